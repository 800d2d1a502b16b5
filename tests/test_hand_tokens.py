"""Hand tokens: VAE tokens whose anchors follow the robot's hand, decoded around their anchors."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY_VAE, step_async_dreams, tiny_config

import gwm_gym
from gwm_gym.data.collection import ProtocolConfig
from gwm_gym.evaluate import EvaluateConfig, evaluate
from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.vae import GaussianVAE, GaussianVAEConfig, hand_offsets
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.splats import Gaussians
from gwm_gym.train import StageConfig, train

SMALL = GaussianVAEConfig(num_tokens=8, gaussians_per_token=8, latent_dim=4, width=32, heads=2, encoder_layers=1,
                          decoder_layers=1)


def test_hand_offsets_lie_on_the_sphere_and_differ() -> None:
    offsets = hand_offsets(8, 0.05)
    assert offsets.shape == (8, 3) and offsets.dtype == torch.float32
    torch.testing.assert_close(offsets.norm(dim=-1), torch.full((8,), 0.05))
    assert torch.cdist(offsets, offsets).add(torch.eye(8)).min() > 0.01
    assert hand_offsets(1, 0.05).abs().max() == 0


def test_config_refuses_hand_tokens_out_of_range() -> None:
    with pytest.raises(ValueError, match=r"hand_tokens must be in \[0, num_tokens=8\)"):
        dataclasses.replace(SMALL, hand_tokens=8)
    with pytest.raises(ValueError, match="hand_radius must be > 0"):
        dataclasses.replace(SMALL, hand_tokens=2, hand_radius=0.0)


def scenes(hands: torch.Tensor, seed: int = 0) -> Gaussians:
    """A fixed random cloud of 48 points and a 'gripper' of 16 points in a 4 cm cube at each hand ``[B, 3]``."""
    gen = torch.Generator().manual_seed(seed)
    B = len(hands)
    still = torch.rand(48, 3, generator=torch.Generator().manual_seed(99)) * 0.6 - 0.3
    gripper = torch.rand(B, 16, 3, generator=gen) * 0.04 - 0.02 + hands[:, None]
    means = torch.cat([still.expand(B, -1, -1), gripper], dim=1)
    colors = torch.cat([torch.full((B, 48, 3), 0.5), torch.tensor([0.0, 1.0, 1.0]).expand(B, 16, 3)], dim=1)
    return Gaussians(means=means, scales=torch.full((B, 64, 3), 0.01),
                     quats=torch.tensor([1.0, 0, 0, 0]).expand(B, 64, 4), opacities=torch.full((B, 64), 0.9),
                     colors=colors)


def test_anchors_and_decoding_need_the_hand() -> None:
    vae = GaussianVAE(dataclasses.replace(SMALL, hand_tokens=2))
    g = scenes(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="needs the hand position"):
        vae.anchors(g)
    hand = torch.tensor([[0.1, 0.2, 0.3], [-0.1, 0.0, 0.2]])
    anchors = vae.anchors(g, hand=hand)
    torch.testing.assert_close(anchors[:, -2:], hand[:, None] + hand_offsets(2, 0.05))
    torch.testing.assert_close(anchors[:, :-2], GaussianVAE(SMALL).anchors(g)[:, :6])  # FPS of M - K points
    moved = vae.follow_hand(anchors, hand + 1)
    torch.testing.assert_close(moved[:, -2:] - anchors[:, -2:], torch.ones(2, 2, 3))
    torch.testing.assert_close(moved[:, :-2], anchors[:, :-2])
    encoding = vae.encode(g, anchors=anchors)
    with pytest.raises(ValueError, match="decodes around anchors"):
        vae.decode(encoding.latents)
    assert vae.decode(encoding.latents, anchors).num_splats == 64
    plain = GaussianVAE(SMALL)
    assert plain.follow_hand(anchors, None) is anchors  # without hand tokens: anchors as they are


def fit(config: GaussianVAEConfig, steps: int = 150) -> tuple[GaussianVAE, float]:
    """A VAE fitted by Chamfer alone to scenes whose gripper sits at random hands; its gripper error (metres, from
    each gripper point to the nearest decoded centre) on held-out hands."""
    torch.manual_seed(0)
    vae = GaussianVAE(config)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)

    def anchored(g: Gaussians, hands: torch.Tensor) -> torch.Tensor:
        first = scenes(torch.zeros(len(hands), 3))  # every episode starts with the hand at the origin
        return vae.follow_hand(vae.anchors(first, hand=torch.zeros(len(hands), 3) if config.hand_tokens else None),
                               hands if config.hand_tokens else None)

    for step in range(steps):
        hands = torch.rand(16, 3, generator=gen) * 0.5 - 0.25
        g = scenes(hands, seed=step)
        anchors = anchored(g, hands)
        decoded = vae.decode(vae.encode(g, anchors=anchors).latents, anchors)
        loss = chamfer_distance(decoded.means, g.means).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        hands = torch.rand(32, 3, generator=torch.Generator().manual_seed(7)) * 0.5 - 0.25
        g = scenes(hands, seed=10_000)
        anchors = anchored(g, hands)
        decoded = vae.decode(vae.encode(g, anchors=anchors).mean, anchors)
        gripper = g.means[:, 48:]
        error = torch.cdist(gripper, decoded.means).min(dim=-1).values.mean()
    return vae, float(error)


def test_hand_tokens_reconstruct_a_moving_gripper_better_than_fixed_anchors() -> None:
    _, fixed = fit(SMALL)
    _, following = fit(dataclasses.replace(SMALL, hand_tokens=2))
    assert following < 0.6 * fixed, (following, fixed)


def test_world_model_config_needs_a_transition_for_hand_tokens() -> None:
    with pytest.raises(ValueError, match="hand tokens .* needs a state\\s+transition"):
        WorldModelConfig(task="reach-v3", protocol=asdict(ProtocolConfig(width=16, height=12).resolved("reach-v3")),
                         vae=dataclasses.replace(SMALL, hand_tokens=2), state=None)


@pytest.mark.slow
def test_a_model_with_hand_tokens_trains_dreams_and_branches_from_the_real_twin(tmp_path: Path) -> None:
    config = dataclasses.replace(tiny_config(tmp_path), vae=dataclasses.replace(TINY_VAE, hand_tokens=4),
                                 dynamics_stage=StageConfig(4, 4, 1e-3))
    train(config)
    model = gwm_gym.load(config.out)
    assert model.vae.config.hand_tokens == 4

    real = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", model=model, obs_mode="latent", max_episode_steps=8)
    obs, info = real.reset(seed=5)
    twin = real.unwrapped
    hand = torch.as_tensor(info["state"][:3], dtype=torch.float32)
    torch.testing.assert_close(twin.anchors[0, -4:], hand + model.vae.hand_offsets)  # the hand tokens at the hand
    for _ in range(3):
        obs, _, _, _, info = real.step(real.action_space.sample())
    # the twin's latent observation is the frame encoded with the hand tokens at the current hand
    foreground = twin.pipeline.foreground(twin.last_frame)
    expected = twin.pipeline.latents([foreground], twin.anchors, [info["state"]])[0]
    np.testing.assert_array_equal(obs, expected.cpu().numpy())
    other = twin.pipeline.latents([foreground], twin.anchors, [info["state"] + 0.1])[0]
    assert not torch.equal(other, expected)  # the hand's place enters the encoding

    # the anchors observation: the hand tokens at the real hand in the twin, at the predicted hand in the dream
    placed = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", model=model, obs_mode=("latent", "anchors"))
    obs, info = placed.reset(seed=5)
    for _ in range(2):
        obs, _, _, _, info = placed.step(np.array([1.0, 0.5, 0.0, 0.0], np.float32))
    hand = torch.as_tensor(info["state"][:3], dtype=torch.float32)
    torch.testing.assert_close(torch.as_tensor(obs["anchors"][-4:]), hand + model.vae.hand_offsets)
    np.testing.assert_array_equal(obs["anchors"][:-4], placed.unwrapped.anchors[0, :-4].numpy())
    branched = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode=("latent", "anchors"))
    dreamed, _ = branched.reset(options={"from_real": placed.unwrapped})
    np.testing.assert_array_equal(dreamed["anchors"], obs["anchors"])
    dreamed, _, _, _, dream_info = branched.step(np.array([-1.0, 0.0, 1.0, 0.0], np.float32))
    hand = torch.as_tensor(dream_info["state"][:3], dtype=torch.float32)
    torch.testing.assert_close(torch.as_tensor(dreamed["anchors"][-4:]), hand + model.vae.hand_offsets)
    assert not np.allclose(dreamed["anchors"][-4:], obs["anchors"][-4:])

    dream = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", start="real", max_episode_steps=8)
    frame, _ = dream.reset(seed=5)
    for _ in range(3):
        frame, *_ = dream.step(dream.action_space.sample())
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0

    def make() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", model=str(config.out), obs_mode="rgb", start="bank")

    frames = step_async_dreams(make)
    assert frames.shape == (2, 64, 64, 3) and frames.std() > 0

    result = evaluate(EvaluateConfig(model=config.out, data=config.data, out=tmp_path / "eval", horizon=4, starts=(0,),
                                     report_horizons=(1, 4), state_horizons=(1, 4), progress=False))
    assert all(np.isfinite(result["per_horizon"][m]["psnr"]).all() for m in ("gwm", "gwm_memory", "vae"))
