"""Agents that train in the dream and run in the real twin, installed as ``gwm_gym.agents``."""
