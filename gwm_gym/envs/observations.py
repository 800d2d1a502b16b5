"""The observation pipeline shared by the dream env and its real twin: modes, spaces, conversions and the
argument checks both apply.

Dimensions: B envs, N splats (the model's decoded count M k), M tokens, C latent channels, H x W pixels.

Both envs hold their scene as foreground Gaussians and produce every mode from them in the same way:
``rgb`` is the policy camera's frame (the real twin's capture; the dream's render over the task's static
background), ``splat`` packs the Gaussians, ``latent`` encodes them with the episode's anchors, and ``anchors`` gives
those anchors (where each latent token sits, in metres; a VAE with hand tokens encodes its tokens relative to them,
so its latents alone do not say where anything is). The real
twin's Gaussians come from its own capture (reconstruction resampled to N), the dream's from the VAE decoder, so
a policy moves between them as is. ``state`` is the task's flat state, goal included (its family's
:class:`~gwm_gym.capture.StateLayout`, e.g. MetaWorld's 39 dims): the real twin's own, the dream's from its state
head and state transition (see :mod:`gwm_gym.models.state`). A tuple of modes gives a ``Dict``
observation with one key per mode.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from gwm_gym.capture import Frame, StateLayout, family_of
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig
from gwm_gym.splats import PACKED_DIM, Gaussians

OBS_MODES = ("rgb", "splat", "latent", "anchors", "state", "proprio", "goal")
STATE_MODES = ("state", "proprio", "goal")
"""the modes read off the flat state (``proprio``: the robot's hand and gripper alone; ``goal``: the task's goal,
which the frames do not show where the capture protocol hides it), not off the frames"""
RENDER_MODES = (None, "rgb_array")

ObsMode = str | tuple[str, ...]
"""one mode (a ``Box`` observation) or several (a ``Dict`` observation, one key per mode)"""


def check_obs_mode(obs_mode: str | Sequence[str]) -> ObsMode:
    """``obs_mode`` as a mode or a tuple of modes (from a tuple or list), or a ValueError that names the problem.

    Raises:
        ValueError: an unknown mode (the message lists the modes), an empty sequence or a repeated mode.
    """
    if isinstance(obs_mode, str):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES} or a tuple of them, got {obs_mode!r}")
        return obs_mode
    if not isinstance(obs_mode, (tuple, list)) or not obs_mode:
        raise ValueError(f"obs_mode must be one of {OBS_MODES} or a non-empty tuple of them, got {obs_mode!r}")
    modes = tuple(check_obs_mode(m) if isinstance(m, str) else _not_a_mode(m) for m in obs_mode)
    if len(set(modes)) != len(modes):
        raise ValueError(f"obs_mode {modes} repeats a mode")
    return modes


def _not_a_mode(mode: Any) -> str:
    raise ValueError(f"obs_mode entries must be mode names from {OBS_MODES}, got {mode!r}")


def obs_modes(obs_mode: ObsMode) -> tuple[str, ...]:
    """The modes an observation holds: ``obs_mode`` itself as a 1-tuple, or the tuple."""
    return (obs_mode,) if isinstance(obs_mode, str) else obs_mode


def check_state_head(model: GaussianWorldModel, obs_mode: ObsMode, name: str) -> None:
    """Refuse observations of :data:`STATE_MODES` of a dream whose model has no state head.

    Raises:
        ValueError: ``obs_mode`` holds one of :data:`STATE_MODES` and ``model`` (called ``name``) has no state head.
    """
    wanted = [m for m in obs_modes(obs_mode) if m in STATE_MODES]
    if wanted and model.state_head is None:
        raise ValueError(f"obs_mode {wanted[0]!r} needs a state head, and the model {name} has no state head "
                         "(trained before state heads existed, or with --state-stage.steps 0); retrain it with "
                         "`gwm-gym train`")


def combine(obs_mode: ObsMode, parts: dict[str, Any]) -> Any:
    """The observation of ``obs_mode`` from one array per mode: the array, or the dict of them."""
    return parts[obs_mode] if isinstance(obs_mode, str) else {m: parts[m] for m in obs_mode}


def obs_at(obs: Any, i: int) -> Any:
    """A copy of env ``i``'s observation in batched observations (arrays or a dict of arrays)."""
    return {k: v[i].copy() for k, v in obs.items()} if isinstance(obs, dict) else obs[i].copy()


def set_obs_at(obs: Any, index: np.ndarray, new: Any) -> None:
    """Write the batched observations ``new`` of envs ``index`` into ``obs`` (arrays or dicts of arrays)."""
    if isinstance(obs, dict):
        for k in obs:
            obs[k][index] = new[k]
    else:
        obs[index] = new


def check_render_mode(render_mode: str | None) -> str | None:
    """``render_mode`` itself, or a ValueError naming it: the envs render ``"rgb_array"`` frames or nothing."""
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    return render_mode


def check_env_task(task: str, family: str | None, goal_env: bool, kind: str) -> None:
    """Refuse a task that the env class (``kind`` ``"Real"`` or ``"Dream"``; ``goal_env`` for the goal-conditioned
    classes) or the family its ID names does not serve.

    Raises:
        ValueError: an unknown task (the message lists the tasks), a task of another family than ``family``, or a
            goal-conditioned task in a plain env or the reverse; the message names the env to use.
    """
    found = family_of(task)
    goal = found.state_layout(task).goal_conditioned
    problems = [f"a {found.name} task, not a {family} one"] if family is not None and found.name != family else []
    if goal != goal_env:
        problems.append(f"a {'goal-conditioned' if goal else 'not goal-conditioned'} {found.name} task")
    if problems:
        raise ValueError(f"{task!r} is {', and '.join(problems)}: use {'Goal' if goal else ''}{kind}Env "
                         f"(GWM{kind}-{found.name}-v0)")


def check_reset_options(options: dict[str, Any] | None, known: Collection[str]) -> dict[str, Any]:
    """``reset``'s ``options`` as a dict (``{}`` for None), or a ValueError naming the keys not in ``known``."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(str(k) for k in options if k not in known)
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; this env takes {sorted(known) or 'none'}")
    return options


def observation_space(
    model: GaussianWorldModel | None, obs_mode: ObsMode, state_dim: int | None = None,
    image_size: tuple[int, int] | None = None, layout: StateLayout | None = None,
) -> gym.spaces.Box | gym.spaces.Dict:
    """The single-env observation space of ``obs_mode`` for ``model``: a ``Box``, or a ``Dict`` of them for a
    tuple of modes. ``anchors`` is ``Box(-inf, inf, (M, 3), float32)``, the latent tokens' places. ``state`` is
    ``Box(-inf, inf, (state_dim,), float64)``, the dtype of the tasks' own states (default the model's flat state,
    e.g. MetaWorld's 39), ``proprio`` and ``goal`` the same of the ``layout``'s
    :attr:`~gwm_gym.capture.protocol.StateLayout.proprio` and ``goal`` dims (default the model's layout); ``rgb``
    frames are
    ``image_size`` (W, H; default the model's). ``splat``, ``latent`` and ``anchors`` need the model."""
    obs_mode = check_obs_mode(obs_mode)
    if not isinstance(obs_mode, str):
        return gym.spaces.Dict({m: observation_space(model, m, state_dim, image_size, layout) for m in obs_mode})
    if obs_mode in ("proprio", "goal"):
        dims = np.arange((layout or model.layout).dim)[getattr(layout or model.layout, obs_mode)]
        return gym.spaces.Box(-np.inf, np.inf, (len(dims),), dtype=np.float64)
    if obs_mode == "state":
        dim = model.layout.dim if state_dim is None else state_dim
        return gym.spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float64)
    width, height = model.image_size if image_size is None else image_size
    if obs_mode == "rgb":
        return gym.spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
    if obs_mode == "splat":
        n = model.config.vae.num_tokens * model.config.vae.gaussians_per_token
        return gym.spaces.Box(-np.inf, np.inf, (n, PACKED_DIM), dtype=np.float32)
    if obs_mode == "anchors":
        return gym.spaces.Box(-np.inf, np.inf, (model.config.vae.num_tokens, 3), np.float32)
    return gym.spaces.Box(-np.inf, np.inf, (model.config.vae.num_tokens, model.config.vae.latent_dim), np.float32)


def goal_space(layout: StateLayout, obs_mode: ObsMode, inner: gym.Space) -> gym.spaces.Dict:
    """The goal-conditioned ``Dict`` space around ``inner``, the space of ``obs_mode`` (its ``state`` the flat state
    without the goal): ``observation`` (one mode) or one key per mode, then ``achieved_goal`` and
    ``desired_goal`` (float64 xyz), as gymnasium-robotics' goal envs and SB3's HER expect."""
    if "goal" in obs_modes(obs_mode):
        raise ValueError("obs_mode 'goal' is for tasks that are not goal-conditioned: a goal env's observation holds "
                         "the goal already, as desired_goal")
    goal = gym.spaces.Box(-np.inf, np.inf, (layout.goal.stop - layout.goal.start,), dtype=np.float64)
    parts = {"observation": inner} if isinstance(obs_mode, str) else dict(inner.spaces)
    return gym.spaces.Dict({**parts, "achieved_goal": goal, "desired_goal": goal})


def goal_observation(layout: StateLayout, obs_mode: ObsMode, observation: Any, state: np.ndarray) -> dict:
    """The goal-conditioned observation (see :func:`goal_space`) of ``observation`` in ``obs_mode`` and the flat
    ``state [..., S]`` it was made at."""
    parts = {"observation": observation} if isinstance(obs_mode, str) else dict(observation)
    goals = {"achieved_goal": state[..., layout.achieved].copy(), "desired_goal": state[..., layout.goal].copy()}
    return {**parts, **goals}


@torch.no_grad()
def observe_anchors(model: GaussianWorldModel, anchors: Tensor, states: Tensor | None) -> np.ndarray:
    """``anchors`` observations ``[B, M, 3]`` float32: the episodes' ``anchors [B, M, 3]`` at the frames of flat
    ``states [B, S]`` (the hand tokens' at each frame's hand; :meth:`~gwm_gym.models.world_model.GaussianWorldModel.
    frame_anchors`)."""
    return model.frame_anchors(anchors, states).float().cpu().numpy().copy()


@torch.no_grad()
def observe(obs_mode: str, foreground: Gaussians | None, latents: Tensor) -> np.ndarray:
    """``splat`` or ``latent`` observations ``[B, ...]`` of B scenes given as Gaussians and normalised latents
    (``rgb`` frames come from the env's renderer)."""
    if obs_mode == "splat":
        return foreground.pack().float().cpu().numpy()
    return latents.float().cpu().numpy().copy()  # the caller keeps it; the env's state tensors change in place


class FramePipeline:
    """Real captures -> the model's inputs and observations, the same for the real twin and the wrappers.

    Args:
        model: the world model whose scene settings (reconstruction, N) and encoder are used.
    """

    def __init__(self, model: GaussianWorldModel) -> None:
        self.model = model
        scenes, vae = model.config.scenes, model.config.vae
        base = scenes.reconstruct.for_task(model.config.task).__dict__
        self._encode_recon = PixelAlignedReconstructor(
            ReconstructConfig(**{**base, "num_gaussians": scenes.num_gaussians})
        )
        self._splat_recon = PixelAlignedReconstructor(
            ReconstructConfig(**{**base, "num_gaussians": vae.num_tokens * vae.gaussians_per_token})
        )

    @torch.no_grad()
    def foreground(self, frame: Frame) -> Gaussians:
        """The frame's foreground as the encoder takes it (B = 1, N = the model's scene size), on the model's
        device."""
        return self._encode_recon(frame.rgb, frame.depth, frame.camera).foreground.to(self.model.device)

    @torch.no_grad()
    def splats(self, frame: Frame) -> np.ndarray:
        """``[M k, 14]`` float32 packed foreground, the size the dream decodes."""
        return self._splat_recon(frame.rgb, frame.depth, frame.camera).foreground.pack()[0].float().numpy()

    @torch.no_grad()
    def anchors(self, foreground: Gaussians, state: np.ndarray | None = None) -> Tensor:
        """``[1, M, 3]`` token anchors of an episode's first foreground (and its flat ``state [S]``, which a VAE with
        hand tokens needs)."""
        return self.model.vae.anchors(foreground, hand=self.model.hand(self._states([state])))

    @torch.no_grad()
    def latents(self, foregrounds: list[Gaussians], anchors: Tensor,
                states: list[np.ndarray | None] | None = None) -> Tensor:
        """``[L, M, C]`` normalised latents of L foregrounds with the episode's anchors (and their flat ``states``,
        which a VAE with hand tokens needs)."""
        frames = Gaussians.cat(foregrounds, dim=0)
        obs = self._states(states or [None] * len(foregrounds))
        return self.model.encode(frames, anchors.expand(len(foregrounds), -1, -1), obs)[0]

    def _states(self, states: list[np.ndarray | None]) -> Tensor | None:
        """``[L, S]`` float32 states on the model's device, or None where any is missing."""
        if any(s is None for s in states):
            return None
        return torch.as_tensor(np.stack(states), dtype=torch.float32, device=self.model.device)


def current_frame(env: gym.Env) -> Frame:
    """The RGB-D capture of an env's current state: a real twin's last capture, or a captured task's (any family's).

    Raises:
        TypeError: the env cannot capture RGB-D.
    """
    inner = env.unwrapped
    if hasattr(inner, "last_frame"):
        return inner.last_frame
    if hasattr(inner, "capture"):
        return inner.capture()
    raise TypeError(f"{type(inner).__name__} cannot capture RGB-D; use a GWMReal env or a task of gwm_gym.capture")
