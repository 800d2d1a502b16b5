"""Tests for gwm_gym.data: episode format, manifest, collection (resume, append), windows and exploration."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from gwm_gym.camera import Camera
from gwm_gym.data import (
    Behaviour,
    CollectConfig,
    Episode,
    ExplorationConfig,
    Manifest,
    ProtocolConfig,
    SequenceDataset,
    collect,
    episode_split,
    load_episode,
    open_dataset,
    plan_behaviour,
    save_episode,
    verify_dataset,
)
from gwm_gym.data.collection import package_versions
from gwm_gym.data.dataset import LOCK_NAME, MANIFEST_NAME, QUARANTINE_DIR, append_agent_episode
from gwm_gym.data.episode import AGENT_INDEX_START, episode_path, write_arrays


def synthetic_episode(task: str, index: int, steps: int, seed: int = 0, kind: str = "expert") -> Episode:
    """A random but well-formed episode of two 8x6 views."""
    rng = np.random.default_rng([seed, index])
    F, C, H, W = steps + 1, 2, 6, 8
    camera = Camera.look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.0], 45.0, W, H)
    camera = Camera(camera.K.repeat(C, 1, 1), camera.world_to_cam.repeat(C, 1, 1), W, H)
    return Episode(
        task=task,
        index=index,
        seed=int(rng.integers(2**31)),
        kind=kind,
        layout=rng.normal(size=6),
        camera=camera,
        rgb=rng.integers(0, 256, size=(F, C, H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 113.0, size=(F, C, H, W)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(steps, 4)).astype(np.float32),
        reward=rng.normal(size=steps).astype(np.float32),
        success=rng.random(steps) < 0.3,
        obs=rng.normal(size=(F, 39)),
        behaviour=np.where(kind == "agent", Behaviour.AGENT, rng.integers(0, 3, size=steps)).astype(np.int8),
        state={"qpos": rng.normal(size=(F, 9)), "step": np.arange(F)},
    )


def synthetic_dataset(root: Path, tasks: tuple[str, ...], episodes: int, steps: int) -> list[Episode]:
    """Write synthetic episodes and their manifest under ``root``."""
    written = [synthetic_episode(t, i, steps) for t in tasks for i in range(episodes)]
    records = [save_episode(root, e) for e in written]
    Manifest({"width": 8}, {"seed": 0}, {"numpy": np.__version__}, records).write(root)
    return written


def assert_episodes_equal(a: Episode, b: Episode) -> None:
    for name in ("rgb", "depth", "action", "reward", "success", "obs", "behaviour", "layout"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.state.keys() == b.state.keys()
    for key in a.state:
        np.testing.assert_array_equal(a.state[key], b.state[key], err_msg=key)
    assert a.camera.to_dict() == b.camera.to_dict()
    assert (a.task, a.index, a.seed, a.kind) == (b.task, b.index, b.seed, b.kind)


def file_digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*.npz")}


def append_synthetic_agent_episodes(root: str, protocol: dict, versions: dict, writer: int, count: int) -> None:
    """Append ``count`` synthetic agent episodes of reach-v3, with seeds ``100 * writer + k`` (a writer process)."""
    for k in range(count):
        append_agent_episode(
            root,
            "reach-v3",
            lambda index, k=k: dataclasses.replace(
                synthetic_episode("reach-v3", index, 3, kind="agent"), seed=100 * writer + k
            ),
            protocol,
            versions,
        )


def damage_episode(root: Path, file: str, damage: str) -> None:
    """Make a listed episode file ``"missing"``, ``"truncated"`` (its first half), ``"altered"`` (a valid file with
    another first reward) or ``"unchecked"`` (its manifest entry loses its sha256, as manifests before checksums)."""
    path = root / file
    if damage == "missing":
        path.unlink()
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "altered":
        episode = load_episode(path)
        episode.reward[0] += 1.0
        write_arrays(path, episode.to_arrays())
    else:
        stored = json.loads((root / MANIFEST_NAME).read_text())
        del next(e for e in stored["episodes"] if e["file"] == file)["sha256"]
        (root / MANIFEST_NAME).write_text(json.dumps(stored))


def tree_state(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime in ns) of ``root`` and of every file and directory under it."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in [root, *root.rglob("*")]}


def rewrite_member(path: Path, name: str, data: bytes) -> None:
    """Replace one member of a zip file by ``data``, keeping the zip itself valid."""
    with zipfile.ZipFile(path) as zf:
        members = {info.filename: zf.read(info) for info in zf.infolist()}
    members[name] = data
    with zipfile.ZipFile(path, "w") as zf:
        for member, content in members.items():
            zf.writestr(member, content)


# ---------------------------------------------------------------- format


@pytest.mark.parametrize("steps", [1, 7])
def test_episode_round_trip(tmp_path: Path, steps: int) -> None:
    """save_episode then load_episode gives back every array, the camera and the metadata exactly."""
    episode = synthetic_episode("reach-v3", 3, steps)
    record = save_episode(tmp_path, episode)
    assert record.file == "episodes/reach-v3/000003.npz"
    assert record.off_expert_steps == int((episode.behaviour != 0).sum())
    assert_episodes_equal(load_episode(tmp_path / record.file), episode)
    assert not list(tmp_path.rglob("*.tmp"))


def test_episode_files_are_byte_reproducible(tmp_path: Path) -> None:
    """Writing the same episode twice gives identical bytes (no zip timestamps)."""
    episode = synthetic_episode("reach-v3", 0, 4)
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    write_arrays(a, episode.to_arrays())
    os.utime(tmp_path, (0, 0))
    write_arrays(b, episode.to_arrays())
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize(
    "field_name, bad",
    [("depth", np.zeros((5, 2, 6, 8), np.float16)), ("reward", np.zeros(3, np.float32)), ("kind", "noisy")],
)
def test_episode_rejects_inconsistent_arrays(field_name: str, bad: object) -> None:
    """An Episode with a wrong shape, dtype or kind raises a ValueError naming the field."""
    kwargs = synthetic_episode("reach-v3", 0, 4).__dict__ | {field_name: bad}
    with pytest.raises(ValueError, match=field_name):
        Episode(**kwargs)


def test_open_dataset_lists_episodes(tmp_path: Path) -> None:
    """open_dataset reads the manifest and loads each listed episode."""
    written = synthetic_dataset(tmp_path, ("push-v3", "reach-v3"), 2, 3)
    dataset = open_dataset(tmp_path)
    assert len(dataset) == 4 and dataset.tasks == ["push-v3", "reach-v3"]
    for i, episode in enumerate(written):
        assert_episodes_equal(dataset[i], episode)


def test_open_dataset_errors(tmp_path: Path) -> None:
    """Missing root, missing or corrupt manifest, other format version and missing episodes name the problem."""
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=MANIFEST_NAME):
        open_dataset(tmp_path)
    synthetic_dataset(tmp_path, ("reach-v3",), 2, 3)
    manifest = json.loads((tmp_path / MANIFEST_NAME).read_text())
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(manifest | {"format_version": 99}))
    with pytest.raises(ValueError, match="format version 99"):
        open_dataset(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(manifest)[:-20])
    with pytest.raises(ValueError, match="manifest.json is corrupt"):
        open_dataset(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(manifest))
    (tmp_path / episode_path("reach-v3", 1)).unlink()
    with pytest.raises(FileNotFoundError, match="000001.npz"):
        open_dataset(tmp_path)


@pytest.mark.parametrize(
    "damage", ["truncate", "garbage", "version", "meta_json", "meta_type", "array_bytes", "array_shape", "array_dtype"]
)
def test_load_episode_errors(tmp_path: Path, damage: str) -> None:
    """A truncated, garbage or other-version episode file, a corrupt meta, or one array damaged inside a
    valid zip raises a ValueError naming the file."""
    episode = synthetic_episode("reach-v3", 0, 4)
    path = tmp_path / save_episode(tmp_path, episode).file
    arrays = episode.to_arrays()
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    elif damage == "array_bytes":
        rewrite_member(path, "rgb.npy", b"\x93NUMPY garbage where the array was")
    else:
        arrays["meta"] = {
            "version": np.array(json.dumps(episode.meta() | {"format_version": 0})),
            "meta_json": np.array('{"format_version": 1, "task": '),
            "meta_type": np.array(5),
        }.get(damage, arrays["meta"])
        if damage == "array_shape":
            arrays["rgb"] = arrays["rgb"][:, :1]
        if damage == "array_dtype":
            arrays["depth"] = arrays["depth"].astype(np.float16)
        write_arrays(path, arrays)
    with pytest.raises(ValueError, match="000000.npz"):
        load_episode(path)
    with pytest.raises(FileNotFoundError, match="missing"):
        load_episode(tmp_path / "absent.npz")


@pytest.mark.parametrize("entry", ["../outside.npz", "absolute", "episodes/reach-v3/000000.npz"])
def test_manifest_entries_stay_inside_the_dataset(tmp_path: Path, entry: str) -> None:
    """A manifest entry whose file is not the format's path (outside the dataset, absolute, another
    episode's) is refused with a ValueError naming it, even where that file exists."""
    root = tmp_path / "data"
    synthetic_dataset(root, ("reach-v3",), 2, 3)
    outside = tmp_path / "outside.npz"
    outside.write_bytes((root / episode_path("reach-v3", 1)).read_bytes())
    entry = str(outside) if entry == "absolute" else entry
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    manifest["episodes"][1]["file"] = entry
    (root / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=f"episode 1: file '{entry}' is not"):
        open_dataset(root)


def test_agent_episodes_take_their_own_indices(tmp_path: Path) -> None:
    """Agent episodes number from AGENT_INDEX_START in their own directory, start a dataset without exploration
    settings, refuse another protocol, and an index outside its kind's range is refused."""
    protocol = {"width": 8}
    for _ in range(2):
        append_synthetic_agent_episodes(str(tmp_path), protocol, {}, writer=1, count=1)
    manifest = Manifest.read(tmp_path)
    assert manifest.exploration == {} and manifest.protocol == protocol
    assert [(r.index, r.kind, r.file) for r in manifest.episodes] == [
        (AGENT_INDEX_START + k, "agent", f"episodes/reach-v3/agent/{AGENT_INDEX_START + k}.npz") for k in range(2)
    ]
    assert load_episode(tmp_path / manifest.episodes[1].file).index == AGENT_INDEX_START + 1
    with pytest.raises(ValueError, match=r"protocol differs.*\(dataset vs requested\): width: 8 vs 16"):
        append_synthetic_agent_episodes(str(tmp_path), {"width": 16}, {}, writer=1, count=1)
    with pytest.raises(ValueError, match="index 3 is outside the range of kind 'agent'"):
        synthetic_episode("reach-v3", 3, 2, kind="agent")
    with pytest.raises(ValueError, match=f"index {AGENT_INDEX_START} is outside the range of kind 'expert'"):
        synthetic_episode("reach-v3", AGENT_INDEX_START, 2)
    stored = manifest.to_dict()
    stored["episodes"][0] |= {"index": 0, "file": episode_path("reach-v3", 0)}
    with pytest.raises(ValueError, match="manifest entry of reach-v3 episode 0: index 0 is outside"):
        Manifest.from_dict(stored)


@pytest.mark.parametrize(
    "index, damage, report",
    [
        (1, "missing", "episodes/reach-v3/000001.npz: missing: missing"),
        (1, "truncated", "episodes/reach-v3/000001.npz: corrupt: truncated or corrupt (episode file"),
        (1, "altered", "episodes/reach-v3/000001.npz: altered: checksum mismatch (sha256"),
        (1, "unchecked", "episodes/reach-v3/000001.npz: unchecked: no checksum recorded yet"),
        (AGENT_INDEX_START, "truncated", f"episodes/reach-v3/agent/{AGENT_INDEX_START}.npz: corrupt: truncated or"),
    ],
)
def test_verify_names_each_damaged_episode_and_writes_nothing(
    tmp_path: Path, index: int, damage: str, report: str, capsys: pytest.CaptureFixture
) -> None:
    """``gwm-gym collect --verify`` passes an intact dataset, then names a missing, truncated, altered, checksum-less
    or damaged agent episode and why, exits 1, and leaves every file, directory and mtime as it was (no lock file)."""
    from gwm_gym.cli import main

    synthetic_dataset(tmp_path, ("reach-v3",), 3, 2)
    append_synthetic_agent_episodes(str(tmp_path), {"width": 8}, {}, writer=1, count=1)
    (tmp_path / LOCK_NAME).unlink()
    main(["collect", "--root", str(tmp_path), "--verify"])
    assert capsys.readouterr().out == f"{tmp_path}: 4 of 4 episodes intact\n"
    damage_episode(tmp_path, episode_path("reach-v3", index), damage)
    before = tree_state(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(["collect", "--root", str(tmp_path), "--verify"])
    assert exit_info.value.code == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(report) and lines[1] == f"{tmp_path}: 3 of 4 episodes intact", lines
    assert tree_state(tmp_path) == before


# ---------------------------------------------------------------- windows and split


@pytest.mark.parametrize("context, horizon", [(1, 1), (2, 3), (2, 8)])
def test_sequence_windows_match_episodes(tmp_path: Path, context: int, horizon: int) -> None:
    """Every window is the right slice of its episode, and every start of every episode appears once."""
    written = synthetic_dataset(tmp_path, ("reach-v3",), 4, 9)
    data = SequenceDataset(tmp_path, context, horizon, split="train", val_fraction=0.0)
    L = context + horizon
    assert len(data) == 4 * (10 - L + 1)
    seen = set()
    for item in data:
        episode, start = written[int(item["episode"])], int(item["start"])
        seen.add((int(item["episode"]), start))
        frames, steps = slice(start, start + L), slice(start, start + L - 1)
        assert item["rgb"].shape == (L, 2, 6, 8, 3) and item["rgb"].dtype == torch.uint8
        assert item["action"].shape == (L - 1, 4)
        np.testing.assert_array_equal(item["rgb"].numpy(), episode.rgb[frames])
        np.testing.assert_array_equal(item["depth"].numpy(), episode.depth[frames])
        np.testing.assert_array_equal(item["obs"].numpy(), episode.obs[frames].astype(np.float32))
        np.testing.assert_array_equal(item["action"].numpy(), episode.action[steps])
        np.testing.assert_array_equal(item["reward"].numpy(), episode.reward[steps])
        np.testing.assert_array_equal(item["success"].numpy(), episode.success[steps])
    assert len(seen) == len(data)


@pytest.mark.parametrize("val_fraction, seed", [(0.3, 0), (0.5, 7)])
def test_split_is_disjoint_and_stable(tmp_path: Path, val_fraction: float, seed: int) -> None:
    """Train and val hold disjoint episodes that together cover the dataset; appending moves none."""
    synthetic_dataset(tmp_path, ("reach-v3", "push-v3"), 12, 3)
    train = SequenceDataset(tmp_path, 1, 1, "train", val_fraction, seed)
    val = SequenceDataset(tmp_path, 1, 1, "val", val_fraction, seed)
    assert not set(train.episodes) & set(val.episodes)
    assert sorted(train.episodes + val.episodes) == list(range(24))
    assert {int(train[i]["episode"]) for i in range(len(train))} == set(train.episodes)
    assert 0.1 < len(val.episodes) / 24 < 0.9
    val_before = {(r.task, r.index) for r in val.records}
    grown = {(t, i) for t in ("reach-v3", "push-v3") for i in range(40)}
    val_after = {key for key in grown if episode_split(*key, val_fraction, seed) == "val"}
    assert val_before == {key for key in val_after if key[1] < 12}


def test_sequence_dataset_errors_and_cache(tmp_path: Path) -> None:
    """Too-long windows and bad arguments raise; a bounded cache keeps at most that many episodes."""
    synthetic_dataset(tmp_path, ("reach-v3",), 3, 4)
    with pytest.raises(ValueError, match="none has 9 frames"):
        SequenceDataset(tmp_path, 2, 7, val_fraction=0.0)
    with pytest.raises(ValueError, match="split"):
        SequenceDataset(tmp_path, split="test")
    data = SequenceDataset(tmp_path, 1, 2, val_fraction=0.0, max_cached_episodes=1)
    first = data[0]["rgb"].clone()
    for item in data:
        item["rgb"].zero_()
    assert len(data._cache) == 1
    assert torch.equal(data[0]["rgb"], first)


# ---------------------------------------------------------------- exploration


@pytest.mark.parametrize(
    "config",
    [
        ExplorationConfig(),
        ExplorationConfig(random_episode_share=0.25, segment_share=0.5, segment_steps=5, segment_random_share=0.2),
        ExplorationConfig(random_episode_share=0.0, segment_share=0.0),
        ExplorationConfig(random_episode_share=1.0),
    ],
)
def test_off_expert_share_matches_config(config: ExplorationConfig) -> None:
    """Random episodes, segment counts, lengths and kinds are exactly what the config asks for."""
    steps, episodes = 100, 40
    rng = np.random.default_rng(0)
    plans = [plan_behaviour(config, i, steps, 4, rng) for i in range(episodes)]
    random_episodes = [i for i, p in enumerate(plans) if (p.behaviour == Behaviour.RANDOM).all()]
    assert len(random_episodes) == round(episodes * config.random_episode_share)
    k = round(config.segment_share * steps / config.segment_steps)
    for i, plan in enumerate(plans):
        if i in random_episodes:
            continue
        off = plan.behaviour != Behaviour.EXPERT
        assert off.sum() == k * config.segment_steps
        random_steps = round(k * config.segment_random_share) * config.segment_steps
        assert (plan.behaviour == Behaviour.RANDOM).sum() == random_steps
        perturbed = plan.behaviour == Behaviour.PERTURBED
        assert (plan.offset[~perturbed] == 0).all() and (np.abs(plan.offset[perturbed]).sum(1) > 0).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"tasks": ("reach-v9",)}, "available: .*reach-v3"),
        ({"tasks": ()}, "empty"),
        ({"workers": 0}, "workers"),
        ({"exploration": {"segment_share": 1.5}}, "segment_share"),
        ({"exploration": {"expert_noise_std": -0.1}}, "expert_noise_std"),
        ({"exploration": {"segment_steps": 0}}, "segment_steps"),
    ],
)
def test_collect_config_errors(kwargs: dict, message: str) -> None:
    """Unknown tasks (listing the available ones) and out-of-range settings raise ValueError."""
    with pytest.raises(ValueError, match=message):
        if "exploration" in kwargs:
            CollectConfig(exploration=ExplorationConfig(**kwargs["exploration"]))
        else:
            CollectConfig(**kwargs)


# ---------------------------------------------------------------- real collection


@pytest.mark.slow
def test_collect_resume_append_and_replay(tmp_path: Path) -> None:
    """Real episodes replay from their recorded states; resume and append lose nothing and redo only what is missing."""
    from gwm_gym.capture import MetaWorldTask, SimState

    protocol = ProtocolConfig(max_episode_steps=6)
    config = CollectConfig(tasks=("reach-v3",), episodes=2, workers=2, capture=protocol)
    manifest = collect(tmp_path, config, progress=False)
    assert [(r.task, r.index, r.steps) for r in manifest.episodes] == [("reach-v3", 0, 6), ("reach-v3", 1, 6)]
    episode = load_episode(tmp_path / manifest.episodes[1].file)
    assert episode.rgb.shape == (7, 2, 64, 64, 3) and episode.depth.shape == (7, 2, 64, 64)
    assert episode.action.shape == (6, 4) and episode.obs.shape == (7, 39) and episode.state["qpos"].shape[0] == 7

    env = MetaWorldTask(protocol.for_task("reach-v3"))
    env.reset(seed=0)
    env.set_state(SimState.from_arrays({k: v[2] for k, v in episode.state.items()}))
    for t in range(2, 6):
        obs, reward, *_ = env.step(episode.action[t])
        np.testing.assert_allclose(obs, episode.obs[t + 1], atol=1e-10, rtol=0)
        assert reward == pytest.approx(float(episode.reward[t]), abs=1e-5)
    np.testing.assert_array_equal(env.capture().rgb, episode.rgb[6])
    env.close()

    digests = file_digests(tmp_path)
    (tmp_path / manifest.episodes[0].file).unlink()  # lost file, still listed in the manifest
    (tmp_path / "episodes" / "reach-v3" / "000009.npz.tmp").write_bytes(b"interrupted")
    with pytest.warns(UserWarning, match=r"collecting 1 damaged episode\(s\) again .*000000.npz \(missing"):
        resumed = collect(tmp_path, CollectConfig(tasks=("reach-v3",), episodes=2, workers=1, capture=protocol), False)
    assert resumed.episodes == manifest.episodes
    assert file_digests(tmp_path) == digests  # re-recorded with 1 worker, byte-identical to the 2-worker file
    assert not list(tmp_path.rglob("*.tmp"))

    appended = collect(tmp_path, CollectConfig(tasks=("reach-v3",), episodes=3, capture=protocol), progress=False)
    assert [r.index for r in appended.episodes] == [0, 1, 2]
    assert {k: v for k, v in file_digests(tmp_path).items() if k in digests} == digests

    with pytest.raises(ValueError, match="protocol differs.*max_episode_steps"):
        collect(tmp_path, CollectConfig(tasks=("reach-v3",), episodes=3, capture=ProtocolConfig(max_episode_steps=7)))


@pytest.mark.slow
def test_concurrent_writers_lose_nothing_and_collection_skips_agent_episodes(tmp_path: Path) -> None:
    """Two recorder processes and a collector writing one dataset at once keep every record under distinct
    indices; extending the collection neither counts nor overwrites agent episodes, and drops lost ones."""
    config = CollectConfig(tasks=("reach-v3",), episodes=1, capture=ProtocolConfig(max_episode_steps=1))
    context = mp.get_context("spawn")
    recorders = [
        context.Process(
            target=append_synthetic_agent_episodes,
            args=(str(tmp_path), config.protocol(), package_versions(), writer, 3),
        )
        for writer in (1, 2)
    ]
    for recorder in recorders:
        recorder.start()
    collect(tmp_path, config, progress=False)
    for recorder in recorders:
        recorder.join()
    assert [recorder.exitcode for recorder in recorders] == [0, 0]
    dataset = open_dataset(tmp_path)
    assert dataset.manifest.exploration == json.loads(json.dumps(config.exploration_settings()))
    assert [(r.index, r.kind) for r in dataset.records[:1]] == [(0, "expert")]
    assert [r.index for r in dataset.records[1:]] == list(range(AGENT_INDEX_START, AGENT_INDEX_START + 6))
    assert {dataset[i].seed for i in range(1, 7)} == {100 * writer + k for writer in (1, 2) for k in range(3)}

    (tmp_path / dataset.records[1].file).unlink()
    agent_files = {k: v for k, v in file_digests(tmp_path).items() if "/agent/" in k}
    with pytest.warns(UserWarning, match=r"agent episodes cannot be collected again.*1000000.npz \(missing"):
        extended = collect(tmp_path, dataclasses.replace(config, episodes=2), progress=False)
    assert [(r.index, r.kind) for r in extended.episodes[:2]] == [(0, "expert"), (1, "expert")]
    assert extended.episodes[2:] == dataset.records[2:]
    assert {k: v for k, v in file_digests(tmp_path).items() if "/agent/" in k} == agent_files
    assert len(open_dataset(tmp_path)) == 7 and not list(tmp_path.rglob("*.tmp"))


@pytest.mark.slow
def test_collect_recollects_damaged_episodes_into_their_first_bytes(tmp_path: Path) -> None:
    """A missing, truncated or altered collected episode, even one past the requested count, is collected again from
    its recorded seed into the same bytes, named in a warning, and keeps its record (index, seed, checksum); a record
    whose checksum the seed no longer gives takes the new one, with a warning naming the file."""
    config = CollectConfig(tasks=("reach-v3",), episodes=4, capture=ProtocolConfig(max_episode_steps=2))
    manifest = collect(tmp_path, config, progress=False)
    digests = file_digests(tmp_path)
    assert [r.sha256 for r in manifest.episodes] == [digests[r.file] for r in manifest.episodes]
    for record, damage in zip(manifest.episodes, ("missing", "truncated", "altered")):
        damage_episode(tmp_path, record.file, damage)
    stored = json.loads((tmp_path / MANIFEST_NAME).read_text())
    stored["episodes"][3]["sha256"] = "0" * 64
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(stored))
    with pytest.warns(UserWarning) as caught:
        repaired = collect(tmp_path, dataclasses.replace(config, episodes=1), progress=False)
    named, differ = (str(w.message) for w in caught if w.category is UserWarning and str(tmp_path) in str(w.message))
    assert "collecting 4 damaged episode(s) again from their recorded seeds" in named
    for index, state in enumerate(("missing: missing", "corrupt: truncated", "altered: checksum", "altered: checksum")):
        assert f"{episode_path('reach-v3', index)} ({state}" in named
    assert "000003.npz was collected again from its seed but its bytes differ" in differ and "0" * 64 in differ
    assert file_digests(tmp_path) == digests
    assert repaired.episodes == manifest.episodes == Manifest.read(tmp_path).episodes
    assert {c.state for c in verify_dataset(tmp_path)} == {"intact"}


@pytest.mark.slow
def test_manifest_without_checksums_loads_and_gets_them_on_the_next_collect(tmp_path: Path) -> None:
    """A manifest written before checksums (no sha256 fields) still opens; its readable episodes are unchecked, and
    the next collect records their checksums without rewriting them, and repairs a truncated one and one whose file
    holds another episode."""
    config = CollectConfig(tasks=("reach-v3",), episodes=3, capture=ProtocolConfig(max_episode_steps=1))
    records = collect(tmp_path, config, progress=False).episodes
    digests = file_digests(tmp_path)
    for record in records:
        damage_episode(tmp_path, record.file, "unchecked")
    assert [r.sha256 for r in open_dataset(tmp_path).records] == [None] * 3
    (tmp_path / records[0].file).write_bytes((tmp_path / records[1].file).read_bytes())
    damage_episode(tmp_path, records[2].file, "truncated")
    mtime = (tmp_path / records[1].file).stat().st_mtime_ns
    checks = verify_dataset(tmp_path)
    assert [c.state for c in checks] == ["altered", "unchecked", "corrupt"]
    assert "contradicts its manifest entry (manifest vs file): index: 0 vs 1" in checks[0].reason
    with pytest.warns(UserWarning, match=r"collecting 2 damaged episode\(s\) again.*000000.npz \(altered.*000002.npz"):
        collected = collect(tmp_path, config, progress=False)
    assert file_digests(tmp_path) == digests and (tmp_path / records[1].file).stat().st_mtime_ns == mtime
    assert collected.episodes == records == Manifest.read(tmp_path).episodes
    assert {c.state for c in verify_dataset(tmp_path)} == {"intact"}


@pytest.mark.slow
def test_collect_quarantines_damaged_agent_episodes(tmp_path: Path) -> None:
    """A truncated or altered agent episode, which no seed reproduces, is dropped from the manifest with a warning
    naming it, its file moved with its bytes to quarantine/; every other episode stays as it was."""
    config = CollectConfig(tasks=("reach-v3",), episodes=1, capture=ProtocolConfig(max_episode_steps=1))
    collect(tmp_path, config, progress=False)
    append_synthetic_agent_episodes(str(tmp_path), config.protocol(), package_versions(), writer=1, count=3)
    records = Manifest.read(tmp_path).episodes
    damage_episode(tmp_path, records[1].file, "truncated")
    damage_episode(tmp_path, records[2].file, "altered")
    damaged = {
        f"{QUARANTINE_DIR}/episodes/reach-v3/agent/{r.index}.{hashlib.sha256(data).hexdigest()[:12]}.npz": data
        for r in records[1:3]
        for data in [(tmp_path / r.file).read_bytes()]
    }
    kept = {r.file: file_digests(tmp_path)[r.file] for r in (records[0], records[3])}
    with pytest.warns(UserWarning, match=rf"agent episodes cannot .*{AGENT_INDEX_START}.npz \(corrupt: .*moved to "
                                         rf".*{AGENT_INDEX_START + 1}.npz \(altered: checksum mismatch"):
        manifest = collect(tmp_path, config, progress=False)
    assert manifest.episodes == [records[0], records[3]] == Manifest.read(tmp_path).episodes
    quarantined = [p for p in (tmp_path / QUARANTINE_DIR).rglob("*") if p.is_file()]
    assert {p.relative_to(tmp_path).as_posix(): p.read_bytes() for p in quarantined} == damaged
    assert {k: v for k, v in file_digests(tmp_path).items() if k in kept} == kept
    assert {c.state for c in verify_dataset(tmp_path)} == {"intact"}


@pytest.mark.slow
def test_collect_reports_a_failing_worker(tmp_path: Path) -> None:
    """A worker that fails (a file stands where its task's episode directory goes) raises RuntimeError with
    the worker's traceback."""
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes" / "reach-v3").write_text("in the way")
    config = CollectConfig(tasks=("reach-v3",), episodes=1, capture=ProtocolConfig(max_episode_steps=1))
    with pytest.raises(RuntimeError, match="(?s)collection worker failed:.*Traceback.*FileExistsError"):
        collect(tmp_path, config, progress=False)
    assert not mp.active_children()


def test_collect_gives_up_on_stalled_workers(tmp_path: Path) -> None:
    """Workers that report no frame within stall_timeout_s (here: still starting up) are terminated and
    collect raises RuntimeError saying so; a non-positive timeout is refused."""
    config = CollectConfig(tasks=("reach-v3",), episodes=1, capture=ProtocolConfig(max_episode_steps=1))
    with pytest.raises(RuntimeError, match="no frame arrived from the collection workers for 0.01 s"):
        collect(tmp_path, config, progress=False, stall_timeout_s=0.01)
    assert not mp.active_children()
    with pytest.raises(ValueError, match="stall_timeout_s must be > 0"):
        collect(tmp_path, config, progress=False, stall_timeout_s=0)


def _children(pid: int) -> set[int]:
    """Process ids of ``pid``'s children (Linux)."""
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return {int(p) for p in path.read_text().split()} if path.exists() else set()


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def kill_collector(script: str, children: int, poll: float) -> list[int]:
    """Run ``script`` (a collect) in a subprocess, SIGKILL it once ``children`` child processes run, wait up to
    120 s for them to end, and return those still alive (then killed)."""
    import signal
    import subprocess
    import sys
    import time

    collector = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.DEVNULL)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(workers) < children and time.monotonic() < deadline:
            workers |= _children(collector.pid)
            time.sleep(poll)
        assert len(workers) >= children, f"the collector started {sorted(workers)} only"
        collector.send_signal(signal.SIGKILL)
        collector.wait()
        deadline = time.monotonic() + 120
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        return [pid for pid in workers if _alive(pid)]
    finally:
        collector.kill()
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from Linux's /proc")
@pytest.mark.slow
def test_collect_workers_stop_when_the_collector_is_killed(tmp_path: Path) -> None:
    """A collector killed outright (no cleanup of its own runs) leaves no worker recording on: each stops at
    its next frame."""
    script = (
        "from gwm_gym.data import CollectConfig, ProtocolConfig, collect; "
        f"collect({str(tmp_path)!r}, CollectConfig(tasks=('reach-v3',), episodes=40, workers=2, "
        "capture=ProtocolConfig(max_episode_steps=50)), progress=False)"
    )
    left = kill_collector(script, children=3, poll=0.2)  # two workers and the resource tracker
    assert not left, "workers went on recording after the collector died"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from Linux's /proc")
@pytest.mark.slow
def test_collector_killed_while_repairing_leaves_the_repair_to_the_next(tmp_path: Path) -> None:
    """A collector killed outright while it collects a truncated episode again leaves that episode listed with its
    first checksum, so the next collect repairs it into its first bytes."""
    config = CollectConfig(tasks=("reach-v3",), episodes=2, capture=ProtocolConfig(max_episode_steps=2))
    manifest = collect(tmp_path, config, progress=False)
    digests = file_digests(tmp_path)
    damage_episode(tmp_path, manifest.episodes[1].file, "truncated")
    script = (
        "from gwm_gym.data import CollectConfig, ProtocolConfig, collect; "
        f"collect({str(tmp_path)!r}, CollectConfig(tasks=('reach-v3',), episodes=2, "
        "capture=ProtocolConfig(max_episode_steps=2)), progress=False)"
    )
    kill_collector(script, children=2, poll=0.05)  # the worker and the resource tracker
    assert Manifest.read(tmp_path).episodes == manifest.episodes
    assert file_digests(tmp_path) != digests, "the killed collector finished the repair; kill it sooner"
    with pytest.warns(UserWarning, match=r"collecting 1 damaged episode\(s\) again.*000001.npz \(corrupt: truncated"):
        collect(tmp_path, config, progress=False)
    assert file_digests(tmp_path) == digests
    assert Manifest.read(tmp_path).episodes == manifest.episodes


# ---------------------------------------------------------------- Ornstein-Uhlenbeck random actions

OU_SEGMENTS = dict(random_episode_share=0.0, segment_share=0.6, segment_steps=5, segment_random_share=0.5)


def random_runs(behaviour: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of every maximal run of consecutive random steps."""
    padded = np.concatenate([[False], behaviour == Behaviour.RANDOM, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


@pytest.mark.parametrize("settings", [dict(random_episode_share=1.0), OU_SEGMENTS])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ou_plan_follows_the_recursion_from_zero_in_every_random_run(settings: dict, seed: int) -> None:
    """An ``"ou"`` plan draws the same behaviour and perturbed offsets as a ``"uniform"`` plan of the same seed,
    then fills each run of random steps with ``x <- x - OU_THETA x + OU_SIGMA z`` from x = 0, z drawn in order."""
    from gwm_gym.data.exploration import OU_SIGMA, OU_THETA

    steps, A = 60, 4
    uniform = plan_behaviour(ExplorationConfig(**settings), 0, steps, A, np.random.default_rng(seed))
    ou = plan_behaviour(ExplorationConfig(**settings, random_process="ou"), 0, steps, A, np.random.default_rng(seed))
    np.testing.assert_array_equal(ou.behaviour, uniform.behaviour)
    random = ou.behaviour == Behaviour.RANDOM
    np.testing.assert_array_equal(ou.offset[~random], uniform.offset[~random])
    assert (uniform.offset[random] == 0).all()

    rng = np.random.default_rng(seed)  # replay the uniform plan's draws, then the path's
    plan_behaviour(ExplorationConfig(**settings), 0, steps, A, rng)
    runs = random_runs(ou.behaviour)
    assert runs and (len(runs) >= 2 or settings["random_episode_share"] == 1.0)
    for start, stop in runs:
        x = np.zeros(A)
        for t in range(start, stop):
            x = x - OU_THETA * x + OU_SIGMA * rng.normal(size=A)
            np.testing.assert_allclose(ou.offset[t], x, rtol=0, atol=1e-12, err_msg=f"step {t}")
    assert np.count_nonzero(ou.offset[random]) == random.sum() * A


@pytest.mark.parametrize("seed", [0, 1])
def test_mixed_plan_draws_a_coin_per_random_run(seed: int) -> None:
    """A ``"mixed"`` plan keeps the uniform plan's behaviour; each run of random steps is wholly an
    Ornstein-Uhlenbeck path (a coin drawn at its first step, then the recursion from 0) or wholly uniform, both
    kinds occur, and ``choose_action`` takes the path on OU steps and a fresh uniform draw on the others."""
    from gwm_gym.data.exploration import OU_SIGMA, OU_THETA, choose_action

    steps, A = 60, 4
    config = ExplorationConfig(**OU_SEGMENTS, random_process="mixed")
    kinds = []
    for index in range(6):
        uniform = plan_behaviour(ExplorationConfig(**OU_SEGMENTS), index, steps, A, np.random.default_rng(seed))
        rng = np.random.default_rng(seed)
        mixed = plan_behaviour(config, index, steps, A, rng)
        np.testing.assert_array_equal(mixed.behaviour, uniform.behaviour)
        replay = np.random.default_rng(seed)
        plan_behaviour(ExplorationConfig(**OU_SEGMENTS), index, steps, A, replay)
        for start, stop in random_runs(mixed.behaviour):
            follows = replay.random() < 0.5
            assert (mixed.ou[start:stop] == follows).all()
            kinds.append(follows)
            x = np.zeros(A)
            for t in range(start, stop):
                if follows:
                    x = x - OU_THETA * x + OU_SIGMA * replay.normal(size=A)
                np.testing.assert_allclose(mixed.offset[t], x if follows else 0, rtol=0, atol=1e-12)
        assert not mixed.ou[mixed.behaviour != Behaviour.RANDOM].any()
        expert = np.full(A, 0.25, np.float32)
        for t in np.flatnonzero(mixed.behaviour == Behaviour.RANDOM):
            draw = np.random.default_rng(t)
            action = choose_action(mixed, int(t), expert, config, draw)
            replay_draw = np.random.default_rng(t)
            replay_draw.normal(0.0, config.expert_noise_std, size=A)
            expected = mixed.offset[t] if mixed.ou[t] else replay_draw.uniform(-1.0, 1.0, size=A)
            np.testing.assert_allclose(action, np.clip(expected, -1, 1).astype(np.float32))
    assert any(kinds) and not all(kinds)


def test_ou_first_steps_of_random_runs_start_from_zero() -> None:
    """The first step of every random run has the spread of one noise step (OU_SIGMA), not of the stationary
    path (about 0.57): the path restarts at 0 at each random segment instead of carrying on."""
    from gwm_gym.data.exploration import OU_SIGMA

    config = ExplorationConfig(**OU_SEGMENTS, random_process="ou")
    rng = np.random.default_rng(3)
    first, later = [], []
    for index in range(300):
        plan = plan_behaviour(config, index, 60, 4, rng)
        for start, stop in random_runs(plan.behaviour):
            first.append(plan.offset[start])
            later.append(plan.offset[stop - 1])
    first_std, later_std = np.std(first), np.std(later)
    assert len(first) > 500
    assert abs(first_std - OU_SIGMA) < 0.03 and later_std > first_std + 0.1


def lag1_autocorrelation(actions: np.ndarray) -> float:
    """Mean over action dims of the correlation of ``actions[t]`` with ``actions[t + 1]``."""
    return float(np.mean([np.corrcoef(a[:-1], a[1:])[0, 1] for a in actions.T]))


def test_ou_plan_with_the_default_theta_draws_the_actions_it_always_drew() -> None:
    """The default ``ou_theta`` (OU_THETA) gives bit for bit the path recorded before the setting existed."""
    plan = plan_behaviour(ExplorationConfig(random_episode_share=1.0, random_process="ou"), 0, 4, 2,
                          np.random.default_rng(0))
    assert plan.offset.tolist() == [[0.03771906632801799, -0.039631458987390566],
                                    [0.2241880015117999, -0.0022167049933700736],
                                    [0.029858989336696645, 0.10659431722848085],
                                    [0.41658015447523333, 0.37472945858298135]]


def test_larger_ou_theta_drives_less_autocorrelated_actions() -> None:
    """On a long random episode the path's lag-1 autocorrelation is about 1 - ou_theta (0.85, 0.5, 0), and the
    clipped actions the arm gets decorrelate with ``ou_theta`` as well."""
    correlations = []
    for theta in (0.15, 0.5, 1.0):
        config = ExplorationConfig(random_episode_share=1.0, random_process="ou", ou_theta=theta)
        plan = plan_behaviour(config, 0, 5000, 4, np.random.default_rng(0))
        assert lag1_autocorrelation(plan.offset) == pytest.approx(1 - theta, abs=0.04)
        correlations.append(lag1_autocorrelation(np.clip(plan.offset, -1, 1)))
    assert correlations[0] > correlations[1] + 0.2 > correlations[2] + 0.4


@pytest.mark.parametrize("theta", [0.0, -0.1, 1.5, float("nan")])
def test_ou_theta_outside_the_unit_interval_is_refused(theta: float) -> None:
    """An ``ou_theta`` outside (0, 1] raises ValueError naming the setting and its range."""
    with pytest.raises(ValueError, match=r"ExplorationConfig.ou_theta must be in \(0, 1\], got"):
        ExplorationConfig(ou_theta=theta)


def test_choose_action_plays_the_ou_path_clipped_and_keeps_expert_and_perturbed_actions() -> None:
    """``choose_action`` returns the clipped OU path on random steps (long random episodes are strongly
    autocorrelated where uniform ones are not); expert and perturbed steps act as with ``"uniform"`` given the
    same plan and generator; every action is float32 in [-1, 1]."""
    from gwm_gym.data.exploration import choose_action

    steps, A = 2000, 4
    expert = np.array([0.9, -0.4, 0.0, 0.95])
    actions = {}
    for process in ("uniform", "ou"):
        config = ExplorationConfig(random_episode_share=1.0, random_process=process)
        plan = plan_behaviour(config, 0, steps, A, np.random.default_rng(5))
        rng = np.random.default_rng(6)
        actions[process] = np.stack([choose_action(plan, t, expert, config, rng) for t in range(steps)])
        assert actions[process].dtype == np.float32 and np.abs(actions[process]).max() <= 1.0
    assert (np.abs(plan.offset) > 1).any(), "the OU path should leave [-1, 1] somewhere, so clipping is exercised"
    np.testing.assert_array_equal(actions["ou"], np.clip(plan.offset, -1, 1).astype(np.float32))
    assert lag1_autocorrelation(actions["ou"]) > 0.7
    assert abs(lag1_autocorrelation(actions["uniform"])) < 0.2

    plans, mixed = {}, {}
    for process in ("uniform", "ou"):
        config = ExplorationConfig(**OU_SEGMENTS, expert_noise_std=0.3, perturb_std=1.0, random_process=process)
        plans[process] = plan = plan_behaviour(config, 0, 200, A, np.random.default_rng(7))
        rng = np.random.default_rng(8)
        mixed[process] = np.stack([choose_action(plan, t, expert, config, rng) for t in range(200)])
        assert mixed[process].dtype == np.float32 and np.abs(mixed[process]).max() <= 1.0
    behaviour = plans["ou"].behaviour
    assert {int(b) for b in behaviour} == {Behaviour.EXPERT, Behaviour.PERTURBED, Behaviour.RANDOM}
    random = behaviour == Behaviour.RANDOM
    np.testing.assert_array_equal(mixed["ou"][~random], mixed["uniform"][~random])
    np.testing.assert_array_equal(mixed["ou"][random], np.clip(plans["ou"].offset[random], -1, 1).astype(np.float32))
    assert not np.array_equal(mixed["ou"][random], mixed["uniform"][random])


def test_unknown_random_process_is_refused() -> None:
    """A random process other than "uniform" and "ou" raises ValueError naming the setting and the choices."""
    with pytest.raises(ValueError, match=r"random_process must be one of \('uniform', 'ou', 'mixed'\), got 'brownian'"):
        ExplorationConfig(random_process="brownian")  # type: ignore[arg-type]


@pytest.mark.slow
def test_dataset_without_random_process_extends_as_uniform_only(tmp_path: Path) -> None:
    """A dataset recorded before ``random_process`` and ``ou_theta`` existed (its manifest's exploration lacks the
    keys) is extended by a default collection, keeping its episode; extending it with ``"ou"`` or another
    ``ou_theta`` is refused by name."""
    protocol = ProtocolConfig(max_episode_steps=1)
    collect(tmp_path, CollectConfig(tasks=("reach-v3",), episodes=1, capture=protocol), progress=False)
    path = tmp_path / MANIFEST_NAME
    stored = json.loads(path.read_text())
    assert stored["exploration"].pop("random_process") == "uniform"
    assert stored["exploration"].pop("ou_theta") == 0.15
    path.write_text(json.dumps(stored))
    digests = file_digests(tmp_path)

    extended = collect(tmp_path, CollectConfig(tasks=("reach-v3",), episodes=2, capture=protocol), progress=False)
    assert [r.index for r in extended.episodes] == [0, 1]
    assert {k: v for k, v in file_digests(tmp_path).items() if k in digests} == digests

    ou = CollectConfig(tasks=("reach-v3",), episodes=3, capture=protocol,
                       exploration=ExplorationConfig(random_process="ou"))
    with pytest.raises(ValueError, match="exploration differs.*random_process: 'uniform' vs 'ou'"):
        collect(tmp_path, ou, progress=False)
    fast = dataclasses.replace(ou, exploration=ExplorationConfig(ou_theta=0.5))
    with pytest.raises(ValueError, match="exploration differs.*ou_theta: 0.15 vs 0.5"):
        collect(tmp_path, fast, progress=False)
    assert [r.index for r in open_dataset(tmp_path).records] == [0, 1]
