"""``gwm-gym train``: collect (or reuse) a dataset, then train the VAE, the state head, the state transition, the
latent dynamics and the reward head.

Dimensions: E episodes, F frames per episode, N Gaussians, M tokens, C latent channels, T context frames,
A action history, D action dimension, V cameras, H x W pixels.

Stages run in order and each is resumable: every ``checkpoint_every`` steps the stage's weights, optimiser
and generator state go to ``<out>/train_state.pt`` (written atomically, loaded with ``weights_only=True``),
and a restarted run continues from there, ending with exactly the weights of an uninterrupted run; a stop request
(:mod:`gwm_gym.interrupts`: the command's SIGINT or SIGTERM) saves the state at the next step and stops. The state
records the run's settings and episodes (:mod:`gwm_gym.train_state`); a resume whose settings differ is refused
with the list of differences, and so is a resume on other episodes (a dataset that gained agent episodes, say). The
finished model is ``<out>`` as a checkpoint directory. Every stage's losses, learning rate, steps per second and
validation metrics also go to TensorBoard event files in ``<out>/tensorboard`` (``tensorboard --logdir <out>``).
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import tqdm

from gwm_gym.capture import family_of
from gwm_gym.data import CollectConfig, ExplorationConfig, ProtocolConfig, collect, episode_split, open_dataset
from gwm_gym.data.collection import state_episodes
from gwm_gym.data.runs import BehaviourRun
from gwm_gym.data.scenes import EpisodeScenes, SceneConfig, TaskScenes, build_task_scenes
from gwm_gym.device import autocast, check_precision
from gwm_gym.distributed import BatchDraw, Processes
from gwm_gym.interrupts import StopRequest
from gwm_gym.metrics import psnr
from gwm_gym.models.dit import DiTConfig
from gwm_gym.models.edm import EDMConfig, edm_loss
from gwm_gym.models.noise import Generators, normal
from gwm_gym.models.reward import RewardHeadConfig, RewardOutput
from gwm_gym.models.rollout import context_window, dynamics_windows
from gwm_gym.models.state import StateHeadConfig, position_errors
from gwm_gym.models.task_input import TASK_INPUTS, task_count, task_told
from gwm_gym.models.transition import LOSS_SCALES, StateTransition, TransitionConfig
from gwm_gym.models.vae import GaussianVAEConfig, VAELossConfig, vae_loss
from gwm_gym.models.world_model import GaussianWorldModel, WorldModelConfig, condition_dim, point_count
from gwm_gym.reconstruct import Workspace
from gwm_gym.render import RenderOutput
from gwm_gym.splats import Gaussians
from gwm_gym.train_state import STATE_FILE, Checkpoint, check_resume, load_state, run_record, start_over

STAGES = ("vae", "state", "transition", "dynamics", "reward")
"""the stages in training order; stage ``name`` is configured by ``TrainConfig.<name>_stage``"""
TENSORBOARD_DIR = "tensorboard"
"""the folder of ``<out>`` that holds the run's TensorBoard event files"""
LOG_EVERY = 10
"""training steps between TensorBoard points of the losses, learning rate and steps per second"""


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
    """how frames become scenes; a workspace left at its default (MetaWorld's) becomes the task family's"""
    vae: GaussianVAEConfig = field(default_factory=lambda: GaussianVAEConfig(latent_dim=16))
    dit_width: int = 128
    """latent DiT width"""
    dit_depth: int = 4
    """latent DiT blocks"""
    dit_heads: int = 4
    """latent DiT attention heads"""
    context_frames: int = 2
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
    vae_temporal: float = 0.0
    """weight of the VAE's temporal term (``VAELossConfig.temporal_weight``): each batch is then batch // 2 frames and
    their successors, and a posterior mean's change between the two costs, in units of each channel's spread, so
    that a code changes only where the renders need it; 0: single frames, no such term"""
    state_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=600, batch=32, lr=1e-3))
    """the state head (frames' latents -> robot and object state); 0 steps: a model without a state head, whose
    reward head takes no state observation"""
    transition_stage: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, batch=64, lr=1e-3))
    """the state transition (observation and actions -> next observation), trained through its own predictions;
    0 steps: none, and the DiT takes no robot state (needs the state head)"""
    transition_horizon: int = 8
    """steps of each open-loop rollout the state transition is trained on"""
    transition_gate: bool = False
    """the state transition's still gate (``TransitionConfig.still_gate``): what nothing touches stays put"""
    transition_loss_scale: str = "state"
    """what the transition's rollout loss divides each dim's error by: "state" (the spread of its values) or
    "change" (the spread of its change in a step; ``TransitionConfig.loss_scale``)"""
    transition_ensemble: int = 1
    """members of the state transition (``TransitionConfig.ensemble``): the dream steps by their mean and reports
    their disagreement"""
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
        if self.scenes.reconstruct.workspace == Workspace():
            reconstruct = replace(self.scenes.reconstruct, workspace=Workspace.of_task(self.task))
            self.scenes = replace(self.scenes, reconstruct=reconstruct)
        if self.episodes < 2:
            raise ValueError(f"episodes must be >= 2 (one for validation), got {self.episodes}")
        if self.transition_stage.steps > 0 and self.state_stage.steps == 0:
            raise ValueError("the state transition needs the state head: transition_stage.steps > 0 with "
                             "state_stage.steps 0")
        if self.point_inputs and (self.transition_stage.steps == 0 or self.positions != "xyz"):
            raise ValueError("point_inputs place the hand and object relative to each token's anchor: they need the "
                             f"state transition (transition_stage.steps > 0, got {self.transition_stage.steps}) "
                             f"and positions 'xyz' (got {self.positions!r})")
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
        """Whether the reward head reads the latents: asked to, or without a state transition, or in a model of
        several tasks that does not tell them apart (only the scene shows the task)."""
        return (self.reward_latents or self.transition_stage.steps == 0
                or not task_told(self.run_tasks, self.task_input))


def world_model_config(config: TrainConfig, protocol: ProtocolConfig) -> WorldModelConfig:
    """The model a run of ``config`` trains, on episodes of ``protocol`` (resolved)."""
    with_state, with_transition = config.state_stage.steps > 0, config.transition_stage.steps > 0
    layout = family_of(config.task).state_layout(config.task)
    K = task_count(config.run_tasks, config.task_input)
    dit = DiTConfig(token_dim=config.vae.latent_dim, num_tokens=config.vae.num_tokens, width=config.dit_width,
                    depth=config.dit_depth, heads=config.dit_heads, positions=config.positions,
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
                                    num_tasks=K, ensemble=config.transition_ensemble)
        if with_transition else None,
        reward=RewardHeadConfig(token_dim=config.vae.latent_dim, action_dim=dit.action_dim,
                                state_dim=layout.dim if with_state else 0,
                                latent_input=config.reward_latent_input, num_tasks=K),
    )


@dataclass
class Split:
    """Training and validation episodes of the run's scenes (of every task)."""

    train: list[EpisodeScenes]
    val: list[EpisodeScenes]


_GAP = object()
"""what :func:`in_turn` fills the shorter groups with"""


def in_turn(groups: Sequence[Sequence[Any]]) -> list[Any]:
    """The groups' items taken one from each group in turn (the first of every group, then the second, ...)."""
    return [item for turn in itertools.zip_longest(*groups, fillvalue=_GAP) for item in turn if item is not _GAP]


def episode_record(episodes: Sequence[EpisodeScenes], tasks: Sequence[str]) -> list[int] | dict[str, list[int]]:
    """The episodes' indices as a run records them: a list for a single-task run, else one list per task."""
    if len(tasks) == 1:
        return [e.index for e in episodes]
    return {task: [e.index for e in episodes if e.task == task] for task in tasks}


def train(config: TrainConfig, stop: StopRequest | None = None) -> GaussianWorldModel:
    """Run every stage (resuming a previous run in ``config.out``) and save the model there; under torchrun, on
    each of its processes (see :mod:`gwm_gym.distributed`).

    Args:
        config: the run.
        stop: once set, the current stage saves the state at its next step and raises
            :class:`~gwm_gym.interrupts.Interrupted` (on every process at the same step).
    """
    processes = Processes.from_environment(config.device)
    device = processes.device
    if not processes.main:  # the main process alone shows progress
        config = replace(config, progress=False)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / STATE_FILE
    state = load_state(path)  # checked before the collection, which may take long
    if state is not None:
        check_resume(state, config, path, STAGES)
    protocol = ProtocolConfig(max_episode_steps=config.max_episode_steps).resolved(config.task)
    model_config = world_model_config(config, protocol)
    source = _init_source(model_config, config) if config.init is not None and state is None else None
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if processes.main:
        collect(config.data, CollectConfig(tasks=config.run_tasks, episodes=config.episodes, seed=config.seed,
                                           workers=config.workers, capture=protocol, exploration=config.exploration),
                progress=config.progress)
    processes.barrier()
    timings["collect_s"] = time.perf_counter() - start

    start = time.perf_counter()
    dataset = open_dataset(config.data)
    # the collected episodes 0 .. episodes - 1 plus every recorded agent episode of each task
    scenes = [build_task_scenes(dataset, task, config.scenes, config.progress, collected=config.episodes).to(device)
              for task in config.run_tasks]
    for other in scenes[1:]:
        if other.camera.to_dict() != scenes[0].camera.to_dict():
            raise ValueError(f"{other.task} was captured with other cameras than {config.task}; one model needs one "
                             "set of cameras")
    split = Split([], [])
    for episode in (e for s in scenes for e in s.episodes):
        getattr(split, episode_split(episode.task, episode.index, config.val_fraction, config.seed)).append(episode)
    if not split.train or not split.val:
        raise ValueError(f"{len(split.train)} training and {len(split.val)} validation episodes; collect more")
    episodes = {part: episode_record(getattr(split, part), config.run_tasks) for part in ("train", "val")}
    if state is not None and state.get("episodes") != episodes:
        raise ValueError(f"{path} was trained on other episodes of {config.data} (stored vs requested): "
                         f"{state.get('episodes')} vs {episodes}; {start_over(out)}")
    checkpoint = Checkpoint(path, run_record(config), episodes, state, processes, stop or StopRequest())
    timings["scenes_s"] = time.perf_counter() - start

    torch.manual_seed(config.seed)
    camera, background = scenes[0].camera, torch.stack([s.background for s in scenes])  # [K, V, H, W, 3]
    model = GaussianWorldModel(model_config, camera, background, bank_size=0).to(device)
    if state is not None:
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as exc:  # same settings, other code: the weights no longer fit the model
            raise ValueError(f"{path} does not fit this model ({exc}); {start_over(out)}") from exc
    anchors = {(e.task, e.index): model.episode_anchors(e.foreground, e.obs) for e in split.train + split.val}

    history: dict[str, Any] = state["history"] if state else {}
    if source is not None:
        _init_stages(model, source, config.init_stages)
        history["init"] = {"path": str(config.init), "weights_sha256": source.weights_sha256,
                           "stages": list(config.init_stages), "continued": list(config.init_continue)}
        history["done"] = [s for s in config.init_stages if s not in config.init_continue]
    # made once, by the first stage that needs them
    runs = functools.cache(lambda: [run.to(device) for run in _state_runs(config, protocol)])
    stages: dict[str, Callable[[], None]] = {
        "vae": lambda: _vae_stage(model, scenes, split, anchors, config, history, checkpoint),
        "state": lambda: _state_stage(model, split, anchors, config, history, checkpoint),
        "transition": lambda: _transition_stage(model, split, runs(), config, history, checkpoint),
        "dynamics": lambda: _dynamics_stage(model, split, anchors, config, history, checkpoint),
        "reward": lambda: _reward_stage(model, split, anchors, runs(), config, history, checkpoint),
    }
    with checkpoint.stop.at_boundaries():
        for name in STAGES:
            if name in history.get("done", []):
                if name == "vae":  # the normaliser came with the weights (a resumed or an init run)
                    _encode_all(model, split, anchors, fit=False)
                continue
            stages[name]()
            history.setdefault("done", []).append(name)
            checkpoint.save(model, None, name, 0, None, history)

    final = GaussianWorldModel(model_config, camera, background,
                               bank_size=min(config.bank_size, len(split.train))).to(device)
    trained = model.state_dict()  # everything but the start bank, which is filled below
    final.load_state_dict({k: v if k.startswith("bank_") else trained[k] for k, v in final.state_dict().items()})
    _fill_bank(final, split.train, anchors)
    extra = {"training": {"config": asdict(config), "history": history, **timings,
                          "train_episodes": episodes["train"], "val_episodes": episodes["val"]}}
    if processes.main:
        final.save(out, extra=extra)
    processes.barrier()
    return final


# ------------------------------------------------------------------------------------------- helpers


STAGE_PARTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "vae": (("vae", "normalizer"), ("task", "tasks", "vae", "scenes")),
    "state": (("state_head",), ("state",)),
    "transition": (("transition",), ("tasks", "transition")),
    "dynamics": (("denoiser", "delta_normalizer"), ("tasks", "dit", "edm", "residual", "delta_context")),
    "reward": (("reward_head",), ("tasks", "reward")),
}
"""per stage: the model's modules it trains, and the ``WorldModelConfig`` fields that shape them"""


def _init_source(model_config: WorldModelConfig, config: TrainConfig) -> GaussianWorldModel:
    """Checkpoint ``config.init``, checked (before any collection or scene building) to hold the stages
    ``config.init_stages`` with the settings of this run's ``model_config``.

    Raises:
        ValueError: the checkpoint's settings of a stage to take differ from this run's (its weights would not fit
            or would mean something else); the message names the field.
    """
    source = GaussianWorldModel.load(config.init)
    for stage in config.init_stages:
        for name in STAGE_PARTS[stage][1]:
            if getattr(source.config, name) != getattr(model_config, name):
                raise ValueError(f"--init {config.init} has another {name} than this run, so its {stage} stage "
                                 f"cannot be taken: {getattr(source.config, name)} vs {getattr(model_config, name)}")
    return source


def _init_stages(model: GaussianWorldModel, source: GaussianWorldModel, stages: Sequence[str]) -> None:
    """Copy the modules of ``stages`` from ``source`` into ``model`` (see :func:`_init_source`)."""
    for stage in stages:
        for name in STAGE_PARTS[stage][0]:
            if getattr(model, name) is not None:
                getattr(model, name).load_state_dict(getattr(source, name).state_dict())


@dataclass
class StateRun:
    """One capture-free state episode as tensors: ``obs [T + 1, 39]`` float32, ``action [T, D]``, ``reward [T]``,
    ``success [T]`` bool, and ``task``, the index of its task among the model's."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    success: Tensor
    task: int = 0

    @classmethod
    def of(cls, run: BehaviourRun, task: int = 0) -> StateRun:
        """``run``'s arrays as tensors (of the model's task ``task``)."""
        return cls(*(torch.from_numpy(a) for a in (run.obs.astype("float32"), run.action, run.reward, run.success)),
                   task=task)

    def to(self, device: torch.device | str) -> StateRun:
        """The episode on ``device``."""
        return StateRun(*(t.to(device) for t in (self.obs, self.action, self.reward, self.success)), task=self.task)


class TransitionBatches:
    """Batches of ``horizon``-step open-loop windows of state episodes for the transition's rollout loss.

    Args:
        runs: the episodes.
        action_history: A, the actions each transition is conditioned on.
        horizon: K.
    """

    def __init__(self, runs: Sequence[StateRun], action_history: int, horizon: int) -> None:
        self.action_history, self.horizon = action_history, horizon
        self.runs: list[StateRun] = []
        self.histories: list[Tensor] = []
        self.windows: list[tuple[int, int]] = []
        for run in runs:
            self.add(run)

    def add(self, run: StateRun) -> None:
        """Draw windows from ``run`` as well."""
        self.windows += [(len(self.runs), t) for t in range(run.action.shape[0] - self.horizon + 1)]
        self.runs.append(run)
        self.histories.append(action_histories(run.action, self.action_history))

    def loss(self, transition: StateTransition, batch: int, draw: BatchDraw) -> Tensor:
        """:meth:`~gwm_gym.models.transition.StateTransition.rollout_loss` of this process's rows of ``batch``
        windows drawn by ``draw``.

        Raises:
            ValueError: no episode has ``horizon`` steps.
        """
        K = self.horizon
        if not self.windows:
            raise ValueError(f"no training episode has transition_horizon={K} steps; lower --transition-horizon")
        pick = draw.indices(len(self.windows), batch).tolist()
        obs, histories, targets, tasks = [], [], [], []
        for i in pick:
            index, t = self.windows[i]
            o = self.runs[index].obs
            obs.append(o[t])
            histories.append(self.histories[index][t : t + K])
            targets.append(o[t + 1 : t + K + 1])
            tasks.append(self.runs[index].task)
        task = torch.tensor(tasks, device=obs[0].device)
        return transition.rollout_loss(torch.stack(obs), torch.stack(histories), torch.stack(targets), task)


RewardSource = tuple[Tensor | None, Tensor | None, Tensor | None, Tensor, Tensor, Tensor, int]
"""``(latents, anchors, observations, actions, rewards, successes, task)`` of one episode, None where the head reads
nothing (``task``: the index of its task among the model's)"""


def state_source(run: StateRun) -> RewardSource:
    """A state episode as the source of a reward head over the state alone."""
    return None, None, run.obs, run.action, run.reward, run.success, run.task


def reward_windows(model: GaussianWorldModel, sources: Sequence[RewardSource], starts: Sequence[int],
                   length: int) -> tuple[RewardOutput, Tensor, Tensor]:
    """The reward head over ``length`` transitions of each source from its start (the LSTM starting afresh), with
    the true rewards and successes ``[B, length]``."""
    columns: list[list] = [[] for _ in range(7)]
    for (x, pos, obs, action, reward, success, _), t in zip(sources, starts):
        frames, steps = slice(t, t + length + 1), slice(t, t + length)
        previous = torch.cat([reward.new_zeros(1), reward[:-1]])[steps]
        row = (None if x is None else x[frames], pos, None if obs is None else obs[frames], action[steps],
               previous, reward[steps], success[steps])
        for column, value in zip(columns, row):
            column.append(value)
    x, pos, obs, action, previous, reward, success = (None if c[0] is None else torch.stack(c) for c in columns)
    task = torch.tensor([src[6] for src in sources], device=action.device)
    return model.reward_head(x, action, previous, pos, observation=obs, task=task), reward, success


def reward_batch_loss(model: GaussianWorldModel, sources: Sequence[RewardSource], window: int, batch: int,
                      draw: BatchDraw) -> tuple[Tensor, Tensor, Tensor]:
    """The reward head's ``(total, symlog MSE, success BCE)`` on this process's rows of ``batch`` windows of
    ``window`` transitions (or whole shorter episodes) drawn from ``sources`` by ``draw``."""
    picked, starts = [], []
    for _ in range(batch):
        src = sources[int(torch.randint(len(sources), (1,), generator=draw.generator))]
        starts.append(int(torch.randint(max(1, src[3].shape[0] - window + 1), (1,), generator=draw.generator)))
        picked.append(src)
    rows = draw.processes.rows(batch)
    out, reward, success = reward_windows(model, picked[rows], starts[rows], window)
    return model.reward_head.loss(out, reward, success)


MOMENT_STRIDE = 5
"""steps between the moments of a held-out episode that :func:`transition_validation` also rolls out from"""


@torch.no_grad()
def transition_validation(transition: StateTransition, runs: Sequence[StateRun],
                          action_history: int) -> dict[str, float]:
    """Hand and object position errors (cm) of open-loop rollouts of ``runs`` beside those of the start state held
    constant: from their first frame at 1, 10 and 25 steps (``val_*`` and ``const_*``, those within the shortest
    run), and from every :data:`MOMENT_STRIDE`-th moment of each run at 1 and 10 steps (``moment_*``, those that fit
    in it; the branches a model-based agent imagines start at any moment, where an arm in mid-motion or in contact
    errs more than from a still start)."""
    horizon = min(r.action.shape[0] for r in runs)
    histories = [action_histories(r.action, action_history) for r in runs]
    out = _open_loop_errors(transition, [(r, h, 0) for r, h in zip(runs, histories)], horizon, (1, 10, 25), "")
    for h in (1, 10):
        starts = [(r, hist, t) for r, hist in zip(runs, histories)
                  for t in range(0, r.action.shape[0] - h + 1, MOMENT_STRIDE)]
        if starts:
            out.update(_open_loop_errors(transition, starts, h, (h,), "moment_"))
    return out


def _open_loop_errors(transition: StateTransition, starts: Sequence[tuple[StateRun, Tensor, int]], horizon: int,
                      steps: Sequence[int], prefix: str) -> dict[str, float]:
    """Mean hand and object errors (cm) at ``steps`` (those within ``horizon``) of ``horizon``-step rollouts from each
    ``(run, its action histories, start)``, and of the start state held constant, keyed ``<prefix>val_*`` and
    ``<prefix>const_*``."""
    obs = torch.stack([r.obs[t] for r, _, t in starts])
    histories = torch.stack([h[t : t + horizon] for _, h, t in starts])
    predicted = transition.rollout(obs, histories, torch.tensor([r.task for r, _, _ in starts], device=obs.device))
    real = torch.stack([r.obs[t + 1 : t + horizon + 1] for r, _, t in starts])
    hand, obj = position_errors(predicted, real, transition.layout)
    const_hand, const_obj = position_errors(obs[:, None].expand_as(real), real, transition.layout)
    out = {}
    for h in steps:
        if h <= horizon:
            out.update({f"{prefix}val_hand_cm_h{h}": hand[:, h - 1].mean().item(),
                        f"{prefix}const_hand_cm_h{h}": const_hand[:, h - 1].mean().item(),
                        f"{prefix}val_object_cm_h{h}": obj[:, h - 1].mean().item(),
                        f"{prefix}const_object_cm_h{h}": const_obj[:, h - 1].mean().item()})
    return out


@torch.no_grad()
def reward_validation(model: GaussianWorldModel, sources: Sequence[RewardSource]) -> dict[str, float]:
    """The reward head's mean absolute reward error and success accuracy over whole episodes ``sources``."""
    errors, hits, count = [], 0, 0
    for src in sources:
        out, reward, success = reward_windows(model, [src], [0], src[3].shape[0])
        errors.append((out.reward[0] - reward[0]).abs())
        hits += int(((out.success_logit[0] > 0) == success[0]).sum())
        count += success.numel()
    return {"val_reward_mae": torch.cat(errors).mean().item(), "val_success_acc": hits / count}


def _state_runs(config: TrainConfig, protocol: ProtocolConfig) -> list[StateRun]:
    """The run's capture-free state episodes (``config.state_episodes`` of each task)."""
    out = []
    for index, task in enumerate(config.run_tasks if config.state_episodes else ()):
        collect_config = CollectConfig(tasks=(task,), episodes=config.state_episodes, seed=config.seed,
                                       capture=protocol, exploration=config.state_exploration)
        out += [StateRun.of(r, index) for r in state_episodes(task, collect_config, config.progress)]
    return out


def _schedule(optimizer: torch.optim.Optimizer, stage: StageConfig, step: int) -> None:
    warm = max(1, stage.steps // 20)
    if step < warm:
        factor = (step + 1) / warm
    else:
        factor = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, stage.steps - warm)))
    for group in optimizer.param_groups:
        group["lr"] = stage.lr * factor


def optimizer_step(optimizer: torch.optim.Optimizer, loss: Tensor, params: Sequence[torch.nn.Parameter]) -> None:
    """One step of ``optimizer`` on ``loss``, its gradients clipped to norm 1 over ``params``."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    optimizer.step()


class _StageLoss(torch.nn.Module):
    """A stage's loss as the forward of a module holding what it trains, so DistributedDataParallel can wrap it."""

    def __init__(self, trained: torch.nn.Module, loss_fn: Callable[[BatchDraw], tuple[Tensor, dict]]) -> None:
        super().__init__()
        self.trained = trained
        self.loss_fn = loss_fn

    def forward(self, draw: BatchDraw) -> tuple[Tensor, dict]:
        return self.loss_fn(draw)


def _run_stage(
    name: str, model: GaussianWorldModel, trained: torch.nn.Module, stage: StageConfig,
    config: TrainConfig, history: dict, loss_fn: Callable[[BatchDraw], tuple[Tensor, dict]],
    validate: Callable[[], dict[str, float]], checkpoint: Checkpoint,
) -> None:
    """The loop shared by all stages: AdamW, schedule, clipping, progress, validation, resumable saves, a stop at a
    step boundary on request; over several processes (:mod:`gwm_gym.distributed`), each step's gradient is averaged
    over them, the main one alone validates, logs and saves, and all stop at the step that any was asked to."""
    processes = checkpoint.processes
    params = list(trained.parameters())
    optimizer = torch.optim.AdamW(params, lr=stage.lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(config.seed * 1000 + len(name))
    step = 0
    resume = checkpoint.resume(name)
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        generator.set_state(resume["generator"])
        step = resume["step"]
    stage_loss = processes.wrap(_StageLoss(trained, loss_fn))
    log = history.setdefault(name, [])
    seconds = history.setdefault("seconds", {})
    before, start = seconds.get(name, 0.0), time.perf_counter()  # time of earlier, interrupted runs included
    main = processes.main
    bar = tqdm(total=stage.steps, initial=step, desc=f"train {name}", disable=not (config.progress and main))
    writer = SummaryWriter(str(checkpoint.path.parent / TENSORBOARD_DIR)) if config.tensorboard and main else None
    since, last = step, time.perf_counter()
    while step < stage.steps:
        if processes.any(checkpoint.stop.requested):  # a boundary: the last step is logged, nothing is pending
            seconds[name] = before + time.perf_counter() - start
            checkpoint.save(model, optimizer, name, step, generator, history)
            raise checkpoint.stop.interrupted(checkpoint.path)
        _schedule(optimizer, stage, step)
        with autocast(processes.device, config.precision):
            loss, terms = stage_loss(BatchDraw(generator, processes, step))
        optimizer_step(optimizer, loss, params)
        step += 1
        bar.update(1)
        logged = step % LOG_EVERY == 0 or step == stage.steps
        saved = step % config.checkpoint_every == 0 or step == stage.steps
        if not (logged or saved):
            continue
        terms = processes.mean({"loss": loss.item(), **terms})  # the whole batch's (every process takes this step)
        loss_value = terms.pop("loss")
        bar.set_postfix({k: f"{v:.4g}" for k, v in terms.items()})
        if writer is not None and logged:
            now = time.perf_counter()
            scalars = {"loss": loss_value, **terms, "lr": optimizer.param_groups[0]["lr"],
                       "steps_per_s": (step - since) / (now - last)}
            for key, value in scalars.items():
                writer.add_scalar(f"{name}/{key}", value, step)
            since, last = step, now
        if saved:
            seconds[name] = before + time.perf_counter() - start
            metrics = validate() if main else {}
            log.append({"step": step, **terms, **metrics})
            if main:
                bar.write(f"{name} step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in log[-1].items()
                                                           if k != "step"))
            if writer is not None:
                for key, value in metrics.items():
                    writer.add_scalar(f"{name}/{key}", value, step)
                writer.flush()
            checkpoint.save(model, optimizer, name, step, generator, history)
    bar.close()
    if writer is not None:
        writer.close()


def _vae_stage(model: GaussianWorldModel, scenes: list[TaskScenes], split: Split, anchors: dict,
               config: TrainConfig, history: dict, checkpoint: Checkpoint) -> None:
    loss_config = VAELossConfig(temporal_weight=config.vae_temporal, render=config.scenes.render)
    frames = [(e, t) for e in split.train for t in range(e.foreground.shape[0])]
    firsts = [(e, t) for e in split.train for t in range(e.foreground.shape[0] - 1)]  # frames with a successor
    # up to 16 frames, every 20th of the held-out episodes taken task by task in turn
    val_frames = in_turn([[(e, t) for e in split.val if e.task == s.task for t in range(0, e.foreground.shape[0], 20)]
                          for s in scenes])[:16]
    camera, background = scenes[0].camera, {s.task: s.background for s in scenes}

    def batch(items: list[tuple[EpisodeScenes, int]]) -> tuple[Gaussians, Tensor, Tensor, RenderOutput]:
        g = Gaussians.unpack(torch.stack([e.foreground[t] for e, t in items]))
        # with hand tokens, their anchors at each frame's hand
        a = torch.stack([model.frame_anchors(anchors[e.task, e.index], e.obs[t].float()) for e, t in items])
        rgb = torch.stack([e.rgb[t] for e, t in items]).float() / 255
        depth = torch.stack([e.depth[t] for e, t in items])
        bg = torch.stack([background[e.task] for e, _ in items])
        return g, a, bg, RenderOutput(rgb=rgb, depth=depth, alpha=torch.ones_like(depth))

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        size, pairs = config.vae_stage.batch, None
        if config.vae_temporal > 0:
            half = draw.indices(len(firsts), size // 2).tolist()
            items = [firsts[i] for i in half]
            items += [(e, t + 1) for e, t in items]
            rows = torch.arange(len(half))
            pairs = torch.stack([rows, rows + len(half)], dim=1)  # row i and its successor, len(half) rows later
            noise = draw.generators(size // 2) + draw.generators(size // 2)
        else:
            items = [frames[i] for i in draw.indices(len(frames), size).tolist()]
            noise = draw.generators(size)
        g, a, bg, target = batch(items)
        out = vae_loss(model.vae, g, camera, noise, loss_config, anchors=a, background=bg, target=target, pairs=pairs)
        logs = {"chamfer": out.chamfer.item(), "l1": out.render.item(), "kl": out.kl.item()}
        return out.total, logs | ({"temporal": out.temporal.item()} if pairs is not None else {})

    @torch.no_grad()
    def validate() -> dict[str, float]:
        g, a, bg, target = batch(val_frames)
        out = vae_loss(model.vae, g, camera, None, loss_config, anchors=a, background=bg, target=target)
        val_psnr = psnr(out.prediction.rgb.clamp(0, 1), target.rgb).mean().item()
        return {"val_chamfer": out.chamfer.item(), "val_psnr": val_psnr}

    _run_stage("vae", model, model.vae, config.vae_stage, config, history, loss_fn, validate, checkpoint)
    _encode_all(model, split, anchors)


@torch.no_grad()
def _encode_all(model: GaussianWorldModel, split: Split, anchors: dict, fit: bool = True) -> None:
    """Posterior means of every frame (``episode.latents``, raw), and the normaliser fitted on training ones
    (``fit``)."""
    model.eval()
    for episode in split.train + split.val:
        episode.latents = model.encode_frames(episode.foreground, anchors[episode.task, episode.index],
                                              obs=episode.obs.float())
    if fit:
        model.normalizer.fit(torch.cat([e.latents for e in split.train]))
    model.train()


def padded_windows(model: GaussianWorldModel, episode: EpisodeScenes) -> tuple[Tensor, Tensor, Tensor]:
    """Dynamics windows of one episode, including its start: frame 0 repeated and zero actions before it,
    exactly the context a dream gets after a reset (see :func:`~gwm_gym.models.rollout.context_window`)."""
    cfg = model.config.dit
    x = model.normalizer.normalize(episode.latents)
    return dynamics_windows(x[None], episode.action[None], cfg.context_frames, cfg.action_history, padded=True)


def episode_windows(model: GaussianWorldModel, windows: tuple[Tensor, Tensor, Tensor], anchors: Tensor, obs: Tensor,
                    task: str) -> tuple[Tensor, ...]:
    """The DiT's training windows of one episode of ``task``: its padded ``windows`` (context, actions and target,
    :func:`padded_windows`), its token ``anchors [1, M, 3]`` and its real states ``obs [L + 1, S]``, as ``(context,
    actions, target, positions [N, M, 3], states [N, 2, S], task [N], frame [N])``; window t's states are
    observations t and t + 1, and its frame is t, the last context frame's index."""
    ctx, act, target = windows
    n = len(ctx)
    return (ctx, act, target, anchors.expand(n, -1, -1), torch.stack([obs[:-1], obs[1:]], dim=1),
            torch.full((n,), model.task_index(task), device=ctx.device), torch.arange(n, device=ctx.device))


def dynamics_condition(model: GaussianWorldModel, states: Tensor, task: Tensor, noise: float = 0.0,
                       generator: Generators | None = None) -> dict[str, Tensor]:
    """The DiT's conditioning of windows of tasks ``task [N]``: with a state transition, on the states ``[N, 2, S]``
    of the last context frame and the target frame, with ``noise`` (a standard deviation) added."""
    cond = {"task": task} if model.config.dit.num_tasks > 0 else {}
    if model.transition is None:
        return cond
    if noise:
        states = states + noise * normal(states.shape, generator).to(states)
    cond["states"] = model.dynamics_states(states[:, 0], states[:, 1])
    points = model.dynamics_points(states[:, 0], states[:, 1])
    if points is not None:
        cond["points"] = points
    return cond


def dynamics_loss(model: GaussianWorldModel, windows: Sequence[Tensor], generators: Generators,
                  state_noise: float) -> Tensor:
    """The DiT's EDM loss on a batch of :func:`episode_windows` (their first six fields)."""
    ctx, act, target, pos, states, task = windows[:6]
    cond = {"positions": pos} if model.config.dit.positions == "xyz" else {}
    return edm_loss(model.denoiser, model.diffusion_target(target, ctx[:, -1]), generators, model.config.edm,
                    context=model.dynamics_context(ctx), actions=act, **cond,
                    **dynamics_condition(model, states, task, state_noise, generators))


@torch.no_grad()
def dynamics_errors(model: GaussianWorldModel, windows: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """The DiT's one-step prediction ``[N, M, C]`` of :func:`episode_windows` (their first six fields; fixed sampling
    noise, real states as its conditioning), its squared error and copying the last context frame's (``[N, M, C]``
    each)."""
    ctx, act, target, pos, states, task = windows[:6]
    cond = dynamics_condition(model, states, task)
    pred = model.predict(ctx, act, pos, torch.Generator().manual_seed(0), cond.get("states"), task=task,
                         points=cond.get("points"))
    return pred, (pred - target).square(), (ctx[:, -1] - target).square()


def dynamics_validation(model: GaussianWorldModel, windows: Sequence[Tensor]) -> dict[str, float]:
    """The DiT's one-step MSE on :func:`episode_windows` (:func:`dynamics_errors`), beside copying the last context
    frame's."""
    _, error, copy_last = dynamics_errors(model, windows)
    return {"val_mse": error.mean().item(), "copy_last_mse": copy_last.mean().item()}


def _dynamics_stage(model: GaussianWorldModel, split: Split, anchors: dict, config: TrainConfig,
                    history: dict, checkpoint: Checkpoint) -> None:
    """Train the DiT on every (padded) window of the training episodes; with a state transition it is conditioned on
    the real states of the last context frame and the target frame (window t: observations t and t + 1), with
    ``state_noise`` added, and validated on the real ones."""

    def windows(episodes: list[EpisodeScenes]) -> tuple[Tensor, ...]:
        parts = [episode_windows(model, padded_windows(model, e), anchors[e.task, e.index], e.obs.float(), e.task)
                 for e in episodes]
        return tuple(torch.cat(field) for field in zip(*parts))

    with torch.no_grad():
        train_w, val_w = windows(split.train), windows(split.val)
        model.delta_normalizer.fit(train_w[2] - train_w[0][:, -1])
    rollout = config.dynamics_rollout

    @torch.no_grad()
    def own_context(first: Tensor, generators: list[torch.Generator]) -> Tensor:
        """The context of windows ``first + R`` as the DiT's own R-step rollout from window ``first`` draws it."""
        ctx = train_w[0][first]
        for k in range(rollout):
            _, act, _, pos, states, task, _ = (w[first + k] for w in train_w)
            cond = dynamics_condition(model, states, task, config.state_noise, generators)
            frame = model.predict(ctx, act, pos, generators, cond.get("states"), task=task, points=cond.get("points"))
            ctx = torch.cat([ctx[:, 1:], frame[:, None]], dim=1)
        return ctx

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        batch = config.dynamics_stage.batch
        pick = draw.indices(len(train_w[0]), batch)
        generators = draw.generators(batch)
        ctx, act, target, pos, states, task, frame = (w[pick] for w in train_w)
        if rollout and 2 * draw.step >= config.dynamics_stage.steps:
            # the even rows of the global batch that lie far enough into their episode
            row = torch.arange(batch, device=pick.device)[draw.processes.rows(batch)]
            own = ((row % 2 == 0) & (frame >= rollout)).nonzero().flatten().tolist()
            if own:
                ctx = ctx.clone()
                ctx[own] = own_context(pick[own] - rollout, [generators[i] for i in own])
        loss = dynamics_loss(model, (ctx, act, target, pos, states, task), generators, config.state_noise)
        return loss, {"edm": loss.item()}

    def validate() -> dict[str, float]:
        return dynamics_validation(model, [w[::7][:256] for w in val_w])

    _run_stage("dynamics", model, model.denoiser, config.dynamics_stage, config, history,
               loss_fn, validate, checkpoint)


def _state_stage(model: GaussianWorldModel, split: Split, anchors: dict, config: TrainConfig,
                 history: dict, checkpoint: Checkpoint) -> None:
    """Regress each frame's current state (``obs[:, :18]``) from its latents, the VAE frozen; validated by the
    hand and object position errors (cm) on held-out episodes, beside those of the constant training mean."""
    head = model.state_head
    if head is None:  # state_stage.steps == 0: a model without a state head
        return

    def frames(episodes: list[EpisodeScenes]) -> tuple[Tensor, Tensor, Tensor]:
        x = torch.cat([model.normalizer.normalize(e.latents) for e in episodes])
        pos = torch.cat([anchors[e.task, e.index].expand(len(e.latents), -1, -1) for e in episodes])
        return x, pos, torch.cat([e.obs[:, model.layout.current] for e in episodes])

    train_f, val_f = frames(split.train), frames(split.val)
    head.fit(train_f[2])

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        pick = draw.indices(len(train_f[0]), config.state_stage.batch)
        loss = head.loss(*(f[pick] for f in train_f))
        return loss, {"state_mse": loss.item()}

    @torch.no_grad()
    def validate() -> dict[str, float]:
        x, pos, real = val_f
        hand, obj = position_errors(head(x, pos), real, model.layout)
        const_hand, const_obj = position_errors(head.mean.expand_as(real), real, model.layout)
        return {"val_hand_cm": hand.mean().item(), "val_object_cm": obj.mean().item(),
                "const_hand_cm": const_hand.mean().item(), "const_object_cm": const_obj.mean().item()}

    _run_stage("state", model, head, config.state_stage, config, history, loss_fn, validate,
               checkpoint)


def action_histories(action: Tensor, action_history: int) -> Tensor:
    """``[L, A, D]``: the actions a_{t-A+1..t} each transition t of an episode's ``action [L, D]`` is conditioned
    on, zero actions before its start (the alignment of :func:`~gwm_gym.models.rollout.context_window`)."""
    t = torch.arange(action.shape[0])
    _, past = context_window(torch.arange(action.shape[0] + 1), action, t, 1, action_history)
    return torch.cat([past, action[:, None]], dim=1)


def _transition_stage(model: GaussianWorldModel, split: Split, runs: list[StateRun], config: TrainConfig,
                      history: dict, checkpoint: Checkpoint) -> None:
    """Train the state transition on the real training episodes and the capture-free state episodes ``runs``
    through its own predictions over ``transition_horizon`` steps; validated by the
    hand and object position errors (cm) of open-loop rollouts of held-out episodes from their first frame, at 1,
    10 and 25 steps, beside those of the start state held constant."""
    transition = model.transition
    if transition is None:  # transition_stage.steps == 0
        return
    A, K = model.config.dit.action_history, config.transition_horizon
    training = [StateRun(e.obs.float(), e.action, e.reward, e.success, model.task_index(e.task))
                for e in split.train] + list(runs)
    transition.fit(torch.cat([r.obs[:-1] for r in training]), torch.cat([r.obs[1:] for r in training]))
    batches = TransitionBatches(training, A, K)

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        loss = batches.loss(transition, config.transition_stage.batch, draw)
        return loss, {"rollout_mse": loss.item()}

    val = [StateRun(e.obs.float(), e.action, e.reward, e.success, model.task_index(e.task)) for e in split.val]

    def validate() -> dict[str, float]:
        return transition_validation(transition, val, A)

    _run_stage("transition", model, transition, config.transition_stage, config, history,
               loss_fn, validate, checkpoint)


def _reward_stage(model: GaussianWorldModel, split: Split, anchors: dict, runs: list[StateRun], config: TrainConfig,
                  history: dict, checkpoint: Checkpoint) -> None:
    """Train the reward head on windows of real transitions; a head that takes the state observation gets it as
    the dream gives it: with a state transition the real observations (which the transition predicts), without
    one the state head's predictions from the true latents and the episode's real goal. A head that reads the
    observations alone (no ``latent_input``) trains on the state episodes ``runs`` as well."""
    L, latent_input = config.reward_window, model.config.reward.latent_input
    observed: dict[tuple[str, int], Tensor] = {}
    if model.config.reward.state_dim:
        with torch.no_grad():
            for e in split.train + split.val:
                x = model.normalizer.normalize(e.latents)
                key = e.task, e.index
                observed[key] = e.obs.float() if model.transition is not None else model.observations(
                    x[None], anchors[key][None], e.obs[:1, model.layout.goal])[0]

    def source(e: EpisodeScenes) -> RewardSource:
        """The episode as a :data:`RewardSource`."""
        key = e.task, e.index
        x = model.normalizer.normalize(e.latents) if latent_input else None
        return (x, anchors[key] if latent_input else None, observed.get(key), e.action, e.reward, e.success,
                model.task_index(e.task))

    train_sources, val_sources = [source(e) for e in split.train], [source(e) for e in split.val]
    if not latent_input:
        train_sources += [state_source(r) for r in runs]

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        total, mse, bce = reward_batch_loss(model, train_sources, L, config.reward_stage.batch, draw)
        return total, {"symlog_mse": mse.item(), "bce": bce.item()}

    def validate() -> dict[str, float]:
        return reward_validation(model, val_sources)

    _run_stage("reward", model, model.reward_head, config.reward_stage, config, history,
               loss_fn, validate, checkpoint)


@torch.no_grad()
def _fill_bank(model: GaussianWorldModel, episodes: list[EpisodeScenes], anchors: dict) -> None:
    """Start contexts: each episode's first frame repeated T times, no past actions, and its real observation
    (with a state head) and task (with several), the tasks taken in turn.

    ``bank_rewards`` is the dream's first previous-reward input r_-1 of the reward head; a frame-0 start has had
    no step, and training feeds 0 there (see :func:`_reward_stage`), so 0 is the right value, not a missing one.
    """
    T = model.config.dit.context_frames
    turns = in_turn([[e for e in episodes if e.task == task] for task in model.config.tasks])
    for k, episode in enumerate(turns[: model.bank_latents.shape[0]]):
        x0 = model.normalizer.normalize(episode.latents[0])
        model.bank_latents[k] = x0.expand(T, -1, -1)
        model.bank_anchors[k] = anchors[episode.task, episode.index]
        model.bank_actions[k] = 0  # the zero actions before a start that training's padded windows use
        model.bank_rewards[k] = 0
        model.bank_rgb[k] = episode.rgb[0, 0]
        if model.state_head is not None:
            model.bank_obs[k] = episode.obs[0]
        if len(model.config.tasks) > 1:
            model.bank_tasks[k] = model.task_index(episode.task)
