"""``GWMDream-MetaWorld-v0`` (and the base of every family's dream ID): the world model as a simulator, one env or
natively batched.

Dimensions: B envs, T context frames, A action history, D action dims, M tokens, C latent channels.

One batched model call advances every env: the DiT samples the next latents of all B envs at once, the
reward head scores the B transitions, and (in ``rgb`` mode) one rasterizer call renders the B scenes.
Each env owns its randomness: its ``np_random`` draws its start (the seed of a real layout, or a bank entry)
and seeds its own torch generator, which draws that env's sampling noise alone. So the same seed and the same
actions give the same dream, and env i of a batch reset with seed s dreams what a single env reset with seed s
dreams (up to float rounding of the batched maths).

For a model with a state head the dream also tracks the task's flat state (its family's layout, e.g. MetaWorld's 39
dims): the real one at the start (goal included), then per step the state head's prediction of the new frame as the
current part, the last current part as the previous one (where the layout has one), and the goal carried
unchanged. It is the ``state`` observation, is in ``info["state"]``, and is what a state-conditioned reward head
sees.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils.seeding import np_random
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from gwm_gym.capture import validate_action
from gwm_gym.envs.dream_batch import DreamBatch, RealStarts, real_twin
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.moments import Moments
from gwm_gym.envs.observations import (
    ObsMode,
    check_env_task,
    check_obs_mode,
    check_render_mode,
    check_reset_options,
    check_state_head,
    obs_at,
    observation_space,
    set_obs_at,
)
from gwm_gym.models.world_model import GaussianWorldModel

RESET_OPTIONS = ("from_real", "from_moments")
VECTOR_RESET_OPTIONS = ("from_real", "from_moments", "envs")
STARTS = ("real", "bank")
"""where a reset without ``from_real`` or ``from_moments`` starts: a fresh real layout (a hidden real twin), or the
checkpoint's bank"""


def branch_moments(options: dict[str, Any], count: int | None, model: GaussianWorldModel,
                   frames: bool, task: str | None = None, carry: float | None = None) -> Moments | None:
    """The moments the ``from_real`` or ``from_moments`` reset option gives ``count`` reset envs of a vector env
    (None: a single env, whose ``from_real`` is one twin), checked against ``model`` (dreams drawing ``frames``
    or not, carrying the Gaussians within ``carry`` metres of the hand: default the model's ``carry_hand``); None
    without either option.

    Raises:
        ValueError: both options, a ``from_real`` list of another length than ``count``, a twin that cannot be
            branched from (see :func:`~gwm_gym.envs.dream_batch.real_twin`), or moments that do not fit.
    """
    real, moments = options.get("from_real"), options.get("from_moments")
    many, count = count is not None, 1 if count is None else count
    if real is not None and moments is not None:
        raise ValueError("pass from_real or from_moments, not both")
    if moments is not None:
        if not isinstance(moments, Moments):
            raise ValueError(f"from_moments must be a gwm_gym.envs.moments.Moments, got {type(moments).__name__}")
        moments.check(model, frames, count, carry)
        return moments
    if real is None:
        return None
    if many and isinstance(real, (list, tuple)):
        if len(real) != count:
            raise ValueError(f"from_real holds {len(real)} envs; pass one, or one per reset env ({count})")
        twins = [real_twin(r, model, frames, task) for r in real]
    else:
        twins = [real_twin(real, model, frames, task)] * count
    return Moments.of_twins(twins, frames, carry)


def check_start(start: str) -> str:
    """``start`` itself, or a ValueError that lists :data:`STARTS`."""
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    return start


def check_dream_obs_mode(model: GaussianWorldModel, obs_mode: ObsMode, task: str, name: Any) -> ObsMode:
    """``obs_mode`` checked for a dream of ``model`` (given as ``name``; None for the task's shipped model).

    Raises:
        ValueError: an unknown mode, or ``state`` for a model without a state head.
    """
    obs_mode = check_obs_mode(obs_mode)
    shown = f"shipped for {task}" if name is None else f"{name!r}" if isinstance(name, (str, Path)) else f"for {task}"
    check_state_head(model, obs_mode, shown)
    return obs_mode


class DreamEnv(gym.Env[Any, np.ndarray]):
    """One dream of a task.

    Args:
        task: a task with a model, of a family that is not goal-conditioned (``family``'s, if given); default
            ``"reach-v3"``.
        obs_mode: ``"rgb"`` (the splat render of the policy camera), ``"splat"``, ``"latent"``, ``"anchors"`` (the
            latent tokens' places in metres: the start frame's, the hand tokens' at the dream's hand), ``"state"``
            (the task's flat state as the dream predicts it, e.g. MetaWorld's 39 dims; models with a state head),
            ``"proprio"`` (the hand xyz and gripper of that state: the robot's own, no object or goal), ``"goal"``
            (its goal, the real layout's carried through the episode), or a tuple
            of them (a ``Dict`` observation, one key per mode).
        render_mode: ``"rgb_array"`` or None.
        model: shipped name, checkpoint path or a loaded model that covers ``task`` (one model may cover several
            tasks, ``model.config.tasks``); default the task's shipped model.
        appearance_memory: show the real start frame wherever the model predicts no change (rgb frames and
            observations; see :mod:`gwm_gym.models.memory`); False shows the bare splat render.
        start: ``"real"`` (default): every reset draws a fresh real layout from its seed (a hidden real twin,
            made on the first reset, resets and the dream branches from it), so the dream sees the real task's
            layouts and goals; ``"bank"``: the checkpoint's recorded starts, no simulator.
        family: the task family the env ID names; None accepts any (goal-conditioned tasks are
            :class:`~gwm_gym.envs.goal_dream.GoalDreamEnv`'s).
        sampling_steps: EDM sampler steps per dream step; None: the model's (``config.edm.num_steps``). One step
            draws the next frame with a single DiT call (``bench/dream_step.py``); what it costs in fidelity,
            ``gwm-gym evaluate --sampling-steps 1`` measures.
        device: where the model, the dream's state and its sampling noise live (``auto``, ``cpu``, ``cuda``,
            ``cuda:N``); None: a given model's device, the CPU for a named one. Observations, rewards and infos
            come back as numpy whatever the device; a given model is moved there in place.
        compile: compile the model's DiT network with ``torch.compile`` (in place, for every env that shares the
            model): the first steps pay the compilation, later ones run faster (``bench/dream_step.py``).
        spread_draws: draw each next frame this many more times (from noise of their own, so the dream is the same
            with or without them), each costing up to one more sampling, and report how far the draws spread in
            ``info["sample_spread"]``: a measure of the model's doubt about the frame (0 draws none).
        guidance_steps: state-guidance steps per dream step (:mod:`gwm_gym.models.guidance`: the frame's hand pulled
            to the state transition's); None: the model's (``config.guidance``), 0: none. Frames only: a dream in
            the state mode draws none.
        carry_hand: the dream draws the start frame's Gaussians within this radius (metres) of the hand at the hand
            its state predicts (:mod:`gwm_gym.models.carry`: the real gripper, fingers included); None: the model's
            (``config.carry_hand``), 0: none. A radius other than the model's needs real starts (the bank keeps
            the model's own).
        sampling_precision: ``"float32"`` or ``"bfloat16"``: the arithmetic of the DiT calls (``EDMConfig.precision``;
            bfloat16 under ``torch.autocast``, faster on CPUs with bfloat16 units and on GPUs); None: the model's.

    ``reset(options={"from_real": real_env})`` branches from a real twin (``GWMReal-<family>-v0``) of the same model
    (its current frames, past actions and observation), and ``reset(options={"from_moments": moments})`` from a
    recorded real moment (a :class:`~gwm_gym.envs.moments.Moments` of one), whatever ``start`` says; no other
    option is taken.
    A state dream that draws no frames (see :func:`~gwm_gym.envs.dream_batch.frames_optional`: no
    ``render_mode``, and a model whose transition and reward head read the state alone) takes only the past
    actions and observation, so it also branches from a twin made with ``capture=False``, and its hidden twin
    captures nothing.
    ``info["success"]`` is the predicted success and the reward the predicted reward; with a state head
    ``info["state"]`` is the dream's flat state, and with an ensemble state transition
    ``info["disagreement"]`` how far its members disagreed on the step (0 at a reset; see
    :meth:`~gwm_gym.models.transition.StateTransition.disagreement`); a dream that draws frames reports in
    ``info["latent_peak"]`` the largest magnitude among its frame's normalised latents, and with ``spread_draws``
    ``info["sample_spread"]`` the spread of its frame's draws
    (:meth:`~gwm_gym.models.world_model.GaussianWorldModel.sample_spread`).

    Raises:
        ValueError: an unknown ``obs_mode``, ``render_mode`` or ``start``, a task of another family than
            ``family`` or a goal-conditioned one, or ``state`` asked of a model without a state head.

    Example:
        >>> env = gym.make("GWMDream-MetaWorld-v0", task="reach-v3")   # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)                                 # doctest: +SKIP
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}
    goal_env = False
    """whether this class serves goal-conditioned tasks (:class:`~gwm_gym.envs.goal_dream.GoalDreamEnv`)"""

    def __init__(
        self,
        task: str = "reach-v3",
        obs_mode: ObsMode = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        appearance_memory: bool = True,
        start: str = "real",
        family: str | None = None,
        sampling_steps: int | None = None,
        device: str | None = None,
        compile: bool = False,
        spread_draws: int = 0,
        guidance_steps: int | None = None,
        carry_hand: float | None = None,
        sampling_precision: str | None = None,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.start = check_start(start)
        check_env_task(task, family, self.goal_env, "Dream")
        name = model
        self.model = resolve_model(task, model, device)
        self.task, self.obs_mode = task, check_dream_obs_mode(self.model, obs_mode, task, name)
        self.observation_space = observation_space(self.model, self.obs_mode)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.model.config.dit.action_dim,), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": _render_fps(self.model)}
        self._batch = DreamBatch(self.model, 1, self.obs_mode, appearance_memory,
                                 render=self.render_mode is not None, sampling_steps=sampling_steps,
                                 compile=compile, task=task, spread_draws=spread_draws,
                                 guidance_steps=guidance_steps, carry_hand=carry_hand,
                                 sampling_precision=sampling_precision)
        self._starts = RealStarts(task, self.model, capture=self._batch.draw_frames)
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        moments = branch_moments(check_reset_options(options, RESET_OPTIONS), None, self.model,
                                 self._batch.draw_frames, self.task, self._batch.carry_hand)
        super().reset(seed=seed)
        if moments is None and self.start == "real":
            moments = Moments.of_twins([self._starts.draw(self.np_random)], self._batch.draw_frames,
                                       self._batch.carry_hand)
        self._batch.reset(np.array([0]), [self.np_random], moments)
        self._needs_reset = False
        return obs_at(self._batch.observe(), 0), {"success": False, **_first(self._batch.infos())}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("the episode is over or has not started; call reset() first")
        action = validate_action(action, self.action_space)
        reward, success = self._batch.step(torch.from_numpy(action)[None])
        truncated = bool(self._batch.steps[0] >= self._batch.horizon)
        self._needs_reset = truncated
        info = {"success": bool(success[0]), **_first(self._batch.infos())}
        return obs_at(self._batch.observe(), 0), float(reward[0]), False, truncated, info

    def render(self) -> np.ndarray | None:
        """The splat render of the dream's current frame from the policy camera, ``[H, W, 3]`` uint8."""
        return None if self.render_mode is None else self._batch.frames()[0]

    def render_comparison(self, real: gym.Env) -> np.ndarray:
        """``[H, 3 W, 3]`` uint8: the real env's frame | this dream's frame | their absolute difference."""
        return side_by_side(real.unwrapped.last_frame.rgb[0], self._batch.frames()[0])

    def close(self) -> None:
        self._starts.close()


class DreamVectorEnv(VectorEnv):
    """B dreams advanced by one batched model call per step, with same-step autoreset.

    Each env has its own RNG, seeded as Gymnasium's vector envs seed their envs: ``reset(seed=s)`` gives env i
    the seed ``s + i``, ``reset(seed=[s_0, ..., s_{B-1}])`` the seed ``s_i``, and ``seed=None`` keeps each env's
    RNG going (a fresh random one the first time). Env i then dreams what a :class:`DreamEnv` reset with its
    seed dreams, its autoresets included (a single env's ``reset()`` without a seed).

    Starts are those of :class:`DreamEnv` (``start="real"`` or ``"bank"``). With ``start="real"`` one hidden
    real twin serves every reset and autoreset, one env after the other (each env's layout seeded from its own
    RNG), so a reset of B envs costs B real resets and captures (no capture for dreams that draw no frames).
    Truncated dreams restart within the same ``step``, as in Gymnasium's ``SAME_STEP`` vector envs: their last
    observation is in ``info["final_obs"]`` (an object array of observations, dicts for a ``Dict`` space, with
    the ``info["_final_obs"]`` mask), their last step's info in ``info["final_info"]`` (batched, with masks),
    and the top-level info holds what their reset gives (``state``, not ``success``).

    Reset options (all optional, in one call; ``from_real`` and ``from_moments`` exclude each other):

    - ``"envs"``: indices of the envs to reset; the others keep their dreams as they are (the model-based loop
      branches some dreams from new real moments while others go on). ``seed`` still holds one seed per env
      (or an int spread over all), of which only the chosen envs' are used. The first reset resets all envs.
    - ``"from_real"``: branch the reset envs from a real twin (``GWMReal-<family>-v0``) of the same model (its current
      frames, past actions and observation), one twin for all of them or a list with one per reset env (in the
      order of ``"envs"``).
    - ``"from_moments"``: branch the reset envs from recorded real moments, a
      :class:`~gwm_gym.envs.moments.Moments` with one per reset env (in the order of ``"envs"``): e.g. the
      states, previous actions and rewards of an agent's replay buffer, which is all a state dream that draws no
      frames reads; dreams that draw frames also need the context latents, anchors and start frame.

    Without either the envs start as ``start`` says. E.g. ``reset(options={"from_real": [twin_a, twin_b],
    "envs": [2, 5]})`` branches env 2 from ``twin_a`` and env 5 from ``twin_b``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40, "autoreset_mode": AutoresetMode.SAME_STEP}
    goal_env = False
    """whether this class serves goal-conditioned tasks (:class:`~gwm_gym.envs.goal_dream.GoalDreamVectorEnv`)"""

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "reach-v3",
        obs_mode: ObsMode = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        appearance_memory: bool = True,
        start: str = "real",
        family: str | None = None,
        sampling_steps: int | None = None,
        device: str | None = None,
        compile: bool = False,
        spread_draws: int = 0,
        guidance_steps: int | None = None,
        carry_hand: float | None = None,
        sampling_precision: str | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.render_mode = check_render_mode(render_mode)
        self.start = check_start(start)
        check_env_task(task, family, self.goal_env, "Dream")
        name = model
        self.model = resolve_model(task, model, device)
        self.num_envs, self.task = num_envs, task
        self.obs_mode = check_dream_obs_mode(self.model, obs_mode, task, name)
        self.single_observation_space = observation_space(self.model, self.obs_mode)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.model.config.dit.action_dim,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {**self.metadata, "render_fps": _render_fps(self.model)}
        self._batch = DreamBatch(self.model, num_envs, self.obs_mode, appearance_memory,
                                 render=self.render_mode is not None, sampling_steps=sampling_steps,
                                 compile=compile, task=task, spread_draws=spread_draws,
                                 guidance_steps=guidance_steps, carry_hand=carry_hand,
                                 sampling_precision=sampling_precision)
        self._starts = RealStarts(task, self.model, capture=self._batch.draw_frames)
        self._rngs: list[np.random.Generator] | None = None  # env i's np_random
        self._needs_reset = True

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset every env, or the chosen ones (see the class docstring for seeds and options); returns the
        observations of all envs.

        Raises:
            ValueError: a seed list of another length than ``num_envs``, an unknown option, ``envs`` that are
                not distinct indices in ``[0, num_envs)`` (or a subset before the first reset), or a
                ``from_real`` that is not a real twin of this model or a list of one per reset env.
        """
        options = check_reset_options(options, VECTOR_RESET_OPTIONS)
        envs = self._chosen(options.get("envs"))
        moments = branch_moments(options, len(envs), self.model, self._batch.draw_frames, self.task,
                                 self._batch.carry_hand)
        seeds = self._seeds(seed)
        rngs = list(self._rngs) if self._rngs is not None else [None] * self.num_envs
        for i in envs:
            rngs[i] = np_random(seeds[i])[0] if seeds[i] is not None or rngs[i] is None else rngs[i]
        self._rngs = rngs
        self._start(envs, moments)
        self._needs_reset = False
        return self._batch.observe(), self._vector_info()

    def step(self, actions: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("the episode is over or has not started; call reset() first")
        actions = validate_action(actions, self.action_space)
        reward, success = self._batch.step(torch.from_numpy(actions))
        truncated = self._batch.steps >= self._batch.horizon
        obs = self._batch.observe()
        info: dict[str, Any] = {"success": success, "_success": np.ones(self.num_envs, bool), **self._vector_info()}
        if truncated.any():
            done = np.flatnonzero(truncated)
            final = np.full(self.num_envs, None, dtype=object)
            for i in done:
                final[i] = obs_at(obs, i)  # obs[i] is overwritten by the reset below
            self._start(done, None)
            set_obs_at(obs, done, self._batch.observe(done))
            # as Gymnasium's SAME_STEP vector envs: the restarted envs' top-level info is their reset's
            info = {**restrict_info(info, ~truncated), **self._vector_info(), "final_obs": final,
                    "_final_obs": truncated.copy(), "final_info": restrict_info(info, truncated),
                    "_final_info": truncated.copy()}
        return obs, reward, np.zeros(self.num_envs, bool), truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        return None if self.render_mode is None else tuple(self._batch.frames())

    def close_extras(self, **kwargs: Any) -> None:
        self._starts.close()

    def _start(self, envs: np.ndarray, moments: Moments | None) -> None:
        """Start the dreams ``envs`` from ``moments``, else as ``start`` says (the hidden twin serves one env
        after the other: each reset replaces the layout the last one branched from)."""
        if moments is None and self.start == "real":
            for i in envs:
                twin = self._starts.draw(self._rngs[i])
                self._batch.reset(np.array([i]), [self._rngs[i]],
                                  Moments.of_twins([twin], self._batch.draw_frames, self._batch.carry_hand))
            return
        self._batch.reset(envs, [self._rngs[i] for i in envs], moments)

    def _chosen(self, envs: Any) -> np.ndarray:
        """The ``envs`` reset option as indices (all envs for None).

        Raises:
            ValueError: not a non-empty sequence of distinct ints in ``[0, num_envs)``, or a subset before the
                first reset.
        """
        if envs is None:
            return np.arange(self.num_envs)
        items = list(envs) if isinstance(envs, (list, tuple, np.ndarray)) else None
        if not items or not all(isinstance(i, (int, np.integer)) and 0 <= i < self.num_envs for i in items) or len(
            set(int(i) for i in items)
        ) != len(items):
            raise ValueError(f"envs must be distinct env indices in [0, {self.num_envs}), got {envs!r}")
        if self._rngs is None and len(items) < self.num_envs:
            raise ValueError(f"the first reset starts every env; reset all {self.num_envs} before choosing envs")
        return np.array([int(i) for i in items])

    def _vector_info(self) -> dict[str, Any]:
        """The batch's infos of every env (:meth:`DreamBatch.infos`), each with its mask."""
        info = self._batch.infos()
        return {**info, **{f"_{k}": np.ones(self.num_envs, bool) for k in info}}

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


def restrict_info(info: dict[str, Any], envs: np.ndarray) -> dict[str, Any]:
    """A batched info whose masks (``_key``) also require ``envs`` (``[B]`` bool), values kept as they are."""
    return {k: v & envs if k.startswith("_") else v for k, v in info.items()}


def _first(info: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Env 0's entries of a batch's per-env info."""
    return {k: v[0] for k, v in info.items()}


def _render_fps(model: GaussianWorldModel) -> int:
    """Agent steps per simulated second: 1 / (2.5 ms x 5 substeps x action repeat)."""
    return round(1 / (0.0125 * int(model.config.protocol["action_repeat"])))
