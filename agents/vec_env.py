"""SB3's ``VecEnv`` over a Gymnasium ``VectorEnv`` with same-step autoreset (the dream's or the real twin's).

Dimensions: B envs.

Stable-Baselines3 speaks its own vector API: ``reset()`` returns observations only, seeds and options wait in
``_seeds`` / ``_options`` for the next reset, ``step`` returns ``dones`` and a list of B info dicts, and a
finished episode's last observation sits in ``info["terminal_observation"]``. Gymnasium's ``SAME_STEP``
autoreset already restarts finished envs inside ``step`` and keeps their last observation in
``info["final_obs"]``, so the adapter only re-labels; it never steps an env twice. ``Dict`` observations
(a tuple of obs modes) pass through as SB3 expects them: dicts of ``[B, ...]`` arrays, and a dict per finished
env in ``terminal_observation``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn


def unbatch_info(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Split a Gymnasium vector info (arrays with ``_key`` masks, nested dicts) into B per-env dicts.

    Args:
        info: ``{key: [B] array, "_key": [B] bool mask, ...}``; a key without a mask belongs to every env.
        num_envs: B.

    Returns:
        B dicts holding, for env i, ``key: value[i]`` for every key whose mask is set at i.
    """
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in info.items():
        if key.startswith("_") and key[1:] in info:
            continue
        mask = np.asarray(info.get(f"_{key}", np.ones(num_envs, dtype=bool)))
        per_env = unbatch_info(value, num_envs) if isinstance(value, dict) else value
        for i in np.flatnonzero(mask):
            out[i][key] = per_env[i]
    return out


class DreamVecEnv(VecEnv):
    """A Gymnasium ``VectorEnv`` seen through SB3's ``VecEnv`` API.

    Args:
        venv: a vector env with ``autoreset_mode=SAME_STEP``: the native ``GWMDream-MetaWorld-v0`` vector env,
            or ``SyncVectorEnv`` / ``AsyncVectorEnv`` of any env (e.g. the real twin).

    Raises:
        ValueError: ``venv`` uses another autoreset mode (its infos would describe the wrong step).

    Per-env infos follow SB3's ``DummyVecEnv``: ``terminal_observation`` on finished episodes,
    ``TimeLimit.truncated`` on every step (True where a time limit, not the task, ended the episode), and
    ``is_success`` beside ``success`` so SB3's success statistics see it. For a finished env the info is the
    one of its last step (Gymnasium's ``final_info``), and the info of the reset that followed goes to
    ``reset_infos``.

    Example:
        >>> venv = DreamVecEnv(gym.make_vec("GWMDream-MetaWorld-v0", num_envs=8))   # doctest: +SKIP
        >>> model = stable_baselines3.PPO("MlpPolicy", venv)                        # doctest: +SKIP
    """

    def __init__(self, venv: VectorEnv) -> None:
        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"DreamVecEnv needs autoreset_mode=AutoresetMode.SAME_STEP, the vector env has {mode}; "
                "make it with gym.make_vec(..., vector_kwargs={'autoreset_mode': AutoresetMode.SAME_STEP})"
            )
        self.venv = venv
        # Sync/Async vector envs hold one env per index; a natively batched env is one object for all B.
        self._per_env = callable(getattr(venv, "call", None))
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    def reset(self) -> VecEnvObs:
        """Reset every env with the pending seeds and options; returns ``[B, ...]`` observations."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        if any(options != self._options[0] for options in self._options):
            raise ValueError("a Gymnasium vector env takes one options dict for all envs; set the same for each")
        obs, info = self.venv.reset(seed=seeds, options=self._options[0] or None)
        self.reset_infos = unbatch_info(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step every env; returns ``(obs [B, ...], rewards [B] float32, dones [B] bool, infos: B dicts)``."""
        if self._actions is None:
            raise RuntimeError("step_wait() without a pending step_async(actions)")
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        infos = unbatch_info(info, self.num_envs)
        dones = np.logical_or(terminated, truncated)
        for i in np.flatnonzero(dones):
            final_obs = infos[i].pop("final_obs")
            self.reset_infos[i], infos[i] = infos[i], dict(infos[i].pop("final_info"))  # the top level: the reset's
            infos[i]["terminal_observation"] = final_obs
        for i, env_info in enumerate(infos):
            env_info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])  # on every step, as SB3's own
            if "success" in env_info:
                env_info["is_success"] = bool(env_info["success"])
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The B frames of the vector env's ``render()`` (None each without a render mode)."""
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Each env's attribute; a natively batched env's own attribute, once per index."""
        indices = list(self._get_indices(indices))
        if self._per_env:
            values = self.venv.get_attr(attr_name)
            return [values[i] for i in indices]
        return [getattr(self.venv, attr_name)] * len(indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set the attribute of the envs at ``indices`` (of all of them for a natively batched env)."""
        indices = list(self._get_indices(indices))
        if self._per_env:
            values = list(self.venv.get_attr(attr_name))
            for i in indices:
                values[i] = value
            self.venv.set_attr(attr_name, values)
            return
        self._require_all(indices, "set_attr")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Call a method of every env (or the batched env's own method, its result repeated per env). A goal env's
        ``compute_reward`` is a function of its arguments alone, so it also serves any subset (SB3's HER asks env 0)."""
        indices = list(self._get_indices(indices))
        if method_name == "compute_reward":
            if not self._per_env:
                return [self.venv.compute_reward(*method_args, **method_kwargs)] * len(indices)
            results = self.venv.call(method_name, *method_args, **method_kwargs)
            return [results[i] for i in indices]
        self._require_all(indices, "env_method")
        if self._per_env:
            return list(self.venv.call(method_name, *method_args, **method_kwargs))
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs)] * self.num_envs

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Whether each env is wrapped by ``wrapper_class`` (False where the envs live in other processes)."""
        indices = list(self._get_indices(indices))
        envs = getattr(self.venv, "envs", None)
        if envs is None:
            return [False] * len(indices)
        return [is_wrapped(envs[i], wrapper_class) for i in indices]

    def _require_all(self, indices: Iterable[int], what: str) -> None:
        if sorted(indices) != list(range(self.num_envs)):
            raise ValueError(f"{what} on a subset of envs is not supported by {type(self.venv).__name__}")
