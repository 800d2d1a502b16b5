"""The settings of a ``gwm-gym train`` run (:class:`TrainConfig`, its stages and size presets) and the world model
they build (:func:`world_model_config`).

``TrainConfig`` is flat where the model configs it builds are not: its fields are the command's flags
(``--dit-width``, ``--transition-gate``) and the record of every run state and checkpoint
(``training.config``), and :func:`world_model_config` fills the model's configs from them and from the task.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from gwm_gym.capture import family_of
from gwm_gym.data import ExplorationConfig, ProtocolConfig
from gwm_gym.data.scenes import SceneConfig
from gwm_gym.device import check_precision
from gwm_gym.models.dit import DiTConfig, condition_dim, point_count
from gwm_gym.models.edm import EDMConfig
from gwm_gym.models.reward import RewardHeadConfig, reward_reads_latents
from gwm_gym.models.state import StateHeadConfig
from gwm_gym.models.task_input import TASK_INPUTS, task_count
from gwm_gym.models.transition import LOSS_SCALES, TransitionConfig
from gwm_gym.models.vae import GaussianVAEConfig, VAELossConfig
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.resume import resume_free

STAGES = ("vae", "state", "transition", "dynamics", "reward")
"""the stages in training order; stage ``name`` is configured by ``TrainConfig.<name>_stage``"""


@dataclass
class StageConfig:
    """One optimisation stage."""

    steps: int
    """optimiser steps (0 skips the stage)"""
    batch: int
    """samples per step"""
    lr: float
    """peak learning rate (linear warm-up over the first 5 %, cosine decay to 10 %)"""


@dataclass(frozen=True)
class SizePreset:
    """The model sizes of a named preset."""

    vae: GaussianVAEConfig
    dit_width: int
    dit_depth: int
    dit_heads: int


PRESETS: dict[str, SizePreset] = {
    "cpu-small": SizePreset(GaussianVAEConfig(latent_dim=16), dit_width=128, dit_depth=4, dit_heads=4),
    "paper": SizePreset(GaussianVAEConfig(num_tokens=512, gaussians_per_token=4, latent_dim=16, width=512, heads=8,
                                          encoder_layers=2, decoder_layers=6),
                        dit_width=512, dit_depth=6, dit_heads=8),
}
"""``cpu-small``: the defaults, sized to train on a 2-core CPU in about two hours. ``paper``: the paper's 2048
Gaussians into 512 latent tokens (4 Gaussians decoded per token), and, as the paper gives no DiT or VAE width,
the width, depth and heads of its policy transformer (512, 6, 8) for the DiT and the VAE's width and heads; a GPU
configuration (see bench/presets.py for its cost here)."""


# a resume may change where the run lives and how fast it goes, not what it learns
@resume_free("out", "progress", "threads", "workers", "tensorboard", "device", "precision")
@dataclass
class TrainConfig:
    """Train a task's world model: collect data if needed, then the VAE, state head, dynamics and reward head
    (resumable)."""

    task: str = "reach-v3"
    """task of any family (e.g. reach-v3, FetchReach-v4)"""
    tasks: tuple[str, ...] = ()
    """several tasks of one family for one model (each collected to ``episodes`` episodes, with ``state_episodes``
    state episodes of its own; the first becomes ``task``); empty: ``task`` alone"""
    task_input: str = "embedding"
    """how a model of several tasks tells them apart (``gwm_gym.models.task_input``): "embedding" (a task embedding
    in the DiT, a one-hot task input to the transition and reward head) or "scene" (none: the task shows only in the
    scene, and the reward head reads the latents)"""
    data: Path = Path("runs/data")
    """dataset root; collected (or extended) to ``episodes`` episodes of the task first"""
    out: Path | None = None
    """checkpoint directory; default runs/models/<task> (several tasks: their names joined by "+")"""
    episodes: int = 60
    """episodes of the task in the dataset"""
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """the behaviour policy of the dataset's collected episodes (a dataset that already holds episodes must have
    been collected with the same; e.g. ``--exploration.random-episode-share 0.5 --exploration.random-process mixed``
    for a dataset where half the episodes act at random, so that the action, not the expert's plan, explains the
    motion the dynamics learn)"""
    workers: int = 2
    """collection worker processes"""
    max_episode_steps: int | None = None
    """agent steps per episode of the collected data; None: the task family's (MetaWorld 100, Fetch 50)"""
    val_fraction: float = 0.1
    """share of episodes held out for validation and evaluation"""
    seed: int = 0
    """seed of collection, initialisation and batches"""
    threads: int = 2
    """torch CPU threads"""
    device: str = "auto"
    """where the model and the dataset live (auto, cpu, cuda, cuda:N; auto: the GPU when there is one); under
    torchrun a CUDA device means each process's own GPU (``LOCAL_RANK``), over nccl"""
    precision: str = "fp32"
    """"fp32", or "bf16": bfloat16 autocast of the training steps (matrix products in bfloat16, weights, optimiser
    and losses in float32; for GPUs with bfloat16 units)"""
    scenes: SceneConfig = field(default_factory=SceneConfig)
    """how frames become scenes; a workspace bound left unset (None) is the task family's"""
    vae: GaussianVAEConfig = field(default_factory=lambda: GaussianVAEConfig(latent_dim=16))
    dit_width: int = PRESETS["cpu-small"].dit_width
    """latent DiT width"""
    dit_depth: int = PRESETS["cpu-small"].dit_depth
    """latent DiT blocks"""
    dit_heads: int = PRESETS["cpu-small"].dit_heads
    """latent DiT attention heads"""
    context_frames: int = DiTConfig.context_frames
    """past frames the DiT sees (``DiTConfig.context_frames``; a dream starts with its first frame repeated that
    often); the DiT sees the actions the state transition sees (``TransitionConfig.action_history``, the last two)
    whatever it is"""
    preset: str = "cpu-small"
    """model sizes (``PRESETS``): "cpu-small" (the defaults) or "paper" (512 tokens, DiT width 512, depth 6); a
    preset sets each of ``vae``, ``dit_width``, ``dit_depth`` and ``dit_heads`` left at its cpu-small value"""
    positions: str = "xyz"
    """RoPE over token anchors ("xyz") or token index ("index")"""
    point_inputs: bool = False
    """the DiT also gets the hand's and object's offsets from each token's anchor, at the last context frame and
    the target frame (``DiTConfig.point_inputs``; needs a state transition and positions "xyz")"""
    edm: EDMConfig = field(default_factory=lambda: EDMConfig(p_mean=0.5))
    """diffusion noise and sampler; the training noise sits higher than the paper's P_mean -0.4 because a
    3-step sampler from sigma 5 returns mostly what the network learned at high noise, the residual's mean"""
    vae_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=1500, batch=8, lr=1e-3))
    vae_temporal: float = VAELossConfig.temporal_weight
    """weight of the VAE's temporal term (``VAELossConfig.temporal_weight``): each batch is then batch // 2 frames and
    their successors, and a posterior mean's change between the two costs, in units of each channel's spread, so
    that a code changes only where the renders need it; 0: single frames, no such term"""
    vae_foreground: float = VAELossConfig.foreground_weight
    """extra weight of the VAE's render error on the pixels where the real frame is not the task's static background
    (``VAELossConfig.foreground_weight``: the arm, its fingers and the objects, a small part of every frame); 0: every
    pixel alike"""
    state_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=600, batch=32, lr=1e-3))
    """the state head (frames' latents -> robot and object state); 0 steps: a model without a state head, whose
    reward head takes no state observation"""
    transition_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, batch=64, lr=1e-3))
    """the state transition (observation and actions -> next observation), trained through its own predictions;
    0 steps: none, and the DiT takes no robot state (needs the state head)"""
    transition_horizon: int = 8
    """steps of each open-loop rollout the state transition is trained on"""
    transition_gate: bool = TransitionConfig.still_gate
    """the state transition's still gate (``TransitionConfig.still_gate``): what nothing touches stays put"""
    transition_loss_scale: str = TransitionConfig.loss_scale
    """what the transition's rollout loss divides each dim's error by: "state" (the spread of its values) or
    "change" (the spread of its change in a step; ``TransitionConfig.loss_scale``)"""
    transition_ensemble: int = TransitionConfig.ensemble
    """members of the state transition (``TransitionConfig.ensemble``): the dream steps by their mean and reports
    their disagreement"""
    transition_hand_target: bool = TransitionConfig.hand_target
    """the state transition also tracks the point the hand is driven to (``TransitionConfig.hand_target``; the
    family's :class:`~gwm_gym.capture.HandTarget`, MetaWorld's mocap target), which the flat state lacks"""
    carry_hand: float = 0.0
    """the dream carries each start frame's own Gaussians within this radius (metres) of the hand with its predicted
    hand (``WorldModelConfig.carry_hand``; needs a state transition; 0: off); the bank keeps them per start"""
    state_episodes: int = 200
    """capture-free episodes of the task (the simulator's states and actions, no frames: about a minute for 200 here)
    that the state transition trains on besides the dataset's; their layouts and actions come from a seed stream
    of their own (``gwm_gym.data.collection.STATE_STREAM``), so they share none with any dataset"""
    state_exploration: ExplorationConfig = field(
        default_factory=lambda: ExplorationConfig(random_episode_share=0.5, random_process="mixed"))
    """the behaviour policy of the state episodes; half of them random, each either Ornstein-Uhlenbeck, so the
    transition sees the arm go where no expert takes it (to the workspace's bounds, say) as a trained agent may,
    or independent per step, as an agent's early exploration acts (a transition trained on Ornstein-Uhlenbeck
    random actions alone misled a dream-trained SAC on button-press-topdown-v3 from its first updates)"""
    dynamics_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=2500, batch=32, lr=5e-4))
    reward_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, batch=32, lr=1e-3))
    """the reward head (3000 steps of batch 32 took 2 minutes here with a head over the state alone; 600 of batch 16
    took 2-2.5 minutes with one that reads the latents too)"""
    dynamics_rollout: int = 0
    """own predictions in the context of half of each dynamics batch from the stage's second half on (the first half
    trains on real contexts alone, so that the rollouts start from a DiT that predicts): those windows (R or more
    frames into their episode) start from the real context R frames earlier, the DiT samples R frames from it with
    the real actions and states, and it learns the real next frame from where its own rollout left it, the lag that
    compounds in an open-loop dream included; 0: real contexts only"""
    state_noise: float = 0.005
    """std of the Gaussian noise added to the robot states the DiT is conditioned on in training (metres, or
    gripper units), so that it tolerates the transition's errors in the dream"""
    reward_window: int = 32
    """transitions per reward-head training sequence"""
    reward_latents: bool = False
    """the reward head also reads the frames' latents and the previous reward (the paper's head over latent
    transitions; always so without a state transition); by default a model with one predicts rewards from the
    state observations alone, trained on the state episodes as well, so an agent in the dream cannot earn reward
    from what the frames look like"""
    bank_size: int = 64
    """start contexts stored in the checkpoint"""
    checkpoint_every: int = 250
    """steps between resumable saves (and validations)"""
    progress: bool = True
    """show progress bars"""
    tensorboard: bool = True
    """write each stage's losses, learning rate, steps per second and validation metrics as TensorBoard scalars
    (tags ``<stage>/<name>``) to ``<out>/tensorboard``"""
    init: Path | None = None
    """a checkpoint of the same task, VAE and scenes whose ``init_stages`` this run takes instead of training them
    (e.g. to retrain the heads and dynamics of a shipped model: its directory, see ``gwm_gym.CHECKPOINTS``)"""
    init_stages: tuple[str, ...] = ("vae",)
    """the stages whose weights come from ``init`` (the VAE always: every other stage reads its latents); each needs
    the same settings in ``init`` as in this run (e.g. ``vae state dynamics reward`` retrains only the transition)"""
    init_continue: tuple[str, ...] = ()
    """stages of ``init_stages`` that train on from the taken weights for their own ``steps`` (a warm start, e.g. a
    longer VAE: ``--init-stages vae transition --init-continue vae --vae-stage.steps 3000``); a continued VAE changes
    the latents, so the stages that read them (state, dynamics, a reward head over latents) cannot be taken beside it"""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {self.preset!r}")
        check_precision(self.precision)
        self.tasks = tuple(self.tasks)
        if self.tasks:
            self.task = self.tasks[0]
        if self.task_input not in TASK_INPUTS:
            raise ValueError(f"task_input must be one of {TASK_INPUTS}, got {self.task_input!r}")
        small, chosen = PRESETS["cpu-small"], PRESETS[self.preset]
        for name in ("vae", "dit_width", "dit_depth", "dit_heads"):
            if getattr(self, name) == getattr(small, name):
                setattr(self, name, getattr(chosen, name))
        if self.out is None:
            self.out = Path("runs/models") / "+".join(self.run_tasks)
        if self.scenes.reconstruct.num_gaussians not in (None, self.scenes.num_gaussians):
            # the scenes' reconstructor always reduces to scenes.num_gaussians (build_task_scenes)
            raise ValueError(f"scenes.reconstruct.num_gaussians {self.scenes.reconstruct.num_gaussians} differs from "
                             f"scenes.num_gaussians {self.scenes.num_gaussians}, which sets the Gaussians per frame: "
                             "set --scenes.num-gaussians instead and leave --scenes.reconstruct.num-gaussians unset")
        self.scenes = replace(self.scenes, reconstruct=self.scenes.reconstruct.for_task(self.task))
        if self.episodes < 2:
            raise ValueError(f"episodes must be >= 2 (one for validation), got {self.episodes}")
        if self.transition_stage.steps > 0 and self.state_stage.steps == 0:
            raise ValueError("the state transition needs the state head: transition_stage.steps > 0 with "
                             "state_stage.steps 0")
        if self.point_inputs and (self.transition_stage.steps == 0 or self.positions != "xyz"):
            raise ValueError("point_inputs place the hand and object relative to each token's anchor: they need the "
                             f"state transition (transition_stage.steps > 0, got {self.transition_stage.steps}) "
                             f"and positions 'xyz' (got {self.positions!r})")
        if self.vae_foreground < 0:
            raise ValueError(f"vae_foreground must be >= 0, got {self.vae_foreground}")
        if self.vae_temporal < 0 or (self.vae_temporal > 0 and self.vae_stage.batch < 2):
            raise ValueError("vae_temporal must be >= 0, and > 0 needs vae_stage.batch >= 2 (a frame and its "
                             f"successor), got {self.vae_temporal} and {self.vae_stage.batch}")
        if self.transition_horizon < 1 or self.state_noise < 0:
            raise ValueError(f"transition_horizon must be >= 1 and state_noise >= 0, got {self.transition_horizon} "
                             f"and {self.state_noise}")
        if self.transition_loss_scale not in LOSS_SCALES:
            raise ValueError(f"transition_loss_scale must be one of {LOSS_SCALES}, got {self.transition_loss_scale!r}")
        if self.state_episodes < 0:
            raise ValueError(f"state_episodes must be >= 0, got {self.state_episodes}")
        if self.transition_hand_target and family_of(self.task).hand_target(self.task, 1) is None:
            raise ValueError(f"transition_hand_target: {family_of(self.task).name} tasks drive their hand to no "
                             "target of their own (each action moves it directly); train without it")
        if self.transition_ensemble < 1:
            raise ValueError(f"transition_ensemble must be >= 1, got {self.transition_ensemble}")
        steps = ProtocolConfig(max_episode_steps=self.max_episode_steps).resolved(self.task).max_episode_steps
        if not 0 <= self.dynamics_rollout < steps - 1:
            raise ValueError(f"dynamics_rollout must be in [0, {steps - 2}] for episodes of {steps} steps (a window "
                             f"R frames into its episode and its target), got {self.dynamics_rollout}")
        self.init_stages = tuple(self.init_stages)
        unknown = [s for s in self.init_stages if s not in STAGES]
        if unknown or "vae" not in self.init_stages or len(set(self.init_stages)) < len(self.init_stages):
            raise ValueError(f"init_stages must be distinct stages of {STAGES}, the VAE among them, got "
                             f"{self.init_stages}")
        self.init_continue = tuple(self.init_continue)
        if not set(self.init_continue) <= set(self.init_stages):
            raise ValueError(f"init_continue {self.init_continue} must be among init_stages {self.init_stages}")
        readers = ("state", "dynamics", "reward") if self.reward_latent_input else ("state", "dynamics")
        stale = [s for s in readers if s in self.init_stages and s not in self.init_continue]
        if "vae" in self.init_continue and stale:
            raise ValueError(f"a continued VAE changes the latents that {', '.join(stale)} read: train them here (drop "
                             "them from init_stages) or continue them too")

    @property
    def run_tasks(self) -> tuple[str, ...]:
        """The tasks the run trains on: ``tasks``, or ``task`` alone."""
        return self.tasks or (self.task,)

    @property
    def reward_latent_input(self) -> bool:
        """Whether the reward head reads the latents (:func:`~gwm_gym.models.reward.reward_reads_latents`): asked to
        (``reward_latents``), or without a state transition, or in a model of several tasks that does not tell them
        apart (only the scene shows the task)."""
        return reward_reads_latents(self.reward_latents, transition=self.transition_stage.steps > 0,
                                    state=self.state_stage.steps > 0, tasks=self.run_tasks,
                                    task_input=self.task_input)


def world_model_config(config: TrainConfig, protocol: ProtocolConfig) -> WorldModelConfig:
    """The model a run of ``config`` trains, on episodes of ``protocol`` (resolved)."""
    with_state, with_transition = config.state_stage.steps > 0, config.transition_stage.steps > 0
    family = family_of(config.task)
    layout = family.state_layout(config.task)
    K = task_count(config.run_tasks, config.task_input)
    dit = DiTConfig(token_dim=config.vae.latent_dim, num_tokens=config.vae.num_tokens, action_dim=family.action_dim,
                    width=config.dit_width, depth=config.dit_depth, heads=config.dit_heads, positions=config.positions,
                    context_frames=config.context_frames, action_history=TransitionConfig.action_history,
                    state_dim=condition_dim(layout) if with_transition else 0, num_tasks=K,
                    point_inputs=point_count(layout) if config.point_inputs else 0)  # with a transition (checked)
    return WorldModelConfig(
        task=config.task,
        protocol=asdict(protocol),
        tasks=config.run_tasks,
        task_input=config.task_input,
        scenes=config.scenes,
        vae=config.vae,
        dit=dit,
        edm=config.edm,
        state=StateHeadConfig(token_dim=config.vae.latent_dim, state_dim=layout.current_dim) if with_state else None,
        transition=TransitionConfig(dit.action_dim, dit.action_history, velocity_input=layout.previous is not None,
                                    still_gate=config.transition_gate, loss_scale=config.transition_loss_scale,
                                    num_tasks=K, ensemble=config.transition_ensemble,
                                    hand_target=config.transition_hand_target)
        if with_transition else None,
        reward=RewardHeadConfig(token_dim=config.vae.latent_dim, action_dim=dit.action_dim,
                                state_dim=layout.dim if with_state else 0,
                                latent_input=config.reward_latent_input, num_tasks=K),
        carry_hand=config.carry_hand,
    )
