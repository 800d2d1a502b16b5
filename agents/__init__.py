"""Agents that train in the dream and run in the real twin, installed as ``gwm_gym.agents``.

:class:`DreamVecEnv` lets Stable-Baselines3 drive any same-step-autoreset Gymnasium vector env (the batched
dream above all), :func:`policy_kwargs_for` picks the features extractor of an observation mode, and
:func:`train_in_dream` is the whole job behind ``gwm-gym agent``; :func:`run_mbpo` is ``gwm-gym mbpo``, SAC with the
world model in the loop (MBPO) or without it, and :mod:`gwm_gym.agents.curves` draws their success curves. Both
commands take their SAC settings as one :class:`SACConfig`.
"""

from gwm_gym.agents.extractors import GWMFeaturesExtractor, LatentExtractor, SplatExtractor, policy_kwargs_for
from gwm_gym.agents.mbpo import MBPOConfig, run_mbpo
from gwm_gym.agents.sac_config import SACConfig
from gwm_gym.agents.train import AgentArgs, AgentConfig, run_real_episodes, train_in_dream
from gwm_gym.agents.vec_env import DreamVecEnv, unbatch_info

__all__ = [
    "AgentArgs",
    "AgentConfig",
    "DreamVecEnv",
    "GWMFeaturesExtractor",
    "LatentExtractor",
    "MBPOConfig",
    "SACConfig",
    "SplatExtractor",
    "policy_kwargs_for",
    "run_mbpo",
    "run_real_episodes",
    "train_in_dream",
    "unbatch_info",
]
