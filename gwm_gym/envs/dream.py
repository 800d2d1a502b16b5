"""``GWMDream-MetaWorld-v0``: the world model as a simulator, one env or natively batched.

Dimensions: B envs, T context frames, A action history, D action dims, M tokens, C latent channels.

One batched model call advances every env: the DiT samples the next latents of all B envs at once, the
reward head scores the B transitions, and (in ``rgb`` mode) one rasterizer call renders the B scenes.
Each env owns its randomness: its ``np_random`` draws its bank start and seeds its own torch generator, which
draws that env's sampling noise alone. So the same seed and the same actions give the same dream, and env i of
a batch reset with seed s dreams what a single env reset with seed s dreams (up to float rounding of the
batched maths).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils.seeding import np_random
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from torch import Tensor

from gwm_gym.capture import validate_action
from gwm_gym.envs import REAL_ID
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import (
    check_obs_mode,
    check_render_mode,
    check_reset_options,
    observation_space,
    observe,
)
from gwm_gym.envs.real import RealEnv
from gwm_gym.models.memory import memory_composite
from gwm_gym.models.rollout import rollout_step
from gwm_gym.models.world_model import GaussianWorldModel

RESET_OPTIONS = ("from_real",)


class DreamBatch:
    """The state of B dreams and the batched step that advances them (no Gymnasium API of its own).

    Every state write runs without autograd: the model's parameters require grad, and a state tensor that
    picked up a graph would keep every earlier reset's and step's graph alive.
    """

    def __init__(self, model: GaussianWorldModel, num_envs: int, obs_mode: str, appearance_memory: bool = True) -> None:
        if model.bank_latents.shape[0] == 0:
            raise ValueError("the model holds no start contexts (bank_size 0); train it with `gwm-gym train`")
        self.model, self.num_envs, self.obs_mode = model, num_envs, obs_mode
        cfg = model.config.dit
        T, A, D, M, C = cfg.context_frames, cfg.action_history, cfg.action_dim, cfg.num_tokens, cfg.token_dim
        self.context = torch.zeros(num_envs, T, M, C)
        self.anchors = torch.zeros(num_envs, M, 3)
        self.past_actions = torch.zeros(num_envs, A - 1, D)
        self.previous_reward = torch.zeros(num_envs)
        width = model.config.reward.width
        self.lstm = (torch.zeros(1, num_envs, width), torch.zeros(1, num_envs, width))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        width, height = model.image_size
        self.memory = torch.zeros(num_envs, height, width, 3)  # real policy-camera frame at the dream's start
        self.memory_render = torch.zeros(num_envs, height, width, 3)  # the model's render of that start
        self.appearance_memory = appearance_memory
        self.horizon = int(model.config.protocol["max_episode_steps"])
        self.generators = [torch.Generator() for _ in range(num_envs)]  # env i's sampling noise

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "generators": [g.get_state() for g in self.generators]}

    def __setstate__(self, state: dict[str, Any]) -> None:
        generators = [torch.Generator() for _ in state["generators"]]
        for generator, saved in zip(generators, state.pop("generators")):
            generator.set_state(saved)
        self.__dict__.update(state, generators=generators)

    @torch.no_grad()
    def reset(
        self, envs: np.ndarray, rngs: Sequence[np.random.Generator], from_real: Sequence[RealEnv] | None = None
    ) -> None:
        """Start the dreams ``envs`` (indices): dream ``envs[k]`` seeds its generator from ``rngs[k]``, then
        starts from a bank context drawn from ``rngs[k]``, or from the real twin ``from_real[k]``'s current
        context (its frames and past actions; see :meth:`RealEnv.context_latents`)."""
        branches: dict[int, tuple[Tensor, Tensor]] = {}  # id(twin) -> its context and past actions, encoded once
        for k, i in enumerate(envs):
            self.generators[i].manual_seed(int(rngs[k].integers(2**63 - 1)))
            if from_real is None:
                j = int(rngs[k].integers(self.model.bank_latents.shape[0]))
                self.context[i] = self.model.bank_latents[j]
                self.anchors[i] = self.model.bank_anchors[j]
                self.past_actions[i] = self.model.bank_actions[j]
                self.previous_reward[i] = self.model.bank_rewards[j]
                self.memory[i] = self.model.bank_rgb[j].float() / 255
            else:
                real = from_real[k]
                if id(real) not in branches:
                    branches[id(real)] = real.context_latents()[0], real.past_actions()[0]
                self.context[i], self.past_actions[i] = branches[id(real)]
                self.anchors[i] = real.anchors[0]
                self.previous_reward[i] = real.last_reward
                self.memory[i] = torch.from_numpy(real.last_frame.rgb[0]).float() / 255
            self.lstm[0][:, i] = 0
            self.lstm[1][:, i] = 0
            self.steps[i] = 0
        if self.appearance_memory:
            self.memory_render[envs] = self._render(self.context[envs, -1])

    @torch.no_grad()
    def step(self, actions: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Advance every dream by ``actions [B, D]``; returns ``(reward [B], success [B])``."""

        def predict(window: Tensor, history: Tensor) -> Tensor:
            return self.model.predict(window, history, self.anchors, self.generators)

        last = self.context[:, -1]
        nxt, self.context, self.past_actions = rollout_step(predict, self.context, self.past_actions, actions)
        frames = torch.stack([last, nxt], dim=1)
        out = self.model.reward(frames, actions[:, None], self.previous_reward[:, None], self.anchors, self.lstm)
        self.lstm = out.state
        reward = out.reward[:, 0]
        self.previous_reward = reward
        self.steps += 1
        return reward.numpy().astype(np.float64), (out.success_logit[:, 0] > 0).numpy()

    @torch.no_grad()
    def observe(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Observations of the current frames of ``envs``."""
        latents = self.context[envs, -1]
        if self.obs_mode == "rgb":
            return self.frames(envs)
        foreground = self.model.decode(latents) if self.obs_mode == "splat" else None
        return observe(self.obs_mode, foreground, latents)

    @torch.no_grad()
    def frames(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """``[B, H, W, 3]`` uint8 dream frames of the policy camera: the splat render, shown through the
        appearance memory (the real start frame wherever the model predicts no change) when it is on."""
        rgb = self._render(self.context[envs, -1])
        if self.appearance_memory:
            rgb = memory_composite(rgb, self.memory_render[envs], self.memory[envs])
        return (rgb * 255).round().to(torch.uint8).numpy()

    def _render(self, latents: Tensor) -> Tensor:
        """``[B, H, W, 3]`` float renders of the policy camera of decoded latents."""
        return self.model.render(self.model.decode(latents)).rgb[:, 0].clamp(0, 1)


def real_twin(env: Any, model: GaussianWorldModel) -> RealEnv:
    """``env`` (a ``GWMReal-MetaWorld-v0`` env, wrapped or not) as a start for dreams of ``model``.

    Raises:
        ValueError: ``env`` is not a real twin, has not been reset, or runs another task or checkpoint than
            ``model`` (its latents would come from another VAE); the message says which.
    """
    inner = env.unwrapped if isinstance(env, gym.Env) else env
    if not isinstance(inner, RealEnv):
        raise ValueError(f"from_real must be a {REAL_ID} env, got {type(env).__name__}")
    if inner.anchors is None:
        raise ValueError("from_real has not been reset; call its reset() first")
    if inner.model.config.task != model.config.task:
        raise ValueError(f"from_real runs {inner.model.config.task}, the dream {model.config.task}")
    if inner.model is not model and inner.model.weights_sha256 != model.weights_sha256:
        raise ValueError(
            f"from_real runs another {model.config.task} checkpoint than the dream (weights differ), so its frames "
            "are encoded by another VAE; make both envs with the same model="
        )
    return inner


class DreamEnv(gym.Env[np.ndarray, np.ndarray]):
    """One dream of a task.

    Args:
        task: MetaWorld task with a model; default ``"reach-v3"``.
        obs_mode: ``"rgb"`` (the splat render of the policy camera), ``"splat"`` or ``"latent"``.
        render_mode: ``"rgb_array"`` or None.
        model: shipped name, checkpoint path or a loaded model; default the task's shipped model.
        appearance_memory: show the real start frame wherever the model predicts no change (rgb frames and
            observations; see :mod:`gwm_gym.models.memory`); False shows the bare splat render.

    ``reset(options={"from_real": real_env})`` branches from a ``GWMReal-MetaWorld-v0`` env of the same model
    (its current frames and past actions); no other option is taken.
    ``info["success"]`` is the predicted success and the reward the predicted reward.

    Example:
        >>> env = gym.make("GWMDream-MetaWorld-v0", task="reach-v3")   # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)                                 # doctest: +SKIP
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(
        self,
        task: str = "reach-v3",
        obs_mode: str = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        appearance_memory: bool = True,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.model = resolve_model(task, model)
        self.task, self.obs_mode = task, check_obs_mode(obs_mode)
        self.observation_space = observation_space(self.model, obs_mode)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.model.config.dit.action_dim,), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": _render_fps(self.model)}
        self._batch = DreamBatch(self.model, 1, obs_mode, appearance_memory)
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        real = check_reset_options(options, RESET_OPTIONS).get("from_real")
        twins = None if real is None else [real_twin(real, self.model)]
        super().reset(seed=seed)
        self._batch.reset(np.array([0]), [self.np_random], twins)
        self._needs_reset = False
        return self._batch.observe()[0], {"success": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("the episode is over or has not started; call reset() first")
        action = validate_action(action, self.action_space)
        reward, success = self._batch.step(torch.from_numpy(action)[None])
        truncated = bool(self._batch.steps[0] >= self._batch.horizon)
        self._needs_reset = truncated
        return self._batch.observe()[0], float(reward[0]), False, truncated, {"success": bool(success[0])}

    def render(self) -> np.ndarray | None:
        """The splat render of the dream's current frame from the policy camera, ``[H, W, 3]`` uint8."""
        return None if self.render_mode is None else self._batch.frames()[0]

    def render_comparison(self, real: gym.Env) -> np.ndarray:
        """``[H, 3 W, 3]`` uint8: the real env's frame | this dream's frame | their absolute difference."""
        return side_by_side(real.unwrapped.last_frame.rgb[0], self._batch.frames()[0])


class DreamVectorEnv(VectorEnv):
    """B dreams advanced by one batched model call per step, with same-step autoreset.

    Each env has its own RNG, seeded as Gymnasium's vector envs seed their envs: ``reset(seed=s)`` gives env i
    the seed ``s + i``, ``reset(seed=[s_0, ..., s_{B-1}])`` the seed ``s_i``, and ``seed=None`` keeps each env's
    RNG going (a fresh random one the first time). Env i then dreams what a :class:`DreamEnv` reset with its
    seed dreams, its autoresets included (a single env's ``reset()`` without a seed).

    ``reset(options={"from_real": real})`` branches every env from one real twin, or env i from
    ``real[i]`` of a list of B twins. Truncated dreams restart from the bank within the same ``step``; their
    last observation is in ``info["final_obs"]`` (an object array, with the ``info["_final_obs"]`` mask).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "reach-v3",
        obs_mode: str = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        appearance_memory: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.render_mode = check_render_mode(render_mode)
        self.model = resolve_model(task, model)
        self.num_envs, self.task, self.obs_mode = num_envs, task, check_obs_mode(obs_mode)
        self.single_observation_space = observation_space(self.model, obs_mode)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.model.config.dit.action_dim,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {**self.metadata, "render_fps": _render_fps(self.model)}
        self._batch = DreamBatch(self.model, num_envs, obs_mode, appearance_memory)
        self._rngs: list[np.random.Generator] | None = None  # env i's np_random
        self._needs_reset = True

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env (see the class docstring for seeds and ``from_real``).

        Raises:
            ValueError: a seed list of another length than ``num_envs``, an unknown option, or a ``from_real``
                that is not a real twin of this model or a list of ``num_envs`` of them.
        """
        real = check_reset_options(options, RESET_OPTIONS).get("from_real")
        twins = None
        if isinstance(real, (list, tuple)):
            if len(real) != self.num_envs:
                raise ValueError(f"from_real holds {len(real)} envs; pass one, or num_envs={self.num_envs}")
            twins = [real_twin(r, self.model) for r in real]
        elif real is not None:
            twins = [real_twin(real, self.model)] * self.num_envs
        seeds = self._seeds(seed)
        self._rngs = [
            np_random(s)[0] if s is not None or self._rngs is None else self._rngs[i] for i, s in enumerate(seeds)
        ]
        self._batch.reset(np.arange(self.num_envs), self._rngs, twins)
        self._needs_reset = False
        return self._batch.observe(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("the episode is over or has not started; call reset() first")
        actions = validate_action(actions, self.action_space)
        reward, success = self._batch.step(torch.from_numpy(actions))
        truncated = self._batch.steps >= self._batch.horizon
        obs = self._batch.observe()
        info: dict[str, Any] = {"success": success, "_success": np.ones(self.num_envs, bool)}
        if truncated.any():
            done = np.flatnonzero(truncated)
            final = np.full(self.num_envs, None, dtype=object)
            for i in done:
                final[i] = obs[i].copy()  # obs[i] is overwritten by the reset below
            info["final_obs"], info["_final_obs"] = final, truncated.copy()
            self._batch.reset(done, [self._rngs[i] for i in done])
            obs[done] = self._batch.observe(done)
        return obs, reward, np.zeros(self.num_envs, bool), truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        return None if self.render_mode is None else tuple(self._batch.frames())

    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        """One seed (or None) per env, as Gymnasium's vector envs spread ``seed``."""
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (int, np.integer)):
            return [int(seed) + i for i in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed holds {len(seeds)} seeds; it must hold num_envs={self.num_envs} (or be an int)")
        for s in seeds:
            if s is not None and not isinstance(s, (int, np.integer)):
                raise ValueError(f"seeds must be ints or None, got {s!r}")
        return [None if s is None else int(s) for s in seeds]


def side_by_side(real: np.ndarray, dream: np.ndarray) -> np.ndarray:
    """``[H, 3 W, 3]`` uint8: real | dream | |real - dream| (scaled 2x)."""
    error = np.clip(np.abs(real.astype(np.int16) - dream.astype(np.int16)) * 2, 0, 255).astype(np.uint8)
    return np.concatenate([real, dream, error], axis=1)


def _render_fps(model: GaussianWorldModel) -> int:
    """Agent steps per simulated second: 1 / (2.5 ms x 5 substeps x action repeat)."""
    return round(1 / (0.0125 * int(model.config.protocol["action_repeat"])))
