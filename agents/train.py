"""``gwm-gym agent``: train an SB3 agent in the batched dream, then score it and a random policy in the real twin.

Dimensions: B dream envs.

The story: load the world model once; B dreams advance in one batched model call per step behind
:class:`~gwm_gym.agents.vec_env.DreamVecEnv`; SAC or PPO learns from the dream's predicted rewards (SAC with
hindsight experience replay on the goal-conditioned Fetch dreams, ``her``), saving a checkpoint every
``checkpoint_every`` dream steps (and at the next rollout on a stop request: the command's SIGINT or SIGTERM,
:mod:`gwm_gym.interrupts`); the agent then plays ``eval_episodes`` episodes of the real task through the
same observation pipeline, and a uniform random policy plays the same layouts (same seeds) as the floor.
``<out>`` receives ``run.json`` (the settings), ``report.json``, the agent (``agent.zip``,
loadable with ``SAC.load`` / ``PPO.load``), SAC's ``replay_buffer.pkl``, the training calls and their checkpoints
(``sessions.json``; the dream curve of those checkpoints as ``dream_curve.csv``) and a GIF of the agent's first real
episode. A rerun with the same ``out`` and settings continues from the saved agent (and buffer).

``world="real"`` trains the same agent in B real twins instead (in one process; a state observation runs the bare
simulator): the reference that a dream-trained agent's real score is read against, for the same number of steps.
"""

from __future__ import annotations

import importlib.util
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym
import numpy as np
import torch
import tyro
from stable_baselines3 import PPO, SAC, HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import CombinedExtractor
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from gwm_gym.agents.critics import check_privileged, sac_policy
from gwm_gym.agents.demos import add_demonstrations
from gwm_gym.agents.extractors import policy_for, policy_kwargs_for
from gwm_gym.agents.sac_config import SACConfig, flat_record, flat_settings
from gwm_gym.agents.vec_env import DreamVecEnv
from gwm_gym.atomic import write_atomic, write_json_atomic, write_text_atomic
from gwm_gym.capture import goal_conditioned
from gwm_gym.config_json import check_same_run
from gwm_gym.device import resolve_device, rss_mb
from gwm_gym.envs import env_ids
from gwm_gym.envs.compare import write_video
from gwm_gym.envs.dream import check_start
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import STATE_MODES, check_obs_mode, obs_modes
from gwm_gym.envs.real import capture_needed
from gwm_gym.interrupts import StopRequest
from gwm_gym.resume import resume_free, resume_free_fields

ALGOS = {"sac": SAC, "ppo": PPO}
WORLDS = ("dream", "real")
REPORT_FILE = "report.json"
SESSIONS_FILE = "sessions.json"
CURVE_FILE = "dream_curve.csv"
"""every checkpoint's dream steps, SB3's mean return and success rate over the last 100 training episodes, memory and
the seconds of its session (the checkpoints of ``sessions.json`` as a table)"""
CURVE_COLUMNS = ("steps", "dream_return", "dream_success", "rss_mb", "session_seconds")
RUN_FILE = "run.json"
AGENT_FILE = "agent.zip"
REPLAY_FILE = "replay_buffer.pkl"
VIDEO_FILE = "real_episode.gif"


# a resume may change these: they do not change what the agent learns (a larger ``total_timesteps`` extends the
# run; its learning rate is constant, so SB3's schedules do not depend on it)
@resume_free("out", "device", "threads", "progress", "eval_episodes", "eval_seed", "checkpoint_every",
             "total_timesteps", "tensorboard_log")
@dataclass
class AgentConfig:
    """An agent trained in a task's dream and evaluated in its real twin."""

    task: str = "reach-v3"
    """task of any family (e.g. reach-v3, FetchReach-v4)"""
    model: str | None = None
    """world-model checkpoint path or shipped name; default the task's shipped model"""
    algo: str = "sac"
    """SB3 algorithm: "sac" or "ppo\""""
    obs_mode: str | tuple[str, ...] = "latent"
    """observation: "rgb" (NatureCNN), "splat" or "latent" (pooled set extractors), "anchors" (the latent tokens'
    places), "state" (MetaWorld's 39 dims, a model with a state head), "proprio" (the hand xyz and gripper alone),
    "goal" (the task's goal, which the frames hide), or several (e.g. --obs-mode latent anchors proprio: a Dict, SB3's
    MultiInputPolicy; latent and anchors are read together, token by token)"""
    start: str = "real"
    """where dream episodes start (world "dream"): "real" (a fresh real layout per reset) or "bank" (the checkpoint's
    starts)"""
    world: str = "dream"
    """where the agent trains: "dream", or "real" (the real twin itself, the reference a dream-trained agent is
    measured against; with obs_mode "state" it runs the bare simulator, see ``capture`` of the real env)"""
    num_envs: int = 16
    """dream envs stepped as one batch"""
    sampling_steps: int | None = None
    """the dreams' EDM sampler steps (``gym.make(..., sampling_steps=)``); default the model's"""
    sampling_precision: str | None = None
    """the dreams' DiT arithmetic, "float32" or "bfloat16" (``gym.make(..., sampling_precision=)``); default the
    model's"""
    total_timesteps: int = 50_000
    """dream transitions to train on (all envs together)"""
    eval_episodes: int = 10
    """real-twin episodes for the agent and, on the same seeds, for the random policy"""
    seed: int = 0
    """seed of the agent, the dreams and (without eval_seed) the evaluation layouts"""
    eval_seed: int | None = None
    """the evaluation layouts' first seed (default ``seed``); a rerun with another scores the trained agent anew"""
    out: Path | None = None
    """output directory, where a run with the same settings is resumed; default runs/agents/<task>-<algo>-<obs_mode>"""
    device: str = "auto"
    """where the agent and the world model run: auto, cpu, cuda or cuda:N (observations cross as numpy)"""
    threads: int = 1
    """torch CPU threads"""
    sac: Annotated[SACConfig, tyro.conf.arg(name="")] = field(default_factory=SACConfig)
    """the agent's hyper-parameters (their flags unprefixed: ``--batch-size``); PPO takes the learning rate, batch,
    discount and extractor width"""
    n_steps: int = 64
    """PPO: steps per env between updates (a rollout is n_steps x num_envs transitions)"""
    learning_starts: int = 1_000
    """SAC: transitions collected before the first update"""
    gradient_steps: int = 1
    """SAC: gradient steps per batched dream step (-1: one per transition)"""
    checkpoint_every: int = 5_000
    """dream transitions between saves of the agent (and SAC's replay buffer) to out; a rerun resumes there"""
    progress: bool = True
    """show SB3's progress bar (needs rich and tqdm; off when rich is missing)"""
    tensorboard_log: str | None = None
    """SB3's ``tensorboard_log``: a folder for the agent's TensorBoard scalars (episode return, losses, fps); a
    resumed run goes on in the same run folder"""
    her: bool = False
    """SAC: hindsight experience replay (SB3's HerReplayBuffer, 4 future goals per transition); goal-conditioned
    tasks (Fetch) only"""
    demos: int = 0
    """SAC: episodes of the task's scripted expert played in the training world into the replay buffer before
    learning (in any obs mode: without "state" the expert reads the state from the env's info); they are not
    counted in total_timesteps"""
    demo_noise_std: float = 0.1
    """std of the Gaussian noise on the demonstrating expert's actions"""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {tuple(ALGOS)}, got {self.algo!r}")
        if self.her and (self.algo != "sac" or not goal_conditioned(self.task)):
            raise ValueError(f"her needs algo 'sac' and a goal-conditioned task (Fetch), got {self.algo!r} and "
                             f"{self.task!r}")
        self.obs_mode = check_obs_mode(self.obs_mode)
        check_start(self.start)
        if self.world not in WORLDS:
            raise ValueError(f"world must be one of {WORLDS}, got {self.world!r}")
        counts = {
            "num_envs": self.num_envs, "total_timesteps": self.total_timesteps, "threads": self.threads,
            "eval_episodes": self.eval_episodes, "n_steps": self.n_steps, "checkpoint_every": self.checkpoint_every,
        }
        small = {k: v for k, v in counts.items() if v < 1}
        if small:
            raise ValueError(f"these must be >= 1: {small}")
        if self.learning_starts < 0 or self.gradient_steps == 0 or self.gradient_steps < -1:
            raise ValueError(
                f"learning_starts must be >= 0 and gradient_steps >= 1 or -1, got {self.learning_starts}, "
                f"{self.gradient_steps}"
            )
        sampler = {"sampling_steps": self.sampling_steps, "sampling_precision": self.sampling_precision}
        if self.world == "real" and any(v is not None for v in sampler.values()):
            raise ValueError(f"the sampler settings {sampler} set the dream's; world 'real' has none")
        if (self.sac.critic_norm or self.sac.privileged_critic) and self.algo != "sac":
            raise ValueError(f"critic_norm and privileged_critic need algo 'sac' (its twin Q critics), got "
                             f"{self.algo!r}")
        if self.sac.privileged_critic:
            check_privileged(self.obs_mode)
            if goal_conditioned(self.task):
                raise ValueError(f"privileged_critic is for tasks that are not goal-conditioned, got {self.task!r}")
        if self.demos and self.algo != "sac":
            raise ValueError(f"demos need algo 'sac' (an off-policy replay buffer), got {self.algo!r}")
        if self.demos < 0 or self.demo_noise_std < 0:
            raise ValueError(f"need demos >= 0 and demo_noise_std >= 0, got {self.demos} and {self.demo_noise_std}")

    @property
    def run_dir(self) -> Path:
        """``out``, or runs/agents/<task>-<algo>-<obs_mode> when it is unset.

        Resolved here, not in ``__post_init__``: the CLI builds the config from a default instance, whose
        resolved directory would ignore the ``--task``, ``--algo`` and ``--obs-mode`` given after it.
        """
        if self.out is not None:
            return Path(self.out)
        modes = self.obs_mode if isinstance(self.obs_mode, str) else "+".join(self.obs_mode)
        return Path("runs/agents") / f"{self.task}-{self.algo}-{modes}{'-real' if self.world == 'real' else ''}"


@dataclass
class AgentArgs:
    """Train an SB3 agent in the dream, then evaluate it against a random policy in the real twin."""

    config: tyro.conf.OmitArgPrefixes[AgentConfig] = field(default_factory=AgentConfig)
    """task, world model, algorithm, budget and evaluation"""
    verbose: int = 1
    """SB3 log level: 0 quiet, 1 training statistics (time/fps: dream transitions per second)"""


def train_in_dream(config: AgentConfig, verbose: int = 0, callback: BaseCallback | None = None,
                   stop: StopRequest | None = None) -> dict[str, Any]:
    """Train in the dream (resuming a run in ``out``), evaluate in the real twin, write ``<out>/report.json``.

    The agent (and SAC's buffer) is saved every ``checkpoint_every`` training steps and at the end; an interrupted
    run keeps its last checkpoint, and the dream and real envs are closed whatever happens.

    Args:
        config: the run.
        verbose: SB3 log level; from 1 on, a resume is announced.
        callback: an extra SB3 callback called during training.
        stop: once set, training saves the agent at its next rollout and raises
            :class:`~gwm_gym.interrupts.Interrupted`.

    Returns:
        The report: ``train`` (``timesteps`` in all, ``resumed_from`` (0 for a fresh run), seconds,
        ``steps_per_s`` (None when nothing was left to train) and ``mean_return`` and ``episodes``, of the training
        episodes (in the dream, or the real twin with ``world="real"``) finished in this call, and ``sessions``:
        ``from``, ``to`` and ``seconds`` of every call that trained this run, an interrupted one up to its last
        checkpoint, and its ``checkpoints``: the ``steps`` and the process's resident memory ``rss_mb`` (MiB) at each
        save, also in ``sessions.json``), ``agent`` and
        ``random`` (real-twin ``success_rate``, ``mean_return``, per-episode ``returns`` and ``successes``),
        ``world``, ``eval_seeds``, ``out``, the written ``files`` and the config.

    Raises:
        ValueError: ``out`` holds a run with other settings (those outside its resume-free fields; the message names
            them), or an agent without its ``run.json``.
        FileNotFoundError: a SAC run to resume lacks its replay buffer.
    """
    out = config.run_dir
    resume = _resumable(config, out)
    model_free = (config.world == "real" and config.model is None
                  and set(obs_modes(config.obs_mode)) <= {*STATE_MODES, "rgb"})
    device = resolve_device(config.device)
    # the real twin needs none
    world_model = None if model_free else resolve_model(config.task, config.model, device)
    write_json_atomic(out / RUN_FILE, flat_record(config), indent=1)

    agent, resumed_from, train_s, sessions, progress = _train(config, world_model, resume, device, verbose,
                                                                callback, stop)

    agent_result, random_result, seeds = _score_in_real(config, agent, world_model, out / VIDEO_FILE)
    trained = agent.num_timesteps - resumed_from
    report = {
        "task": config.task,
        "algo": config.algo,
        "obs_mode": config.obs_mode,
        "world": config.world,
        "train": {
            "timesteps": int(agent.num_timesteps),
            "resumed_from": int(resumed_from),
            "seconds": round(train_s, 2),
            "steps_per_s": round(trained / train_s, 1) if trained else None,
            "mean_return": float(np.mean(progress.returns)) if progress.returns else None,
            "episodes": len(progress.returns),
            "sessions": sessions,
        },
        "agent": agent_result,
        "random": random_result,
        "eval_seeds": seeds,
        "out": str(out),
        "files": {"run": RUN_FILE, "agent": AGENT_FILE, "video": VIDEO_FILE, "sessions": SESSIONS_FILE,
                  "curve": CURVE_FILE,
                  **({"replay_buffer": REPLAY_FILE} if config.algo == "sac" else {})},
        "config": flat_settings(config),
    }
    write_json_atomic(out / REPORT_FILE, report, indent=1, default=str)
    return report


def _train(config: AgentConfig, world_model: Any, resume: bool, device: Any, verbose: int,
           callback: BaseCallback | None, stop: StopRequest | None) -> tuple[Any, int, float, list, DreamProgress]:
    """Train (or resume) the agent in its training envs up to ``total_timesteps``, saving as it goes. Returns the
    agent, the step it resumed from, the seconds trained, the sessions on record and the progress callback."""
    out = config.run_dir
    dream = VecMonitor(DreamVecEnv(_training_envs(config, world_model)))
    try:
        agent = _load_agent(config, out, dream, device, verbose) if resume else _new_agent(config, dream, device,
                                                                                            verbose)
        if config.demos and not resume:
            added = add_demonstrations(agent, config.task, config.obs_mode, config.demos, config.demo_noise_std,
                                       config.seed, progress=config.progress)
            if verbose:
                print(f"{added} expert transitions ({config.demos} episodes or more) in the replay buffer")
        resumed_from = agent.num_timesteps
        if resumed_from > config.total_timesteps:
            raise ValueError(f"{out / AGENT_FILE} has trained {resumed_from} steps, more than total_timesteps="
                             f"{config.total_timesteps}; ask for at least {resumed_from}, or use another out")
        if resume and verbose:
            print(f"resuming {out / AGENT_FILE} at {resumed_from} of {config.total_timesteps} {config.world} steps")
        earlier = _earlier_sessions(out) if resume else []
        saves: list[dict[str, Any]] = []

        def checkpoint(seconds: float | None = None) -> list[dict[str, Any]]:
            """Save the agent, then the training calls up to this save (so an interrupted call's is on record)."""
            save_checkpoint(agent, out)
            sessions = list(earlier)
            if agent.num_timesteps > resumed_from:
                seconds = time.perf_counter() - start if seconds is None else seconds
                saves.append({"steps": int(agent.num_timesteps), "rss_mb": round(rss_mb(), 1),
                              "session_seconds": round(seconds, 2), **recent_episodes(agent)})
                sessions.append({"from": int(resumed_from), "to": int(agent.num_timesteps),
                                 "seconds": round(seconds, 2), "checkpoints": list(saves)})
            write_json_atomic(out / SESSIONS_FILE, sessions, indent=1)
            write_text_atomic(out / CURVE_FILE, curve_csv(sessions))
            return sessions

        stop = stop or StopRequest()
        progress = DreamProgress(checkpoint, config.checkpoint_every, stop, out / AGENT_FILE)
        start = time.perf_counter()
        with stop.at_boundaries():  # its last save is the final one
            if resumed_from < config.total_timesteps:
                agent.learn(config.total_timesteps - resumed_from,
                            callback=[progress, *([callback] if callback else [])], reset_num_timesteps=False,
                            progress_bar=config.progress and progress_bar_available())
            train_s = time.perf_counter() - start
            sessions = checkpoint(train_s)
    finally:
        dream.close()
    return agent, resumed_from, train_s, sessions, progress


def _score_in_real(config: AgentConfig, agent: Any, world_model: Any, video: Path) -> tuple[dict, dict, list[int]]:
    """The agent, then a random policy, on the same held-out layouts of the real twin; the agent's episodes go to
    ``video``. Returns both results and the layouts' seeds."""
    real = gym.make(env_ids(config.task)[1], task=config.task, obs_mode=config.obs_mode, model=world_model,
                    render_mode="rgb_array")
    first = config.seed if config.eval_seed is None else config.eval_seed
    seeds = [first + k for k in range(config.eval_episodes)]
    frames: list[np.ndarray] = []
    try:
        agent_result = run_real_episodes(real, lambda obs: agent.predict(obs, deterministic=True)[0], seeds, frames)
        real.action_space.seed(first)
        random_result = run_real_episodes(real, lambda obs: real.action_space.sample(), seeds)
        fps = int(real.metadata["render_fps"])
    finally:
        real.close()
    write_video(np.stack(frames), video, fps=fps, scale=1)
    return agent_result, random_result, seeds


class DreamProgress(BaseCallback):
    """Records the return of every finished dream episode and checkpoints the run every ``every`` dream steps, and at
    the next rollout once ``stop`` is requested, then stops it.

    Args:
        save: writes the checkpoint.
        every: dream transitions (all envs together) between checkpoints.
        stop: the run's stop request.
        saved: where ``save`` writes the agent (named when the run stops).
    """

    def __init__(self, save: Callable[[], Any], every: int, stop: StopRequest, saved: Path) -> None:
        super().__init__()
        self.save, self.every, self.stop, self.saved = save, every, stop, saved
        self.returns: list[float] = []
        self.saved_at = 0

    def _on_training_start(self) -> None:
        self.saved_at = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        # Between rollouts every counted transition is in SAC's buffer and PPO has trained on its rollout, so
        # the checkpoint holds what its step count says.
        if self.stop.requested:
            self.save()
            raise self.stop.interrupted(self.saved)
        if self.model.num_timesteps - self.saved_at >= self.every:
            self.save()
            self.saved_at = self.model.num_timesteps

    def _on_step(self) -> bool:
        self.returns.extend(float(info["episode"]["r"]) for info in self.locals["infos"] if "episode" in info)
        return True


def recent_episodes(agent: BaseAlgorithm) -> dict[str, float | None]:
    """SB3's mean return and success rate over its last (up to 100) training episodes (None before any, and the
    success rate None where the envs report no ``is_success``), as its ``rollout/`` log shows them."""
    returns = [float(e["r"]) for e in agent.ep_info_buffer or []]
    successes = list(agent.ep_success_buffer or [])
    return {"dream_return": round(float(np.mean(returns)), 3) if returns else None,
            "dream_success": round(float(np.mean(successes)), 3) if successes else None}


def curve_csv(sessions: list[dict[str, Any]]) -> str:
    """:data:`CURVE_FILE`'s text: one row per checkpoint of ``sessions`` (those recorded before the curve's
    columns existed leave them empty)."""
    rows = [",".join(CURVE_COLUMNS)]
    for session in sessions:
        for saved in session.get("checkpoints", []):
            rows.append(",".join("" if saved.get(k) is None else str(saved[k]) for k in CURVE_COLUMNS))
    return "\n".join(rows) + "\n"


def save_checkpoint(agent: BaseAlgorithm, out: Path) -> None:
    """Write SAC's replay buffer, then the agent, each atomically, into ``out``."""
    # The buffer goes first: an interruption between the two renames leaves the agent with a buffer at least as
    # full as the one it trained on, never an older one.
    if isinstance(agent, SAC):
        write_atomic(out / REPLAY_FILE, agent.save_replay_buffer)
    write_atomic(out / AGENT_FILE, agent.save)


def _earlier_sessions(out: Path) -> list[dict[str, Any]]:
    """The training calls recorded in ``out``: ``sessions.json``, written at every checkpoint, or else (runs from
    before it) the report's, where a report from before sessions were recorded gives its own call."""
    if (out / SESSIONS_FILE).is_file():
        return json.loads((out / SESSIONS_FILE).read_text())
    if not (out / REPORT_FILE).is_file():
        return []
    train = json.loads((out / REPORT_FILE).read_text())["train"]
    if "sessions" in train:
        return train["sessions"]
    trained = train["timesteps"] > train["resumed_from"]
    return [{"from": train["resumed_from"], "to": train["timesteps"], "seconds": train["seconds"]}] if trained else []


def _new_agent(config: AgentConfig, dream: VecEnv, device: torch.device, verbose: int) -> BaseAlgorithm:
    sac = config.sac
    if goal_conditioned(config.task):  # a Dict of the mode's observation and the goals: SB3's combined extractor
        policy, policy_kwargs = "MultiInputPolicy", {"features_extractor_class": CombinedExtractor}
    else:
        policy, policy_kwargs = policy_for(config.obs_mode), policy_kwargs_for(config.obs_mode, sac.features_dim)
    policy = sac_policy(policy, sac.critic_norm, sac.privileged_critic)
    common = dict(learning_rate=sac.learning_rate, batch_size=sac.batch_size, gamma=sac.gamma,
                  policy_kwargs=policy_kwargs, seed=config.seed, device=device, verbose=verbose,
                  tensorboard_log=config.tensorboard_log)
    if config.algo == "sac":
        her = {"replay_buffer_class": HerReplayBuffer,
               "replay_buffer_kwargs": {"n_sampled_goal": 4, "goal_selection_strategy": "future"}} if config.her else {}
        return SAC(policy, dream, buffer_size=sac.buffer_size, learning_starts=config.learning_starts,
                   gradient_steps=config.gradient_steps, **her, **common)
    return PPO(policy, dream, n_steps=config.n_steps, **common)


def _load_agent(config: AgentConfig, out: Path, dream: VecEnv, device: torch.device, verbose: int) -> BaseAlgorithm:
    agent = ALGOS[config.algo].load(out / AGENT_FILE, env=dream, device=device, verbose=verbose,
                                    tensorboard_log=config.tensorboard_log)
    if isinstance(agent, SAC):
        agent.load_replay_buffer(out / REPLAY_FILE)
    # A fresh seed per resume point: the continued run is reproducible, and not a replay of the first dreams.
    agent.set_random_seed(config.seed + agent.num_timesteps)
    return agent


def _training_envs(config: AgentConfig, world_model: Any) -> gym.vector.VectorEnv:
    """B dreams stepped by one batched world-model call, or (``world="real"``) B real twins in one process."""
    dream_id, real_id = env_ids(config.task)
    if config.world == "dream":
        return gym.make_vec(dream_id, num_envs=config.num_envs, task=config.task, obs_mode=config.obs_mode,
                            model=world_model, start=config.start, sampling_steps=config.sampling_steps,
                            sampling_precision=config.sampling_precision)
    return gym.make_vec(real_id, num_envs=config.num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}, task=config.task,
                        obs_mode=config.obs_mode, model=world_model, capture=capture_needed(config.obs_mode))


def _resumable(config: AgentConfig, out: Path) -> bool:
    """Whether ``out`` holds an agent of this run to continue; raises where it holds another run."""
    if not (out / RUN_FILE).is_file():
        if (out / AGENT_FILE).exists():
            raise ValueError(f"{out} holds {AGENT_FILE} but no {RUN_FILE} with its settings; use another out")
        return False
    # a setting added after the run was written was at its default then
    stored = {**flat_record(AgentConfig(task=config.task)), **json.loads((out / RUN_FILE).read_text())}
    check_same_run(stored, flat_record(config), resume_free_fields(config), out)
    if not (out / AGENT_FILE).is_file():
        return False  # interrupted before its first checkpoint
    if config.algo == "sac" and not (out / REPLAY_FILE).is_file():
        raise FileNotFoundError(f"{out / AGENT_FILE} has no {REPLAY_FILE} beside it to resume SAC with")
    return True


def run_real_episodes(
    env: gym.Env, act: Callable[[np.ndarray], np.ndarray], seeds: list[int], frames: list[np.ndarray] | None = None
) -> dict[str, Any]:
    """Play one episode per seed with ``act(obs) -> action``.

    Args:
        env: the real twin (any env whose info carries ``success``).
        act: the policy.
        seeds: the reset seed of each episode.
        frames: if given, receives ``env.render()`` of the first episode, from the reset on.

    Returns:
        ``success_rate`` (share of episodes with ``info["success"]`` at any step, as MetaWorld counts; at the last
        step for a goal env, ``info["is_success"]``, as the HER literature counts Fetch),
        ``mean_return`` (undiscounted real reward), and the per-episode ``returns`` and ``successes``.
    """
    at_end = hasattr(env.unwrapped, "compute_reward")
    returns, successes = [], []
    for k, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        record = frames is not None and k == 0
        if record:
            frames.append(env.render())
        total, success, done = 0.0, False, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total += float(reward)
            success = bool(info["success"]) if at_end else success or bool(info["success"])
            done = terminated or truncated
            if record:
                frames.append(env.render())
        returns.append(total)
        successes.append(success)
    return {"success_rate": float(np.mean(successes)), "mean_return": float(np.mean(returns)),
            "returns": returns, "successes": successes}


def run(args: AgentArgs, stop: StopRequest | None = None) -> dict[str, Any]:
    """The ``agent`` subcommand: train, evaluate, print the summary; returns the report."""
    report = train_in_dream(args.config, verbose=args.verbose, stop=stop)
    train, agent, rand = report["train"], report["agent"], report["random"]
    resumed = f", resumed from step {train['resumed_from']}" if train["resumed_from"] else ""
    print(f"trained {train['timesteps']} {report['world']} steps{resumed}; this run {train['seconds']} s "
          f"({train['steps_per_s']} steps/s)")
    print(f"real twin, {len(report['eval_seeds'])} episodes: agent success {agent['success_rate']:.2f}, "
          f"return {agent['mean_return']:.1f}; random success {rand['success_rate']:.2f}, "
          f"return {rand['mean_return']:.1f}")
    print(f"wrote {Path(report['out']) / REPORT_FILE}")
    return report


def progress_bar_available() -> bool:
    """Whether SB3 can show its progress bar (it needs rich and tqdm)."""
    return all(importlib.util.find_spec(name) is not None for name in ("rich", "tqdm"))
