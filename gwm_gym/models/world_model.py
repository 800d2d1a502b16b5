"""The composed Gaussian World Model: its config, its networks, and how it encodes, dreams, scores and renders.

Dimensions: B batch, N Gaussians, M tokens, C latent channels, T context frames, A action history,
D action dimension, K start contexts in the bank, V cameras, H x W pixels.

Latents outside this module's :meth:`GaussianWorldModel.encode` / :meth:`decode` pair are always the
normalised ones the dynamics works in. Checkpoints are :mod:`gwm_gym.models.checkpoint`'s.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from gwm_gym.camera import Camera
from gwm_gym.capture.protocol import StateLayout, family_of
from gwm_gym.data.scenes import SceneConfig
from gwm_gym.models.carry import CARRIED, hand_splats, place
from gwm_gym.models.checkpoint import CONFIG_FILE as CONFIG_FILE  # re-exported: imported from here before the move
from gwm_gym.models.checkpoint import WEIGHTS_FILE as WEIGHTS_FILE
from gwm_gym.models.checkpoint import HashCache, config_from_dict, load_checkpoint, save_checkpoint
from gwm_gym.models.checkpoint import state_dict_sha256 as state_dict_sha256
from gwm_gym.models.dit import DiT, DiTConfig, condition_dim, point_count
from gwm_gym.models.edm import Denoiser, EDMConfig, LatentNormalizer, sample
from gwm_gym.models.guidance import GuidanceConfig, guide
from gwm_gym.models.noise import Generators
from gwm_gym.models.reward import RewardHead, RewardHeadConfig, RewardOutput, reward_reads_latents
from gwm_gym.models.rollout import autoregressive_rollout
from gwm_gym.models.state import StateHead, StateHeadConfig
from gwm_gym.models.task_input import TASK_INPUTS, task_count, task_told
from gwm_gym.models.transition import StateTransition, TransitionConfig
from gwm_gym.models.vae import GaussianVAE, GaussianVAEConfig
from gwm_gym.render import RenderOutput, rasterize
from gwm_gym.splats import PACKED_DIM, Gaussians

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


class GaussianWorldModel(nn.Module):
    """Encoder, dynamics, reward head, state head (optional) and renderer of one task or several of one family,
    with each task's static background.

    The methods that depend on the task take ``task [B]``, indices into ``config.tasks`` (:meth:`task_index`);
    None means the only task of a single-task model.

    Args:
        config: the model's configuration.
        camera: the V capture cameras of its tasks (the same for all).
        background: ``[V, H, W, 3]`` render of the static backdrop, composited behind every prediction, or
            ``[K, V, H, W, 3]`` one per task of a K-task model (in ``config.tasks`` order; held as ``[K V, H, W,
            3]``, so a single-task model's buffer keeps its shape).
        bank_size: K, start contexts held (filled by training, stored in the checkpoint): latents, anchors,
            past actions, previous reward, and the real policy-camera frame (the dream's appearance memory);
            with a state head also ``bank_obs [K, S]``, the real flat state of the start frame (goal included);
            with several tasks also ``bank_tasks [K]``, the task of each start; with ``config.carry_hand`` also
            ``bank_carried [K, 256, 14]``, the Gaussians each start carries with the hand; with a transition that
            tracks the hand's target (:attr:`hand_target`) also ``bank_targets [K, 3]``, that target at each start.
    """

    config_class: ClassVar[type[WorldModelConfig]] = WorldModelConfig  # what load rebuilds the config as

    def __init__(self, config: WorldModelConfig, camera: Camera, background: Tensor, bank_size: int = 0) -> None:
        super().__init__()
        self.config = config
        self.layout = config.layout
        # One initialisation seed per network, one draw of the caller's generator each: changing one network's size
        # (e.g. the DiT's inputs) leaves every other network's initial weights, and so a seeded run's other stages,
        # as they were.
        def seeded(build: Callable[[], Any]) -> Any:
            seed = int(torch.randint(2**62, ()))
            with torch.random.fork_rng(devices=[]):
                torch.default_generator.manual_seed(seed)  # the CPU generator alone, as forked
                return build()

        self.vae = seeded(lambda: GaussianVAE(config.vae))
        self.normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.delta_normalizer = LatentNormalizer(config.vae.latent_dim, config.edm.sigma_data)
        self.denoiser = seeded(lambda: Denoiser(DiT(config.dit), config.edm.sigma_data))
        self._condition = list(self.layout.condition)  # the state dims the DiT reads
        self._condition_at = [i - self.layout.current.start for i in self._condition]  # in the transition's stats
        self.reward_head = seeded(lambda: RewardHead(config.reward, self.layout))
        self.state_head = seeded(lambda: StateHead(config.state) if config.state is not None else None)
        self.transition = seeded(lambda: StateTransition(config.transition, self.layout)
                                 if config.transition is not None else None)
        T, A, D = config.dit.context_frames, config.dit.action_history, config.dit.action_dim
        M, C = config.vae.num_tokens, config.vae.latent_dim
        self.register_buffer("camera_K", camera.K.float().clone())
        self.register_buffer("camera_world_to_cam", camera.world_to_cam.float().clone())
        self.image_size = (camera.width, camera.height)
        tasks, views = len(config.tasks), camera.K.shape[0]
        if tuple(background.shape[-3:]) != (camera.height, camera.width, 3) or background.numel() != (
                tasks * views * camera.height * camera.width * 3):
            raise ValueError(f"background must be [{tasks}, {views}, {camera.height}, {camera.width}, 3] (tasks, "
                             f"views, H, W, rgb), got {list(background.shape)}")
        self.register_buffer("background", background.float().reshape(tasks * views, *background.shape[-3:]).clone())
        self.register_buffer("bank_latents", torch.zeros(bank_size, T, M, C))
        self.register_buffer("bank_anchors", torch.zeros(bank_size, M, 3))
        self.register_buffer("bank_actions", torch.zeros(bank_size, A - 1, D))
        self.register_buffer("bank_rewards", torch.zeros(bank_size))
        if self.state_head is not None:  # older checkpoints keep their tensor set
            self.register_buffer("bank_obs", torch.zeros(bank_size, self.layout.dim))
        if tasks > 1:
            self.register_buffer("bank_tasks", torch.zeros(bank_size, dtype=torch.long))
        if config.carry_hand:  # each start's Gaussians around the hand (:meth:`carried_splats`)
            self.register_buffer("bank_carried", torch.zeros(bank_size, CARRIED, PACKED_DIM))
        if self.hand_target:
            self.register_buffer("bank_targets", torch.zeros(bank_size, 3))
        width, height = camera.width, camera.height
        self.register_buffer("bank_rgb", torch.zeros(bank_size, height, width, 3, dtype=torch.uint8))  # policy view
        self.hash_cache = HashCache()  # the weights' hash, known from a save or a load until a tensor changes

    @property
    def hand_target(self) -> bool:
        """Whether the model's state transition tracks the hand's target (``TransitionConfig.hand_target``): its
        dreams then hold that target beside the state, from each real start."""
        return self.config.transition is not None and self.config.transition.hand_target

    @property
    def weights_sha256(self) -> str:
        """SHA-256 of the current weights (:func:`state_dict_sha256`): equal hashes mean the same checkpoint (the
        hash known from :meth:`load` or :meth:`save` is reused while no tensor changes, see :class:`HashCache`)."""
        return self.hash_cache.sha256(self)

    @property
    def device(self) -> torch.device:
        """Where the model's weights and buffers are."""
        return self.camera_K.device

    @property
    def camera(self) -> Camera:
        """The capture cameras (float32, on the model's device)."""
        return Camera(self.camera_K, self.camera_world_to_cam, *self.image_size)

    def task_index(self, task: str) -> int:
        """The index of ``task`` in ``config.tasks``.

        Raises:
            ValueError: the model does not cover ``task`` (the message lists the tasks it covers).
        """
        tasks = self.config.tasks
        if task not in tasks:
            raise ValueError(f"the model was trained on {repr(tasks[0]) if len(tasks) == 1 else list(tasks)}, not on "
                             f"{task!r}")
        return self.config.tasks.index(task)

    def bank_starts(self, task: str) -> Tensor:
        """The indices of the bank's starts of ``task`` (all of them for a single-task model)."""
        index = self.task_index(task)
        if len(self.config.tasks) == 1:
            return torch.arange(self.bank_latents.shape[0])
        return (self.bank_tasks == index).nonzero()[:, 0].cpu()

    def encode(self, foreground: Gaussians, anchors: Tensor | None = None,
               obs: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Foreground Gaussians -> ``(normalised latents [B, M, C], anchors [B, M, 3])`` (posterior means).

        Pass the anchors of an episode's first frame for every later frame of it, so token i stays in place, and
        with hand tokens the frames' states ``obs [B, S]``, which move the hand tokens' anchors to each frame.
        """
        if anchors is not None:
            anchors = self.frame_anchors(anchors, obs)
        encoding = self.vae.encode(foreground, anchors=anchors)
        return self.normalizer.normalize(encoding.mean), encoding.anchors

    def hand(self, obs: Tensor | None) -> Tensor | None:
        """The hand positions ``[..., 3]`` of flat states ``obs [..., S]`` when the VAE has hand tokens, else None
        (what :meth:`encode_frames`, :meth:`frame_anchors` and :meth:`decode` take as ``hand``)."""
        if not self.vae.config.hand_tokens or obs is None:
            return None
        return obs[..., self.layout.hand].to(self.device, torch.float32)

    def episode_anchors(self, foreground: Tensor, obs: Tensor | None = None) -> Tensor:
        """``[M, 3]`` anchors of the first of an episode's packed foregrounds ``[F, N, 14]``, used for every
        frame of the episode (see :meth:`encode_frames`): its FPS anchors, then with hand tokens those around the
        hand of its first state ``obs[0]`` (``obs [F, S]`` or ``[S]``; needed then)."""
        hand = self.hand(None if obs is None else obs.reshape(-1, obs.shape[-1])[:1])
        return self.vae.anchors(Gaussians.unpack(foreground[:1]), hand=hand)[0]

    def frame_anchors(self, anchors: Tensor, obs: Tensor | None) -> Tensor:
        """Episode ``anchors [..., M, 3]`` moved to the frames of states ``obs [..., S]``: the hand tokens' anchors
        follow the hand (the anchors unchanged without hand tokens).

        Raises:
            ValueError: hand tokens and no ``obs``.
        """
        return self.vae.follow_hand(anchors, self.hand(obs))

    @torch.no_grad()
    def encode_frames(self, foreground: Tensor, anchors: Tensor, chunk: int = 64, obs: Tensor | None = None) -> Tensor:
        """Raw (unnormalised) posterior means ``[F, M, C]`` of one episode's packed foregrounds ``[F, N, 14]``,
        all encoded with the episode's ``anchors [M, 3]`` (with hand tokens moved to each frame's state of
        ``obs [F, S]``), ``chunk`` frames at a time."""
        frame_anchors = self.frame_anchors(anchors.expand(len(foreground), -1, -1), obs)
        return torch.cat([self.vae.encode(Gaussians.unpack(part), anchors=a).mean
                          for part, a in zip(foreground.split(chunk), frame_anchors.split(chunk))])

    def decode(self, latents: Tensor, anchors: Tensor | None = None, obs: Tensor | None = None,
               carried: Tensor | None = None) -> Gaussians:
        """Normalised latents ``[B, M, C]`` -> foreground Gaussians; with hand tokens around the episode
        ``anchors [B, M, 3]`` moved to the states ``obs [B, S]`` of these frames (both needed then; the VAE
        refuses their absence); with ``carried [B, K, 14]`` (:meth:`carried_splats`) those Gaussians added at the
        hands of ``obs`` (needed then).

        Raises:
            ValueError: ``carried`` without ``obs``.
        """
        if anchors is not None:
            anchors = self.frame_anchors(anchors.expand(len(latents), -1, -1), obs)
        decoded = self.vae.decode(self.normalizer.denormalize(latents), anchors)
        if carried is None:
            return decoded
        if obs is None:
            raise ValueError("carried splats are drawn at the frames' hands: pass the frames' states obs")
        hand = obs[..., self.layout.hand].to(self.device, torch.float32)
        return Gaussians.cat([decoded, place(carried.expand(len(latents), -1, -1), hand)])

    def carried_splats(self, foreground: Tensor, obs: Tensor, radius: float | None = None) -> Tensor | None:
        """``[B, K, 14]`` the Gaussians of the packed start foregrounds ``[B, N, 14]`` within ``radius`` (default
        ``config.carry_hand``) of the hands of their states ``obs [B, S]``, which :meth:`decode` draws at later
        hands (:mod:`gwm_gym.models.carry`); None when the radius is 0."""
        radius = self.config.carry_hand if radius is None else radius
        if not radius:
            return None
        hand = obs[..., self.layout.hand].to(foreground.device, torch.float32)
        return hand_splats(foreground.float(), hand, radius)

    def render(self, foreground: Gaussians, views: list[int] | None = None, task: Tensor | None = None) -> RenderOutput:
        """The full frame of the capture cameras ``views`` (indices; default all, view 0 the policy camera): the
        foreground over the static background of its task (``task [B]``; None for a single-task model).

        Raises:
            ValueError: a model of several tasks is given no ``task``.
        """
        B, tasks, camera = foreground.batch_size, len(self.config.tasks), self.camera
        backgrounds = self.background.reshape(tasks, -1, *self.background.shape[1:])  # [K, V, H, W, 3]
        if views is not None:  # before the per-row pick, which copies
            backgrounds, camera = backgrounds[:, views], camera[views]
        if task is None:
            if tasks > 1:
                raise ValueError(f"this model covers {list(self.config.tasks)}: pass task, [B] indices into them")
            background = backgrounds[0].expand(B, *backgrounds.shape[1:])
        else:
            background = backgrounds[task.to(self.device)]
        background = background.to(foreground.dtype)
        return rasterize(foreground, camera.to(foreground.device), background, self.config.scenes.render)

    def diffusion_target(self, next_latents: Tensor, last_latents: Tensor) -> Tensor:
        """What the diffusion models for a transition: the normalised change (residual) or the next frame."""
        if self.config.residual:
            return self.delta_normalizer.normalize(next_latents - last_latents)
        return next_latents

    def to_frame(self, sampled: Tensor, last_latents: Tensor) -> Tensor:
        """Inverse of :meth:`diffusion_target`: the next frame's latents from a sample."""
        return last_latents + self.delta_normalizer.denormalize(sampled) if self.config.residual else sampled

    def dynamics_context(self, window: Tensor) -> Tensor:
        """What the DiT is conditioned on for a window of frames ``[B, T, M, C]`` (same shape): with
        ``delta_context`` the normalised changes ``x_{i+1} - x_i`` of consecutive frames, then the last frame."""
        if not self.config.delta_context:
            return window
        return torch.cat([self.delta_normalizer.normalize(window[:, 1:] - window[:, :-1]), window[:, -1:]], dim=1)

    def predict(
        self, context: Tensor, history: Tensor, anchors: Tensor, generator: Generators,
        states: Tensor | None = None, edm: EDMConfig | None = None, task: Tensor | None = None,
        points: Tensor | None = None,
    ) -> Tensor:
        """Sample the next frame's latents ``[B, M, C]`` from ``context [B, T, M, C]`` and ``history [B, A, D]``;
        ``generator`` is one, or one per row (see :func:`~gwm_gym.models.edm.sample`);
        a model with a state transition also needs the DiT's ``states`` (:meth:`dynamics_states`), and one whose
        DiT has point inputs its ``points`` (:meth:`dynamics_points`). ``edm`` replaces the model's sampler
        settings (e.g. fewer steps, bfloat16 calls)."""
        edm = edm or self.config.edm
        cond = self.dit_condition(anchors, task, states, points)
        frames = self.dynamics_context(context)
        with torch.autocast(context.device.type, torch.bfloat16, enabled=edm.precision == "bfloat16"), \
                warnings.catch_warnings():  # RMSNorm of bfloat16 inputs runs unfused, as it should here
            warnings.filterwarnings("ignore", "Mismatch dtype between input and weight", UserWarning)
            memory = self.denoiser.network.context_memory(frames, cond.get("positions"))  # once for every call
            sampled = sample(self.denoiser, tuple(context[:, 0].shape), edm, generator, device=context.device,
                             dtype=context.dtype, context=frames, actions=history, context_memory=memory, **cond)
        return self.to_frame(sampled.to(context.dtype), context[:, -1])

    def dit_condition(self, anchors: Tensor, task: Tensor | None = None, states: Tensor | None = None,
                      points: Tensor | None = None) -> dict[str, Tensor]:
        """The DiT's keyword conditioning besides context and actions: the token ``anchors [B, M, 3]`` where its
        positions are xyz, the ``task [B]`` of a model of several, and ``states`` (:meth:`dynamics_states`) and
        ``points`` (:meth:`dynamics_points`) where given, on the anchors' device and dtype."""
        cond = {"positions": anchors} if self.config.dit.positions == "xyz" else {}
        if self.config.dit.num_tasks:
            cond["task"] = task
        if states is not None:
            cond["states"] = states.to(anchors)
        if points is not None:
            cond["points"] = points.to(anchors)
        return cond

    def dynamics_states(self, obs: Tensor, next_obs: Tensor) -> Tensor:
        """The DiT's state input ``[B, 2 c]``: the layout's ``condition`` dims (c of them) of the states
        ``[B, S]`` of the last context frame and of the target frame, normalised by the transition's statistics
        (float32)."""
        if self.transition is None:
            raise ValueError("this model has no state transition; its dynamics take no states")
        mean, std = self.transition.mean[self._condition_at], self.transition.std[self._condition_at]
        parts = [(o[:, self._condition].to(mean) - mean) / std for o in (obs, next_obs)]
        return torch.cat(parts, dim=1)

    def dynamics_points(self, obs: Tensor, next_obs: Tensor) -> Tensor | None:
        """The DiT's point input ``[B, P, 3]`` (metres): the hand, then the object, of the states ``[B, S]`` of the
        last context frame and of the target frame; None for a DiT without point inputs."""
        if not self.config.dit.point_inputs:
            return None
        layout = self.layout
        parts = [layout.hand] + ([layout.object] if layout.object is not None else [])
        return torch.stack([o[:, part].float() for o in (obs, next_obs) for part in parts], dim=1)

    def guided(self, latents: Tensor, anchors: Tensor, obs: Tensor, guidance: GuidanceConfig) -> Tensor:
        """Frames ``latents [B, M, C]`` guided (:func:`~gwm_gym.models.guidance.guide`) to show the hand of the
        states ``obs [B, S]`` as the state head reads it."""
        if not guidance.steps:
            return latents
        layout = self.layout
        hand = slice(layout.hand.start - layout.current.start, layout.hand.stop - layout.current.start)
        with torch.inference_mode(False):
            anchors = anchors.clone()  # a normal tensor, which autograd can save, whatever mode the caller is in
        return guide(latents, lambda x: self.predict_state(x, anchors)[:, hand], obs[:, layout.hand], guidance)

    def dream_step(
        self, context: Tensor, history: Tensor, anchors: Tensor, generator: torch.Generator, obs: Tensor | None,
        edm: EDMConfig | None = None, task: Tensor | None = None, guidance: GuidanceConfig | None = None,
        target: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """One dream transition: ``(next latents [B, M, C], next state [B, S] or None)``; ``edm`` as
        :meth:`predict`'s, ``guidance`` replaces the model's (``config.guidance``), ``target [B, 3]`` the hand's
        target at ``obs`` for a model that tracks it (:attr:`hand_target`; the caller advances its own copy with
        ``transition.next_target``).

        With a state transition the state ``obs [B, S]`` is advanced first and the next frame is drawn
        conditioned on both states, then guided to the new state's hand (:mod:`gwm_gym.models.guidance`); without
        one (older checkpoints) the next frame is drawn first and its current state read off it by the state head,
        the previous half being the last frame's; without a state head either (or with ``obs`` None) no state is
        tracked. The goal is carried unchanged.

        Raises:
            ValueError: a model with a state transition is given no ``obs`` (its DiT needs the states).
        """
        if self.transition is not None:
            if obs is None:
                raise ValueError("this model's dynamics are conditioned on the robot state: pass obs, the "
                                 "observation of the last context frame")
            next_obs = self.transition(obs, history, task, target)
            states, points = self.dynamics_states(obs, next_obs), self.dynamics_points(obs, next_obs)
            frame = self.predict(context, history, anchors, generator, states, edm, task, points)
            return self.guided(frame, anchors, next_obs, guidance or self.config.guidance), next_obs
        frame = self.predict(context, history, anchors, generator, edm=edm, task=task)
        if obs is None or self.state_head is None:
            return frame, None
        current = self.predict_state(frame, anchors).to(obs)
        layout = self.layout
        return frame, layout.assemble(current, obs[:, layout.current], obs[:, layout.goal])

    def sample_spread(
        self, frame: Tensor, context: Tensor, history: Tensor, anchors: Tensor, generator: Generators, draws: int,
        obs: Tensor | None = None, next_obs: Tensor | None = None, edm: EDMConfig | None = None,
        task: Tensor | None = None, guidance: GuidanceConfig | None = None,
    ) -> Tensor:
        """How much the DiT's next frame depends on its sampling noise: ``[B]``, the mean over tokens and channels
        of the standard deviation of ``frame [B, M, C]`` (one draw of :meth:`predict`) and ``draws`` more drawn
        from ``generator`` (one, or one per row: row b's ``draws`` rows then all come from its generator), in
        normalised latent units. A model with a state transition is given the states of the last context frame
        and of the target frame (``obs``, ``next_obs`` [B, S]), as :meth:`dream_step` conditions on them, and
        each extra draw is guided to ``next_obs`` as :meth:`dream_step` guides its frame (``guidance`` as there),
        so that a guided ``frame`` is compared with guided draws."""
        states = points = None
        if self.transition is not None:
            states, points = self.dynamics_states(obs, next_obs), self.dynamics_points(obs, next_obs)

        def repeat(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.repeat_interleave(draws, dim=0)

        rows = generator if isinstance(generator, torch.Generator) else [g for g in generator for _ in range(draws)]
        more = self.predict(repeat(context), repeat(history), repeat(anchors), rows, repeat(states), edm,
                            repeat(task), repeat(points))
        if self.transition is not None:
            more = self.guided(more, repeat(anchors), repeat(next_obs), guidance or self.config.guidance)
        drawn = torch.cat([frame[:, None], more.unflatten(0, (len(frame), draws))], dim=1)
        return drawn.std(dim=1).mean(dim=(-2, -1))

    def rollout(
        self, context: Tensor, actions: Tensor, past_actions: Tensor, anchors: Tensor, generator: torch.Generator,
        obs: Tensor | None = None, task: Tensor | None = None, target: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """Open loop from ``context [B, T, M, C]``, future ``actions [B, H, D]``, ``past_actions [B, A - 1, D]``
        and the state ``obs [B, S]`` of the last context frame (needed by a model with a state transition), with the
        hand's ``target [B, 3]`` there for a model that tracks it (:attr:`hand_target`): :meth:`dream_step` stepped
        by :func:`~gwm_gym.models.rollout.autoregressive_rollout`.

        Returns:
            ``(latents [B, H, M, C], states [B, H, S] or None)`` of the H predicted frames.

        Raises:
            ValueError: a model with a state transition is given no ``obs``.
        """
        observed: list[Tensor] = []
        targets = [target]

        def step(window: Tensor, history: Tensor) -> Tensor:
            frame, next_obs = self.dream_step(window, history, anchors, generator, observed[-1] if observed else obs,
                                              task=task, target=targets[-1])
            if next_obs is not None:
                observed.append(next_obs)
            if targets[-1] is not None:
                targets.append(self.transition.next_target(targets[-1], history[:, -1], task))
            return frame

        frames = autoregressive_rollout(step, context, actions, past_actions)
        return frames, torch.stack(observed, dim=1) if observed else None

    def reward(
        self, latents: Tensor, actions: Tensor, previous_reward: Tensor, anchors: Tensor,
        state: tuple[Tensor, Tensor] | None = None, *, observation: Tensor | None = None, task: Tensor | None = None,
    ) -> RewardOutput:
        """Reward and success of transitions; see :meth:`gwm_gym.models.reward.RewardHead.forward` (a head with
        ``state_dim > 0`` needs ``observation``, e.g. from :meth:`observations`)."""
        return self.reward_head(latents, actions, previous_reward, anchors, state, observation=observation, task=task)

    def predict_state(self, latents: Tensor, anchors: Tensor) -> Tensor:
        """The current state ``[B, s]`` (the layout's current part, in the task's units) of frames given by
        their normalised latents ``[B, M, C]`` and anchors ``[B, M, 3]``.

        Raises:
            ValueError: the model has no state head, or the shapes do not fit it.
        """
        if self.state_head is None:
            raise ValueError("this model has no state head (checkpoint trained before state heads existed); "
                             "retrain it with `gwm-gym train`")
        return self.state_head(latents, anchors)

    def observations(self, latents: Tensor, anchors: Tensor, goal: Tensor, previous: Tensor | None = None) -> Tensor:
        """The flat states ``[B, L, S]`` of a sequence of frames as the dream knows them: each frame's predicted
        current state, the previous frame's prediction as its previous part (where the layout has one), and the
        real goal.

        Args:
            latents: ``[B, L, M, C]`` consecutive frames (normalised latents).
            anchors: ``[B, M, 3]``.
            goal: ``[B, 3]`` the episode's goal, metres.
            previous: ``[B, s]`` the state of the frame before the first, or None for an episode's start (where
                MetaWorld's previous half equals the current one).

        Raises:
            ValueError: the model has no state head, or the shapes do not fit.
        """
        B, L, M, C = latents.shape
        current = self.predict_state(latents.reshape(B * L, M, C), anchors.repeat_interleave(L, dim=0))
        current = current.reshape(B, L, -1)
        first = current[:, :1] if previous is None else previous[:, None]
        previous = torch.cat([first, current[:, :-1]], dim=1)
        return self.layout.assemble(current, previous, goal[:, None].expand(B, L, -1))

    @property
    def heads(self) -> list[str]:
        """The model's heads besides the VAE (:attr:`WorldModelConfig.heads`), recorded by :meth:`save`."""
        return self.config.heads

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write the checkpoint ``path`` (:func:`~gwm_gym.models.checkpoint.save_checkpoint`); returns ``path``."""
        return save_checkpoint(self, path, extra)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> GaussianWorldModel:
        """The model of the checkpoint ``path`` (:func:`~gwm_gym.models.checkpoint.load_checkpoint`)."""
        return load_checkpoint(cls, path, device)
