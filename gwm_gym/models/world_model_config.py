"""The world model's config: which networks it has and how they fit together, checked on construction.

Dimensions: M tokens, C latent channels, K tasks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from gwm_gym.capture.protocol import StateLayout, family_of
from gwm_gym.data.scenes import SceneConfig
from gwm_gym.models.checkpoint import config_from_dict
from gwm_gym.models.dit import DiTConfig, condition_dim, point_count
from gwm_gym.models.edm import EDMConfig
from gwm_gym.models.guidance import GuidanceConfig
from gwm_gym.models.reward import RewardHeadConfig, reward_reads_latents
from gwm_gym.models.state import StateHeadConfig
from gwm_gym.models.task_input import TASK_INPUTS, task_count, task_told
from gwm_gym.models.transition import TransitionConfig
from gwm_gym.models.vae import GaussianVAEConfig

_DEFAULT_HEAD: Any = object()
"""Default of ``WorldModelConfig.state`` and ``.transition``, replaced by a head sized from the other configs (None
means none)."""


@dataclass(frozen=True)
class WorldModelConfig:
    """Everything needed to rebuild a world model (its weights aside).

    Attributes:
        task: the (first) task the model was trained on (its family's state layout sizes the state parts).
        tasks: every task the model covers, ``task`` first, all of one family and state layout; empty (the
            default) means ``(task,)``, which is what the field holds after construction.
        task_input: how a model of several tasks tells them apart (:mod:`gwm_gym.models.task_input`):
            ``"embedding"``, a task embedding for the DiT and a one-hot task input for the transition and reward head
            (their ``num_tasks`` is then K, the task count; 0 for a single task), or ``"scene"``, none (the task shows
            only in the scene; the reward head must then read the latents, as the state alone does not say which
            task pays).
        protocol: the capture protocol of its data (``gwm_gym.data.ProtocolConfig`` as a dict).
        scenes: how frames become scenes (reconstruction, N, rendering).
        vae: the Gaussian VAE. dit: the latent DiT. edm: diffusion training and sampling.
        reward: the reward and success head; by default it takes the task's flat state (``state_dim`` S, 39 for
            MetaWorld) when the model has a state head, and none otherwise, and reads the latents unless the model has a
            state transition (then its rewards are functions of the state alone).
        state: the state head; by default one sized like the reward head; None: no state head (checkpoints
            trained before state heads existed).
        residual: the diffusion models the change x_t+1 - x_t (normalised by its own dataset statistics), not
            x_t+1; copying the last frame is then the zero prediction. One training step of the DiT on reach-v3
            was 27x worse than copying in latent MSE after 250 steps when predicting x_t+1 directly.
        delta_context: the DiT sees its T context frames as the T - 1 normalised changes between consecutive
            frames followed by the last frame (see :meth:`GaussianWorldModel.dynamics_context`): the motion is
            then on the same unit scale as the target instead of a few percent of each token.
        transition: the state transition (next observation from the current one and the actions); by default
            one with the DiT's action history when the model has a state head, and none otherwise. With it the
            DiT is conditioned on the robot state (``dit.state_dim`` :func:`condition_dim`), and the dream
            advances its state with it instead of reading the state off the predicted latents.
        guidance: state guidance of the dream's frames (:mod:`gwm_gym.models.guidance`): after each DiT sample,
            gradient steps pull the hand the state head reads in the frame to the transition's; needs a state
            transition; off by default.
        carry_hand: the dream carries the start frame's own Gaussians within this radius of the hand (metres) with
            its predicted hand (:mod:`gwm_gym.models.carry`); needs a state transition; 0 (the default): off.
    """

    task: str
    protocol: dict[str, Any]
    tasks: tuple[str, ...] = ()
    task_input: str = "embedding"
    scenes: SceneConfig = field(default_factory=SceneConfig)
    vae: GaussianVAEConfig = field(default_factory=GaussianVAEConfig)
    dit: DiTConfig | None = None
    edm: EDMConfig = field(default_factory=EDMConfig)
    reward: RewardHeadConfig | None = None
    residual: bool = True
    delta_context: bool = True
    state: StateHeadConfig | None = _DEFAULT_HEAD
    transition: TransitionConfig | None = _DEFAULT_HEAD
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    carry_hand: float = 0.0

    def __post_init__(self) -> None:
        C, M = self.vae.latent_dim, self.vae.num_tokens
        self._check_tasks()
        layout = self.layout
        condition = condition_dim(layout)
        K, actions = self.num_tasks, family_of(self.task).action_dim
        if self.transition is _DEFAULT_HEAD:  # with a state head, unless a DiT without state input is given
            dit = self.dit or DiTConfig(token_dim=C, num_tokens=M, state_dim=condition, action_dim=actions)
            wanted = self.state is not None and dit.state_dim > 0
            object.__setattr__(self, "transition", TransitionConfig(
                dit.action_dim, dit.action_history, velocity_input=layout.previous is not None, num_tasks=K)
                if wanted else None)
        if self.dit is None:
            object.__setattr__(self, "dit", DiTConfig(token_dim=C, num_tokens=M, action_dim=actions,
                                                      state_dim=condition if self.transition else 0, num_tasks=K))
        if self.state is _DEFAULT_HEAD:
            width, frequencies = (self.reward.width, self.reward.fourier_frequencies) if self.reward else (128, 4)
            object.__setattr__(self, "state", StateHeadConfig(token_dim=C, width=width, fourier_frequencies=frequencies,
                                                              state_dim=layout.current_dim))
        if self.reward is None:  # with a state transition the state alone, else the latents too
            state_dim = 0 if self.state is None else layout.dim
            latent_input = reward_reads_latents(False, transition=self.transition is not None, state=bool(state_dim),
                                                tasks=self.tasks, task_input=self.task_input)
            object.__setattr__(self, "reward", RewardHeadConfig(token_dim=C, action_dim=self.dit.action_dim,
                                                                state_dim=state_dim, latent_input=latent_input,
                                                                num_tasks=K))
        if (self.dit.token_dim, self.dit.num_tokens, self.reward.token_dim) != (C, M, C) or (
            self.state is not None and self.state.token_dim != C
        ):
            raise ValueError(f"dit, reward and state must use the VAE's tokens (M={M}, C={C}): {self.dit}, "
                             f"{self.reward}, {self.state}")
        if self.reward.state_dim and self.state is None:
            raise ValueError(f"reward.state_dim {self.reward.state_dim} needs a state head (the dream feeds the "
                             "reward head the state head's predictions); pass state= or reward.state_dim=0")
        if self.transition is not None:
            if self.state is None:
                raise ValueError("a state transition needs a state head (the dream starts from real states)")
            A, D = self.dit.action_history, self.dit.action_dim
            if (self.transition.action_history, self.transition.action_dim) != (A, D):
                raise ValueError(f"transition must see the DiT's actions (A={A}, D={D}): {self.transition}")
        if self.dit.state_dim not in (0, condition) or bool(self.dit.state_dim) != (self.transition is not None):
            raise ValueError(f"dit.state_dim must be {condition} with a transition and 0 without, got "
                             f"{self.dit.state_dim} (transition {self.transition})")
        if self.vae.hand_tokens and self.transition is None:
            raise ValueError("a VAE with hand tokens decodes around the hand of each frame: the dream needs a state "
                             "transition to say where the hand goes")
        if self.guidance.steps and self.transition is None:
            raise ValueError("guidance pulls the frames to the state transition's hand: it needs a state transition")
        if self.carry_hand < 0 or (self.carry_hand and self.transition is None):
            raise ValueError(f"carry_hand must be >= 0 metres and needs a state transition (it carries splats with "
                             f"the predicted hand), got {self.carry_hand} (transition {self.transition})")
        if self.dit.point_inputs not in (0, point_count(layout)) or (self.dit.point_inputs and not self.transition):
            raise ValueError(f"dit.point_inputs must be 0, or {point_count(layout)} (the hand and object of "
                             f"{self.task}, at two frames) with a state transition, got {self.dit.point_inputs}")
        if self.state is not None and self.state.state_dim != layout.current_dim:
            raise ValueError(f"state.state_dim must be {layout.current_dim}, the current state of {self.task}, got "
                             f"{self.state.state_dim}")
        if self.reward.state_dim not in (0, layout.dim):
            raise ValueError(f"reward.state_dim must be 0 or {layout.dim}, the state of {self.task}, got "
                             f"{self.reward.state_dim}")
        heads = {"dit": self.dit, "reward": self.reward, "transition": self.transition}
        wrong = {name: head.num_tasks for name, head in heads.items() if head is not None and head.num_tasks != K}
        if wrong:
            raise ValueError(f"with {len(self.tasks)} task(s) and task_input {self.task_input!r} every num_tasks must "
                             f"be {K}, got {wrong}")
        if not task_told(self.tasks, self.task_input) and not self.reward.latent_input:
            raise ValueError("a model of several tasks with task_input 'scene' needs a reward head over the latents "
                             "(reward.latent_input): the state alone does not say which task pays")

    def _check_tasks(self) -> None:
        """Fill ``tasks`` and refuse tasks of other families or layouts, repeated ones, or an unknown input."""
        if self.task_input not in TASK_INPUTS:
            raise ValueError(f"task_input must be one of {TASK_INPUTS}, got {self.task_input!r}")
        tasks = tuple(self.tasks) or (self.task,)
        if tasks[0] != self.task or len(set(tasks)) < len(tasks):
            raise ValueError(f"tasks must be distinct and begin with task {self.task!r}, got {list(tasks)}")
        layout = family_of(self.task).state_layout(self.task)
        other = [t for t in tasks if family_of(t).state_layout(t) != layout]
        if other:
            raise ValueError(f"one model covers tasks of one family and state layout: {other} differ from "
                             f"{self.task!r}")
        object.__setattr__(self, "tasks", tasks)

    @property
    def num_tasks(self) -> int:
        """K, the ``num_tasks`` of the networks that read the task: the task count with ``task_input`` "embedding"
        and several tasks, else 0."""
        return task_count(self.tasks, self.task_input)

    @property
    def layout(self) -> StateLayout:
        """The layout of the task's flat state (from its family)."""
        return family_of(self.task).state_layout(self.task)

    @property
    def heads(self) -> list[str]:
        """The model's heads besides the VAE: ``"dynamics"``, ``"reward"`` and, where present, ``"state"`` and
        ``"transition"``."""
        return ["dynamics", "reward"] + (["state"] if self.state is not None else []) + (
            ["transition"] if self.transition is not None else [])

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> WorldModelConfig:
        """Inverse of :meth:`to_dict`, checked field by field (:func:`~gwm_gym.models.checkpoint.config_from_dict`)."""
        return config_from_dict(cls, d)
