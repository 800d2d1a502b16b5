"""One env whose episodes run in the dream or in the real task, with real transitions recorded for model updates."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

WORLDS = ("dream", "real")


class RealDreamSwitch(gym.Env):
    """Each episode runs in ``dream`` or ``real``, chosen per episode by a dream/real ratio or forced by :meth:`use`.

    A dream episode branches from the real twin's state right after a real reset with the same seed, so both
    worlds start from the same real scene. Real episodes are written, when ``record_to`` is set, as agent
    episodes of the dataset format under that root (see :func:`gwm_gym.data.append_agent_episode`;
    several recorders and a collector may share one root), ready for ``gwm-gym train`` to update the model:
    it collects its episodes into the same root and trains on both.

    Args:
        real: a ``GWMReal-MetaWorld-v0`` env.
        dream: a ``GWMDream-MetaWorld-v0`` env of the same task and observation mode.
        dream_ratio: probability that an episode runs in the dream, in [0, 1].
        record_to: dataset root for the real episodes, or None.

    ``info["world"]`` says where the current episode runs.

    Raises:
        ValueError: the two envs' spaces differ, or the ratio is outside [0, 1].
    """

    def __init__(self, real: gym.Env, dream: gym.Env, dream_ratio: float = 0.5, record_to: str | Path | None = None):
        if real.observation_space != dream.observation_space or real.action_space != dream.action_space:
            raise ValueError("the real and dream envs must have identical observation and action spaces")
        if not 0.0 <= dream_ratio <= 1.0:
            raise ValueError(f"dream_ratio must lie in [0, 1], got {dream_ratio}")
        self.real, self.dream = real, dream
        self.observation_space, self.action_space = real.observation_space, real.action_space
        self.metadata = real.metadata
        self.render_mode = real.render_mode
        self.dream_ratio = dream_ratio
        self.record_to = None if record_to is None else Path(record_to)
        self.world = "real"
        self._forced: str | None = None
        self._recording: _Recorder | None = None

    def use(self, world: str | None) -> None:
        """Run the next episodes in ``world`` (``"dream"`` or ``"real"``), or by the ratio again with None."""
        if world not in (*WORLDS, None):
            raise ValueError(f"world must be one of {WORLDS} or None, got {world!r}")
        self._forced = world

    @property
    def active(self) -> gym.Env:
        return self.dream if self.world == "dream" else self.real

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.world = self._forced or ("dream" if self.np_random.random() < self.dream_ratio else "real")
        real_seed = int(self.np_random.integers(2**31))
        obs, info = self.real.reset(seed=real_seed)
        if self.world == "dream":
            obs, info = self.dream.reset(seed=int(self.np_random.integers(2**31)), options={"from_real": self.real})
            self._recording = None
        elif self.record_to is not None:
            self._recording = _Recorder(self.real, real_seed, info)
        return obs, {**info, "world": self.world}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.active.step(action)
        if self._recording is not None:
            self._recording.add(action, reward, info)
            if terminated or truncated:
                self._recording.save(self.record_to)
                self._recording = None
        return obs, reward, terminated, truncated, {**info, "world": self.world}

    def render(self) -> Any:
        return self.active.render()

    def close(self) -> None:
        self.real.close()
        self.dream.close()


class _Recorder:
    """Frames, actions, rewards and simulator states of one real episode, saved in the dataset format."""

    def __init__(self, real: gym.Env, seed: int, info: dict) -> None:
        self.env = real.unwrapped
        self.seed = seed
        self.frames = [self.env.last_frame]
        self.states = [self.env.real.get_state().to_arrays()]
        self.obs = [np.asarray(info["state"])]
        self.actions, self.rewards, self.successes = [], [], []

    def add(self, action: Any, reward: float, info: dict) -> None:
        self.actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
        self.rewards.append(reward)
        self.successes.append(bool(info["success"]))
        self.frames.append(self.env.last_frame)
        self.states.append(self.env.real.get_state().to_arrays())
        self.obs.append(np.asarray(info["state"]))

    def save(self, root: Path) -> None:
        """Append the episode to the dataset at ``root`` as its task's next agent episode (safe beside other
        recorders and collectors of that dataset)."""
        from gwm_gym.data import Behaviour, Episode, append_agent_episode
        from gwm_gym.data.collection import package_versions

        def build(index: int) -> Episode:
            return Episode(
                task=self.env.task,
                index=index,
                seed=self.seed,
                kind="agent",
                layout=self.env.real.layout,
                camera=self.frames[0].camera,
                rgb=np.stack([f.rgb for f in self.frames]),
                depth=np.stack([f.depth for f in self.frames]).astype(np.float32),
                action=np.stack(self.actions),
                reward=np.asarray(self.rewards, dtype=np.float32),
                success=np.asarray(self.successes, dtype=bool),
                obs=np.stack(self.obs).astype(np.float64),
                behaviour=np.full(len(self.actions), Behaviour.AGENT, dtype=np.int8),
                state={k: np.stack([s[k] for s in self.states]) for k in self.states[0]},
            )

        append_agent_episode(root, self.env.task, build, dict(self.env.model.config.protocol), package_versions())
