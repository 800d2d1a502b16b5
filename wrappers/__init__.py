"""Gymnasium wrappers over real and dream environments, installed as ``gwm_gym.wrappers``."""

from gwm_gym.wrappers.moment import MomentObservation
from gwm_gym.wrappers.observations import LatentObservation, SplatObservation
from gwm_gym.wrappers.reward import RewardHead
from gwm_gym.wrappers.switch import RealDreamSwitch

__all__ = ["LatentObservation", "MomentObservation", "RealDreamSwitch", "RewardHead", "SplatObservation"]
