"""The SAC settings that ``gwm-gym agent`` and ``gwm-gym mbpo`` share, and the flat run record of a config holding them.

Both commands nest one :class:`SACConfig` as their ``sac`` field, its flags unprefixed (``--batch-size``, not
``--sac.batch-size``). Their run records (``run.json``, the report's ``config``, what a resume compares) keep the
SAC settings at the top level, as the records written before the two commands shared this config hold them
(:func:`flat_record`), so such runs resume and their curves group as before.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

SAC_FIELD = "sac"
"""the field of an agent or mbpo config that holds its :class:`SACConfig`"""


@dataclass
class SACConfig:
    """SAC's hyper-parameters (PPO of ``gwm-gym agent`` takes its learning rate, batch, discount and extractor width
    too)."""

    learning_rate: float = 3e-4
    """Adam learning rate"""
    batch_size: int = 256
    """minibatch size"""
    gamma: float = 0.99
    """discount factor"""
    buffer_size: int = 100_000
    """SAC: replay buffer transitions (mbpo: real steps, also those of the episodes the loop keeps for its dreams)"""
    features_dim: int = 128
    """width of the features extractor's output (the splat, latent and rgb extractors, ``gwm_gym.agents.extractors``)"""
    critic_norm: bool = False
    """SAC: a LayerNorm after every hidden layer of the critics (:class:`~gwm_gym.agents.critics.NormedCriticPolicy`)"""
    privileged_critic: bool = False
    """SAC: the critics also read the observation's ``state``, which the actor never reads (asymmetric actor-critic,
    :class:`~gwm_gym.agents.critics.PrivilegedCriticPolicy`; obs_mode must hold ``state`` beside the actor's modes)"""

    def __post_init__(self) -> None:
        small = {k: v for k, v in {"batch_size": self.batch_size, "buffer_size": self.buffer_size,
                                   "features_dim": self.features_dim}.items() if v < 1}
        if small:
            raise ValueError(f"these must be >= 1: {small}")
        if not self.learning_rate > 0 or not 0 < self.gamma <= 1:
            raise ValueError(f"need learning_rate > 0 and 0 < gamma <= 1, got {self.learning_rate}, {self.gamma}")


def flat_settings(config: Any) -> dict[str, Any]:
    """``dataclasses.asdict(config)`` with the settings of its ``sac`` field in that field's place."""
    settings = asdict(config)
    return {k: v for key, value in settings.items()
            for k, v in (value.items() if key == SAC_FIELD else [(key, value)])}


def flat_record(config: Any) -> dict[str, Any]:
    """The JSON-ready record of an agent or mbpo config (paths as strings), its SAC settings at the top level."""
    return json.loads(json.dumps(flat_settings(config), default=str))
