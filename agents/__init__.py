"""Agents that train in the dream and run in the real twin, installed as ``gwm_gym.agents``.

:class:`DreamVecEnv` lets Stable-Baselines3 drive any same-step-autoreset Gymnasium vector env (the batched
dream above all), :func:`policy_kwargs_for` picks the features extractor of an observation mode, and
:func:`train_in_dream` is the whole job behind ``gwm-gym agent``.
"""

from gwm_gym.agents.extractors import LatentExtractor, SplatExtractor, policy_kwargs_for
from gwm_gym.agents.train import AgentArgs, AgentConfig, run_real_episodes, train_in_dream
from gwm_gym.agents.vec_env import DreamVecEnv, unbatch_info

__all__ = [
    "AgentArgs",
    "AgentConfig",
    "DreamVecEnv",
    "LatentExtractor",
    "SplatExtractor",
    "policy_kwargs_for",
    "run_real_episodes",
    "train_in_dream",
    "unbatch_info",
]
