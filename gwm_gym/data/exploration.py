"""Behaviour policy of data collection: the scripted expert with noise, random episodes and off-expert segments.

Dimensions: T agent steps, A action dims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gwm_gym.data.episode import Behaviour

RANDOM_PROCESSES = ("uniform", "ou", "mixed")
OU_THETA = 0.15
"""default mean reversion per step of the Ornstein-Uhlenbeck random actions (``ExplorationConfig.ou_theta``)"""
OU_SIGMA = 0.3
"""noise per step of the Ornstein-Uhlenbeck random actions (stationary std ``OU_SIGMA / sqrt(theta (2 - theta))``
before clipping: about 0.57 at theta 0.15, 0.35 at 0.5)"""
LEGACY_EXPLORATION = {"random_process": "uniform", "ou_theta": OU_THETA}
"""what a dataset recorded before a setting existed used, by the setting's name"""


@dataclass
class ExplorationConfig:
    """How far collected actions stray from the scripted expert; the world model must see off-expert actions.

    Per task, episode ``index`` is a *random* episode when ``floor((index + 1) * random_episode_share)``
    exceeds ``floor(index * random_episode_share)``, so the first n episodes hold exactly
    ``floor(n * random_episode_share)`` random episodes; every action of a random episode is drawn
    uniformly from [-1, 1]^A. Every other (*expert*) episode of T steps holds
    ``k = min(round(segment_share * T / segment_steps), T // segment_steps)`` non-overlapping segments of
    ``segment_steps`` consecutive steps at random places; the first ``round(k * segment_random_share)`` of
    them (in a random order) act uniformly at random, the rest are *perturbed*: the expert action plus one
    offset drawn from N(0, perturb_std^2) per segment and held over it, which steers the arm off the
    expert's path for a while. All remaining steps take the expert action plus fresh N(0, expert_noise_std^2)
    noise per step. Every action is clipped to [-1, 1] and recorded with its :class:`Behaviour`.

    With ``random_process="ou"`` every run of consecutive random steps (a random episode, a random segment, or
    two adjacent random segments) follows an
    Ornstein-Uhlenbeck process instead, started at 0: ``x <- x - ou_theta x + OU_SIGMA N(0, 1)`` per step and
    action dim. Its actions stay correlated for about 1 / ou_theta steps (lag-1 autocorrelation 1 - ou_theta), so
    the arm travels where uniform actions only jitter it in place; a larger ``ou_theta`` drives faster-changing
    actions, as an agent's exploration may. With ``"mixed"`` each run is Ornstein-Uhlenbeck or uniform by a fair coin:
    a model must follow both, since an agent's early exploration (SAC's, say) draws independent actions per step.

    Attributes:
        expert_noise_std: std of the Gaussian noise on expert actions, >= 0 (actions span [-1, 1]).
        random_episode_share: share of a task's episodes that act uniformly at random throughout, in [0, 1].
        segment_share: target share of an expert episode's steps inside off-expert segments, in [0, 1].
        segment_steps: length of one off-expert segment in agent steps, >= 1.
        segment_random_share: share of segments with uniform random actions (the rest are perturbed), in [0, 1].
        perturb_std: std of the per-segment offset added to expert actions in perturbed segments, >= 0.
        random_process: ``"uniform"`` (independent per step), ``"ou"`` (Ornstein-Uhlenbeck) or ``"mixed"`` (each
            run of random steps one of the two) random actions.
        ou_theta: mean reversion per step of the Ornstein-Uhlenbeck actions, in (0, 1] (1: independent Gaussian
            draws per step).
    """

    expert_noise_std: float = 0.1
    random_episode_share: float = 0.1
    segment_share: float = 0.2
    segment_steps: int = 10
    segment_random_share: float = 0.5
    perturb_std: float = 0.5
    random_process: Literal["uniform", "ou", "mixed"] = "uniform"
    ou_theta: float = OU_THETA

    def __post_init__(self) -> None:
        if self.random_process not in RANDOM_PROCESSES:
            raise ValueError(f"ExplorationConfig.random_process must be one of {RANDOM_PROCESSES}, got "
                             f"{self.random_process!r}")
        for name in ("random_episode_share", "segment_share", "segment_random_share"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"ExplorationConfig.{name} must be in [0, 1], got {value}")
        for name in ("expert_noise_std", "perturb_std"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"ExplorationConfig.{name} must be finite and >= 0, got {value}")
        if not 0.0 < self.ou_theta <= 1.0:
            raise ValueError(f"ExplorationConfig.ou_theta must be in (0, 1], got {self.ou_theta}")
        if self.segment_steps < 1:
            raise ValueError(f"ExplorationConfig.segment_steps must be >= 1, got {self.segment_steps}")

    def is_random_episode(self, index: int) -> bool:
        """Whether episode ``index`` of a task acts uniformly at random throughout."""
        share = self.random_episode_share
        # the epsilon keeps products such as 0.57 * 100 = 56.99999999999999 on the right integer
        return math.floor((index + 1) * share + 1e-9) > math.floor(index * share + 1e-9)

    def num_segments(self, steps: int) -> int:
        """How many off-expert segments an expert episode of ``steps`` agent steps holds."""
        return min(round(self.segment_share * steps / self.segment_steps), steps // self.segment_steps)


@dataclass
class BehaviourPlan:
    """Who acts at each step of one episode, fixed before it starts.

    Attributes:
        behaviour: ``[T]`` int8 :class:`Behaviour` per step.
        offset: ``[T, A]`` float64 offset added to the expert action on perturbed steps; on Ornstein-Uhlenbeck
            random steps, the action itself; zero elsewhere.
        ou: ``[T]`` bool, the random steps that take their Ornstein-Uhlenbeck ``offset`` (the other random steps act
            uniformly).
    """

    behaviour: np.ndarray
    offset: np.ndarray
    ou: np.ndarray


def plan_behaviour(
    config: ExplorationConfig, index: int, steps: int, action_dim: int, rng: np.random.Generator
) -> BehaviourPlan:
    """Draw the behaviour of every step of episode ``index`` (see :class:`ExplorationConfig`).

    Args:
        config: exploration settings.
        index: episode number within its task.
        steps: T, agent steps of the episode.
        action_dim: A.
        rng: the episode's generator.

    Returns:
        The episode's :class:`BehaviourPlan`.
    """
    behaviour = np.full(steps, Behaviour.EXPERT, dtype=np.int8)
    offset = np.zeros((steps, action_dim))
    if config.is_random_episode(index):
        behaviour[:] = Behaviour.RANDOM
        return _with_ou(behaviour, offset, config, rng)
    k, length = config.num_segments(steps), config.segment_steps
    # k sorted distinct slots among the free steps, each widened into a segment, never overlapping
    slots = np.sort(rng.choice(steps - k * length + k, size=k, replace=False))
    starts = slots + np.arange(k) * (length - 1)
    random_segments = np.zeros(k, dtype=bool)
    random_segments[: round(k * config.segment_random_share)] = True
    rng.shuffle(random_segments)
    for start, is_random in zip(starts, random_segments):
        span = slice(start, start + length)
        if is_random:
            behaviour[span] = Behaviour.RANDOM
        else:
            behaviour[span] = Behaviour.PERTURBED
            offset[span] = rng.normal(0.0, config.perturb_std, size=action_dim)
    return _with_ou(behaviour, offset, config, rng)


def _with_ou(behaviour: np.ndarray, offset: np.ndarray, config: ExplorationConfig,
             rng: np.random.Generator) -> BehaviourPlan:
    """The plan of ``behaviour`` and ``offset``, every run of its random steps filled with an Ornstein-Uhlenbeck
    path from 0: all of them for ``"ou"``, each by a coin drawn at its first step for ``"mixed"``, none for
    ``"uniform"``."""
    plan = BehaviourPlan(behaviour, offset, np.zeros(len(behaviour), dtype=bool))
    if config.random_process == "uniform":
        return plan
    x = np.zeros(plan.offset.shape[1])
    follow = True
    for t, kind in enumerate(plan.behaviour):
        if kind != Behaviour.RANDOM:
            x[:] = 0.0
            continue
        if config.random_process == "mixed" and (t == 0 or plan.behaviour[t - 1] != Behaviour.RANDOM):
            follow = bool(rng.random() < 0.5)
        if follow:
            x = x - config.ou_theta * x + OU_SIGMA * rng.normal(size=x.shape)
            plan.offset[t], plan.ou[t] = x, True
    return plan


def choose_action(
    plan: BehaviourPlan,
    step: int,
    expert_action: np.ndarray,
    config: ExplorationConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """The action to apply at ``step``: ``[A]`` float32 in [-1, 1].

    Args:
        plan: the episode's plan.
        step: agent step t.
        expert_action: ``[A]`` the scripted expert's action for the current observation.
        config: exploration settings.
        rng: the episode's generator (drawn from on every step, whoever acts, so the stream stays aligned).
    """
    noise = rng.normal(0.0, config.expert_noise_std, size=expert_action.shape)
    uniform = rng.uniform(-1.0, 1.0, size=expert_action.shape)
    kind = plan.behaviour[step]
    if kind == Behaviour.RANDOM:
        action = plan.offset[step] if plan.ou[step] else uniform
    elif kind == Behaviour.PERTURBED:
        action = expert_action + plan.offset[step]
    else:
        action = expert_action + noise
    return np.clip(action, -1.0, 1.0).astype(np.float32)
