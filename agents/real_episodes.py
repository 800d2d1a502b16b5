"""The real episodes of an MBPO run: the training env that records them, and the store of those kept for the dreams.

Dimensions: E episodes kept, k moments, A action history, D action dims.

:class:`RealEpisodes` wraps the real twin the agent trains in: episode n resets with :func:`episode_seed` (seed, n),
so a resumed run meets the same layouts, and every finished episode is handed on as a
:class:`~gwm_gym.data.runs.BehaviourRun`. :class:`EpisodeStore` keeps the newest of them that fit in ``buffer_size``
real steps, writes every one to ``<out>/episodes``, and draws the real moments the dreams branch from.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from gwm_gym.data.episode import Behaviour
from gwm_gym.data.runs import BehaviourRun, load_run, run_path, save_run
from gwm_gym.envs.moments import Moments
from gwm_gym.models.dit import DiTConfig
from gwm_gym.models.rollout import context_window
from gwm_gym.training.batches import action_histories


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
        self._targets: list[np.ndarray | None] = []  # the hand's target at each frame (None: the family has none)
        self._anchors: np.ndarray | None = None
        self._seed = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        start = time.perf_counter()
        self._seed = episode_seed(self.seed, self.episodes)
        obs, info = self.env.reset(seed=self._seed, options=options)
        self._obs, self._actions, self._rewards, self._successes, self._latents, self._rgb = [], [], [], [], [], []
        self._targets.clear()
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
        self._targets.append(real.hand_target())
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
                                 if self._anchors is not None else (None, None, None)),
                               target=None if self._targets[0] is None else np.stack(self._targets))
            self.episodes += 1
            self.on_episode(run)
        return obs, float(reward) + self.bonus * success, terminated, truncated, info


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of training episode ``episode`` of a run with ``seed`` (a stream of its own, far from the
    small evaluation seeds)."""
    return int(np.random.SeedSequence([seed, episode, 0x3B90]).generate_state(1)[0])


class EpisodeStore:
    """The newest real episodes that fit in ``buffer_size`` real steps (always the newest one), each with its action
    histories, and the real moments drawn from them; every episode also goes to ``directory`` as a run file.

    Args:
        directory: where the run files go (``<out>/episodes``).
        task: the task (names the run files).
        buffer_size: real steps the episodes kept may hold.
        dit: the world model's DiT config (its action history, and the context of a captured moment).
    """

    def __init__(self, directory: Path, task: str, buffer_size: int, dit: DiTConfig) -> None:
        self.directory, self.task, self.buffer_size, self.dit = directory, task, buffer_size, dit
        self.runs: list[BehaviourRun] = []
        self.histories: list[np.ndarray] = []  # per run, [L, A, D] the action history at each of its steps
        self.episodes = 0  # real episodes finished, kept or not
        self.latent_peak = 0.0  # the largest latent magnitude of the captured real frames so far, kept or not

    @property
    def steps(self) -> int:
        """Real steps of the episodes kept."""
        return sum(len(r.action) for r in self.runs)

    def add(self, run: BehaviourRun, save: bool = True) -> int:
        """Keep a finished episode (and write it as episode :attr:`episodes` unless ``save`` is False), dropping the
        oldest ones kept where they would exceed ``buffer_size`` steps; returns how many were dropped."""
        index = self.episodes
        self.episodes += 1
        self.runs.append(run)
        if run.captured:
            self.latent_peak = max(self.latent_peak, float(np.abs(run.latents).max()))
        self.histories.append(action_histories(torch.from_numpy(run.action), self.dit.action_history).numpy())
        if save:
            save_run(self.directory, self.task, index, run)
        steps, oldest = self.steps, 0
        while oldest < len(self.runs) - 1 and steps > self.buffer_size:
            steps -= len(self.runs[oldest].action)
            oldest += 1
        del self.runs[:oldest], self.histories[:oldest]
        return oldest

    def resumed_runs(self, count: int) -> list[BehaviourRun]:
        """Of the first ``count`` episodes in :attr:`directory`, those the store keeps (oldest first), and
        :attr:`episodes` set to the count before them: a resumed run's, to :meth:`add` again."""
        runs: list[BehaviourRun] = []
        for index in reversed(range(count)):
            run = load_run(run_path(self.directory, self.task, index))
            if runs and sum(len(r.action) for r in runs) + len(run.action) > self.buffer_size:
                break
            runs.append(run)
        self.episodes = count - len(runs)
        return runs[::-1]

    def draw(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``(episode [count], t [count])`` of ``count`` real steps drawn uniformly over those of the episodes kept."""
        lengths = np.array([len(r.action) for r in self.runs])
        flat = rng.integers(lengths.sum(), size=count)
        episode = np.searchsorted(np.cumsum(lengths), flat, side="right")
        return episode, flat - np.concatenate([[0], np.cumsum(lengths)[:-1]])[episode]

    def moments(self, episode: np.ndarray, t: np.ndarray, captured: bool) -> Moments:
        """The real moments at frames ``t`` of the kept episodes ``episode``; ``captured``: with the context as the
        real twin held it there (start padded), the anchors and the image."""
        runs = [self.runs[e] for e in episode]
        frames = {}
        if captured:
            cfg = self.dit
            frames = {"context": np.stack([context_window(torch.from_numpy(r.latents), torch.from_numpy(r.action), k,
                                                          cfg.context_frames, cfg.action_history)[0].numpy()
                                           for r, k in zip(runs, t)]),
                      "anchors": np.stack([r.anchors for r in runs]),
                      "rgb": np.stack([r.rgb[k] for r, k in zip(runs, t)])}
        target = None if runs[0].target is None else np.stack([r.target[k] for r, k in zip(runs, t)])
        return Moments(past_actions=np.stack([self.histories[e][k][:-1] for e, k in zip(episode, t)]),
                       previous_reward=np.array([r.reward[k - 1] if k else 0.0 for r, k in zip(runs, t)], np.float32),
                       obs=np.stack([r.obs[k] for r, k in zip(runs, t)]), target=target, **frames)
