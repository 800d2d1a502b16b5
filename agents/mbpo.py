"""``gwm-gym mbpo``: model-based RL with the world model in the loop (MBPO, the paper's Algorithm 1).

Dimensions: R imagined rollouts, H rollout horizon.

The story: SB3's SAC acts in the real task, one env whose episode n resets with a seed drawn from (run seed, n),
so a resumed run meets the same layouts (:mod:`gwm_gym.agents.real_episodes`). The loop keeps the newest real
episodes that fit in ``buffer_size`` real steps (as many as SAC's buffer of real transitions holds, so a long run's
memory stops growing once both are full). After ``seed_steps`` uniform random steps, at the end of every real episode
R dreams branch from real moments drawn from the episodes kept and the current policy's sampled actions run them H
steps; their predicted rewards, plus ``success_bonus`` where the model predicts success (as the real rewards get it
where the task reports success), fill a buffer of imagined transitions, rollouts cut where the model guesses
(:mod:`gwm_gym.agents.imagination`). SAC's batches are ``real_ratio`` real and the rest imagined
(:class:`~gwm_gym.agents.imagination.MixedReplayBuffer`), ``updates_per_step`` per real step (with ``critic_norm``,
on critics with normalised hidden layers, :mod:`gwm_gym.agents.critics`). Every ``model_update_every`` real steps the
world model's state transition and reward head take one gradient step on windows of the real episodes kept
(:mod:`gwm_gym.agents.model_updates`). In ``obs_mode="state"`` the real task runs uncaptured and the dreams draw no
frames. In a frame mode (latent, splat, rgb, anchors, alone or in a ``Dict`` of modes beside ``proprio``, the robot's
hand and gripper) every real frame is captured and encoded: the episodes keep their
latents and images, the moments carry their context, the dreams draw frames with the DiT, and the DiT takes a
gradient step on the episodes' windows with each model update. The VAE and the state head stay as they are (see
:mod:`gwm_gym.finetune`).

``init="seed-data"`` starts the transition and reward head afresh and trains them on the run's own seed episodes
alone (``seed_model_steps`` updates at ``seed_model_lr``, at the end of the seed steps), as the paper does not
pretrain; ``init="pretrained"`` starts from ``model`` as it is. ``imagination=False`` is the model-free baseline:
the same SAC, the same real steps and evaluation, no dreams and no model.

Every ``eval_every`` real steps (and before the first) the agent plays ``eval_episodes`` real layouts held out from
training, a row goes to ``<out>/progress.csv`` (:mod:`gwm_gym.agents.mbpo_evaluation`), and the run is checkpointed
(agent, both buffers, the model, its optimisers and the loop's counters) into a fresh directory that
``<out>/latest.json`` then points to, so an interruption at any moment leaves the last whole checkpoint
(:mod:`gwm_gym.agents.mbpo_state`); a rerun with the same ``out`` and settings resumes there (a larger
``total_steps`` extends the run). A stop request (the command's SIGINT or SIGTERM, :mod:`gwm_gym.interrupts`)
checkpoints the run at the next end of a real episode, without an evaluation, and stops it. The real episodes go to
``<out>/episodes`` as run files (:mod:`gwm_gym.data.runs`), the input of ``gwm-gym finetune``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym
import numpy as np
import torch
import tyro
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from gwm_gym.agents.critics import check_privileged, sac_policy
from gwm_gym.agents.extractors import MODES, policy_for, policy_kwargs_for
from gwm_gym.agents.imagination import (  # checkpoints saved before the move name MixedReplayBuffer here
    Imagination,
    MixedDictReplayBuffer,
    MixedReplayBuffer,
)
from gwm_gym.agents.mbpo_evaluation import PARTS, PROGRESS_FILE, held_out_scores, progress_row, random_scores, write_csv
from gwm_gym.agents.mbpo_state import (
    AGENT_FILE,
    EPISODES_DIR,
    LATEST_FILE,
    LOOP_FILE,
    MODEL_DIR,
    REPLAY_FILE,
    RUN_FILE,
    checkpoint_dir,
    latest_checkpoint,
    save_checkpoint,
)
from gwm_gym.agents.model_updates import ModelUpdates
from gwm_gym.agents.real_episodes import EpisodeStore, RealEpisodes
from gwm_gym.agents.sac_config import SACConfig, flat_record
from gwm_gym.agents.train import progress_bar_available
from gwm_gym.atomic import write_json_atomic
from gwm_gym.config_json import check_same_run, with_defaults
from gwm_gym.data.runs import BehaviourRun
from gwm_gym.device import resolve_device, rss_mb
from gwm_gym.envs import DREAM_ID
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import STATE_MODES, check_obs_mode, obs_modes
from gwm_gym.envs.real import RealEnv
from gwm_gym.finetune import UpdateConfig, check_updatable
from gwm_gym.interrupts import StopRequest
from gwm_gym.models.edm import PRECISIONS
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.resume import resume_free, resume_free_fields
from gwm_gym.train_state import load_state

INITS = ("pretrained", "seed-data")


# a resume may change these (a larger ``total_steps`` extends the run)
@resume_free("out", "threads", "progress", "verbose", "total_steps", "tensorboard_log", "device")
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
    obs_mode: str | tuple[str, ...] = "state"
    """the agent's observation, which the real and dream envs share: "state" (MetaWorld's 39 dims; the dreams draw
    no frames and the real task runs uncaptured), or frames, "latent", "splat" or "rgb" (every real frame is captured
    and encoded, and the dreams draw frames with the DiT), or several modes (a Dict; e.g. --obs-mode latent anchors
    proprio: the frames and the robot's own hand and gripper, never the objects or the goal)"""
    sampling_steps: int | None = None
    """the dreams' EDM sampler steps (``gym.make(..., sampling_steps=)``); default the model's"""
    sampling_precision: str | None = None
    """the dreams' DiT arithmetic, "float32" or "bfloat16" (``gym.make(..., sampling_precision=)``); default the
    model's"""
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
    sac: Annotated[SACConfig, tyro.conf.arg(name="")] = field(default_factory=SACConfig)
    """SAC's hyper-parameters (their flags unprefixed: ``--batch-size``); its ``buffer_size`` real transitions are kept
    by SAC's buffer, and as whole real episodes (the newest that fit) by the loop for its dreams' moments and the model
    updates"""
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
        self.obs_mode = check_obs_mode(self.obs_mode)
        unknown = [m for m in obs_modes(self.obs_mode) if m not in MODES]
        if unknown:
            raise ValueError(f"obs_mode must be one of {MODES} or a tuple of them, got {self.obs_mode!r}")
        if self.sac.privileged_critic:
            check_privileged(self.obs_mode)
        if self.sampling_steps is not None and self.sampling_steps < 1:
            raise ValueError(f"sampling_steps must be >= 1 (or None: the model's), got {self.sampling_steps}")
        if self.sampling_precision not in (None, *PRECISIONS):
            raise ValueError(f"sampling_precision must be one of {PRECISIONS} (or None: the model's), got "
                             f"{self.sampling_precision!r}")
        if not self.imagination and (self.sampling_steps, self.sampling_precision) != (None, None):
            raise ValueError("sampling_steps and sampling_precision set the dreams' sampler; the model-free baseline "
                             "(imagination False) has none")
        counts = {"total_steps": self.total_steps, "rollouts": self.rollouts, "rollout_horizon": self.rollout_horizon,
                  "updates_per_step": self.updates_per_step, "model_update_every": self.model_update_every,
                  "imagined_buffer_size": self.imagined_buffer_size, "eval_every": self.eval_every,
                  "eval_episodes": self.eval_episodes, "threads": self.threads}
        small = {k: v for k, v in counts.items() if v < 1}
        if small:
            raise ValueError(f"these must be >= 1: {small}")
        limits = {"seed_steps": self.seed_steps, "seed_model_steps": self.seed_model_steps,
                  "cut_margin": self.cut_margin, "cut_disagreement": self.cut_disagreement,
                  "spread_draws": self.spread_draws, "cut_spread": self.cut_spread}
        negative = {k: v for k, v in limits.items() if v < 0}
        if negative:
            raise ValueError(f"these must be >= 0: {negative}")
        if self.spread_draws and not self.captured:
            raise ValueError(f"spread_draws ({self.spread_draws}) needs a frame obs_mode (latent, splat, rgb): a state "
                             "loop's dreams draw no frames")
        if self.ensemble is not None and (self.ensemble < 1 or self.init != "seed-data"):
            raise ValueError(f"ensemble ({self.ensemble}) must be >= 1 and needs init 'seed-data' (a pretrained "
                             f"transition keeps its own members), got init {self.init!r}")
        if not 0 <= self.real_ratio <= 1:
            raise ValueError(f"real_ratio must lie in [0, 1], got {self.real_ratio}")
        if self.total_steps % self.eval_every:
            raise ValueError(f"total_steps ({self.total_steps}) must be a multiple of eval_every ({self.eval_every})")
        if not self.seed_model_lr > 0:
            raise ValueError(f"seed_model_lr must be > 0, got {self.seed_model_lr}")

    @property
    def captured(self) -> bool:
        """Whether the real task is captured and the dreams draw frames (any mode but those of ``STATE_MODES``)."""
        return not set(obs_modes(self.obs_mode)) <= set(STATE_MODES)

    @property
    def method(self) -> str:
        """``mbpo-pretrained``, ``mbpo-seed-data`` or ``sac`` (model-free)."""
        return f"mbpo-{self.init}" if self.imagination else "sac"

    @property
    def run_dir(self) -> Path:
        """``out``, or runs/mbpo/<task>-<method>-s<seed>."""
        return Path(self.out) if self.out is not None else Path("runs/mbpo") / f"{self.task}-{self.method}-s{self.seed}"


class TimedSAC(SAC):
    """SB3's SAC, counting the seconds its gradient steps take (``train_seconds``, saved with the agent)."""

    train_seconds = 0.0

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        start = time.perf_counter()
        super().train(gradient_steps, batch_size)
        self.train_seconds += time.perf_counter() - start


class Loop(BaseCallback):
    """The model-based part of the run, driven by SB3's step callbacks: real episodes in, model updates,
    imagination, evaluations and checkpoints (see the module docstring).

    Args:
        config: the run.
        model: the world model, updated in place.
        state: a checkpoint's loop state to resume from (:meth:`state_dict`), or None.
        stop: once set, the run is checkpointed at the next end of a real episode and stopped.

    Attributes:
        store: the real episodes kept. updates: the model's updates. imagination: the imagined rollouts.
        rows: the progress rows. seconds: the wall time per part of :data:`~gwm_gym.agents.mbpo_evaluation.PARTS`.
        real_env: the training env (set by :func:`run_mbpo`).
    """

    def __init__(self, config: MBPOConfig, model: GaussianWorldModel, state: dict[str, Any] | None,
                 stop: StopRequest | None = None) -> None:
        super().__init__()
        self.config, self.world_model, self.stop = config, model, stop or StopRequest()
        self.out = config.run_dir
        self.store = EpisodeStore(self.out / EPISODES_DIR, config.task, config.sac.buffer_size, model.config.dit)
        self.updates = ModelUpdates(config, model)
        self.imagination = Imagination(config, model, self.store, np.random.default_rng([config.seed, 0x1A6]))
        self.rows: list[dict[str, Any]] = []
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self.real_env: RealEpisodes | None = None
        self.wall_before = 0.0
        self.imagined_at = 0  # real episodes finished when the last imagination ran
        self.saved_steps: int | None = None  # real steps of the checkpoint on disk
        if state is not None:
            self.imagination.rng.bit_generator.state = state["rng"]
            self.rows, self.seconds, self.updates.seeded = state["rows"], state["seconds"], state["seeded"]
            self.updates.losses = state.get("losses", [])  # those since the last row (a stop's checkpoint holds some)
            self.imagination.imagined, self.imagination.cuts = state["imagined"], state["cuts"]
            self.wall_before = state["wall_s"]
            # a finished run's last episode was not imagined from yet; checkpoints before the key had imagined all
            self.imagined_at = state.get("imagined_at", state["episodes"])
            self.store.latent_peak = state.get("latent_peak", 0.0)  # also of the episodes no longer kept
            self.updates.load_state_dict(state["updater"])
        self.started = time.perf_counter()

    def state_dict(self) -> dict[str, Any]:
        """The loop's state, as a checkpoint's ``loop.pt`` holds it."""
        imagination = self.imagination
        return {"rng": imagination.rng.bit_generator.state, "rows": self.rows, "seconds": self.seconds,
                "seeded": self.updates.seeded, "imagined": imagination.imagined, "cuts": imagination.cuts,
                "episodes": self.store.episodes, "wall_s": self.wall_before + time.perf_counter() - self.started,
                "losses": self.updates.losses, "latent_peak": self.store.latent_peak,
                "updater": self.updates.state_dict(), "imagined_at": self.imagined_at}

    # -------------------------------------------------------------------------------- real episodes in

    def add_episode(self, run: BehaviourRun, save: bool = True) -> None:
        """A finished real episode: kept for moments, written to ``<out>/episodes``, and given to the model, in place
        of the oldest ones kept where the episodes kept would exceed ``buffer_size`` steps."""
        dropped = self.store.add(run, save)
        self.updates.add(run)
        self.updates.forget(dropped)

    def load_episodes(self, count: int) -> None:
        """Of the first ``count`` episodes in ``<out>/episodes``, those the loop kept (a resumed run's)."""
        for run in self.store.resumed_runs(count):
            self.add_episode(run, save=False)

    # -------------------------------------------------------------------------------- SB3 hooks

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        # SB3 has stored and trained on every counted real step here.
        steps, config = self.model.num_timesteps, self.config
        if config.imagination and steps >= config.seed_steps and self.store.runs:
            start = time.perf_counter()
            if not self.updates.seeded:
                self.updates.seed(self.store.runs)
            if steps % config.model_update_every == 0:
                self.updates.step()
            self.seconds["model"] += time.perf_counter() - start
            if self.real_env.episodes > self.imagined_at:
                start = time.perf_counter()
                self.imagination.imagine(self.model)
                self.seconds["imagination"] += time.perf_counter() - start
        self.imagined_at = self.real_env.episodes
        if steps % config.eval_every == 0 and steps > self.rows[-1]["real_steps"]:
            self.evaluate_and_save()
        if self.stop.requested and not self.real_env.mid_episode:  # a real env cannot be saved mid-episode
            raise self.stop.interrupted(self.save() if steps != self.saved_steps else checkpoint_dir(self.out, steps))

    # -------------------------------------------------------------------------------- evaluation, checkpoints

    def evaluate(self) -> dict[str, Any]:
        """A CSV row: the agent on the held-out real layouts, the model's losses since the last row, counts, the
        process's resident memory (MiB, before the evaluation's real env holds any) and times."""
        start, memory = time.perf_counter(), rss_mb()
        scores = held_out_scores(self.config, self.world_model,
                                 lambda obs: self.model.predict(obs, deterministic=True)[0])
        self.seconds["eval"] += time.perf_counter() - start
        self.seconds["real"] = self.real_env.seconds if self.real_env is not None else self.seconds["real"]
        self.seconds["agent"] = getattr(self.model, "train_seconds", 0.0)
        row = progress_row(int(self.model.num_timesteps), scores, self.updates.losses, self.imagination.imagined,
                           self.imagination.cuts, memory, self.wall_before + time.perf_counter() - self.started,
                           self.seconds)
        self.updates.losses.clear()
        return row

    def evaluate_and_save(self) -> None:
        self.rows.append(self.evaluate())
        write_csv(self.out / PROGRESS_FILE, self.rows)
        self.save()

    def save(self) -> Path:
        """A whole checkpoint (:func:`~gwm_gym.agents.mbpo_state.save_checkpoint`); returns its directory."""
        directory = save_checkpoint(self.out, self.model, self.world_model, self.state_dict())
        self.saved_steps = int(self.model.num_timesteps)
        return directory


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
    drawn = sorted({"rgb", "splat"} & set(obs_modes(config.obs_mode)))
    if config.imagination and drawn and model.config.carry_hand:
        raise ValueError(f"the model {config.model or config.task!r} draws its frames with the hand's Gaussians "
                         f"carried (carry_hand {model.config.carry_hand:g}), which the loop's real episodes do not "
                         f"record for its dreams' moments; observe {drawn} of a model without carry_hand, or latents")
    horizon = int(model.config.protocol["max_episode_steps"])
    if config.imagination and config.rollout_horizon > horizon:
        raise ValueError(f"rollout_horizon {config.rollout_horizon} exceeds the model's episode of {horizon} steps")
    if config.eval_every % horizon:
        raise ValueError(f"eval_every ({config.eval_every}) must be a multiple of the episode length ({horizon}), so "
                         "checkpoints fall between episodes")
    write_json_atomic(out / RUN_FILE, flat_record(config), indent=1)
    state = load_state(checkpoint / LOOP_FILE) if checkpoint else None
    loop = Loop(config, model, state, stop)
    loop.saved_steps = latest["real_steps"] if latest else None
    if state is not None:  # the episodes written after the checkpoint are played again
        loop.load_episodes(state["episodes"])
    real = RealEpisodes(RealEnv(config.task, obs_mode=config.obs_mode, model=model, capture=config.captured),
                        config.seed, config.success_bonus, loop.add_episode, episodes=loop.store.episodes)
    loop.real_env = real
    if state is not None:
        real.seconds = state["seconds"]["real"]
    dream = loop.imagination.dream = gym.make_vec(
        DREAM_ID, num_envs=config.rollouts, task=config.task, obs_mode=config.obs_mode, model=model, start="bank",
        spread_draws=config.spread_draws, sampling_steps=config.sampling_steps,
        sampling_precision=config.sampling_precision, carry_hand=0.0) if config.imagination else None
    # carried Gaussians only change drawn frames (refused above), never latents, states or rewards
    try:
        agent = _agent(config, real, checkpoint, device, config.verbose)
        done = agent.num_timesteps
        if done > config.total_steps:
            raise ValueError(f"{checkpoint} has trained {done} real steps, more than total_steps={config.total_steps}; "
                             f"ask for at least {done}, or use another out")
        if config.verbose and done:
            print(f"resuming {checkpoint} at {done} of {config.total_steps} real steps")
        loop.model = agent  # BaseCallback.init_callback sets it within learn, which a finished run skips
        if not loop.rows:
            loop.evaluate_and_save()
        if done < config.total_steps:
            with loop.stop.at_boundaries():
                agent.learn(config.total_steps - done, callback=[loop, *([callback] if callback else [])],
                            reset_num_timesteps=False, progress_bar=config.progress and progress_bar_available())
                if loop.stop.requested:  # asked during the last episode, which has ended: keep it
                    raise loop.stop.interrupted(loop.save())
        if loop.rows[-1]["real_steps"] < agent.num_timesteps:  # the callback's last call came before the last step
            loop.evaluate_and_save()
    finally:
        real.close()
        if dream is not None:
            dream.close()
    random = random_scores(config, model)
    report = {"task": config.task, "method": config.method, "rows": loop.rows, "agent": loop.rows[-1],
              "random": random, "out": str(out), "config": flat_record(config)}
    write_json_atomic(out / "report.json", report, indent=1)
    return report


def _agent(config: MBPOConfig, env: gym.Env, checkpoint: Path | None, device: torch.device, verbose: int) -> TimedSAC:
    if checkpoint is not None:
        agent = TimedSAC.load(checkpoint / AGENT_FILE, env=env, device=device, verbose=verbose,
                              tensorboard_log=config.tensorboard_log)
        agent.load_replay_buffer(checkpoint / REPLAY_FILE)
        agent.set_random_seed(config.seed + agent.num_timesteps)  # a fresh stream per resume point, reproducibly
        return agent
    sac = config.sac
    policy = sac_policy(policy_for(config.obs_mode), sac.critic_norm, sac.privileged_critic)
    return TimedSAC(policy, env, policy_kwargs=policy_kwargs_for(config.obs_mode, sac.features_dim),
                    learning_rate=sac.learning_rate, buffer_size=sac.buffer_size,
                    learning_starts=config.seed_steps, batch_size=sac.batch_size, gamma=sac.gamma,
                    train_freq=1, gradient_steps=config.updates_per_step,
                    replay_buffer_class=MixedDictReplayBuffer if isinstance(env.observation_space, gym.spaces.Dict)
                    else MixedReplayBuffer,
                    replay_buffer_kwargs={"real_ratio": config.real_ratio if config.imagination else 1.0,
                                          "imagined_size": config.imagined_buffer_size},
                    seed=config.seed, device=device, verbose=verbose, tensorboard_log=config.tensorboard_log)


def _resumable(config: MBPOConfig, out: Path) -> dict[str, Any] | None:
    """``latest.json`` of the run in ``out`` to resume (None for a fresh run); raises where ``out`` holds another
    run."""
    if not (out / RUN_FILE).is_file():
        if (out / LATEST_FILE).exists():
            raise ValueError(f"{out} holds {LATEST_FILE} but no {RUN_FILE} with its settings; use another out")
        return None
    # a setting added after the run was written was at its default then
    stored = with_defaults(json.loads((out / RUN_FILE).read_text()), flat_record(MBPOConfig(task=config.task)))
    check_same_run(stored, flat_record(config), resume_free_fields(config), out)
    return latest_checkpoint(out)  # None: interrupted before its first checkpoint
