"""The task-family seam: what a family of real tasks provides, its capture config, and the registry that finds it.

Dimensions: C cameras, H x W pixels, S state dims, D action dims.

A family (MetaWorld, Fetch, ...) is one object satisfying :class:`TaskFamily`, registered under its name with
:func:`register_family`. Everything downstream asks :func:`family_of` for a task's family and never names a
family itself: the task list, the capture defaults (cameras, action repeat, episode length), the action size,
the reconstruction's workspace, the real env factory with RGB-D capture and state save/restore, the flat state
vector's layout (which the state head, state transition and reward head read) and the scripted experts.
The built-in families are registered on first use, so importing this module loads neither MetaWorld nor
gymnasium-robotics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import import_module
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from gwm_gym.camera import Camera

BUILTIN_FAMILIES = {"MetaWorld": "gwm_gym.capture.metaworld:FAMILY", "Fetch": "gwm_gym.capture.fetch:FAMILY"}
"""family name -> ``module:attribute`` of its :class:`TaskFamily`, imported on first use"""
_FAMILIES: dict[str, TaskFamily] = {}


@dataclass(frozen=True)
class StateLayout:
    """Where things sit in a family's flat state vector ``[S]`` (``info["state"]`` of its real tasks).

    Attributes:
        dim: S, the vector's length.
        current: the state of the frame itself (what a state head reads off a frame, and what a state transition
            predicts, with ``previous``).
        goal: the goal xyz, metres (carried unchanged through an episode).
        hand: the end effector's xyz, metres.
        gripper: the gripper's opening.
        object: the first object's xyz, metres, or None for a task without objects.
        previous: the state one simulator step before the frame, laid out as ``current`` (MetaWorld's frame
            stacking), or None.
        achieved: what a goal-conditioned task compares with the goal (hand or object xyz), or None for a task
            that is not goal-conditioned.
        condition: the dims the latent dynamics is conditioned on (robot and first object pose).
    """

    dim: int
    current: slice
    goal: slice
    hand: slice
    gripper: slice
    object: slice | None
    previous: slice | None = None
    achieved: slice | None = None
    condition: tuple[int, ...] = ()

    @property
    def goal_conditioned(self) -> bool:
        """Whether the task compares an achieved goal with the goal (a goal env: its reward and success follow)."""
        return self.achieved is not None

    @property
    def proprio(self) -> list[int]:
        """The robot's own dims, hand then gripper: what the ``proprio`` observation holds (no object, no goal)."""
        return [*range(self.hand.start, self.hand.stop), *range(self.gripper.start, self.gripper.stop)]

    @property
    def current_dim(self) -> int:
        """The dims of ``current`` (and of ``previous``)."""
        return self.current.stop - self.current.start

    @property
    def advanced(self) -> list[int]:
        """The dims a state transition predicts: ``current`` then ``previous``, each as an offset from the
        current state (:attr:`base`)."""
        parts = [self.current] + ([self.previous] if self.previous is not None else [])
        return [i for part in parts for i in range(part.start, part.stop)]

    @property
    def base(self) -> list[int]:
        """For each of :attr:`advanced`, the current-state dim it is an offset from."""
        return list(range(self.current.start, self.current.stop)) * (2 if self.previous is not None else 1)

    def relations(self) -> tuple[tuple[slice, slice], ...]:
        """The offsets that manipulation rewards are functions of: hand to goal (reach), and where there is an
        object, object to goal (push, place) and hand to object (grasp, press)."""
        if self.object is None:
            return ((self.hand, self.goal),)
        return (self.hand, self.goal), (self.object, self.goal), (self.hand, self.object)

    def assemble(self, current: Any, previous: Any, goal: Any) -> Any:
        """The flat state ``[..., S]`` of tensors ``current [..., s]``, ``previous`` (ignored without a previous
        part) and ``goal [..., 3]`` (in the layout's order: current, previous, goal).

        Raises:
            ValueError: the parts do not fit the layout.
        """
        import torch

        parts = [current] + ([previous] if self.previous is not None else []) + [goal]
        if sum(p.shape[-1] for p in parts) != self.dim or len({p.shape[:-1] for p in parts}) != 1:
            raise ValueError(f"need current [..., {self.current_dim}], previous of its shape and goal [..., 3] "
                             f"making {self.dim} dims, got {[list(p.shape) for p in parts]}")
        return torch.cat(parts, dim=-1)


class CapturedTask(Protocol):
    """A real task under the capture protocol: a Gymnasium env whose ``info["state"]`` is the family's flat
    state and ``info["success"]`` the task's success, plus capture and exact state save/restore."""

    config: CaptureConfig
    observation_space: gym.Space
    action_space: gym.spaces.Box

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]: ...
    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]: ...
    def capture(self, cameras: tuple[str, ...] | None = None, segmentation: bool = False) -> Frame: ...
    def get_state(self) -> Any: ...
    def set_state(self, state: Any) -> None: ...
    def close(self) -> None: ...

    @property
    def layout(self) -> np.ndarray: ...

    @property
    def dt(self) -> float: ...


@dataclass(frozen=True)
class HandTarget:
    """A hand driven to a target point that each action moves (MetaWorld's mocap weld): after an agent step the
    target is ``clip(target + step * action[:3], low, high)``, and the hand follows it with a lag. The target is
    simulator state the flat observation does not hold; a state transition that tracks it knows where the hand is
    pulled (see :class:`~gwm_gym.models.transition.TransitionConfig`'s ``hand_target``).

    Attributes:
        step: metres per unit of action per agent step (over all its simulator steps).
        low, high: the target's bounds, metres.
    """

    step: float
    low: tuple[float, float, float]
    high: tuple[float, float, float]


class TaskFamily(Protocol):
    """What a task family provides (one implementation per family, found through :func:`family_of`).

    Attributes:
        name: the family's registry name (e.g. ``"MetaWorld"``).
        default_task: the task used when none is named.
        cameras: the default capture cameras, the policy camera first.
        action_repeat: the default simulator steps per agent step.
        max_episode_steps: the default agent steps per episode.
        action_dim: D, the size of its tasks' actions (each task's ``action_space`` is ``Box(-1, 1, (D,))``).
        workspace: ``(low xyz, high xyz)`` metres, the box that holds everything that moves (the reconstruction's
            foreground), above the table's surface.
    """

    name: str
    default_task: str
    cameras: tuple[str, ...]
    action_repeat: int
    max_episode_steps: int
    action_dim: int
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]]

    def tasks(self) -> tuple[str, ...]:
        """Every task name of the family, sorted."""

    def state_layout(self, task: str) -> StateLayout:
        """The layout of ``task``'s flat state vector."""

    def make(self, config: CaptureConfig, render_mode: str | None = None) -> CapturedTask:
        """The real task of ``config`` with its cameras."""

    def expert(self, task: str) -> Callable[[np.ndarray], np.ndarray]:
        """The scripted expert of ``task``: flat state ``[S]`` -> action ``[D]`` (the task clips it to [-1, 1]).

        Raises:
            ValueError: the family has no expert for ``task``.
        """

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> Any:
        """The simulation state that ``get_state().to_arrays()`` stored."""

    def hand_target(self, task: str, action_repeat: int) -> HandTarget | None:
        """How ``task``'s actions move the point its hand is driven to, with ``action_repeat`` simulator steps per
        agent step; None where the family's hand has no such target of its own (it follows each action directly)."""

    def target_of(self, arrays: dict[str, np.ndarray]) -> np.ndarray | None:
        """``[..., 3]`` the hand's target in states that ``get_state().to_arrays()`` stored (stacked over frames
        or not); None for a family without a :meth:`hand_target`."""


class GoalFamily(TaskFamily, Protocol):
    """A family of goal-conditioned tasks (its layouts set ``achieved``): their reward and success are functions
    of the achieved and desired goals, so a dream computes them exactly from its predicted state."""

    def is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """``[...]`` bool of goals ``[..., 3]``."""

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """``[...]`` the tasks' reward of goals ``[..., 3]``, vectorised (gymnasium-robotics' signature)."""


def register_family(family: TaskFamily) -> None:
    """Add ``family`` to the registry (replacing one of the same name).

    Raises:
        ValueError: one of its tasks already belongs to another registered family.
    """
    for other in families():
        if other.name != family.name and set(other.tasks()) & set(family.tasks()):
            raise ValueError(f"family {family.name!r} shares tasks with {other.name!r}: "
                             f"{sorted(set(other.tasks()) & set(family.tasks()))}")
    _FAMILIES[family.name] = family


def families() -> tuple[TaskFamily, ...]:
    """Every registered family (the built-in ones first)."""
    for name, target in BUILTIN_FAMILIES.items():
        if name not in _FAMILIES:
            module, attribute = target.split(":")
            _FAMILIES[name] = getattr(import_module(module), attribute)
    return tuple(_FAMILIES.values())


def get_family(name: str) -> TaskFamily:
    """The family registered as ``name``.

    Raises:
        ValueError: no such family; the message lists the registered ones.
    """
    found = {f.name: f for f in families()}
    if name not in found:
        raise ValueError(f"unknown task family {name!r}; registered: {sorted(found)}")
    return found[name]


def family_of(task: str) -> TaskFamily:
    """The family that ``task`` belongs to.

    Raises:
        ValueError: no registered family has the task; the message lists each family's tasks.
    """
    for family in families():
        if task in family.tasks():
            return family
    raise ValueError(f"unknown task {task!r}; available: {', '.join(all_tasks())} (families: "
                     f"{', '.join(f.name for f in families())})")


def all_tasks() -> tuple[str, ...]:
    """Every task of every registered family."""
    return tuple(t for family in families() for t in family.tasks())


def goal_conditioned(task: str) -> bool:
    """Whether ``task``'s envs are goal envs (a ``Dict`` of observation and goals, ``compute_reward``)."""
    return family_of(task).state_layout(task).goal_conditioned


def one_family(tasks: tuple[str, ...]) -> TaskFamily:
    """The family that all of ``tasks`` belong to.

    Raises:
        ValueError: a task is unknown, or the tasks span several families (a dataset holds one family).
    """
    found = {task: family_of(task).name for task in tasks}
    if len(set(found.values())) > 1:
        raise ValueError(f"the tasks belong to several families ({found}); a dataset holds tasks of one family")
    return family_of(tasks[0])


@dataclass(frozen=True)
class CaptureConfig:
    """One real task under the capture protocol (DESIGN §2).

    Attributes:
        task: task name of a registered family (see :func:`all_tasks`).
        width: image width W in pixels.
        height: image height H in pixels.
        cameras: camera names, the policy camera first, the rest feed reconstruction; None: the family's.
        action_repeat: simulator steps per agent step; None: the family's.
        max_episode_steps: agent steps before the episode is truncated; None: the family's.
        supersample: odd s; anti-aliasing by s x s samples per pixel (colour averaged, depth at the centre).
        hide_goal: leave the task's goal markers out of every image; the state keeps the goal.
    """

    task: str = "reach-v3"
    width: int = 64
    height: int = 64
    cameras: tuple[str, ...] | None = None
    action_repeat: int | None = None
    max_episode_steps: int | None = None
    supersample: int = 3
    hide_goal: bool = True

    def __post_init__(self) -> None:
        family = family_of(self.task)
        for name in ("cameras", "action_repeat", "max_episode_steps"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, getattr(family, name))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.width < 1 or self.height < 1:
            raise ValueError(f"width and height must be >= 1, got {self.width}x{self.height}")
        if not self.cameras:
            raise ValueError(f"cameras is empty; name at least the policy camera, e.g. {family.cameras[:1]}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras has duplicates: {self.cameras}")
        if self.supersample < 1 or self.supersample % 2 == 0:
            raise ValueError(f"supersample must be odd and >= 1, got {self.supersample}")
        if self.action_repeat < 1 or self.max_episode_steps < 1:
            raise ValueError(
                f"action_repeat and max_episode_steps must be >= 1, got {self.action_repeat}, {self.max_episode_steps}"
            )


class StoredState:
    """A dataclass of a task's simulation state, float64 arrays and an int ``step``, stored by field name."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays by field name (``step`` as an int64 scalar), for storage."""
        return {f.name: np.array(getattr(self, f.name), dtype=np.int64 if f.name == "step" else np.float64)
                for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Any:
        """Inverse of :meth:`to_arrays`.

        Raises:
            ValueError: a field is missing.
        """
        missing = [f.name for f in fields(cls) if f.name not in arrays]
        if missing:
            raise ValueError(f"sim state lacks {missing}")
        values = {f.name: np.array(arrays[f.name], dtype=np.float64) for f in fields(cls) if f.name != "step"}
        return cls(step=int(arrays["step"]), **values)


@dataclass
class Frame:
    """One capture of every camera.

    Attributes:
        rgb: ``[C, H, W, 3]`` uint8, upright.
        depth: ``[C, H, W]`` float32 metric depth along each camera's view axis (background at the far plane).
        camera: the C cameras (OpenCV axes, float64).
        segmentation: ``[C, H, W]`` int32 MuJoCo geom id, -1 where no geom, if requested.
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    segmentation: np.ndarray | None = None


def validate_action(action: Any, space: gym.spaces.Box) -> np.ndarray:
    """``action`` as a float32 array clipped to ``space``.

    Raises:
        ValueError: non-numeric dtype, wrong shape, NaN or inf; the message names which.
    """
    array = np.asarray(action)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise ValueError(f"action must be numeric, got dtype {array.dtype}")
    if array.shape != space.shape:
        raise ValueError(f"action must have shape {space.shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"action contains NaN or inf: {array}")
    return np.clip(array.astype(np.float32), space.low, space.high)
