"""Tests for gwm_gym.models.reward: symlog, shapes, state carry, and learning a reward from latents."""

from __future__ import annotations

import torch

from gwm_gym.models.reward import RewardHead, RewardHeadConfig, symexp, symlog


def test_symlog_inverts() -> None:
    """symexp(symlog(x)) = x, symlog is odd and compresses large values."""
    x = torch.tensor([-100.0, -1.0, 0.0, 0.5, 10.0, 1000.0], dtype=torch.float64)
    torch.testing.assert_close(symexp(symlog(x)), x)
    torch.testing.assert_close(symlog(-x), -symlog(x))
    assert symlog(torch.tensor(1000.0)) < 7.0


def test_state_carries_across_calls() -> None:
    """Predicting a sequence in two calls with the carried LSTM state equals predicting it in one."""
    torch.manual_seed(0)
    head = RewardHead(RewardHeadConfig(token_dim=4, width=16))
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
    head = RewardHead(RewardHeadConfig(token_dim=4, width=32))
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
