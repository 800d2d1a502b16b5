"""Tests for gwm_gym.minari_export: collected episodes as Minari datasets, bit for bit, with the twins' spaces."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest

from gwm_gym.capture import family_of
from gwm_gym.cli import main
from gwm_gym.data import CollectConfig, ExplorationConfig, Manifest, ProtocolConfig, collect, open_dataset, save_episode
from gwm_gym.envs import env_ids
from gwm_gym.minari_export import NO_BEHAVIOUR, MinariExportConfig, export_minari

TASKS = ("reach-v3", "FetchReach-v4")


@pytest.fixture(scope="module", params=TASKS)
def dataset_root(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real two-episode dataset of the task, one expert and one random episode of 3 steps."""
    root = tmp_path_factory.mktemp("data")
    config = CollectConfig(tasks=(request.param,), episodes=2, workers=1, capture=ProtocolConfig(max_episode_steps=3),
                           exploration=ExplorationConfig(random_episode_share=0.5))
    collect(root, config, progress=False)
    return root


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A Minari datasets root in the test's directory, where ``minari.load_dataset`` looks."""
    out = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    return out


def export(root: Path, out: Path, **kw) -> minari.MinariDataset:
    """Export ``root`` as ``gwm-gym/<its task>/demos-v0`` under ``out``."""
    task = open_dataset(root).tasks[0]
    return export_minari(MinariExportConfig(dataset_id=f"gwm-gym/{task}/demos-v0", out=out, root=root, **kw))


@pytest.mark.parametrize("cameras", ["policy", "all"])
def test_episodes_match_the_source_bit_for_bit(dataset_root: Path, minari_root: Path, cameras: str) -> None:
    """Every exported episode's observations, actions, rewards, ends, infos and seed equal the source's exactly."""
    source = open_dataset(dataset_root)
    task = source.tasks[0]
    export(dataset_root, minari_root, kinds=("expert", "random"), cameras=cameras)
    loaded = minari.load_dataset(f"gwm-gym/{task}/demos-v0")
    assert loaded.total_episodes == 2 and loaded.total_steps == 6
    layout = family_of(task).state_layout(task)
    metadata = list(loaded.storage.get_episode_metadata(range(2)))
    for i, episode in enumerate(loaded.iterate_episodes()):
        src = source[i]
        assert metadata[i] == {"id": i, "seed": src.seed, "task": task, "index": src.index, "kind": src.kind,
                               "total_steps": 3}
        expected = {"rgb": src.rgb[:, 0], "state": src.obs}
        if cameras == "all":
            expected["rgb_" + source.manifest.protocol["cameras"][1]] = src.rgb[:, 1]
        if layout.goal_conditioned:
            expected.update(state=src.obs[:, : layout.goal.start], achieved_goal=src.obs[:, layout.achieved],
                            desired_goal=src.obs[:, layout.goal])
        assert episode.observations.keys() == expected.keys()
        arrays = {**{f"observations[{k}]": (episode.observations[k], v) for k, v in expected.items()},
                  "actions": (episode.actions, src.action), "rewards": (episode.rewards, src.reward),
                  "terminations": (episode.terminations, np.zeros(3, bool)),
                  "truncations": (episode.truncations, np.array([False, False, True])),
                  "infos[success]": (episode.infos["success"], np.concatenate([[False], src.success])),
                  "infos[behaviour]": (episode.infos["behaviour"],
                                       np.concatenate([[NO_BEHAVIOUR], src.behaviour]).astype(np.int8))}
        for name, (got, want) in arrays.items():
            assert got.dtype == want.dtype, name
            np.testing.assert_array_equal(got, want, err_msg=name)
    assert [r.kind for r in source.records] == ["expert", "random"]


@pytest.mark.shipped
def test_spaces_are_the_real_twins(dataset_root: Path, minari_root: Path) -> None:
    """The spaces are those of GWMReal-<family>-v0 with obs_mode=("rgb", "state"); the metadata names the twin."""
    task = open_dataset(dataset_root).tasks[0]
    export(dataset_root, minari_root)
    loaded = minari.load_dataset(f"gwm-gym/{task}/demos-v0")
    twin = gym.make(env_ids(task)[1], task=task, obs_mode=("rgb", "state")).unwrapped
    assert loaded.observation_space == twin.observation_space
    assert loaded.action_space == twin.action_space
    twin.close()
    metadata = loaded.storage.metadata
    assert metadata["jpeg_encoding"] is False and metadata["minari_version"] == minari.__version__
    assert metadata["gwm_gym"]["twin"] == [env_ids(task)[1]]
    assert metadata["gwm_gym"]["protocol"] == open_dataset(dataset_root).manifest.protocol
    assert f"gwm-gym/{task}/demos-v0" in minari.list_local_datasets()
    assert json.loads((minari_root / "gwm-gym" / task / "namespace_metadata.json").read_text()) == {}


def test_kinds_select_the_episodes(dataset_root: Path, minari_root: Path) -> None:
    """The default exports the expert episodes only; kinds=("random",) the random one only."""
    experts = export(dataset_root, minari_root)
    assert experts.total_episodes == 1
    randoms = export(dataset_root, minari_root, kinds=("random",), overwrite=True)
    assert randoms.total_episodes == 1
    np.testing.assert_array_equal(randoms[0].actions, open_dataset(dataset_root)[1].action)


def test_refuses_an_existing_id_and_overwrite_replaces_it(dataset_root: Path, minari_root: Path) -> None:
    """An id already under --out is refused without overwrite, and replaced whole with it."""
    task = open_dataset(dataset_root).tasks[0]
    export(dataset_root, minari_root)
    with pytest.raises(ValueError, match=f"'gwm-gym/{task}/demos-v0' is already at .*overwrite=True"):
        export(dataset_root, minari_root, kinds=("expert", "random"))
    export(dataset_root, minari_root, kinds=("expert", "random"), overwrite=True)
    assert minari.load_dataset(f"gwm-gym/{task}/demos-v0").total_episodes == 2
    assert sorted(p.name for p in (minari_root / "gwm-gym" / task).iterdir()) == ["demos-v0", "namespace_metadata.json"]


def test_a_failed_export_leaves_nothing(dataset_root: Path, minari_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An export that fails midway leaves neither a dataset nor its temporary directory."""
    import gwm_gym.minari_export

    def fail(path: Path) -> None:
        raise OSError(f"cannot read {path}")

    monkeypatch.setattr(gwm_gym.minari_export, "load_episode", fail)
    with pytest.raises(OSError, match="cannot read"):
        export(dataset_root, minari_root, kinds=("expert", "random"))
    task = open_dataset(dataset_root).tasks[0]
    assert list((minari_root / "gwm-gym" / task).iterdir()) == []


def test_refuses_bad_selections_and_ids(dataset_root: Path, minari_root: Path, tmp_path: Path) -> None:
    """Missing or unknown tasks, unlike spaces, empty selections, damaged episodes, bad ids and kinds are refused."""
    source = open_dataset(dataset_root)
    task = source.tasks[0]
    with pytest.raises(ValueError, match=r"no episodes of task\(s\) \['push-v3'\]"):
        export(dataset_root, minari_root, tasks=("push-v3",))
    with pytest.raises(ValueError, match=r"is of kind \['agent'\]; it holds \{'expert': 1, 'random': 1, 'agent': 0\}"):
        export(dataset_root, minari_root, kinds=("agent",))
    with pytest.raises(ValueError, match="must be .namespace/.name-v<version>"):
        MinariExportConfig(dataset_id="gwm-gym/demos", out=minari_root, root=dataset_root)
    with pytest.raises(ValueError, match="kinds must be distinct kinds from"):
        MinariExportConfig(dataset_id="demos-v0", out=minari_root, root=dataset_root, kinds=("experts",))

    manifest = source.manifest
    renamed = tmp_path / "renamed"
    record = save_episode(renamed, dataclasses.replace(source[0], task="reach-v9"))
    Manifest(manifest.protocol, manifest.exploration, manifest.versions, [record]).write(renamed)
    with pytest.raises(ValueError, match=r"holds task\(s\) \['reach-v9'\] that this gwm_gym does not know"):
        export(renamed, minari_root)

    if task == "FetchReach-v4":  # FetchPush-v4's state has an object, so more dims; MetaWorld's tasks share 39
        mixed = tmp_path / "mixed"
        pushed = dataclasses.replace(source[0], task="FetchPush-v4")
        records = [save_episode(mixed, source[0]), save_episode(mixed, pushed)]
        Manifest(manifest.protocol, manifest.exploration, manifest.versions, records).write(mixed)
        with pytest.raises(ValueError, match=r"the tasks \['FetchPush-v4', 'FetchReach-v4'\] have different spaces"):
            export(mixed, minari_root)

    damaged = tmp_path / "damaged"
    record = save_episode(damaged, source[0])
    Manifest(manifest.protocol, manifest.exploration, manifest.versions, [record]).write(damaged)
    (damaged / record.file).write_bytes((damaged / record.file).read_bytes()[:-100])
    with pytest.raises(ValueError, match=f"1 selected episode.s. are damaged, e.g. {record.file}: truncated"):
        export(damaged, minari_root)
    assert not (minari_root / "gwm-gym" / task).exists()


def test_cli_exports(dataset_root: Path, minari_root: Path, capsys: pytest.CaptureFixture) -> None:
    """``gwm-gym export-minari`` writes the dataset and says how to open it."""
    task = open_dataset(dataset_root).tasks[0]
    main(["export-minari", "--root", str(dataset_root), "--dataset-id", f"gwm-gym/{task}/expert-v0",
          "--out", str(minari_root), "--kinds", "expert", "random", "--author", "A. Tester"])
    out = capsys.readouterr().out
    assert f"wrote 2 episodes (6 steps) to {minari_root / 'gwm-gym' / task / 'expert-v0'}" in out
    assert f"MINARI_DATASETS_PATH={minari_root}" in out
    loaded = minari.load_dataset(f"gwm-gym/{task}/expert-v0")
    assert loaded.total_episodes == 2 and loaded.storage.metadata["author"] == {"A. Tester"}
