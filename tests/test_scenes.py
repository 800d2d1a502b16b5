"""Tests for gwm_gym.data.scenes: per-frame foregrounds, the merged static backdrop and its background image."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from gwm_gym.data import Behaviour, CollectConfig, ProtocolConfig, collect, load_episode, open_dataset
from gwm_gym.data.dataset import append_agent_episode
from gwm_gym.data.episode import AGENT_INDEX_START
from gwm_gym.data.scenes import SceneConfig, build_task_scenes, merge_backdrops
from gwm_gym.metrics import psnr
from gwm_gym.render import rasterize
from gwm_gym.splats import Gaussians


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scenes")
    collect(root, CollectConfig(tasks=("reach-v3",), episodes=2, capture=ProtocolConfig(max_episode_steps=8)), False)
    return root


def test_merge_backdrops_keeps_one_per_voxel() -> None:
    """Gaussians falling in one voxel merge to the first of them; distinct voxels all survive."""
    means = torch.tensor([[[0.001, 0.001, 0.001], [0.002, 0.003, 0.001], [0.5, 0.5, 0.5]]])
    g = Gaussians(means, torch.full((1, 3, 3), 0.01), torch.tensor([1.0, 0, 0, 0]).expand(1, 3, 4),
                  torch.full((1, 3), 0.9), torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]]))
    merged = merge_backdrops([g, g], voxel=0.004)
    assert merged.num_splats == 2
    torch.testing.assert_close(merged.colors[0], torch.tensor([[1.0, 0, 0], [0, 0, 1.0]]))


def test_task_scenes_reproduce_the_frames(dataset_root: Path) -> None:
    """Fixed-size foregrounds rendered over the background image give back the real frames (> 30 dB)."""
    scenes = build_task_scenes(open_dataset(dataset_root), "reach-v3", SceneConfig(num_gaussians=2048), False)
    assert [e.index for e in scenes.episodes] == [0, 1]
    episode = scenes.episodes[1]
    assert episode.foreground.shape == (9, 2048, 14) and episode.rgb.shape == (9, 2, 64, 64, 3)
    assert episode.action.shape == (8, 4) and scenes.background.shape == (2, 64, 64, 3)
    for t in (0, 8):
        fg = Gaussians.unpack(episode.foreground[t : t + 1])
        out = rasterize(fg, scenes.camera, scenes.background[None], SceneConfig().render)
        values = psnr(out.rgb[0].clamp(0, 1), episode.rgb[t].float() / 255)
        assert (values > 30).all(), values


def test_unknown_task_lists_the_dataset_tasks(dataset_root: Path) -> None:
    """Asking for a task the dataset lacks names the tasks it holds."""
    with pytest.raises(ValueError, match=r"no episode of 'push-v3'; it holds \['reach-v3'\]"):
        build_task_scenes(open_dataset(dataset_root), "push-v3", progress=False)


def test_task_scenes_use_collected_and_agent_episodes(dataset_root: Path, tmp_path: Path) -> None:
    """``collected=n`` keeps collected episodes 0 .. n - 1 and adds every agent episode after them."""
    root = tmp_path / "data"
    shutil.copytree(dataset_root, root)
    dataset = open_dataset(root)
    source = load_episode(dataset.path(1))
    agent = dataclasses.replace(source, kind="agent", index=AGENT_INDEX_START,
                                behaviour=np.full(source.num_steps, Behaviour.AGENT, np.int8))
    append_agent_episode(root, "reach-v3", lambda index: dataclasses.replace(agent, index=index),
                         dataset.manifest.protocol, dataset.manifest.versions)
    scenes = build_task_scenes(open_dataset(root), "reach-v3", SceneConfig(num_gaussians=64), False, collected=1)
    assert [e.index for e in scenes.episodes] == [0, AGENT_INDEX_START]
    assert torch.equal(scenes.episodes[1].rgb, torch.from_numpy(source.rgb))
