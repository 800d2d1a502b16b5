"""SAC policies with other critics: twin Q critics that normalise every hidden layer (LayerNorm before each
activation), and critics that read a privileged ``state`` the actor never reads.

Off-policy critics trained at several updates per real step, half on a model's imagined transitions, drift to
Q values far outside what the rewards support, and the policy that ascends them swings with them; normalised
hidden layers bound how far the features, and so the Q values, can run (the critics of RLPD, BRO and TD-MPC2 are
built so). The actor is SB3's own.

    SAC(NormedCriticPolicy, env, policy_kwargs=policy_kwargs_for("state"))

Privileged critics (asymmetric actor-critic, Pinto et al. 2018): in the dream the task's state is known, so the
critics may read it beside the frames and learn values as fast as a state agent's, while the actor reads only the
other keys of the ``Dict`` observation (its extractor is built over them alone) and so acts from frames and the
robot's own state in the real task. The observation still carries ``state`` (SB3 preprocesses every key of the
space); the actor's actions do not depend on it.
"""

from __future__ import annotations

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.sac.policies import Actor, SACPolicy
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


PRIVILEGED = "state"
"""the observation key only the critics of :class:`PrivilegedCriticPolicy` read"""


class _ActorWithoutState:
    """``make_actor`` of a SAC policy whose actor's extractor is built over the ``Dict`` space without
    :data:`PRIVILEGED` (the extractor reads only the keys of its own space)."""

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        seen = {k: v for k, v in self.observation_space.spaces.items() if k != PRIVILEGED}
        extractor = self.features_extractor_class(spaces.Dict(seen), **self.features_extractor_kwargs)
        return Actor(**self._update_features_extractor(self.actor_kwargs, extractor)).to(self.device)


class PrivilegedCriticPolicy(_ActorWithoutState, SACPolicy):
    """SB3's ``SACPolicy`` over a ``Dict`` observation whose critics read every key and whose actor reads all but
    ``state`` (give the ``Dict`` extractor through ``policy_kwargs``)."""


class NormedPrivilegedCriticPolicy(_ActorWithoutState, NormedCriticPolicy):
    """:class:`PrivilegedCriticPolicy` with :class:`NormedCritic` critics."""


def check_privileged(obs_mode: str | tuple[str, ...]) -> None:
    """Refuse a privileged critic for an observation without ``state`` beside other modes.

    Raises:
        ValueError: ``obs_mode`` is not a tuple holding ``state`` and at least one other mode.
    """
    if isinstance(obs_mode, str) or PRIVILEGED not in obs_mode or len(obs_mode) < 2:
        raise ValueError(f"privileged_critic needs obs_mode with 'state' (the critics') beside the actor's modes, "
                         f"e.g. ('latent', 'anchors', 'proprio', 'state'); got {obs_mode!r}")


def sac_policy(default: str | type, critic_norm: bool, privileged_critic: bool) -> str | type:
    """The SAC policy for these critic settings: ``default`` (SB3's policy name for the observation) without either;
    the policies of this module take the extractor that ``policy_kwargs`` names, for any space."""
    if privileged_critic:
        return NormedPrivilegedCriticPolicy if critic_norm else PrivilegedCriticPolicy
    return NormedCriticPolicy if critic_norm else default
