"""Dream environments driven by the world model, their real twins, and their Gymnasium registration.

Importing ``gwm_gym`` registers the IDs of every built-in family (:data:`FAMILY_ENVS`) with Gymnasium, at once if
gymnasium is loaded and else as soon as it is (importing gwm_gym does not import it); the env modules (and torch,
MuJoCo) load only when one is made.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NamedTuple

DREAM_ID = "GWMDream-MetaWorld-v0"
REAL_ID = "GWMReal-MetaWorld-v0"
FETCH_DREAM_ID = "GWMDream-Fetch-v0"
FETCH_REAL_ID = "GWMReal-Fetch-v0"


class FamilyEnvs(NamedTuple):
    """What a built-in task family's two IDs make, known without importing the family (MetaWorld,
    gymnasium-robotics): the families load on first use, the IDs at import."""

    task: str
    """the IDs' default task"""
    goal: bool
    """a goal-conditioned family: its IDs make the ``Goal*`` envs (``goal_dream``, ``GoalRealEnv``)"""
    dream_family: bool = True
    """the dream ID passes ``family`` (refusing the tasks of other families); False: it takes a task of any family
    that is not goal-conditioned, as ``GWMDream-MetaWorld-v0`` always has"""


FAMILY_ENVS: dict[str, FamilyEnvs] = {
    "MetaWorld": FamilyEnvs(task="reach-v3", goal=False, dream_family=False),
    "Fetch": FamilyEnvs(task="FetchReach-v4", goal=True),
}
"""the registered families of :data:`gwm_gym.capture.protocol.BUILTIN_FAMILIES`, by name"""


def family_env_ids(family: str) -> tuple[str, str]:
    """The dream and real env IDs of the family named ``family`` (``GWMDream-<family>-v0``, ``GWMReal-<family>-v0``)."""
    return f"GWMDream-{family}-v0", f"GWMReal-{family}-v0"


def register_envs() -> None:
    """Register the dream and real IDs of every built-in family (idempotent; imports gymnasium, not the envs)."""
    from gymnasium.envs.registration import register, registry

    for family, envs in FAMILY_ENVS.items():
        dream_id, real_id = family_env_ids(family)
        dream = "gwm_gym.envs.goal_dream:GoalDream" if envs.goal else "gwm_gym.envs.dream:Dream"
        if dream_id not in registry:
            register(id=dream_id, entry_point=f"{dream}Env", vector_entry_point=f"{dream}VectorEnv",
                     kwargs={"task": envs.task, **({"family": family} if envs.dream_family else {})})
        if real_id not in registry:
            register(id=real_id, entry_point=f"gwm_gym.envs.real:{'GoalRealEnv' if envs.goal else 'RealEnv'}",
                     kwargs={"task": envs.task, "family": family})


def env_ids(task: str) -> tuple[str, str]:
    """The dream and real env IDs of ``task``'s family (``GWMDream-<family>-v0``, ``GWMReal-<family>-v0``).

    Raises:
        ValueError: an unknown task (the message lists the tasks).
    """
    from gwm_gym.capture import family_of

    return family_env_ids(family_of(task).name)


def _single_torch_thread_after_fork() -> None:
    """In a forked child (e.g. an ``AsyncVectorEnv`` worker), run torch on one thread.

    The OpenMP thread pool torch used in the parent does not survive ``fork``: the child's first parallel op
    (a weight init, a matmul) waits forever on threads that do not exist. One thread never enters the pool.
    Torch is not imported here; a process that has not loaded it has no pool to lose.
    """
    torch = sys.modules.get("torch")
    if torch is not None:  # the forked process's own setup, not a library call: the thread count stays the caller's
        torch.set_num_threads(1)


class _RegisterWithGymnasium(importlib.abc.MetaPathFinder):
    """Registers the IDs as soon as gymnasium's registry has loaded, so that importing gwm_gym imports neither
    gymnasium nor numpy (``gwm-gym --help``) and ``gym.make`` finds the IDs whichever a program imports first.

    It finds ``gymnasium.envs`` as the finders after it would, and has its loader register the IDs once the module
    (gymnasium's own registrations) has run.
    """

    def find_spec(self, name: str, path: Sequence[str] | None, target: ModuleType | None = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if name != "gymnasium.envs":
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = None if finder is self or find is None else find(name, path, target)
            if spec is not None:
                break
        else:
            return None
        loader = spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_then_register(module: ModuleType) -> None:
            exec_module(module)
            register_envs()

        loader.exec_module = exec_then_register  # this spec's own loader (a finder makes one per spec)
        return spec


if "gymnasium.envs" in sys.modules:
    register_envs()
elif not any(isinstance(finder, _RegisterWithGymnasium) for finder in sys.meta_path):
    sys.meta_path.insert(0, _RegisterWithGymnasium())
if hasattr(os, "register_at_fork"):  # POSIX; spawned workers start fresh and need nothing
    os.register_at_fork(after_in_child=_single_torch_thread_after_fork)

__all__ = ["DREAM_ID", "FAMILY_ENVS", "FETCH_DREAM_ID", "FETCH_REAL_ID", "REAL_ID", "FamilyEnvs", "env_ids",
           "family_env_ids", "register_envs"]
