"""Gymnasium wrappers over real and dream environments, installed as ``gwm_gym.wrappers``."""
