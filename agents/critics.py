"""A SAC policy whose twin Q critics normalise every hidden layer (LayerNorm before each activation).

Off-policy critics trained at several updates per real step, half on a model's imagined transitions, drift to
Q values far outside what the rewards support, and the policy that ascends them swings with them; normalised
hidden layers bound how far the features, and so the Q values, can run (the critics of RLPD, BRO and TD-MPC2 are
built so). The actor is SB3's own.

    SAC(NormedCriticPolicy, env, policy_kwargs=policy_kwargs_for("state"))
"""

from __future__ import annotations

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.sac.policies import SACPolicy
from torch import nn


class NormedCritic(ContinuousCritic):
    """SB3's ``ContinuousCritic`` (same arguments, same ``qf<i>`` modules) with a LayerNorm after every hidden
    linear layer of each Q network."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, net_arch: list[int],
                 features_extractor: BaseFeaturesExtractor, features_dim: int,
                 activation_fn: type[nn.Module] = nn.ReLU, **kwargs: Any) -> None:
        super().__init__(observation_space, action_space, net_arch, features_extractor, features_dim, activation_fn,
                         **kwargs)
        self.q_networks = []
        for index in range(self.n_critics):
            q_net = nn.Sequential(*create_mlp(features_dim + get_action_dim(action_space), 1, net_arch, activation_fn,
                                              post_linear_modules=[nn.LayerNorm]))
            self.add_module(f"qf{index}", q_net)  # replaces the parent's
            self.q_networks.append(q_net)


class NormedCriticPolicy(SACPolicy):
    """SB3's ``SACPolicy`` (``MlpPolicy``; give an extractor through ``policy_kwargs`` for other observations) with
    :class:`NormedCritic` critics."""

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> NormedCritic:
        kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return NormedCritic(**kwargs).to(self.device)
