"""Dream environments driven by the world model, their real twins, and their Gymnasium registration.

Importing ``gwm_gym`` registers the IDs; the env modules (and torch, MuJoCo) load only when one is made.
"""

from gymnasium.envs.registration import register, registry

DREAM_ID = "GWMDream-MetaWorld-v0"
REAL_ID = "GWMReal-MetaWorld-v0"


def register_envs() -> None:
    """Register the dream and real IDs (idempotent)."""
    if DREAM_ID not in registry:
        register(
            id=DREAM_ID,
            entry_point="gwm_gym.envs.dream:DreamEnv",
            vector_entry_point="gwm_gym.envs.dream:DreamVectorEnv",
            kwargs={"task": "reach-v3"},
        )
    if REAL_ID not in registry:
        register(id=REAL_ID, entry_point="gwm_gym.envs.real:RealEnv", kwargs={"task": "reach-v3"})


register_envs()

__all__ = ["DREAM_ID", "REAL_ID", "register_envs"]
