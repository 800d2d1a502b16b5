"""The imagination of an MBPO run: R dreams from real moments under the policy, cut where the model guesses.

Dimensions: R imagined rollouts, H rollout horizon.

At the end of every real episode R dreams branch from real moments drawn from the episodes kept (the dream vector
env's ``reset(options={"from_moments": ...})``; one batched model call per step serves all R) and the current
policy's sampled actions run them H steps; their predicted rewards, plus ``success_bonus`` where the model predicts
success, fill SAC's buffer of imagined transitions (:class:`MixedReplayBuffer`). A rollout is cut short (and counted)
at a step whose predictions are not finite or whose reward leaves the range the real rewards span, widened by
``cut_margin`` of it on each side; in a frame mode also where the frame's largest latent magnitude leaves the real
frames' range so widened; with an ensemble transition where its members disagree by more than ``cut_disagreement``
times what they do on the run's real steps; with ``spread_draws`` where the DiT's draws spread more than
``cut_spread`` times what they do from the run's real moments under their real actions (the limits are calibrated
anew at each imagination).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecTransposeImage

from gwm_gym.agents.real_episodes import EpisodeStore
from gwm_gym.envs.moments import Moments
from gwm_gym.models.world_model import GaussianWorldModel

if TYPE_CHECKING:
    from gwm_gym.agents.mbpo import MBPOConfig

CALIBRATION_STEPS = 2048
"""real steps that the ensemble's disagreement limit is set on at each imagination"""
CALIBRATION_MOMENTS = 128
"""real moments that the DiT's sample-spread limit is set on at each imagination (frame modes)"""


class _Mixed:
    """The batches of :class:`MixedReplayBuffer` and :class:`MixedDictReplayBuffer`: ``real_ratio`` real, the rest
    from :attr:`imagined`, a buffer of the same kind holding ``imagined_size`` transitions (the newest)."""

    imagined_kind: type[ReplayBuffer | DictReplayBuffer]

    def __init__(self, buffer_size: int, observation_space: gym.spaces.Space, action_space: gym.spaces.Space,
                 device: torch.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, real_ratio: float = 0.5, imagined_size: int = 20_000):
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage,
                         handle_timeout_termination)
        self.real_ratio = real_ratio
        self.imagined = self.imagined_kind(imagined_size, observation_space, action_space, device, n_envs=1,
                             handle_timeout_termination=False)

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples | DictReplayBufferSamples:
        real = round(batch_size * self.real_ratio) if self.imagined.size() else batch_size
        if real == batch_size:
            return super().sample(batch_size, env)
        if real == 0:
            return self.imagined.sample(batch_size, env)
        first, second = super().sample(real, env), self.imagined.sample(batch_size - real, env)
        return type(first)(*(_cat(a, b) for a, b in zip(first, second)))


def _cat(a: Any, b: Any) -> Any:
    """Two batches' field joined: tensors, dicts of tensors (Dict observations) or None."""
    if a is None:
        return None
    if isinstance(a, dict):
        return {k: torch.cat([a[k], b[k]]) for k in a}
    return torch.cat([a, b])


class MixedReplayBuffer(_Mixed, ReplayBuffer):
    """SAC's buffer of real transitions, whose batches are ``real_ratio`` real and the rest drawn from
    :attr:`imagined` (an ordinary buffer of ``imagined_size`` transitions) once that holds any.

    Args:
        real_ratio: share of real transitions per batch.
        imagined_size: transitions :attr:`imagined` keeps (the newest).
        The others are ``ReplayBuffer``'s.
    """

    imagined_kind = ReplayBuffer


class MixedDictReplayBuffer(_Mixed, DictReplayBuffer):
    """:class:`MixedReplayBuffer` for ``Dict`` observations (SB3's ``DictReplayBuffer``, both parts)."""

    imagined_kind = DictReplayBuffer


class Imagination:
    """The run's imagined rollouts into SAC's imagined buffer, and the limits they are cut at.

    Args:
        config: the run.
        model: the world model the dreams run (updated in place by the run).
        store: the real episodes kept, whose moments the dreams start from.
        rng: the draws of the dreams' seeds and moments (the run's, saved with its checkpoints).

    Attributes:
        dream: the dream vector env of ``config.rollouts`` envs (set by the run).
        imagined: imagined transitions stored so far. cuts: rollouts cut so far.
    """

    def __init__(self, config: MBPOConfig, model: GaussianWorldModel, store: EpisodeStore,
                 rng: np.random.Generator) -> None:
        self.config, self.model, self.store, self.rng = config, model, store, rng
        self.dream: Any = None
        self.imagined = self.cuts = 0

    def moments(self, count: int) -> Moments:
        """``count`` real moments drawn uniformly over the frames of the episodes kept that a real step followed."""
        return self.store.moments(*self.store.draw(self.rng, count), self.config.captured)

    @torch.no_grad()
    def disagreement_limit(self) -> float:
        """``cut_disagreement`` times the 95th percentile of the ensemble transition's disagreement on up to
        :data:`CALIBRATION_STEPS` real steps of the run (inf without an ensemble)."""
        transition, store = self.model.transition, self.store
        if transition.config.ensemble == 1:
            return float("inf")
        episode, t = store.draw(self.rng, min(CALIBRATION_STEPS, store.steps))
        device = self.model.device
        obs = torch.from_numpy(np.stack([store.runs[e].obs[k] for e, k in zip(episode, t)])).to(device)
        history = torch.from_numpy(np.stack([store.histories[e][k] for e, k in zip(episode, t)])).to(device)
        task = torch.full((len(obs),), self.model.task_index(self.config.task), device=device)
        target = (torch.from_numpy(np.stack([store.runs[e].target[k] for e, k in zip(episode, t)])).to(device)
                  if self.model.hand_target else None)
        spread = transition.disagreement(obs, history, task, target)
        return self.config.cut_disagreement * float(torch.quantile(spread.double(), 0.95))

    def spread_limit(self) -> float:
        """``cut_spread`` times the 95th percentile of the DiT's sample spread one dream step from
        :data:`CALIBRATION_MOMENTS` real moments of the run under their real actions (inf without ``spread_draws``)."""
        config, store = self.config, self.store
        if not config.spread_draws:
            return float("inf")
        spreads = []
        for _ in range(-(-CALIBRATION_MOMENTS // config.rollouts)):
            episode, t = store.draw(self.rng, config.rollouts)
            self.dream.reset(seed=[int(s) for s in self.rng.integers(2**31, size=config.rollouts)],
                             options={"from_moments": store.moments(episode, t, config.captured)})
            actions = np.stack([store.runs[e].action[k] for e, k in zip(episode, t)])
            spreads.append(self.dream.step(actions)[4]["sample_spread"])
        return config.cut_spread * float(np.quantile(np.concatenate(spreads), 0.95))

    def imagine(self, agent: SAC) -> None:
        """R rollouts of H steps from real moments under ``agent``'s sampled actions, into its imagined buffer."""
        config, buffer = self.config, agent.replay_buffer.imagined
        rewards = np.concatenate([r.reward for r in self.store.runs])
        low, high = float(rewards.min()), float(rewards.max())
        margin = config.cut_margin * (high - low) + 1e-6
        limit, spread_limit = self.disagreement_limit(), self.spread_limit()
        latent_limit = (1 + 2 * config.cut_margin) * self.store.latent_peak if config.captured else np.inf
        obs, _ = self.dream.reset(seed=[int(s) for s in self.rng.integers(2**31, size=config.rollouts)],
                                  options={"from_moments": self.moments(config.rollouts)})
        alive = np.ones(config.rollouts, bool)
        # SB3 stores images channel first (VecTransposeImage, also an rgb key of a Dict); its predict takes them
        # either way
        env = agent.get_env()
        stored = env.transpose_observations if isinstance(env, VecTransposeImage) else lambda o: o
        for _ in range(config.rollout_horizon):
            action, _ = agent.predict(obs, deterministic=False)
            next_obs, reward, _, _, info = self.dream.step(action)
            parts = next_obs.values() if isinstance(next_obs, dict) else [next_obs]
            finite = np.logical_and.reduce([np.isfinite(p.reshape(len(p), -1)).all(axis=1) for p in parts])
            bad = ~finite | ~np.isfinite(reward) | (reward < low - margin) | (reward > high + margin) | (
                info.get("disagreement", 0.0) > limit) | (info.get("latent_peak", 0.0) > latent_limit) | (
                info.get("sample_spread", 0.0) > spread_limit)
            self.cuts += int((alive & bad).sum())
            alive &= ~bad
            bonus = reward + config.success_bonus * info["success"]
            before, after = stored(obs), stored(next_obs)
            for i in np.flatnonzero(alive):
                buffer.add(_rows(before, i), _rows(after, i), action[i : i + 1], bonus[i : i + 1],
                           np.zeros(1, bool), [{}])
            self.imagined += int(alive.sum())
            obs = next_obs


def _rows(obs: Any, i: int) -> Any:
    """Env ``i``'s observation of a batch, kept as a batch of one (an array, or a dict of them)."""
    return {k: v[i : i + 1] for k, v in obs.items()} if isinstance(obs, dict) else obs[i : i + 1]
