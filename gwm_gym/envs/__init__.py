"""Dream environments driven by the world model, their real twins, and their Gymnasium registration.

Importing ``gwm_gym`` registers the IDs; the env modules (and torch, MuJoCo) load only when one is made.
"""

import os
import sys

from gymnasium.envs.registration import register, registry

DREAM_ID = "GWMDream-MetaWorld-v0"
REAL_ID = "GWMReal-MetaWorld-v0"
FETCH_DREAM_ID = "GWMDream-Fetch-v0"
FETCH_REAL_ID = "GWMReal-Fetch-v0"


def register_envs() -> None:
    """Register the dream and real IDs (idempotent)."""
    if DREAM_ID not in registry:
        register(
            id=DREAM_ID,
            entry_point="gwm_gym.envs.dream:DreamEnv",
            vector_entry_point="gwm_gym.envs.dream:DreamVectorEnv",
            kwargs={"task": "reach-v3"},
        )
    if FETCH_DREAM_ID not in registry:
        register(
            id=FETCH_DREAM_ID,
            entry_point="gwm_gym.envs.goal_dream:GoalDreamEnv",
            vector_entry_point="gwm_gym.envs.goal_dream:GoalDreamVectorEnv",
            kwargs={"task": "FetchReach-v4", "family": "Fetch"},
        )
    for env_id, entry, task, family in ((REAL_ID, "RealEnv", "reach-v3", "MetaWorld"),
                                        (FETCH_REAL_ID, "GoalRealEnv", "FetchReach-v4", "Fetch")):
        if env_id not in registry:
            register(id=env_id, entry_point=f"gwm_gym.envs.real:{entry}", kwargs={"task": task, "family": family})


def env_ids(task: str) -> tuple[str, str]:
    """The dream and real env IDs of ``task``'s family (``GWMDream-<family>-v0``, ``GWMReal-<family>-v0``).

    Raises:
        ValueError: an unknown task (the message lists the tasks).
    """
    from gwm_gym.capture import family_of

    name = family_of(task).name
    return f"GWMDream-{name}-v0", f"GWMReal-{name}-v0"


def _single_torch_thread_after_fork() -> None:
    """In a forked child (e.g. an ``AsyncVectorEnv`` worker), run torch on one thread.

    The OpenMP thread pool torch used in the parent does not survive ``fork``: the child's first parallel op
    (a weight init, a matmul) waits forever on threads that do not exist. One thread never enters the pool.
    Torch is not imported here; a process that has not loaded it has no pool to lose.
    """
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


register_envs()
if hasattr(os, "register_at_fork"):  # POSIX; spawned workers start fresh and need nothing
    os.register_at_fork(after_in_child=_single_torch_thread_after_fork)

__all__ = ["DREAM_ID", "FETCH_DREAM_ID", "FETCH_REAL_ID", "REAL_ID", "env_ids", "register_envs"]
