"""The state of B dreams and the batched step that advances them, and the real twins dreams start from.

Dimensions: B envs, T context frames, A action history, D action dims, M tokens, C latent channels.

:class:`DreamBatch` holds everything a batch of dreams carries between steps (context latents, anchors, past
actions, previous rewards, the reward head's LSTM state, the appearance memory, with a state head the task's flat
state, and with a transition that tracks it the hand's target) and advances all B with one model call; it has no
Gymnasium API of its own (:mod:`gwm_gym.envs.dream` wraps it). Every write to that state runs without autograd, so
branching a dream any number of times keeps memory flat.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from gwm_gym.config_json import with_given
from gwm_gym.envs import env_ids
from gwm_gym.envs.moments import Moments
from gwm_gym.envs.observations import (
    STATE_MODES,
    ObsMode,
    combine,
    obs_modes,
    observe,
    observe_anchors,
)
from gwm_gym.envs.real import GoalRealEnv, RealEnv
from gwm_gym.models.carry import CARRIED
from gwm_gym.models.edm import PRECISIONS
from gwm_gym.models.memory import memory_composite
from gwm_gym.models.rollout import rollout_step
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import PACKED_DIM, Gaussians

GENERATORS = ("generators", "spread_generators")
"""a DreamBatch's lists of generators, pickled as their states"""


def frames_optional(model: GaussianWorldModel, obs_mode: ObsMode) -> bool:
    """Whether dreams of ``model`` in ``obs_mode`` may skip drawing frames: the observation is read off the state
    alone (:data:`~gwm_gym.envs.observations.STATE_MODES`), the model advances it with its transition and its reward
    head reads nothing else."""
    return (set(obs_modes(obs_mode)) <= set(STATE_MODES) and model.transition is not None
            and not model.config.reward.latent_input)


class DreamBatch:
    """The state of B dreams and the batched step that advances them (no Gymnasium API of its own).

    Every state write runs without autograd: the model's parameters require grad, and a state tensor that
    picked up a graph would keep every earlier reset's and step's graph alive.

    Dreams that nobody renders (``render`` False) and that :func:`frames_optional` allows advance the state alone
    (``draw_frames`` False): the transition and a reward head over the state need no frame, and the context
    latents stay those of the start. Dreams that draw frames with ``spread_draws`` > 0 also draw each next frame
    that many more times (in one batched sampling) and report how far the draws spread (:meth:`infos`).
    """

    def __init__(
        self, model: GaussianWorldModel, num_envs: int, obs_mode: ObsMode, appearance_memory: bool = True,
        render: bool = True, sampling_steps: int | None = None, compile: bool = False, task: str | None = None,
        spread_draws: int = 0, guidance_steps: int | None = None, carry_hand: float | None = None,
        sampling_precision: str | None = None,
    ) -> None:
        if model.bank_latents.shape[0] == 0:
            raise ValueError("the model holds no start contexts (bank_size 0); train it with `gwm-gym train`")
        task = model.config.task if task is None else task
        self.bank_starts = model.bank_starts(task)  # the bank's starts of this task, which bank resets draw from
        if len(self.bank_starts) == 0:
            raise ValueError(f"the model's bank holds no start of {task!r}")
        if sampling_steps is not None and sampling_steps < 1:
            raise ValueError(f"sampling_steps must be >= 1 (or None: the model's), got {sampling_steps}")
        if sampling_precision is not None and sampling_precision not in PRECISIONS:
            raise ValueError(f"sampling_precision must be one of {PRECISIONS} (or None: the model's), got "
                             f"{sampling_precision!r}")
        if spread_draws < 0:
            raise ValueError(f"spread_draws must be >= 0, got {spread_draws}")
        # the sampler's settings with another step count or precision, or None for the model's own; the same for
        # the guidance
        edm = with_given(model.config.edm, num_steps=sampling_steps, precision=sampling_precision)
        self.edm = None if edm is model.config.edm else edm
        self.guidance = None if guidance_steps is None else replace(model.config.guidance, steps=guidance_steps)
        if self.guidance is not None and self.guidance.steps and model.transition is None:
            raise ValueError("guidance_steps pull the frames to the state transition's hand: this model has no "
                             "state transition")
        # the radius of the hand's carried Gaussians (metres, 0: none); the model's own unless given
        self.carry_hand = model.config.carry_hand if carry_hand is None else float(carry_hand)
        if self.carry_hand < 0 or (self.carry_hand and model.transition is None):
            raise ValueError(f"carry_hand must be >= 0 metres, and the carried Gaussians follow the state "
                             f"transition's hand: got {carry_hand} for a model with transition {model.transition}")
        self.model, self.num_envs, self.obs_mode = model, num_envs, obs_mode
        cfg = model.config.dit
        T, A, D, M, C = cfg.context_frames, cfg.action_history, cfg.action_dim, cfg.num_tokens, cfg.token_dim
        self.device = device = model.device  # the dreams' state lives with the model; observations leave as numpy
        # [B] the dreams' task among the model's (all the same), for the networks and the background that depend on it
        self.task_ids = torch.full((num_envs,), model.task_index(task), dtype=torch.long, device=device)
        self.context = torch.zeros(num_envs, T, M, C, device=device)
        self.anchors = torch.zeros(num_envs, M, 3, device=device)
        self.past_actions = torch.zeros(num_envs, A - 1, D, device=device)
        self.previous_reward = torch.zeros(num_envs, device=device)
        # [B, S] float64 (the tasks' dtype, so a real start's goal is kept exactly); None without a state head
        self.obs = None if model.state_head is None else torch.zeros(num_envs, model.layout.dim, dtype=torch.float64,
                                                                     device=device)
        # [B, 3] float64 the point each dream's hand is driven to (None: the transition tracks none)
        self.target = torch.zeros(num_envs, 3, dtype=torch.float64, device=device) if model.hand_target else None
        # [B] the ensemble transition's disagreement on each dream's last step (0 after a reset; see ensembled)
        self.disagreement = torch.zeros(num_envs, dtype=torch.float64, device=device)
        width = model.config.reward.width
        self.lstm = (torch.zeros(1, num_envs, width, device=device), torch.zeros(1, num_envs, width, device=device))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        width, height = model.image_size
        # real policy-camera frame at the dream's start, and the model's render of it
        self.memory = torch.zeros(num_envs, height, width, 3, device=device)
        self.memory_render = torch.zeros(num_envs, height, width, 3, device=device)
        # [B, K, 14] each start's Gaussians carried with the hand (config.carry_hand), None where none are carried
        self.carried = torch.zeros(num_envs, CARRIED, PACKED_DIM, device=device) if self.carry_hand else None
        self.appearance_memory = appearance_memory
        self.draw_frames = render or not frames_optional(model, obs_mode)
        self.horizon = int(model.config.protocol["max_episode_steps"])
        self.generators = [torch.Generator(device) for _ in range(num_envs)]  # env i's sampling noise
        # extra draws of every next frame, from generators of their own so the dream itself draws the same
        if spread_draws and not self.draw_frames:
            raise ValueError(f"spread_draws={spread_draws} needs dreams that draw frames (a frame obs_mode, or a "
                             "render_mode); these advance the state alone")
        self.spread_draws = spread_draws
        self.spread_generators = [torch.Generator(device) for _ in range(num_envs if self.spread_draws else 0)]
        self.spread = torch.zeros(num_envs, dtype=torch.float64, device=device)  # 0 after a reset
        if compile:  # in place and idempotent; the module's weights and state_dict keys stay as they are
            model.denoiser.network.compile(dynamic=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, **{k: [g.get_state() for g in self.__dict__[k]] for k in GENERATORS}}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for key in GENERATORS:
            generators = [torch.Generator(state["device"]) for _ in state[key]]
            for generator, saved in zip(generators, state.pop(key)):
                generator.set_state(saved)
            state[key] = generators
        self.__dict__.update(state)

    @torch.no_grad()
    def reset(self, envs: np.ndarray, rngs: Sequence[np.random.Generator], moments: Moments | None = None) -> None:
        """Start the dreams ``envs`` (indices): dream ``envs[k]`` seeds its generator from ``rngs[k]``, then
        starts from moment ``k`` of ``moments``, or from a bank start drawn from ``rngs[k]``.

        Raises:
            ValueError: ``moments`` are not one per env or lack what these dreams read (see :meth:`Moments.check`).
        """
        drawn = []
        for k, i in enumerate(envs):
            seed = int(rngs[k].integers(2**63 - 1))
            self.generators[i].manual_seed(seed)
            if self.spread_draws:  # a stream of its own, drawing nothing more from the env's RNG
                self.spread_generators[i].manual_seed(int(np.random.SeedSequence([seed, 0x5D]).generate_state(1)[0]))
            if moments is None:
                drawn.append(int(self.bank_starts[rngs[k].integers(len(self.bank_starts))]))
        if moments is None:
            moments = Moments.of_bank(self.model, drawn, self.carry_hand)
        moments.check(self.model, self.draw_frames, len(envs), self.carry_hand)
        self.past_actions[envs] = moments.past_actions.to(self.past_actions)
        self.previous_reward[envs] = moments.previous_reward.to(self.previous_reward)
        if self.obs is not None:
            self.obs[envs] = moments.obs.to(self.obs)
        if self.target is not None:
            self.target[envs] = moments.target.to(self.target)
        if self.draw_frames:
            self.context[envs] = moments.context.to(self.context)
            self.anchors[envs] = moments.anchors.to(self.anchors)
            self.memory[envs] = moments.rgb.to(self.memory) / 255
            if self.carried is not None:
                self.carried[envs] = moments.carried.to(self.carried)
            if self.appearance_memory:
                self.memory_render[envs] = self._render(envs)
        self.lstm[0][:, envs] = 0
        self.lstm[1][:, envs] = 0
        self.steps[envs] = 0
        self.disagreement[envs] = 0
        self.spread[envs] = 0

    @torch.no_grad()
    def step(self, actions: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Advance every dream by ``actions [B, D]`` (on any device); returns ``(reward [B], success [B])``."""
        actions = actions.to(self.device)
        observed: list[Tensor | None] = []  # the next observation from the model's dream step (None: no state)

        def predict(window: Tensor, history: Tensor) -> Tensor:
            if self.ensembled:
                self.disagreement = self.model.transition.disagreement(self.obs, history, self.task_ids,
                                                                       self.target).double()
            if not self.draw_frames:  # the state alone; the context keeps the start frame
                observed.append(self.model.transition(self.obs, history, self.task_ids, self.target))
                return window[:, -1]
            frame, next_obs = self.model.dream_step(window, history, self.anchors, self.generators, self.obs, self.edm,
                                                    self.task_ids, self.guidance, self.target)
            if self.spread_draws:
                self.spread = self.model.sample_spread(frame, window, history, self.anchors, self.spread_generators,
                                                       self.spread_draws, self.obs, next_obs, self.edm,
                                                       self.task_ids, self.guidance).double()
            observed.append(next_obs)
            return frame

        last = self.context[:, -1]
        nxt, self.context, self.past_actions = rollout_step(predict, self.context, self.past_actions, actions)
        frames = torch.stack([last, nxt], dim=1)
        observation = None
        if self.obs is not None:
            if self.model.config.reward.state_dim:
                observation = torch.stack([self.obs, observed[0]], dim=1).float()  # the transition's two frames
            self.obs = observed[0]
        if self.target is not None:
            self.target = self.model.transition.next_target(self.target, actions, self.task_ids)
        out = self.model.reward(frames, actions[:, None], self.previous_reward[:, None], self.anchors, self.lstm,
                                observation=observation, task=self.task_ids)
        self.lstm = out.state
        reward = out.reward[:, 0]
        self.previous_reward = reward
        self.steps += 1
        return reward.cpu().numpy().astype(np.float64), (out.success_logit[:, 0] > 0).cpu().numpy()

    @torch.no_grad()
    def observe(self, envs: np.ndarray | slice = slice(None)) -> Any:
        """Observations of the current frames of ``envs``: ``[b, ...]`` arrays, or a dict of them per mode."""
        latents = self.context[envs, -1]
        parts: dict[str, np.ndarray] = {}
        for mode in obs_modes(self.obs_mode):
            if mode == "rgb":
                parts[mode] = self.frames(envs)
            elif mode == "state":
                parts[mode] = self.state(envs)
            elif mode in ("proprio", "goal"):
                parts[mode] = self.state(envs)[:, getattr(self.model.layout, mode)]
            elif mode == "anchors":
                states = None if self.obs is None else self.obs[envs]
                parts[mode] = observe_anchors(self.model, self.anchors[envs], states)
            else:
                parts[mode] = observe(mode, self._decode(envs, carry=False) if mode == "splat" else None, latents)
        return combine(self.obs_mode, parts)

    def state(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """``[b, S]`` float64 flat states of ``envs`` (a copy).

        Raises:
            ValueError: the model has no state head.
        """
        if self.obs is None:
            raise ValueError("this dream tracks no state: its model has no state head; retrain it with `gwm-gym train`")
        return self.obs[envs].cpu().numpy().copy()

    @property
    def ensembled(self) -> bool:
        """Whether the model's state transition is an ensemble (read at every step: the model-based loop may swap
        the transition)."""
        return self.model.transition is not None and self.model.transition.config.ensemble > 1

    def infos(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """``{"state": [b, S]}`` where the dream tracks its state (else ``{}``); with an ensemble transition
        ``"disagreement" [b]``, its members' disagreement on the last step
        (:meth:`~gwm_gym.models.transition.StateTransition.disagreement`; 0 at a start); and where the dreams draw
        frames ``"latent_peak" [b]``, the largest magnitude among the current frame's normalised latents (of unit
        scale on the training data; one far above the real frames' says the dream has left them); with
        ``spread_draws`` ``"sample_spread" [b]``, how much the last frame depended on the sampling noise
        (:meth:`~gwm_gym.models.world_model.GaussianWorldModel.sample_spread` of the drawn frame and
        ``spread_draws`` more; 0 at a start)."""
        infos = {} if self.obs is None else {"state": self.state(envs)}
        if self.ensembled:
            infos["disagreement"] = self.disagreement[envs].cpu().numpy().copy()
        if self.draw_frames:
            infos["latent_peak"] = self.context[envs, -1].abs().amax(dim=(-2, -1)).double().cpu().numpy()
        if self.spread_draws:
            infos["sample_spread"] = self.spread[envs].cpu().numpy().copy()
        return infos

    @torch.no_grad()
    def frames(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """``[B, H, W, 3]`` uint8 dream frames of the policy camera: the splat render, shown through the
        appearance memory (the real start frame wherever the model predicts no change) when it is on.

        Raises:
            RuntimeError: the dreams draw no frames (``draw_frames`` False).
        """
        if not self.draw_frames:
            raise RuntimeError("these dreams draw no frames (state observations and no render_mode); make the env "
                               "with render_mode='rgb_array' to see them")
        rgb = self._render(envs)
        if self.appearance_memory:
            rgb = memory_composite(rgb, self.memory_render[envs], self.memory[envs])
        return (rgb * 255).round().to(torch.uint8).cpu().numpy()

    def _render(self, envs: np.ndarray | slice) -> Tensor:
        """``[b, H, W, 3]`` float renders of the policy camera of the current frames of ``envs``."""
        return self.model.render(self._decode(envs), views=[0], task=self.task_ids[envs]).rgb[:, 0].clamp(0, 1)

    def _decode(self, envs: np.ndarray | slice, carry: bool = True) -> Gaussians:
        """The current frames of ``envs`` as foreground Gaussians (a VAE with hand tokens decodes them around
        the hand of the dream's state), with ``carry`` and a model that carries them also the start's carried
        Gaussians at that hand (not in the splat observation, which keeps the size of the real twin's)."""
        obs = None if self.obs is None else self.obs[envs]
        carried = None if self.carried is None or not carry else self.carried[envs]
        return self.model.decode(self.context[envs, -1], self.anchors[envs], obs, carried)


def real_twin(env: Any, model: GaussianWorldModel, frames: bool = True, task: str | None = None) -> RealEnv:
    """``env`` (a ``GWMReal-<family>-v0`` env, wrapped or not) as a start for dreams of ``model`` on ``task``
    (None: the model's first) that draw ``frames`` (dreams that draw none also branch from a twin made with
    ``capture=False``).

    Raises:
        ValueError: ``env`` is not a real twin, holds no frames where they are needed, has not been reset, or
            runs another task or checkpoint than ``model`` (its latents would come from another VAE); the
            message says which.
    """
    inner = env.unwrapped if isinstance(env, gym.Env) else env
    if not isinstance(inner, RealEnv):
        raise ValueError(f"from_real must be a {env_ids(model.config.task)[1]} env, got {type(env).__name__}")
    if inner.model is None:
        raise ValueError("from_real runs without a world model: give it the dream's model (model=...)")
    if frames and not inner.capture:
        raise ValueError("from_real was made with capture=False: it holds no frames to branch from, and these "
                         "dreams draw frames")
    if inner.last_state is None:
        raise ValueError("from_real has not been reset; call its reset() first")
    task = model.config.task if task is None else task
    if inner.task != task:
        raise ValueError(f"from_real runs {inner.task}, the dream {task}")
    if inner.model is not model and inner.model.weights_sha256 != model.weights_sha256:
        raise ValueError(
            f"from_real runs another {inner.task} checkpoint than the dream (weights differ), so its frames "
            "are encoded by another VAE; make both envs with the same model="
        )
    return inner


class RealStarts:
    """The hidden real twin behind ``start="real"``: made on first use, it resets with a seed drawn from a
    dream env's RNG, and the dream branches from it (goal included).

    Args:
        task: the task.
        model: the dream's model (the twin encodes its frames with the same VAE).
        capture: capture the start frame; ``False`` (for dreams that draw no frames) runs the bare simulator.
    """

    def __init__(self, task: str, model: GaussianWorldModel, capture: bool = True) -> None:
        self.task, self.model, self.capture = task, model, capture
        self.env: RealEnv | None = None

    def draw(self, rng: np.random.Generator) -> RealEnv:
        """The twin reset on a fresh layout seeded from ``rng``."""
        if self.env is None:  # its state observation renders nothing: a branch captures what it needs
            twin = GoalRealEnv if self.model.layout.goal_conditioned else RealEnv
            self.env = twin(self.task, obs_mode="state", model=self.model, capture=self.capture)
        self.env.reset(seed=int(rng.integers(2**31)))
        return self.env

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
