"""Tests for checkpoints from the Hugging Face Hub, offline: a hub id resolves through a local cache laid out as
huggingface_hub lays it out, to the same model as its directory."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest
import torch
from conftest import COMMIT, cached_repo

import gwm_gym
from gwm_gym.hub import hub_reference


def test_hub_ids_are_told_from_names_and_paths() -> None:
    assert hub_reference("org/name") == ("org/name", None)
    assert hub_reference(f"org/gwm-reach_v3.1@{COMMIT}") == ("org/gwm-reach_v3.1", COMMIT)
    assert hub_reference("reach-v3") is None and hub_reference("runs/models/reach-v3") is None


@pytest.mark.slow
def test_a_hub_id_loads_from_the_cache_as_its_directory(tiny_model_path: Path, offline_cache: Path) -> None:
    """``org/name`` (its default branch) and ``org/name@commit`` load the cached snapshot, the same weights as the
    checkpoint directory; the dream env takes the id as model=."""
    cached_repo(offline_cache, "org/tiny-reach", tiny_model_path)
    reference = gwm_gym.load(tiny_model_path).state_dict()
    for name in ("org/tiny-reach", f"org/tiny-reach@{COMMIT}"):
        weights = gwm_gym.load(name).state_dict()
        assert weights.keys() == reference.keys() and all(torch.equal(weights[k], reference[k]) for k in reference)
    env = gym.make("GWMDream-MetaWorld-v0", model="org/tiny-reach", obs_mode="latent")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()


def test_missing_hub_ids_and_revisions_are_named(tiny_model_path: Path, offline_cache: Path) -> None:
    cached_repo(offline_cache, "org/tiny-reach", tiny_model_path)
    with pytest.raises(FileNotFoundError, match=r"no checkpoint 'org/other'.*hub checkpoint 'org/other' is neither "
                                                 r"in the local cache"):
        gwm_gym.load("org/other")
    with pytest.raises(FileNotFoundError, match="hub checkpoint 'org/tiny-reach@v2' is neither in the local cache"):
        gwm_gym.load("org/tiny-reach@v2")


def test_a_hub_snapshot_is_checked_like_a_directory(tiny_model_path: Path, offline_cache: Path) -> None:
    """A cached snapshot whose weights were altered is refused by their checksum, as a local checkpoint is."""
    snapshot = cached_repo(offline_cache, "org/tiny-reach", tiny_model_path)
    data = bytearray((snapshot / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (snapshot / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"does not match its config \(changed or corrupted\)"):
        gwm_gym.load("org/tiny-reach")
