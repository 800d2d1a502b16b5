"""``gwm-gym mbpo``: model-based RL with the world model in the loop (MBPO, the paper's Algorithm 1).

Dimensions: R imagined rollouts, H rollout horizon, A action history, D action dims.

The story: SB3's SAC acts in the real task, one env whose episode n resets with a seed drawn from (run seed, n),
so a resumed run meets the same layouts. The loop keeps the newest real episodes that fit in ``buffer_size`` real
steps (as many as SAC's buffer of real transitions holds, so a long run's memory stops growing once both are full).
After ``seed_steps`` uniform random steps, at the end of every real episode R dreams branch from real moments
drawn from the episodes kept (the dream vector env's
``reset(options={"from_moments": ...})``; one batched model call per step serves all R) and the current policy's
sampled actions run them H steps; their predicted rewards, plus ``success_bonus`` where the model predicts success
(as the real rewards get it where the task reports success), fill a buffer of imagined transitions. SAC's batches
are ``real_ratio`` real and the rest imagined (:class:`MixedReplayBuffer`), ``updates_per_step`` per real step
(with ``critic_norm``, on critics with normalised hidden layers, :mod:`gwm_gym.agents.critics`).
Every ``model_update_every`` real steps the world model's state transition and reward head take one gradient step
on windows of the real episodes kept (:class:`~gwm_gym.finetune.ModelUpdater`). In ``obs_mode="state"`` the real task
runs uncaptured and the dreams draw no frames. In a frame mode (latent, splat, rgb) every real frame is captured
and encoded: the episodes keep their latents and images, the moments carry their context, the dreams draw frames
with the DiT, and the DiT takes a gradient step on the episodes' windows with each model update. The VAE and the
state head stay as they are (see :mod:`gwm_gym.finetune`). An imagined rollout is cut
short (and counted) at a step whose predictions are not finite or whose reward leaves the range the real rewards
span, widened by ``cut_margin`` of it on each side; in a frame mode also where the frame's largest latent magnitude
leaves the real frames' range so widened; the state cannot leave its range, as the transition clamps it.
With an ensemble transition (``ensemble`` > 1 members, trained afresh under ``init="seed-data"``) a rollout is also
cut where the members disagree by more than ``cut_disagreement`` times what they do on the run's real steps: there
the model guesses, and an agent trained on its guesses learns to seek them out. In a frame mode with
``spread_draws`` > 0 the DiT draws each imagined frame that many more times, and a rollout is cut where the draws
spread more than ``cut_spread`` times what they do from the run's real moments under their real actions.

``init="seed-data"`` starts the transition and reward head afresh and trains them on the run's own seed episodes
alone (``seed_model_steps`` updates at ``seed_model_lr``, at the end of the seed steps), as the paper does not
pretrain; ``init="pretrained"`` starts from ``model`` as it is. ``imagination=False`` is the model-free baseline:
the same SAC, the same real steps and evaluation, no dreams and no model.

Every ``eval_every`` real steps (and before the first) the agent plays ``eval_episodes`` real layouts held out from
training (seeds ``eval_seed`` on, deterministic actions), a row goes to ``<out>/progress.csv``, and the run is
checkpointed (agent, both buffers, the model, its optimisers and the loop's counters) into a fresh directory that
``<out>/latest.json`` then points to, so an interruption at any moment leaves the last whole checkpoint; a rerun
with the same ``out`` and settings resumes there (a larger ``total_steps`` extends the run). A stop request (the
command's SIGINT or SIGTERM, :mod:`gwm_gym.interrupts`) checkpoints the run at the next end of a real episode,
without an evaluation, and stops it. The real episodes go to ``<out>/episodes`` as run files
(:mod:`gwm_gym.data.runs`), the input of ``gwm-gym finetune``.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecTransposeImage

from gwm_gym.agents.critics import NormedCriticPolicy
from gwm_gym.agents.extractors import MODES, policy_for, policy_kwargs_for
from gwm_gym.agents.train import _progress_bar_available, run_real_episodes
from gwm_gym.atomic import write_atomic, write_json_atomic, write_text_atomic
from gwm_gym.config_json import check_same_run, json_record, with_defaults
from gwm_gym.data.episode import Behaviour
from gwm_gym.data.runs import BehaviourRun, load_run, run_path, save_run
from gwm_gym.device import resolve_device, rss_mb
from gwm_gym.envs import DREAM_ID
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.moments import Moments
from gwm_gym.envs.real import RealEnv
from gwm_gym.finetune import ModelUpdater, UpdateConfig, check_updatable
from gwm_gym.interrupts import StopRequest
from gwm_gym.models.reward import RewardHead
from gwm_gym.models.rollout import context_window
from gwm_gym.models.transition import StateTransition
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train import StateRun, action_histories
from gwm_gym.train_state import load_state, save_state

INITS = ("pretrained", "seed-data")
RUN_FILE = "run.json"
LATEST_FILE = "latest.json"
PROGRESS_FILE = "progress.csv"
EPISODES_DIR = "episodes"
AGENT_FILE = "agent.zip"
REPLAY_FILE = "replay_buffer.pkl"
LOOP_FILE = "loop.pt"
MODEL_DIR = "model"
PARTS = ("real", "agent", "imagination", "model", "eval")
"""where the wall time goes, per part (``<part>_s`` columns of the CSV)"""
CALIBRATION_STEPS = 2048
"""real steps that the ensemble's disagreement limit is set on at each imagination"""
CALIBRATION_MOMENTS = 128
"""real moments that the DiT's sample-spread limit is set on at each imagination (frame modes)"""
COLUMNS = ("real_steps", "success_rate", "mean_return", "transition_loss", "reward_loss", "dynamics_loss", "imagined",
           "cut_rollouts", "rss_mb", "wall_s", *(f"{p}_s" for p in PARTS))
RESUME_FREE = ("out", "threads", "progress", "verbose", "total_steps", "tensorboard_log", "device")
"""settings a resume may change (a larger ``total_steps`` extends the run)"""


@dataclass
class MBPOConfig:
    """A model-based (or, without imagination, model-free) SAC run in the real task; defaults after iVideoGPT's open
    MBPO on Meta-World, which GWM follows."""

    task: str = "button-press-topdown-v3"
    """MetaWorld task"""
    model: str | None = None
    """world model (checkpoint path or shipped name) with a state transition and a state reward head; default the
    task's shipped model"""
    init: str = "pretrained"
    """"pretrained": the model as it is; "seed-data": its transition and reward head trained afresh on the run's
    seed episodes alone"""
    imagination: bool = True
    """False: the model-free baseline (no dreams, no model updates)"""
    obs_mode: str = "state"
    """the agent's observation, one mode the real and dream envs share: "state" (MetaWorld's 39 dims; the dreams draw
    no frames and the real task runs uncaptured), or "latent", "splat" or "rgb" (every real frame is captured and
    encoded, and the dreams draw frames with the DiT)"""
    features_dim: int = 128
    """features of the splat, latent and rgb extractors (``gwm_gym.agents.extractors``)"""
    total_steps: int = 30_000
    """real environment steps"""
    seed_steps: int = 2_000
    """uniform random real steps before the agent learns (and imagination starts)"""
    rollouts: int = 32
    """R, imagined rollouts at the end of every real episode"""
    rollout_horizon: int = 10
    """H, steps of each imagined rollout"""
    real_ratio: float = 0.5
    """share of real transitions in each SAC batch (the rest imagined)"""
    updates_per_step: int = 2
    """SAC gradient steps per real step"""
    batch_size: int = 256
    """SAC batch"""
    model_update_every: int = 5
    """real steps between model updates"""
    model_update: UpdateConfig = field(default_factory=UpdateConfig)
    """one model update (learning rate, windows)"""
    seed_model_steps: int = 2_000
    """init "seed-data": updates that train the transition and reward head on the seed episodes"""
    seed_model_lr: float = 1e-3
    """init "seed-data": their learning rate"""
    cut_margin: float = 0.5
    """an imagined rollout is cut at a predicted reward outside the real rewards' range widened by this share of it
    on each side (in a frame mode also at a latent magnitude outside the real frames' range, so widened)"""
    ensemble: int | None = None
    """init "seed-data": members of the fresh state transition (default the model's own count); with more than one,
    rollouts are also cut where they disagree (``cut_disagreement``)"""
    cut_disagreement: float = 2.0
    """with an ensemble transition: an imagined rollout is cut at a step whose members' disagreement exceeds this
    multiple of their disagreement's 95th percentile on real steps of the run"""
    spread_draws: int = 0
    """frame modes: the DiT draws each imagined frame this many more times (each up to one more sampling); with one
    or more, rollouts are also cut where the draws spread (``cut_spread``)"""
    cut_spread: float = 2.0
    """with ``spread_draws``: an imagined rollout is cut at a step whose frame's sample spread exceeds this multiple
    of the spread's 95th percentile one step from real moments of the run under their real actions"""
    success_bonus: float = 10.0
    """added to the reward of every success step, real and imagined"""
    imagined_buffer_size: int = 20_000
    """imagined transitions kept (the newest)"""
    buffer_size: int = 100_000
    """real transitions kept: by SAC's buffer, and as whole real episodes (the newest that fit), by the loop for its
    dreams' moments and the model updates"""
    learning_rate: float = 3e-4
    """SAC's Adam learning rate"""
    gamma: float = 0.99
    """discount factor"""
    critic_norm: bool = False
    """a LayerNorm after every hidden layer of SAC's critics (:class:`~gwm_gym.agents.critics.NormedCriticPolicy`)"""
    eval_every: int = 1_000
    """real steps between evaluations and checkpoints (a multiple of the episode length)"""
    eval_episodes: int = 20
    """real episodes per evaluation"""
    eval_seed: int = 0
    """the evaluation layouts' first seed (training layouts come from another stream)"""
    seed: int = 0
    """seed of the agent, the training layouts, the imagination and the model updates"""
    out: Path | None = None
    """output directory, where a run with the same settings is resumed; default runs/mbpo/<task>-<method>-s<seed>"""
    threads: int = 1
    """torch CPU threads"""
    device: str = "auto"
    """where the agent and the world model run: auto, cpu, cuda or cuda:N"""
    progress: bool = True
    """show SB3's progress bar (needs rich and tqdm)"""
    verbose: int = 0
    """SB3 log level (1: training statistics); from 1 on, a resume is announced"""
    tensorboard_log: str | None = None
    """SB3's ``tensorboard_log``: a folder for the agent's TensorBoard scalars (episode return, losses, fps); a
    resumed run goes on in the same run folder"""

    def __post_init__(self) -> None:
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.obs_mode not in MODES:
            raise ValueError(f"obs_mode must be one of {MODES}, got {self.obs_mode!r} (the loop's buffers hold one "
                             "mode's observations, not a Dict of several)")
        counts = {"total_steps": self.total_steps, "rollouts": self.rollouts, "rollout_horizon": self.rollout_horizon,
                  "updates_per_step": self.updates_per_step, "batch_size": self.batch_size,
                  "model_update_every": self.model_update_every, "imagined_buffer_size": self.imagined_buffer_size,
                  "buffer_size": self.buffer_size, "eval_every": self.eval_every,
                  "eval_episodes": self.eval_episodes, "threads": self.threads, "features_dim": self.features_dim}
        small = {k: v for k, v in counts.items() if v < 1}
        if small:
            raise ValueError(f"these must be >= 1: {small}")
        limits = {"seed_steps": self.seed_steps, "seed_model_steps": self.seed_model_steps,
                  "cut_margin": self.cut_margin, "cut_disagreement": self.cut_disagreement,
                  "spread_draws": self.spread_draws, "cut_spread": self.cut_spread}
        negative = {k: v for k, v in limits.items() if v < 0}
        if negative:
            raise ValueError(f"these must be >= 0: {negative}")
        if self.spread_draws and self.obs_mode == "state":
            raise ValueError(f"spread_draws ({self.spread_draws}) needs a frame obs_mode (latent, splat, rgb): a state "
                             "loop's dreams draw no frames")
        if self.ensemble is not None and (self.ensemble < 1 or self.init != "seed-data"):
            raise ValueError(f"ensemble ({self.ensemble}) must be >= 1 and needs init 'seed-data' (a pretrained "
                             f"transition keeps its own members), got init {self.init!r}")
        if not 0 <= self.real_ratio <= 1:
            raise ValueError(f"real_ratio must lie in [0, 1], got {self.real_ratio}")
        if self.total_steps % self.eval_every:
            raise ValueError(f"total_steps ({self.total_steps}) must be a multiple of eval_every ({self.eval_every})")
        if not (self.learning_rate > 0 and self.seed_model_lr > 0 and 0 < self.gamma <= 1):
            raise ValueError(f"need learning rates > 0 and 0 < gamma <= 1: {self.learning_rate}, "
                             f"{self.seed_model_lr}, {self.gamma}")

    @property
    def captured(self) -> bool:
        """Whether the real task is captured and the dreams draw frames (every mode but "state")."""
        return self.obs_mode != "state"

    @property
    def method(self) -> str:
        """``mbpo-pretrained``, ``mbpo-seed-data`` or ``sac`` (model-free)."""
        return f"mbpo-{self.init}" if self.imagination else "sac"

    @property
    def run_dir(self) -> Path:
        """``out``, or runs/mbpo/<task>-<method>-s<seed>."""
        return Path(self.out) if self.out is not None else Path("runs/mbpo") / f"{self.task}-{self.method}-s{self.seed}"


class MixedReplayBuffer(ReplayBuffer):
    """SAC's buffer of real transitions, whose batches are ``real_ratio`` real and the rest drawn from
    :attr:`imagined` (an ordinary buffer of ``imagined_size`` transitions) once that holds any.

    Args:
        real_ratio: share of real transitions per batch.
        imagined_size: transitions :attr:`imagined` keeps (the newest).
        The others are ``ReplayBuffer``'s.
    """

    def __init__(self, buffer_size: int, observation_space: gym.spaces.Space, action_space: gym.spaces.Space,
                 device: torch.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, real_ratio: float = 0.5, imagined_size: int = 20_000):
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage,
                         handle_timeout_termination)
        self.real_ratio = real_ratio
        self.imagined = ReplayBuffer(imagined_size, observation_space, action_space, device, n_envs=1,
                                     handle_timeout_termination=False)

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        real = round(batch_size * self.real_ratio) if self.imagined.size() else batch_size
        if real == batch_size:
            return super().sample(batch_size, env)
        if real == 0:
            return self.imagined.sample(batch_size, env)
        parts = zip(super().sample(real, env), self.imagined.sample(batch_size - real, env))
        return ReplayBufferSamples(*(None if a is None else torch.cat([a, b]) for a, b in parts))


class TimedSAC(SAC):
    """SB3's SAC, counting the seconds its gradient steps take (``train_seconds``, saved with the agent)."""

    train_seconds = 0.0

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        start = time.perf_counter()
        super().train(gradient_steps, batch_size)
        self.train_seconds += time.perf_counter() - start


class RealEpisodes(gym.Wrapper):
    """The loop's training env: episode n resets with :func:`episode_seed` (seed, n), success steps earn
    ``bonus`` more reward, and every finished episode goes to ``on_episode`` as its states, actions, raw rewards
    and successes (behaviour "agent"), and where the twin captures, its frames' latents and images.

    Args:
        env: the real twin (``GWMReal-MetaWorld-v0``; a :class:`~gwm_gym.envs.real.RealEnv` underneath).
        seed: the run's seed.
        bonus: the success bonus.
        on_episode: called with each finished episode.
        episodes: episodes finished before (a resumed run's count); the next reset starts episode ``episodes``.
    """

    def __init__(self, env: gym.Env, seed: int, bonus: float, on_episode: Callable[[BehaviourRun], None],
                 episodes: int = 0) -> None:
        super().__init__(env)
        self.seed, self.bonus, self.on_episode, self.episodes = seed, bonus, on_episode, episodes
        self.seconds = 0.0
        self._obs: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._successes: list[bool] = []
        self._latents: list[np.ndarray] = []
        self._rgb: list[np.ndarray] = []
        self._anchors: np.ndarray | None = None
        self._seed = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        start = time.perf_counter()
        self._seed = episode_seed(self.seed, self.episodes)
        obs, info = self.env.reset(seed=self._seed, options=options)
        self._obs, self._actions, self._rewards, self._successes, self._latents, self._rgb = [], [], [], [], [], []
        real = self.env.unwrapped
        self._anchors = real.anchors[0].cpu().numpy() if real.capture else None
        self._record()
        self.seconds += time.perf_counter() - start
        return obs, info

    @property
    def mid_episode(self) -> bool:
        """Whether the current episode has taken a step (its states are not in any run yet)."""
        return bool(self._actions)

    def _record(self) -> None:
        """The current frame's state, and its latents and image where the twin captures."""
        real = self.env.unwrapped
        self._obs.append(np.asarray(real.last_state, np.float64))
        if real.capture:
            self._latents.append(real.frame_latents().cpu().numpy())
            self._rgb.append(real.last_frame.rgb[0].copy())

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        start = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        success = bool(info["success"])
        self._record()
        self._actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
        self._rewards.append(float(reward))
        self._successes.append(success)
        self.seconds += time.perf_counter() - start
        if terminated or truncated:
            run = BehaviourRun(self._seed, np.zeros(0), np.stack(self._obs), np.stack(self._actions),
                               np.asarray(self._rewards, np.float32), np.asarray(self._successes),
                               np.full(len(self._actions), Behaviour.AGENT, np.int8),
                               *((np.stack(self._latents), self._anchors, np.stack(self._rgb))
                                 if self._anchors is not None else ()))
            self.episodes += 1
            self.on_episode(run)
        return obs, float(reward) + self.bonus * success, terminated, truncated, info


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of training episode ``episode`` of a run with ``seed`` (a stream of its own, far from the
    small evaluation seeds)."""
    return int(np.random.SeedSequence([seed, episode, 0x3B90]).generate_state(1)[0])


class Loop(BaseCallback):
    """The model-based part of the run, driven by SB3's step callbacks: real episodes in, model updates,
    imagination, evaluations and checkpoints (see the module docstring).

    Args:
        config: the run.
        model: the world model, updated in place.
        state: a checkpoint's loop state to resume from, or None.
        stop: once set, the run is checkpointed at the next end of a real episode and stopped.
    """

    def __init__(self, config: MBPOConfig, model: GaussianWorldModel, state: dict[str, Any] | None,
                 stop: StopRequest | None = None) -> None:
        super().__init__()
        self.config, self.world_model, self.stop = config, model, stop or StopRequest()
        self.out = config.run_dir
        self.runs: list[BehaviourRun] = []  # the newest real episodes, up to buffer_size steps in all
        self.histories: list[np.ndarray] = []
        self.episodes = 0  # real episodes finished, kept or not
        self.updater = ModelUpdater(model, config.model_update, config.seed) if config.imagination else None
        self.rng = np.random.default_rng([config.seed, 0x1A6])
        self.rows: list[dict[str, Any]] = []
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self.seeded = config.init == "pretrained"  # the model is ready to dream
        self.losses: list[dict[str, float]] = []
        self.imagined = self.cuts = 0
        self.dream: Any = None
        self.real_env: RealEpisodes | None = None
        self.wall_before = 0.0
        self.imagined_at = 0  # real episodes finished when the last imagination ran
        self.latent_peak = 0.0  # the largest latent magnitude of the captured real frames so far
        self.saved_steps: int | None = None  # real steps of the checkpoint on disk
        if state is not None:
            self.rng.bit_generator.state = state["rng"]
            self.rows, self.seconds, self.seeded = state["rows"], state["seconds"], state["seeded"]
            self.losses = state.get("losses", [])  # those since the last row (a stop's checkpoint holds some)
            self.imagined, self.cuts, self.wall_before = state["imagined"], state["cuts"], state["wall_s"]
            self.latent_peak = state.get("latent_peak", 0.0)  # also of the episodes no longer kept
            if self.updater is not None:
                self.updater.load_state_dict(state["updater"])
        self.started = time.perf_counter()

    # -------------------------------------------------------------------------------- real episodes in

    def add_episode(self, run: BehaviourRun, save: bool = True) -> None:
        """A finished real episode: kept for moments, written to ``<out>/episodes``, and given to the model, in place
        of the oldest ones kept where the episodes kept would exceed ``buffer_size`` steps."""
        index = self.episodes
        self.episodes += 1
        self.runs.append(run)
        if run.captured:
            self.latent_peak = max(self.latent_peak, float(np.abs(run.latents).max()))
        self.histories.append(action_histories(torch.from_numpy(run.action),
                                               self.world_model.config.dit.action_history).numpy())
        if save:
            save_run(self.out / EPISODES_DIR, self.config.task, index, run)
        if self.updater is not None:
            self.updater.add([StateRun.of(run)])
            if run.captured:
                self.updater.add_frames([run])
        steps, oldest = sum(len(r.action) for r in self.runs), 0
        while oldest < len(self.runs) - 1 and steps > self.config.buffer_size:
            steps -= len(self.runs[oldest].action)
            oldest += 1
        del self.runs[:oldest], self.histories[:oldest]
        if self.updater is not None and oldest:
            self.updater.forget(oldest)

    def load_episodes(self, count: int) -> None:
        """Of the first ``count`` episodes in ``<out>/episodes``, those the loop kept (a resumed run's)."""
        runs: list[BehaviourRun] = []
        for index in reversed(range(count)):
            run = load_run(run_path(self.out / EPISODES_DIR, self.config.task, index))
            if runs and sum(len(r.action) for r in runs) + len(run.action) > self.config.buffer_size:
                break
            runs.append(run)
        self.episodes = count - len(runs)
        for run in reversed(runs):
            self.add_episode(run, save=False)

    # -------------------------------------------------------------------------------- SB3 hooks

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        # SB3 has stored and trained on every counted real step here.
        steps, config = self.model.num_timesteps, self.config
        if config.imagination and steps >= config.seed_steps and self.runs:
            start = time.perf_counter()
            if not self.seeded:
                self._seed_model()
            if steps % config.model_update_every == 0:
                self.losses.append(self.updater.step())
            self.seconds["model"] += time.perf_counter() - start
            if self.real_env.episodes > self.imagined_at:
                start = time.perf_counter()
                self.imagine()
                self.seconds["imagination"] += time.perf_counter() - start
        self.imagined_at = self.real_env.episodes
        if steps % config.eval_every == 0 and steps > self.rows[-1]["real_steps"]:
            self.evaluate_and_save()
        if self.stop.requested and not self.real_env.mid_episode:  # a real env cannot be saved mid-episode
            raise self.stop.interrupted(self.save() if steps != self.saved_steps else self._directory(steps))

    # -------------------------------------------------------------------------------- model

    def _seed_model(self) -> None:
        """init "seed-data": the transition (its statistics fitted to the seed episodes) and reward head trained
        afresh on the seed episodes alone."""
        model, config = self.world_model, self.config
        transition = replace(model.transition.config, ensemble=config.ensemble or model.transition.config.ensemble)
        model.config = replace(model.config, transition=transition)
        model.transition = StateTransition(transition, model.layout).to(model.device)
        model.reward_head = RewardHead(model.reward_head.config).to(model.device)
        runs = [StateRun.of(r).to(model.device) for r in self.runs]
        model.transition.fit(torch.cat([r.obs[:-1] for r in runs]), torch.cat([r.obs[1:] for r in runs]))
        seeding = ModelUpdater(model, UpdateConfig(**{**asdict(config.model_update), "lr": config.seed_model_lr,
                                                      "dynamics_batch": 0}), config.seed)
        seeding.add(runs)
        for _ in range(config.seed_model_steps):
            seeding.step()
        self.updater = ModelUpdater(model, config.model_update, config.seed + 1)
        self.updater.add(runs)
        self.updater.add_frames([r for r in self.runs if r.captured])
        self.seeded = True

    # -------------------------------------------------------------------------------- imagination

    def _draw(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``(episode, t)`` of ``count`` real steps drawn uniformly over those of the episodes kept."""
        lengths = np.array([len(r.action) for r in self.runs])
        flat = self.rng.integers(lengths.sum(), size=count)
        episode = np.searchsorted(np.cumsum(lengths), flat, side="right")
        return episode, flat - np.concatenate([[0], np.cumsum(lengths)[:-1]])[episode]

    def moments(self, count: int) -> Moments:
        """``count`` real moments drawn uniformly over the frames of the episodes kept that a real step followed."""
        return self._moments(*self._draw(count))

    def _moments(self, episode: np.ndarray, t: np.ndarray) -> Moments:
        """The real moments at frames ``t`` of episodes ``episode``."""
        runs = [self.runs[e] for e in episode]
        frames = {}
        if self.config.captured:  # the context as the real twin held it there (start padded), anchors and image
            cfg = self.world_model.config.dit
            frames = {"context": np.stack([context_window(torch.from_numpy(r.latents), torch.from_numpy(r.action), k,
                                                          cfg.context_frames, cfg.action_history)[0].numpy()
                                           for r, k in zip(runs, t)]),
                      "anchors": np.stack([r.anchors for r in runs]),
                      "rgb": np.stack([r.rgb[k] for r, k in zip(runs, t)])}
        return Moments(past_actions=np.stack([self.histories[e][k][:-1] for e, k in zip(episode, t)]),
                       previous_reward=np.array([r.reward[k - 1] if k else 0.0 for r, k in zip(runs, t)], np.float32),
                       obs=np.stack([r.obs[k] for r, k in zip(runs, t)]), **frames)

    @torch.no_grad()
    def disagreement_limit(self) -> float:
        """``cut_disagreement`` times the 95th percentile of the ensemble transition's disagreement on up to
        :data:`CALIBRATION_STEPS` real steps of the run (inf without an ensemble)."""
        transition = self.world_model.transition
        if transition.config.ensemble == 1:
            return float("inf")
        episode, t = self._draw(min(CALIBRATION_STEPS, sum(len(r.action) for r in self.runs)))
        device = self.world_model.device
        obs = torch.from_numpy(np.stack([self.runs[e].obs[k] for e, k in zip(episode, t)])).to(device)
        history = torch.from_numpy(np.stack([self.histories[e][k] for e, k in zip(episode, t)])).to(device)
        task = torch.full((len(obs),), self.world_model.task_index(self.config.task), device=device)
        spread = transition.disagreement(obs, history, task)
        return self.config.cut_disagreement * float(torch.quantile(spread.double(), 0.95))

    def spread_limit(self) -> float:
        """``cut_spread`` times the 95th percentile of the DiT's sample spread one dream step from
        :data:`CALIBRATION_MOMENTS` real moments of the run under their real actions (inf without ``spread_draws``)."""
        config = self.config
        if not config.spread_draws:
            return float("inf")
        spreads = []
        for _ in range(-(-CALIBRATION_MOMENTS // config.rollouts)):
            episode, t = self._draw(config.rollouts)
            self.dream.reset(seed=[int(s) for s in self.rng.integers(2**31, size=config.rollouts)],
                             options={"from_moments": self._moments(episode, t)})
            actions = np.stack([self.runs[e].action[k] for e, k in zip(episode, t)])
            spreads.append(self.dream.step(actions)[4]["sample_spread"])
        return config.cut_spread * float(np.quantile(np.concatenate(spreads), 0.95))

    def imagine(self) -> None:
        """R rollouts of H steps from real moments under the policy's sampled actions, into the imagined buffer."""
        config, buffer = self.config, self.model.replay_buffer.imagined
        rewards = np.concatenate([r.reward for r in self.runs])
        low, high = float(rewards.min()), float(rewards.max())
        margin = config.cut_margin * (high - low) + 1e-6
        limit, spread_limit = self.disagreement_limit(), self.spread_limit()
        latent_limit = (1 + 2 * config.cut_margin) * self.latent_peak if config.captured else np.inf
        obs, _ = self.dream.reset(seed=[int(s) for s in self.rng.integers(2**31, size=config.rollouts)],
                                  options={"from_moments": self.moments(config.rollouts)})
        alive = np.ones(config.rollouts, bool)
        # SB3 stores images channel first (VecTransposeImage); its predict takes them either way
        transposed = isinstance(self.model.get_env(), VecTransposeImage)
        stored = VecTransposeImage.transpose_image if transposed else np.asarray
        for _ in range(config.rollout_horizon):
            action, _ = self.model.predict(obs, deterministic=False)
            next_obs, reward, _, _, info = self.dream.step(action)
            bad = ~np.isfinite(next_obs.reshape(len(next_obs), -1)).all(axis=1) | ~np.isfinite(reward) | (
                reward < low - margin) | (
                reward > high + margin) | (info.get("disagreement", 0.0) > limit) | (
                info.get("latent_peak", 0.0) > latent_limit) | (info.get("sample_spread", 0.0) > spread_limit)
            self.cuts += int((alive & bad).sum())
            alive &= ~bad
            bonus = reward + config.success_bonus * info["success"]
            before, after = stored(obs), stored(next_obs)
            for i in np.flatnonzero(alive):
                buffer.add(before[i : i + 1], after[i : i + 1], action[i : i + 1], bonus[i : i + 1],
                           np.zeros(1, bool), [{}])
            self.imagined += int(alive.sum())
            obs = next_obs

    # -------------------------------------------------------------------------------- evaluation, checkpoints

    def evaluate(self) -> dict[str, Any]:
        """A CSV row: the agent on the held-out real layouts, the model's losses since the last row, counts, the
        process's resident memory (MiB, before the evaluation's real env holds any) and times."""
        start, memory = time.perf_counter(), rss_mb()
        env = RealEnv(self.config.task, obs_mode=self.config.obs_mode, model=self.world_model,
                      capture=self.config.captured)
        seeds = [self.config.eval_seed + k for k in range(self.config.eval_episodes)]
        try:
            result = run_real_episodes(env, lambda obs: self.model.predict(obs, deterministic=True)[0], seeds)
        finally:
            env.close()
        self.seconds["eval"] += time.perf_counter() - start
        self.seconds["real"] = self.real_env.seconds if self.real_env is not None else self.seconds["real"]
        self.seconds["agent"] = getattr(self.model, "train_seconds", 0.0)
        losses = {k: float(np.mean([d[k] for d in self.losses if k in d] or np.nan))
                  for k in ("transition", "reward", "dynamics")}
        self.losses.clear()
        return {"real_steps": int(self.model.num_timesteps), "success_rate": result["success_rate"],
                "mean_return": result["mean_return"], "transition_loss": losses["transition"],
                "reward_loss": losses["reward"], "dynamics_loss": losses["dynamics"], "imagined": self.imagined,
                "cut_rollouts": self.cuts, "rss_mb": round(memory, 1),
                "wall_s": round(self.wall_before + time.perf_counter() - self.started, 2),
                **{f"{p}_s": round(s, 2) for p, s in self.seconds.items()}}

    def evaluate_and_save(self) -> None:
        self.rows.append(self.evaluate())
        write_csv(self.out / PROGRESS_FILE, self.rows)
        self.save()

    def save(self) -> Path:
        """A whole checkpoint in a fresh directory, then ``latest.json`` pointing to it, then the older ones
        removed; returns the directory."""
        steps = int(self.model.num_timesteps)
        directory = self._directory(steps)
        if directory.exists():
            shutil.rmtree(directory)
        write_atomic(directory / REPLAY_FILE, self.model.save_replay_buffer)
        write_atomic(directory / AGENT_FILE, self.model.save)
        self.world_model.save(directory / MODEL_DIR)
        state = {"rng": self.rng.bit_generator.state, "rows": self.rows, "seconds": self.seconds,
                 "seeded": self.seeded, "imagined": self.imagined, "cuts": self.cuts, "episodes": self.episodes,
                 "wall_s": self.wall_before + time.perf_counter() - self.started, "losses": self.losses,
                 "latent_peak": self.latent_peak,
                 "updater": None if self.updater is None else self.updater.state_dict()}
        save_state(directory / LOOP_FILE, state)
        write_json_atomic(self.out / LATEST_FILE, {"checkpoint": directory.name, "real_steps": steps})
        self.saved_steps = steps
        for old in self.out.glob("checkpoint-*"):
            if old != directory:
                shutil.rmtree(old)
        return directory

    def _directory(self, steps: int) -> Path:
        """The checkpoint directory of ``steps`` real steps."""
        return self.out / f"checkpoint-{steps:09d}"


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """The progress rows as CSV (atomically); a column a row predates is NaN."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, restval="nan")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, text.getvalue())


def run_mbpo(config: MBPOConfig, callback: BaseCallback | None = None,
             stop: StopRequest | None = None) -> dict[str, Any]:
    """Run (or resume, or extend) the loop to ``total_steps`` real steps; returns the report written to
    ``<out>/report.json``: the ``rows`` of ``progress.csv``, the final ``agent``'s and a random policy's scores on the
    evaluation layouts, the ``method`` and the config. Once ``stop`` is set, the run is checkpointed at the next end
    of a real episode and raises :class:`~gwm_gym.interrupts.Interrupted`.

    Raises:
        ValueError: the model cannot dream in state (no transition or state reward head), the rollout horizon
            exceeds the model's episode, ``eval_every`` is not a multiple of the episode length, ``out`` holds a run
            with other settings (named), or its checkpoint has trained more steps than ``total_steps``.
    """
    out = config.run_dir
    latest = _resumable(config, out)
    checkpoint = out / latest["checkpoint"] if latest else None
    device = resolve_device(config.device)
    model = resolve_model(config.task, str(checkpoint / MODEL_DIR) if checkpoint else config.model, device)
    if config.imagination:
        check_updatable(model, repr(config.model or config.task))
    horizon = int(model.config.protocol["max_episode_steps"])
    if config.imagination and config.rollout_horizon > horizon:
        raise ValueError(f"rollout_horizon {config.rollout_horizon} exceeds the model's episode of {horizon} steps")
    if config.eval_every % horizon:
        raise ValueError(f"eval_every ({config.eval_every}) must be a multiple of the episode length ({horizon}), so "
                         "checkpoints fall between episodes")
    write_json_atomic(out / RUN_FILE, json_record(config), indent=1)
    state = load_state(checkpoint / LOOP_FILE) if checkpoint else None
    loop = Loop(config, model, state, stop)
    loop.saved_steps = latest["real_steps"] if latest else None
    if state is not None:  # the episodes written after the checkpoint are played again
        loop.load_episodes(state["episodes"])
    real = RealEpisodes(RealEnv(config.task, obs_mode=config.obs_mode, model=model, capture=config.captured),
                        config.seed, config.success_bonus, loop.add_episode, episodes=loop.episodes)
    loop.real_env = real
    if state is not None:
        real.seconds = state["seconds"]["real"]
    loop.dream = gym.make_vec(DREAM_ID, num_envs=config.rollouts, task=config.task, obs_mode=config.obs_mode,
                              model=model, start="bank", spread_draws=config.spread_draws
                              ) if config.imagination else None
    try:
        agent = _agent(config, real, checkpoint, device, config.verbose)
        done = agent.num_timesteps
        if done > config.total_steps:
            raise ValueError(f"{checkpoint} has trained {done} real steps, more than total_steps={config.total_steps}; "
                             f"ask for at least {done}, or use another out")
        if config.verbose and done:
            print(f"resuming {checkpoint} at {done} of {config.total_steps} real steps")
        loop.imagined_at = real.episodes
        loop.model = agent  # BaseCallback.init_callback sets it within learn, which a finished run skips
        if not loop.rows:
            loop.evaluate_and_save()
        if done < config.total_steps:
            with loop.stop.at_boundaries():
                agent.learn(config.total_steps - done, callback=[loop, *([callback] if callback else [])],
                            reset_num_timesteps=False, progress_bar=config.progress and _progress_bar_available())
                if loop.stop.requested:  # asked during the last episode, which has ended: keep it
                    raise loop.stop.interrupted(loop.save())
        if loop.rows[-1]["real_steps"] < agent.num_timesteps:  # the callback's last call came before the last step
            loop.evaluate_and_save()
    finally:
        real.close()
        if loop.dream is not None:
            loop.dream.close()
    random = _random_scores(config, model)
    report = {"task": config.task, "method": config.method, "rows": loop.rows, "agent": loop.rows[-1],
              "random": random, "out": str(out), "config": json_record(config)}
    write_json_atomic(out / "report.json", report, indent=1)
    return report


def _agent(config: MBPOConfig, env: gym.Env, checkpoint: Path | None, device: torch.device, verbose: int) -> TimedSAC:
    if checkpoint is not None:
        agent = TimedSAC.load(checkpoint / AGENT_FILE, env=env, device=device, verbose=verbose,
                              tensorboard_log=config.tensorboard_log)
        agent.load_replay_buffer(checkpoint / REPLAY_FILE)
        agent.set_random_seed(config.seed + agent.num_timesteps)  # a fresh stream per resume point, reproducibly
        return agent
    policy = NormedCriticPolicy if config.critic_norm else policy_for(config.obs_mode)
    return TimedSAC(policy, env, policy_kwargs=policy_kwargs_for(config.obs_mode, config.features_dim),
                    learning_rate=config.learning_rate, buffer_size=config.buffer_size,
                    learning_starts=config.seed_steps, batch_size=config.batch_size, gamma=config.gamma,
                    train_freq=1, gradient_steps=config.updates_per_step, replay_buffer_class=MixedReplayBuffer,
                    replay_buffer_kwargs={"real_ratio": config.real_ratio if config.imagination else 1.0,
                                          "imagined_size": config.imagined_buffer_size},
                    seed=config.seed, device=device, verbose=verbose, tensorboard_log=config.tensorboard_log)


def _random_scores(config: MBPOConfig, model: GaussianWorldModel) -> dict[str, Any]:
    """A uniform random policy on the evaluation layouts (the floor of the curves)."""
    env = RealEnv(config.task, obs_mode="state", model=model, capture=False)
    env.action_space.seed(config.seed)
    try:
        seeds = [config.eval_seed + k for k in range(config.eval_episodes)]
        result = run_real_episodes(env, lambda obs: env.action_space.sample(), seeds)
    finally:
        env.close()
    return {"success_rate": result["success_rate"], "mean_return": result["mean_return"]}


def _resumable(config: MBPOConfig, out: Path) -> dict[str, Any] | None:
    """``latest.json`` of the run in ``out`` to resume (None for a fresh run); raises where ``out`` holds another
    run."""
    if not (out / RUN_FILE).is_file():
        if (out / LATEST_FILE).exists():
            raise ValueError(f"{out} holds {LATEST_FILE} but no {RUN_FILE} with its settings; use another out")
        return None
    # a setting added after the run was written was at its default then
    stored = with_defaults(json.loads((out / RUN_FILE).read_text()), json_record(MBPOConfig(task=config.task)))
    check_same_run(stored, json_record(config), RESUME_FREE, out)
    if not (out / LATEST_FILE).is_file():
        return None  # interrupted before its first checkpoint
    latest = json.loads((out / LATEST_FILE).read_text())
    if not (out / latest["checkpoint"] / LOOP_FILE).is_file():
        raise FileNotFoundError(f"{out / LATEST_FILE} points to {latest['checkpoint']}, which is incomplete")
    return latest
