"""Tests for gwm_gym.models.features, the MomentObservation wrapper and the SB3 extractor over them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

import gwm_gym
from gwm_gym.agents.extractors import GWMFeaturesExtractor
from gwm_gym.envs import DREAM_ID, REAL_ID
from gwm_gym.envs.moments import Moments
from gwm_gym.models.features import GWMFeatures
from gwm_gym.models.guidance import GuidanceConfig
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.wrappers.moment import MomentObservation, moment_space


@pytest.fixture(scope="module")
def model_path(tiny_model_path: Path) -> str:
    """The shared tiny reach-v3 checkpoint (xyz RoPE, a state transition: its DiT reads anchors and states)."""
    return str(tiny_model_path)


def twin_moments(model_path: str, steps: tuple[int, ...] = (0, 3)) -> tuple[Moments, GaussianWorldModel]:
    """A real twin's moments after each count of ``steps`` random actions (one episode, seed 0), and its model."""
    env = gym.make(REAL_ID, model=model_path, obs_mode="rgb")
    env.reset(seed=0)
    rng, twins = np.random.default_rng(0), []
    for t in range(max(steps) + 1):
        if t in steps:
            twins.append(Moments.of_twins([env.unwrapped]))
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    fields = ("context", "anchors", "past_actions", "obs", "previous_reward")
    moments = Moments(**{f: torch.cat([getattr(m, f) for m in twins]) for f in fields})
    return moments, env.unwrapped.model


def inputs(moments: Moments) -> tuple[torch.Tensor, ...]:
    return moments.context, moments.anchors, moments.past_actions, moments.obs


def dit_weights(model: GaussianWorldModel) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.denoiser.network.state_dict().items()}


def test_tokens_are_the_dreams_first_denoising_step(model_path: str) -> None:
    """With the dream's generators, the tokens are the DiT's output-normed hidden tokens at the first network call of
    the dream's own step (same noise, same conditioning on anchors, actions and transition states)."""
    moments, model = twin_moments(model_path)
    action = torch.tensor([[0.5, -0.2, 0.1, 0.0], [-1.0, 0.3, 0.0, 1.0]])
    got = GWMFeatures(model).tokens(*inputs(moments), action, [torch.Generator().manual_seed(s) for s in (1, 2)])
    seen: list[torch.Tensor] = []
    hook = model.denoiser.network.out_norm.register_forward_hook(lambda module, i, out: seen.append(out))
    with torch.no_grad():
        model.dream_step(moments.context, torch.cat([moments.past_actions, action[:, None]], dim=1), moments.anchors,
                         [torch.Generator().manual_seed(s) for s in (1, 2)], moments.obs,
                         replace(model.config.edm, num_steps=1), guidance=GuidanceConfig())
    hook.remove()
    assert len(seen) == 1
    torch.testing.assert_close(got, seen[0], rtol=0, atol=0)
    assert got.shape == (2, model.config.dit.num_tokens, model.config.dit.width)


@pytest.mark.parametrize("pool, width_factor", [("max_mean", 2), ("mean", 1), ("max", 1)])
def test_pooled_features_have_the_documented_shape(model_path: str, pool: str, width_factor: int) -> None:
    """The feature is [B, F] with F = 2 W for max_mean (the max, then the mean, over tokens) and W otherwise."""
    moments, model = twin_moments(model_path)
    features = GWMFeatures(model, pool=pool)
    pooled, tokens = features(*inputs(moments)), features.tokens(*inputs(moments))
    W = model.config.dit.width
    assert features.features_dim == width_factor * W and pooled.shape == (2, width_factor * W)
    expected = {"max_mean": torch.cat([tokens.amax(1), tokens.mean(1)], -1), "mean": tokens.mean(1),
                "max": tokens.amax(1)}[pool]
    torch.testing.assert_close(pooled, expected)


def test_features_are_deterministic_and_differ_between_frames(model_path: str) -> None:
    """Zero noise gives the same features for the same frames twice, different ones for frames 0 and 3, and other
    ones at another noise level."""
    moments, model = twin_moments(model_path)
    features = GWMFeatures(model)
    first, again = features(*inputs(moments)), features(*inputs(moments))
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert (first[0] - first[1]).abs().max() > 1e-3
    assert not torch.equal(GWMFeatures(model, sigma=0.5)(*inputs(moments)), first)  # a barely trained adaLN: small


def test_frozen_features_take_no_gradient_and_fine_tuned_train_the_dit_alone(model_path: str) -> None:
    """Frozen: eval mode whatever train() says and no graph; fine-tuned: the DiT follows train() and gets
    gradients, the state transition none."""
    moments, model = twin_moments(model_path)
    frozen = GWMFeatures(model, frozen=True).train()
    assert not model.denoiser.network.training and not frozen(*inputs(moments)).requires_grad
    tuned = GWMFeatures(gwm_gym.load(model_path), frozen=False).train()
    network = tuned.model.denoiser.network
    assert network.training and not tuned.model.transition.training
    tuned(*inputs(moments)).square().sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in network.parameters())
    assert all(p.grad is None for p in tuned.model.transition.parameters())
    assert not tuned.eval().model.denoiser.network.training


@pytest.mark.parametrize("kwargs, message", [({"pool": "sum"}, "pool must be one of"),
                                             ({"sigma": 0.0}, "sigma must be > 0"),
                                             ({"task": "push-v3"}, "not on 'push-v3'")])
def test_features_refuse_bad_settings(model_path: str, kwargs: dict, message: str) -> None:
    """An unknown pool, a non-positive sigma or a task the model does not cover is refused by name."""
    with pytest.raises(ValueError, match=message):
        GWMFeatures(gwm_gym.load(model_path), **kwargs)


def test_features_need_the_state_of_a_state_conditioned_model(model_path: str) -> None:
    """A model with a state transition is given no obs: a ValueError says to pass it."""
    moments, model = twin_moments(model_path)
    with pytest.raises(ValueError, match="pass obs"):
        GWMFeatures(model)(moments.context, moments.anchors, moments.past_actions)


@pytest.mark.parametrize("obs_mode", ["rgb", "latent"])
def test_moment_observation_is_the_twins_branch_moment(model_path: str, obs_mode: str) -> None:
    """The wrapped twin's observation lies in its space and holds the twin's context, anchors, past actions and
    state, whatever the twin's own obs_mode."""
    env = MomentObservation(gym.make(REAL_ID, model=model_path, obs_mode=obs_mode))
    assert env.observation_space == moment_space(env.unwrapped.model)
    env.reset(seed=0)
    obs, *_ = env.step(np.full(4, 0.5, np.float32))
    twin = env.unwrapped
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs["context"], twin.context_latents()[0].numpy())
    np.testing.assert_array_equal(obs["anchors"], twin.anchors[0].numpy())
    np.testing.assert_array_equal(obs["past_actions"], twin.past_actions()[0].numpy())
    np.testing.assert_array_equal(obs["obs"], twin.last_state)


@pytest.mark.parametrize("make", [lambda p: gym.make(DREAM_ID, model=p, obs_mode="latent", start="bank"),
                                  lambda p: gym.make(REAL_ID, model=p, obs_mode="state", capture=False)])
def test_moment_observation_refuses_what_has_no_real_frames(model_path: str, make) -> None:
    """A dream env or a twin without capture is refused with a ValueError."""
    with pytest.raises(ValueError, match="MomentObservation needs a real twin"):
        MomentObservation(make(model_path))


def test_extractor_refuses_another_space(model_path: str) -> None:
    """The extractor over the twin's plain rgb space is refused, naming the moment space it needs."""
    space = gym.make(REAL_ID, model=model_path, obs_mode="rgb").observation_space
    with pytest.raises(ValueError, match="needs the MomentObservation space"):
        GWMFeaturesExtractor(space, model=model_path)


@pytest.mark.parametrize("algo", [SAC, PPO])
@pytest.mark.parametrize("frozen", [True, False])
@pytest.mark.slow
def test_extractor_learns_in_sb3_on_the_real_twins_rgb(model_path: str, algo: type, frozen: bool) -> None:
    """SAC and PPO learn a few steps on the wrapped rgb twin with the extractor; a frozen DiT is unchanged after
    learning (PPO's orthogonal re-initialisation of its extractor included), a fine-tuned one moved; the features are
    [B, F] and differ between frames."""
    env = MomentObservation(gym.make(REAL_ID, model=model_path, obs_mode="rgb"))
    settings = {"learning_starts": 4, "batch_size": 4, "buffer_size": 64} if algo is SAC else {
        "n_steps": 8, "batch_size": 4, "n_epochs": 1}
    agent = algo("MultiInputPolicy", env, seed=0, policy_kwargs={
        "features_extractor_class": GWMFeaturesExtractor,
        "features_extractor_kwargs": {"model": model_path, "frozen": frozen}}, **settings)
    extractor = agent.policy.actor.features_extractor if algo is SAC else agent.policy.features_extractor
    checkpoint = dit_weights(gwm_gym.load(model_path))

    def moved() -> float:
        now = dit_weights(extractor.features.model)
        return max((now[k] - v).abs().max().item() for k, v in checkpoint.items())

    assert moved() == 0  # SB3's initialisation left the pretrained DiT as it was
    agent.learn(12)
    assert (moved() == 0) if frozen else (moved() > 0)

    first, _ = env.reset(seed=1)
    later, *_ = env.step(np.ones(4, np.float32))
    batch = {k: np.stack([first[k], later[k]]) for k in first}
    with torch.no_grad():
        features = agent.policy.extract_features(agent.policy.obs_to_tensor(batch)[0], extractor)
    assert features.shape == (2, extractor.features_dim) == (2, 2 * gwm_gym.load(model_path).config.dit.width)
    assert (features[0] - features[1]).abs().max() > 1e-3
