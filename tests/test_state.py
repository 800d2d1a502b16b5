"""Tests for gwm_gym.models.state: the state head, its position errors and its training on a tiny model."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import gwm_gym
from gwm_gym.capture.metaworld import CURRENT, HAND, METAWORLD_STATE, OBJECT1_POS, OBJECT2_POS, STATE_DIM
from gwm_gym.data import open_dataset
from gwm_gym.data.scenes import build_task_scenes
from gwm_gym.models.state import StateHead, StateHeadConfig, position_errors


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"width": 0}, "width, depth and queries must be >= 1"), ({"queries": 0}, "queries must be >= 1"),
     ({"fourier_frequencies": -1}, "fourier_frequencies >= 0"), ({"state_dim": 0}, "state_dim must be >= 1")],
)
def test_state_head_config_is_validated(kwargs: dict, message: str) -> None:
    """A state head config with a non-positive size is refused (a world model checks it against its task's)."""
    with pytest.raises(ValueError, match=message):
        StateHeadConfig(token_dim=4, **{"state_dim": STATE_DIM, **kwargs})


def test_state_head_is_order_free_and_in_dataset_units() -> None:
    """Shuffling the tokens (with their anchors) leaves the prediction unchanged; a network that predicts 0 in
    normalised units returns the fitted dataset mean; mismatched shapes are refused."""
    torch.manual_seed(0)
    head = StateHead(StateHeadConfig(token_dim=4, width=16, state_dim=STATE_DIM))
    states = torch.rand(50, STATE_DIM) * 0.3 + torch.linspace(-1, 1, STATE_DIM)
    head.fit(states)
    latents, anchors = torch.randn(3, 10, 4), torch.rand(3, 10, 3)
    order = torch.randperm(10)
    torch.testing.assert_close(head(latents[:, order], anchors[:, order]), head(latents, anchors))
    torch.nn.init.zeros_(head.out[-1].weight)
    torch.nn.init.zeros_(head.out[-1].bias)
    torch.testing.assert_close(head(latents, anchors), states.mean(0).expand(3, -1))
    with pytest.raises(ValueError, match=r"need latents \[B, M, 4\] and anchors \[B, M, 3\]"):
        head(latents, anchors[:, :5])
    with pytest.raises(ValueError, match=r"states must be finite \[\.\.\., 18\]"):
        head.fit(torch.full((4, STATE_DIM), torch.nan))


def test_position_errors_are_centimetres_of_hand_and_first_object() -> None:
    """Hand and first-object position errors are Euclidean distances in cm; other parts do not count."""
    real, predicted = torch.zeros(2, STATE_DIM), torch.zeros(2, STATE_DIM)
    predicted[:, HAND] = torch.tensor([0.03, 0.04, 0.0])
    predicted[:, OBJECT1_POS.start] = 0.1
    predicted[:, OBJECT2_POS] = 5.0
    hand, obj = position_errors(predicted, real, METAWORLD_STATE)
    torch.testing.assert_close(hand, torch.full((2,), 5.0))
    torch.testing.assert_close(obj, torch.full((2,), 10.0))


def test_state_head_learns_hand_position_on_held_out_frames(tiny_model_path: Path) -> None:
    """On the tiny trained model's latents, a state head trained on the even frames of its training episodes
    predicts the hand of the held-out odd frames at least twice as well as the constant dataset mean."""
    model = gwm_gym.load(tiny_model_path)
    training = model.meta["training"]
    scenes = build_task_scenes(open_dataset(tiny_model_path.parent / "data"), "reach-v3", model.config.scenes,
                               progress=False, collected=training["config"]["episodes"])
    latents, anchors, states = [], [], []
    for episode in scenes.episodes:
        if episode.index in training["train_episodes"]:
            a = model.episode_anchors(episode.foreground)
            latents.append(model.normalizer.normalize(model.encode_frames(episode.foreground, a)))
            anchors.append(a.expand(len(latents[-1]), -1, -1))
            states.append(episode.obs[:, CURRENT])
    x, pos, s = (torch.cat(parts) for parts in (latents, anchors, states))
    held_out = torch.arange(len(x)) % 2 == 1
    torch.manual_seed(0)
    head = StateHead(model.config.state).fit(s[~held_out])
    optimizer = torch.optim.AdamW(head.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(200):
        pick = torch.randint(int((~held_out).sum()), (16,), generator=generator)
        loss = head.loss(x[~held_out][pick], pos[~held_out][pick], s[~held_out][pick])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        hand, _ = position_errors(head(x[held_out], pos[held_out]), s[held_out], model.layout)
    constant, _ = position_errors(head.mean.expand(int(held_out.sum()), -1), s[held_out], model.layout)
    assert hand.mean() < 0.5 * constant.mean(), f"hand error {hand.mean():.2f} cm vs constant {constant.mean():.2f}"
