"""Tests for gwm_gym.models.reward: symlog, shapes, state carry, the observation input, and learning rewards."""

from __future__ import annotations

import pytest
import torch

from gwm_gym.capture.metaworld import GOAL, HAND, METAWORLD_STATE, OBS_DIM
from gwm_gym.models.reward import RewardHead, RewardHeadConfig, symexp, symlog


def reward_head(**options: object) -> RewardHead:
    """A reward head of 4-channel tokens and 4-dim actions over MetaWorld's layout."""
    return RewardHead(RewardHeadConfig(token_dim=4, action_dim=4, **options), METAWORLD_STATE)


def test_symlog_inverts() -> None:
    """symexp(symlog(x)) = x, symlog is odd and compresses large values."""
    x = torch.tensor([-100.0, -1.0, 0.0, 0.5, 10.0, 1000.0], dtype=torch.float64)
    torch.testing.assert_close(symexp(symlog(x)), x)
    torch.testing.assert_close(symlog(-x), -symlog(x))
    assert symlog(torch.tensor(1000.0)) < 7.0


def test_state_carries_across_calls() -> None:
    """Predicting a sequence in two calls with the carried LSTM state equals predicting it in one."""
    torch.manual_seed(0)
    head = reward_head(width=16)
    x, a, prev, anchors = torch.randn(2, 7, 5, 4), torch.randn(2, 6, 4), torch.rand(2, 6), torch.rand(2, 5, 3)
    full = head(x, a, prev, anchors)
    first = head(x[:, :4], a[:, :3], prev[:, :3], anchors)
    second = head(x[:, 3:], a[:, 3:], prev[:, 3:], anchors, first.state)
    torch.testing.assert_close(torch.cat([first.reward, second.reward], 1), full.reward)
    assert full.reward.shape == full.success_logit.shape == (2, 6)


def test_learns_reward_and_success_from_latents() -> None:
    """A reward that depends on the next frame's tokens is learned far better than the constant baseline."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    head = reward_head(width=32)
    opt = torch.optim.Adam(head.parameters(), 3e-3)

    def batch(n: int) -> tuple[torch.Tensor, ...]:
        x = torch.randn(n, 9, 6, 4, generator=gen)
        reward = 5 * torch.sigmoid(2 * x[:, 1:, :, 0].mean(-1))  # in (0, 5), from frame t + 1
        return x, torch.randn(n, 8, 4, generator=gen), torch.zeros(n, 8), reward, reward > 2.5

    for _ in range(300):
        x, a, prev, r, s = batch(32)
        loss, _, _ = head.loss(head(x, a, prev, torch.zeros(32, 6, 3)), r, s)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, a, prev, r, s = batch(256)
    with torch.no_grad():
        out = head(x, a, prev, torch.zeros(256, 6, 3))
    mae, baseline = (out.reward - r).abs().mean(), (r - r.mean()).abs().mean()
    assert mae < 0.35 * baseline, f"MAE {mae:.3f} vs constant {baseline:.3f}"
    assert ((out.success_logit > 0) == s).float().mean() > 0.9


def test_observation_input_is_used_and_required() -> None:
    """A head with ``state_dim > 0`` changes its prediction with the goal in the observation, and refuses a missing
    or misshaped observation; a head without one refuses an observation rather than ignore it."""
    torch.manual_seed(0)
    head = reward_head(width=16, state_dim=OBS_DIM)
    x, a, prev, anchors = torch.randn(2, 4, 5, 4), torch.randn(2, 3, 4), torch.rand(2, 3), torch.rand(2, 5, 3)
    obs = torch.rand(2, 4, OBS_DIM)
    moved = obs.clone()
    moved[..., GOAL] += 0.2
    assert not torch.allclose(head(x, a, prev, anchors, observation=obs).reward,
                              head(x, a, prev, anchors, observation=moved).reward)
    with pytest.raises(ValueError, match=r"needs observation \[B, L \+ 1, S\] = \[2, 4, 39\], got None"):
        head(x, a, prev, anchors)
    with pytest.raises(ValueError, match=r"= \[2, 4, 39\], got \[2, 3, 39\]"):
        head(x, a, prev, anchors, observation=obs[:, 1:])
    with pytest.raises(ValueError, match="takes no observation"):
        reward_head(width=16)(x, a, prev, anchors, observation=obs)


@pytest.mark.slow
def test_learns_hand_to_goal_reward_from_the_observation() -> None:
    """A reach-style reward (a function of the hand-to-goal distance, invisible in the latents) is learned from the
    observation input far better than the constant baseline."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    head = reward_head(width=32, state_dim=OBS_DIM)
    opt = torch.optim.Adam(head.parameters(), 3e-3)

    def batch(n: int) -> tuple[torch.Tensor, ...]:
        obs = torch.rand(n, 9, OBS_DIM, generator=gen) * 0.4
        distance = (obs[:, 1:, HAND] - obs[:, 1:, GOAL]).norm(dim=-1)
        reward = 10 * torch.exp(-5 * distance)  # like reach-v3's: high near the goal
        x = torch.randn(n, 9, 6, 4, generator=gen)
        return x, torch.randn(n, 8, 4, generator=gen), torch.zeros(n, 8), reward, distance < 0.15, obs

    for _ in range(500):
        x, a, prev, r, s, obs = batch(32)
        loss, _, _ = head.loss(head(x, a, prev, torch.zeros(32, 6, 3), observation=obs), r, s)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, a, prev, r, s, obs = batch(256)
    with torch.no_grad():
        out = head(x, a, prev, torch.zeros(256, 6, 3), observation=obs)
    mae, baseline = (out.reward - r).abs().mean(), (r - r.mean()).abs().mean()
    assert mae < 0.4 * baseline, f"MAE {mae:.3f} vs constant {baseline:.3f}"


def test_state_only_head_ignores_latents_and_previous_reward() -> None:
    """A head without ``latent_input`` gives the same prediction whatever the latents, anchors and previous rewards
    (and without them), changes with the observation, has no token MLP, and needs a state observation."""
    torch.manual_seed(0)
    head = reward_head(width=16, state_dim=OBS_DIM, latent_input=False)
    assert head.token_mlp is None
    x, a, prev, anchors = torch.randn(2, 4, 5, 4), torch.randn(2, 3, 4), torch.rand(2, 3), torch.rand(2, 5, 3)
    obs = torch.rand(2, 4, OBS_DIM)
    alone = head(None, a, None, None, observation=obs).reward
    assert torch.equal(head(x, a, prev, anchors, observation=obs).reward, alone)
    assert torch.equal(head(-x, a, prev + 5, anchors + 1, observation=obs).reward, alone)
    moved = obs.clone()
    moved[..., HAND] += 0.2
    assert not torch.allclose(head(None, a, None, None, observation=moved).reward, alone)
    with pytest.raises(ValueError, match="needs observation"):
        head(None, a, None, None)
    with pytest.raises(ValueError, match="reads the latents, the previous reward and the anchors; got None"):
        reward_head(width=16, state_dim=OBS_DIM)(None, a, None, None, observation=obs)
    with pytest.raises(ValueError, match="without latent_input reads the state observation: state_dim must be"):
        RewardHeadConfig(token_dim=4, action_dim=4, latent_input=False)
