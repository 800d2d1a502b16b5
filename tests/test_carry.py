"""Carried hand splats: the start frame's Gaussians around the hand, drawn where the dream's hand goes."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import step_async_dreams, tiny_config

import gwm_gym
from gwm_gym.data.collection import ProtocolConfig
from gwm_gym.envs.moments import Moments
from gwm_gym.evaluate import EvaluateConfig, evaluate
from gwm_gym.models.carry import CARRIED, hand_splats, place
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.splats import Gaussians
from gwm_gym.train import train


def cloud(n: int = 40, seed: int = 0) -> torch.Tensor:
    """``[1, n, 14]`` packed Gaussians spread over a 40 cm cube, every third one invalid (opacity 0)."""
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(1, n, 3, generator=gen) * 0.4 - 0.2
    opacities = torch.where(torch.arange(n) % 3 == 0, 0.0, 0.8)[None]
    g = Gaussians(means=means, scales=torch.full((1, n, 3), 0.01), quats=torch.tensor([1.0, 0, 0, 0]).expand(1, n, 4),
                  opacities=opacities, colors=torch.rand(1, n, 3, generator=gen))
    return g.pack()


def test_hand_splats_keep_the_valid_gaussians_within_the_radius_nearest_first_relative_to_the_hand() -> None:
    packed, hand = cloud(), torch.tensor([[0.05, -0.02, 0.01]])
    carried = hand_splats(packed, hand, radius=0.12, count=CARRIED)
    assert carried.shape == (1, CARRIED, 14)
    distance = (packed[0, :, :3] - hand[0]).norm(dim=-1)
    wanted = ((distance < 0.12) & (packed[0, :, 10] > 0)).nonzero()[:, 0]
    wanted = wanted[distance[wanted].argsort()]
    kept = carried[0, :, 10] > 0
    assert 0 < len(wanted) < packed.shape[1] and int(kept.sum()) == len(wanted)
    assert kept[: len(wanted)].all()  # the carried ones first, then opacity-0 rows that draw nothing
    torch.testing.assert_close(carried[0, : len(wanted), :3], packed[0, wanted, :3] - hand[0])
    torch.testing.assert_close(carried[0, : len(wanted), 3:], packed[0, wanted, 3:])
    # drawn at a moved hand: the same Gaussians, shifted by the hand's displacement
    moved = place(carried, hand + torch.tensor([[0.1, 0.0, -0.05]]))
    torch.testing.assert_close(moved.means[0, : len(wanted)], packed[0, wanted, :3] + torch.tensor([0.1, 0.0, -0.05]))
    # only the nearest ``count`` when more lie within the radius
    few = hand_splats(packed, hand, radius=0.12, count=3)
    torch.testing.assert_close(few[0], carried[0, :3])


def test_hand_splats_refuse_bad_shapes_and_radii() -> None:
    with pytest.raises(ValueError, match=r"need foreground \[B, N, 14\] and hand \[B, 3\]"):
        hand_splats(cloud(), torch.zeros(2, 3), 0.1)
    with pytest.raises(ValueError, match="radius must be > 0"):
        hand_splats(cloud(), torch.zeros(1, 3), 0.0)


def test_world_model_config_refuses_carrying_without_a_transition_or_with_a_negative_radius() -> None:
    protocol = asdict(ProtocolConfig(width=16, height=12).resolved("reach-v3"))
    with pytest.raises(ValueError, match="carry_hand must be >= 0 metres and needs a state transition"):
        WorldModelConfig(task="reach-v3", protocol=protocol, state=None, carry_hand=0.1)
    with pytest.raises(ValueError, match="carry_hand must be >= 0"):
        WorldModelConfig(task="reach-v3", protocol=protocol, carry_hand=-0.1)


@pytest.fixture(scope="module")
def carrying_model(tiny_model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny reach-v3 model trained with ``carry_hand`` on the tiny model's data."""
    out = tmp_path_factory.mktemp("carrying") / "model"
    train(replace(tiny_config(tiny_model_path.parent), out=out, carry_hand=0.15))
    return out


def test_a_carrying_model_keeps_each_bank_start_s_splats_and_dreams_them_at_its_hand(carrying_model: Path) -> None:
    model = gwm_gym.load(carrying_model)
    assert model.config.carry_hand == 0.15
    bank = model.bank_carried
    assert bank.shape == (model.bank_latents.shape[0], CARRIED, 14)
    valid = bank[..., 10] > 0
    assert valid.any(dim=1).all()  # every start carries something: the gripper is near its hand
    assert (bank[..., :3].norm(dim=-1)[valid] < 0.15).all()

    dream = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", start="bank", max_episode_steps=8)
    dream.reset(seed=3)
    for _ in range(3):
        dream.step(dream.action_space.sample())
    batch = dream.unwrapped._batch
    scene = batch._decode(slice(None))
    hand = batch.obs[:, model.layout.hand].float()
    torch.testing.assert_close(scene.means[:, -CARRIED:], batch.carried[..., :3] + hand[:, None])
    assert batch._decode(slice(None), carry=False).num_splats == scene.num_splats - CARRIED  # not in splat obs

    moments = Moments.of_bank(model, [0])
    moments.carried = None
    with pytest.raises(ValueError, match=r"moments need carried \[1, 256, 14\]: these dreams carry"):
        moments.check(model, True, 1)
    moments.check(model, False, 1)  # a state dream draws nothing and needs none


def test_a_dream_branched_from_the_real_twin_carries_the_twin_s_current_splats(carrying_model: Path) -> None:
    model = gwm_gym.load(carrying_model)
    real = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", model=model, obs_mode="state", max_episode_steps=8)
    real.reset(seed=5)
    for _ in range(2):
        real.step(real.action_space.sample())
    twin = real.unwrapped
    carried = twin.carried_splats()
    foreground = twin.pipeline.foreground(twin.last_frame).pack()
    state = torch.as_tensor(twin.last_state, dtype=torch.float32)[None]
    torch.testing.assert_close(carried, hand_splats(foreground, state[:, :3], 0.15))
    moments = Moments.of_twins([twin])
    torch.testing.assert_close(moments.carried, carried)


def test_evaluate_scores_the_dream_with_and_without_carried_splats(tiny_model_path: Path, tmp_path: Path) -> None:
    config = EvaluateConfig(model=tiny_model_path, data=tiny_model_path.parent / "data", horizon=4, starts=(0,),
                            report_horizons=(1, 4), state_horizons=(1, 4), progress=False, out=tmp_path / "off")
    off = evaluate(config)
    on = evaluate(dataclasses.replace(config, carry_hand=0.15, out=tmp_path / "on"))
    assert off["carry_hand"] == 0.0 and on["carry_hand"] == 0.15
    assert on["per_horizon"]["copy_last"]["psnr"] == off["per_horizon"]["copy_last"]["psnr"]
    for method in ("gwm", "vae"):  # the carried gripper changes what the dream and the decoder draw
        assert not np.allclose(on["per_horizon"][method]["psnr"], off["per_horizon"][method]["psnr"])
    assert on["chamfer_m"] == off["chamfer_m"]  # Chamfer scores the decoded scene alone
    card = (tmp_path / "on" / "MODEL_CARD.md").read_text()
    assert "the hand's Gaussians carried within 0.15 m)" in card
    assert "carried" not in (tmp_path / "off" / "MODEL_CARD.md").read_text()


def test_a_shipped_style_model_carries_in_real_started_dreams_when_asked(tiny_model_path: Path) -> None:
    model = gwm_gym.load(tiny_model_path)  # trained without carrying: its bank keeps no carried Gaussians
    assert model.config.carry_hand == 0
    real = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", model=model, obs_mode="state", max_episode_steps=8)
    real.reset(seed=2)
    dream = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", carry_hand=0.15, max_episode_steps=8)
    dream.reset(seed=1, options={"from_real": real})
    batch = dream.unwrapped._batch
    torch.testing.assert_close(batch.carried, real.unwrapped.carried_splats(0.15))
    frame_carried, *_ = dream.step(np.zeros(4, np.float32))
    plain = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", max_episode_steps=8)
    plain.reset(seed=1, options={"from_real": real})
    assert plain.unwrapped._batch.carried is None
    frame_plain, *_ = plain.step(np.zeros(4, np.float32))
    assert not np.array_equal(frame_carried, frame_plain)  # the carried gripper is drawn

    vector = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=2, model=model, obs_mode="rgb", carry_hand=0.15)
    frames, _ = vector.reset(seed=0)  # start="real": a hidden twin gives each env its carried Gaussians
    assert (vector.unwrapped._batch.carried[..., 10] > 0).any(dim=1).all()
    vector.close()

    banked = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", start="bank", carry_hand=0.15)
    with pytest.raises(ValueError, match=r"bank keeps no carried Gaussians, not of 0.15 m: start these dreams from"):
        banked.reset(seed=0)
    with pytest.raises(ValueError, match="carry_hand must be >= 0 metres"):
        gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="rgb", carry_hand=-1.0)


@pytest.mark.slow
def test_carrying_dreams_run_in_async_vector_env_workers(carrying_model: Path, tiny_model_path: Path) -> None:
    def banked() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", model=str(carrying_model), obs_mode="rgb", start="bank")

    def real_started() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", model=str(tiny_model_path), obs_mode="rgb", carry_hand=0.15)

    for make in (banked, real_started):
        frames = step_async_dreams(make)
        assert frames.shape == (2, 64, 64, 3) and frames.std() > 0


@pytest.mark.slow
def test_mbpo_on_a_carrying_model_runs_on_latents_and_refuses_drawn_frames(carrying_model: Path,
                                                                           tmp_path: Path) -> None:
    """The loop's real episodes keep latents and images, not the hand's Gaussians: on latents the dreams run
    without carrying them (which changes no latent, state or reward); rgb and splat loops are refused by name."""
    from gwm_gym.agents.mbpo import MBPOConfig, run_mbpo
    from gwm_gym.agents.sac_config import SACConfig
    from gwm_gym.finetune import UpdateConfig

    def loop(obs_mode: str, out: Path) -> MBPOConfig:
        return MBPOConfig(task="reach-v3", model=str(carrying_model), obs_mode=obs_mode, total_steps=16,
                          seed_steps=8, rollouts=2, rollout_horizon=2, eval_every=16, eval_episodes=1, out=out,
                          cut_margin=1e3,
                          progress=False, model_update=UpdateConfig(batch=4, horizon=2, window=4, dynamics_batch=2),
                          sac=SACConfig(batch_size=8, features_dim=8))

    report = run_mbpo(loop("latent", tmp_path / "latent"))
    assert report["rows"][-1]["imagined"] == 2 * 2  # one episode ended after the seed steps, 2 rollouts x 2 steps
    for obs_mode in ("rgb", "splat"):
        with pytest.raises(ValueError, match=r"carried \(carry_hand 0.15\), which the loop's real episodes do not "
                                             rf"record.*\['{obs_mode}'\]"):
            run_mbpo(loop(obs_mode, tmp_path / obs_mode))
