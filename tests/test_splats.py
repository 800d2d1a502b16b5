"""Tests for gwm_gym.splats: the Gaussians container, farthest point sampling and .ply I/O."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement
from torch import Tensor

from gwm_gym.splats import (
    PACKED_LAYOUT,
    Gaussians,
    farthest_point_sample,
    fps_gaussians,
    load_ply,
    quat_to_rotmat,
    save_ply,
)

# The vertex layout written by the reference 3DGS implementation, spelled out independently of the package.
STANDARD_3DGS_PROPERTIES = (
    ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    + [f"f_rest_{i}" for i in range(45)]
    + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
)
C0 = 0.28209479177387814
FIELDS = ("means", "scales", "quats", "opacities", "colors")


def random_gaussians(B: int, N: int, seed: int = 0, dtype: torch.dtype = torch.float32) -> Gaussians:
    """Valid Gaussians with opacities and colours away from the ends of [0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    quats = torch.randn(B, N, 4, generator=gen, dtype=torch.float64)
    return Gaussians(
        means=torch.randn(B, N, 3, generator=gen, dtype=torch.float64).to(dtype),
        scales=torch.empty(B, N, 3, dtype=torch.float64).uniform_(1e-3, 0.2, generator=gen).to(dtype),
        quats=(quats / quats.norm(dim=-1, keepdim=True)).to(dtype),
        opacities=torch.empty(B, N, dtype=torch.float64).uniform_(0.05, 0.95, generator=gen).to(dtype),
        colors=torch.empty(B, N, 3, dtype=torch.float64).uniform_(0.02, 0.98, generator=gen).to(dtype),
    )


def reference_fps(points: np.ndarray, k: int, start: int, valid: np.ndarray) -> list[int]:
    """Greedy FPS by brute force: recompute every candidate's distance to the whole chosen set each step."""
    pts = points.astype(np.float64).tolist()
    chosen = [start]
    while len(chosen) < k:
        best, best_dist = -1, -1.0
        for j, p in enumerate(pts):
            if not valid[j] or j in chosen:
                continue
            dist = min(sum((a - b) ** 2 for a, b in zip(p, pts[c])) for c in chosen)
            if dist > best_dist:
                best, best_dist = j, dist
        chosen.append(best)
    return chosen


def covering_radius(points: Tensor, subset: Tensor) -> float:
    """Largest distance from any point ``[N, 3]`` to its nearest member of the subset ``[K]``."""
    return torch.cdist(points, points[subset]).min(dim=1).values.max().item()


# ---------------------------------------------------------------------------------------------- FPS


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize(("B", "N", "k"), [(1, 50, 10), (3, 64, 16), (2, 30, 20)])
def test_fps_matches_bruteforce_reference(B: int, N: int, k: int, masked: bool, dtype: torch.dtype) -> None:
    """Batched FPS picks exactly the brute-force greedy sequence, per scene, with masks and start indices."""
    gen = torch.Generator().manual_seed(B * 1000 + N)
    points = torch.rand(B, N, 3, generator=gen, dtype=torch.float64)
    mask = torch.rand(B, N, generator=gen) < 0.7 if masked else torch.ones(B, N, dtype=torch.bool)
    mask[:, :k] = True  # enough valid points in every scene
    start = torch.stack([torch.nonzero(m)[torch.randint(int(m.sum()), (1,), generator=gen)][0, 0] for m in mask])
    got = farthest_point_sample(points.to(dtype), k, start=start, mask=mask if masked else None)
    assert got.dtype == torch.int64 and got.shape == (B, k)
    for b in range(B):
        expected = reference_fps(points[b].numpy(), k, int(start[b]), mask[b].numpy())
        assert got[b].tolist() == expected


@pytest.mark.parametrize("start", [0, 7, torch.tensor([3, 0, 11])])
def test_fps_first_pick_is_start_and_picks_are_distinct(start: Tensor | int) -> None:
    """The first index is the given start and no index repeats within a scene."""
    points = torch.rand(3, 40, 3, generator=torch.Generator().manual_seed(1))
    got = farthest_point_sample(points, 40, start=start)
    assert torch.equal(got[:, 0], torch.as_tensor(start).expand(3))
    assert all(len(set(row.tolist())) == 40 for row in got)


def test_fps_on_duplicates_covers_each_position_before_repeating_one() -> None:
    """With repeated positions FPS takes each distinct position once, then distinct duplicate indices."""
    corners = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    points = corners.repeat(4, 1)[None]  # [1, 12, 3], index i sits at corner i % 3
    got = farthest_point_sample(points, 9)[0]
    assert sorted(i % 3 for i in got[:3].tolist()) == [0, 1, 2]
    assert len(set(got.tolist())) == 9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fps_covering_radius_beats_random_subsets(seed: int) -> None:
    """FPS's covering radius is no worse than that of any of 20 random subsets of the same size."""
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(1, 400, 3, generator=gen)
    fps_radius = covering_radius(points[0], farthest_point_sample(points, 24)[0])
    random_radii = [covering_radius(points[0], torch.randperm(400, generator=gen)[:24]) for _ in range(20)]
    assert fps_radius <= min(random_radii)


def test_fps_masked_points_are_never_picked() -> None:
    """Masked-out points stay out even when they are the farthest ones."""
    points = torch.rand(2, 30, 3, generator=torch.Generator().manual_seed(3))
    points[:, 20:] += 100.0  # far away, but masked
    mask = torch.arange(30).expand(2, 30) < 20
    got = farthest_point_sample(points, 20, mask=mask)
    assert (got < 20).all() and all(sorted(row.tolist()) == list(range(20)) for row in got)


def test_fps_docstring_example() -> None:
    """The documented 1-D example picks the ends first, then the midpoint."""
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0.5, 0, 0]]])
    assert farthest_point_sample(pts, 3).tolist() == [[0, 1, 3]]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k": 0}, "k must be a positive int"),
        ({"k": -2}, "k must be a positive int"),
        ({"k": 2.0}, "k must be a positive int"),
        ({"k": 11}, "exceeds the number of points"),
        ({"points": torch.rand(10, 3)}, r"points must be \[B, N, 3\]"),
        ({"points": torch.rand(2, 10, 2)}, r"points must be \[B, N, 3\]"),
        ({"points": torch.ones(2, 10, 3, dtype=torch.int64)}, "floating-point"),
        ({"start": 10}, r"start indices must lie in \[0, N=10\)"),
        ({"start": -1}, r"start indices must lie in \[0, N=10\)"),
        ({"start": torch.tensor([0, 1, 2])}, r"\[B=2\] tensor"),
        ({"start": torch.tensor([0.0, 1.0])}, "integer tensor"),
        ({"mask": torch.ones(2, 9, dtype=torch.bool)}, r"mask must be a \[B=2, N=10\] bool"),
        ({"mask": torch.ones(2, 10)}, r"mask must be a \[B=2, N=10\] bool"),
        ({"mask": torch.arange(10).expand(2, 10) < 3, "k": 4}, "exceeds the number of valid points"),
        ({"mask": torch.arange(10).expand(2, 10) > 0}, "valid \\(unmasked\\)"),
    ],
)
def test_fps_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    """Each bad argument gives a ValueError naming the problem."""
    args = {"points": torch.rand(2, 10, 3), "k": 3, **kwargs}
    with pytest.raises(ValueError, match=match):
        farthest_point_sample(**args)


def test_fps_gaussians_keeps_the_sampled_splats() -> None:
    """fps_gaussians returns the Gaussians at the FPS indices of their centres, every field gathered."""
    g = random_gaussians(2, 50, seed=4)
    mask = torch.rand(2, 50, generator=torch.Generator().manual_seed(5)) < 0.8
    mask[:, 0] = True
    idx = farthest_point_sample(g.means, 12, mask=mask)
    sampled = fps_gaussians(g, 12, mask=mask)
    assert sampled.num_splats == 12
    for name in FIELDS:
        full = getattr(g, name)
        expected = torch.stack([full[b, idx[b]] for b in range(2)])
        assert torch.equal(getattr(sampled, name), expected)


# ---------------------------------------------------------------------------------------------- PLY


def write_vertices(path: Path, columns: dict[str, np.ndarray], element: str = "vertex") -> None:
    """Write a binary PLY with one element of float32 scalar properties, bypassing save_ply."""
    n = len(next(iter(columns.values())))
    data = np.zeros(n, dtype=[(name, "<f4") for name in columns])
    for name, values in columns.items():
        data[name] = values
    PlyData([PlyElement.describe(data, element)], byte_order="<").write(str(path))


def standard_columns(path: Path) -> dict[str, np.ndarray]:
    """Every property of a file written by save_ply, as float32 columns."""
    vertex = PlyData.read(str(path))["vertex"]
    return {prop.name: np.array(vertex[prop.name]) for prop in vertex.properties}


@pytest.mark.parametrize(("B", "N", "index"), [(1, 1, None), (1, 257, None), (3, 40, 2), (3, 40, -3)])
def test_ply_round_trip_is_exact_to_float32(tmp_path: Path, B: int, N: int, index: int | None) -> None:
    """save_ply then load_ply gives back the same scene within float32 rounding."""
    g = random_gaussians(B, N, seed=N)
    loaded = load_ply(save_ply(tmp_path / "scene.ply", g, index=index))
    scene = g[0 if index is None else index]
    assert loaded.batch_size == 1 and loaded.dtype == torch.float32
    for name in FIELDS:
        torch.testing.assert_close(getattr(loaded, name), getattr(scene, name), rtol=1e-6, atol=1e-6)


def test_ply_layout_is_the_standard_3dgs_one(tmp_path: Path) -> None:
    """Binary little-endian, one vertex element, float32 properties in the standard order, pre-activation."""
    g = random_gaussians(1, 16, seed=7)
    path = save_ply(tmp_path / "scene.ply", g)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 16\n")
    ply = PlyData.read(str(path))
    assert [e.name for e in ply.elements] == ["vertex"]
    assert [p.name for p in ply["vertex"].properties] == STANDARD_3DGS_PROPERTIES
    assert {p.val_dtype for p in ply["vertex"].properties} == {"f4"}
    cols = standard_columns(path)
    as64 = {name: getattr(g, name)[0].double().numpy() for name in FIELDS}
    p = as64["opacities"]
    np.testing.assert_allclose(cols["opacity"], np.log(p / (1 - p)), rtol=1e-6, atol=1e-6)
    for i in range(3):
        np.testing.assert_allclose(cols[f"scale_{i}"], np.log(as64["scales"][:, i]), rtol=1e-6)
        np.testing.assert_allclose(cols[f"f_dc_{i}"], (as64["colors"][:, i] - 0.5) / C0, rtol=1e-6, atol=1e-6)
    for i in range(4):
        np.testing.assert_allclose(cols[f"rot_{i}"], as64["quats"][:, i], rtol=1e-6)
    zero_names = ["nx", "ny", "nz"] + [f"f_rest_{i}" for i in range(45)]
    assert all((cols[name] == 0).all() for name in zero_names)


def test_ply_saturated_opacities_stay_finite(tmp_path: Path) -> None:
    """Opacities of exactly 0 and 1 are stored as finite logits and load back within 2e-6."""
    g = random_gaussians(1, 2, seed=8)
    g.opacities = torch.tensor([[0.0, 1.0]])
    path = save_ply(tmp_path / "scene.ply", g)
    assert np.isfinite(standard_columns(path)["opacity"]).all()
    torch.testing.assert_close(load_ply(path).opacities, g.opacities, rtol=0, atol=2e-6)


def test_ply_load_normalises_quats_and_clamps_colours(tmp_path: Path) -> None:
    """Non-unit rotations come back unit with the same direction; DC colours outside [0, 1] are clamped."""
    g = random_gaussians(1, 4, seed=9)
    cols = standard_columns(save_ply(tmp_path / "scene.ply", g))
    for i in range(4):
        cols[f"rot_{i}"] = cols[f"rot_{i}"] * 3.0
    cols["f_dc_0"] = np.array([10.0, -10.0, 0.0, 0.0], dtype=np.float32)
    write_vertices(tmp_path / "edited.ply", cols)
    loaded = load_ply(tmp_path / "edited.ply")
    torch.testing.assert_close(loaded.quats, g.quats, rtol=1e-6, atol=1e-6)
    assert loaded.colors[0, :, 0].tolist()[:3] == [1.0, 0.0, 0.5]


@pytest.mark.parametrize("cut", [5, 60, 900, -3])
def test_ply_truncated_file_is_rejected(tmp_path: Path, cut: int) -> None:
    """A file cut anywhere, in the header or in the data, gives a ValueError naming the file."""
    data = save_ply(tmp_path / "scene.ply", random_gaussians(1, 8)).read_bytes()
    bad = tmp_path / "truncated.ply"
    bad.write_bytes(data[:cut])
    with pytest.raises(ValueError, match=r"truncated\.ply: not a readable PLY file .*end-of-file"):
        load_ply(bad)


def test_ply_garbage_file_is_rejected(tmp_path: Path) -> None:
    """Bytes that are not a PLY header give a ValueError naming the file."""
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match=r"garbage\.ply: not a readable PLY file"):
        load_ply(bad)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ("drop:opacity", r"lacks properties \['opacity'\]"),
        ("drop:rot_3", r"lacks properties \['rot_3'\]"),
        ("nan:scale_1", "property 'scale_1' has 1 non-finite"),
        ("inf:x", "property 'x' has 1 non-finite"),
        ("zero_rot", "all-zero rotation"),
        ("huge_scale", "scales contains NaN or inf"),
        ("rename", r"expected a 'vertex' element, found elements \['points'\]"),
    ],
)
def test_ply_invalid_content_is_rejected(tmp_path: Path, edit: str, match: str) -> None:
    """Missing properties, non-finite values, degenerate rotations and wrong elements each name file and problem."""
    cols = standard_columns(save_ply(tmp_path / "scene.ply", random_gaussians(1, 5)))
    kind, _, name = edit.partition(":")
    element = "vertex"
    if kind == "drop":
        del cols[name]
    elif kind in ("nan", "inf"):
        cols[name][2] = np.nan if kind == "nan" else np.inf
    elif kind == "zero_rot":
        for i in range(4):
            cols[f"rot_{i}"][1] = 0.0
    elif kind == "huge_scale":
        cols["scale_0"][0] = 100.0  # exp overflows float32
    else:
        element = "points"
    write_vertices(tmp_path / "bad.ply", cols, element=element)
    with pytest.raises(ValueError, match=rf"bad\.ply: .*{match}"):
        load_ply(tmp_path / "bad.ply")


def test_ply_loads_files_without_normals_or_higher_sh(tmp_path: Path) -> None:
    """Files of SH degree 0 without normals (as some exporters write) load to the same Gaussians."""
    g = random_gaussians(1, 6, seed=10)
    cols = standard_columns(save_ply(tmp_path / "scene.ply", g))
    kept = {k: v for k, v in cols.items() if not k.startswith(("n", "f_rest_"))}
    write_vertices(tmp_path / "dc_only.ply", kept)
    torch.testing.assert_close(load_ply(tmp_path / "dc_only.ply").means, g.means)


def test_ply_atomic_write_leaves_only_the_file(tmp_path: Path) -> None:
    """Saving (and overwriting) leaves no temporary file; a failed replace cleans its temporary up."""
    save_ply(tmp_path / "scene.ply", random_gaussians(1, 3, seed=1))
    save_ply(tmp_path / "scene.ply", random_gaussians(1, 5, seed=2))
    assert [p.name for p in tmp_path.iterdir()] == ["scene.ply"]
    assert load_ply(tmp_path / "scene.ply").num_splats == 5
    (tmp_path / "taken.ply").mkdir()
    with pytest.raises(OSError):
        save_ply(tmp_path / "taken.ply", random_gaussians(1, 3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.ply", "taken.ply"]


def test_ply_save_rejects_bad_requests(tmp_path: Path) -> None:
    """Several scenes without an index, an index out of range and a missing folder are refused."""
    g = random_gaussians(2, 3)
    with pytest.raises(ValueError, match="B=2: pass index="):
        save_ply(tmp_path / "scene.ply", g)
    with pytest.raises(IndexError, match="out of range for B=2"):
        save_ply(tmp_path / "scene.ply", g, index=2)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_ply(tmp_path / "missing" / "scene.ply", g, index=0)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- Gaussians


def test_pack_unpack_round_trip_and_layout() -> None:
    """pack follows PACKED_LAYOUT channel by channel and unpack inverts it, also for an unbatched [N, 14]."""
    g = random_gaussians(2, 7, seed=11)
    packed = g.pack()
    assert packed.shape == (2, 7, 14) and len(PACKED_LAYOUT) == 14
    channels = dict(zip(PACKED_LAYOUT, packed.unbind(-1)))
    for i, axis in enumerate("xyz"):
        assert torch.equal(channels[axis], g.means[..., i])
        assert torch.equal(channels[f"s{axis}"], g.scales[..., i])
        assert torch.equal(channels[f"q{axis}"], g.quats[..., i + 1])
        assert torch.equal(channels["rgb"[i]], g.colors[..., i])
    assert torch.equal(channels["qw"], g.quats[..., 0]) and torch.equal(channels["opacity"], g.opacities)
    assert torch.equal(Gaussians.unpack(packed).pack(), packed)
    assert torch.equal(Gaussians.unpack(packed[1]).pack(), packed[1:])


def _corrupt(g: Gaussians, name: str, how: str) -> dict[str, Tensor]:
    """The fields of g with one of them broken in the named way."""
    values = {f: getattr(g, f).clone() for f in FIELDS}
    value = values[name]
    if how == "nan":
        value.view(-1)[0] = float("nan")
    elif how == "inf":
        value.view(-1)[0] = float("inf")
    elif how == "shape":
        value = value[..., :2] if name == "means" else value[:, :-1]
    elif how == "int":
        value = value.round().to(torch.int64)
    elif how == "float64":
        value = value.double()
    elif how == "low":
        value.view(-1)[0] = -0.1 if name != "quats" else 0.0
    elif how == "high":
        value.view(-1)[0] = 1.1 if name != "quats" else 2.0
    values[name] = value
    return values


@pytest.mark.parametrize(
    ("name", "how", "match"),
    [
        ("means", "nan", "means contains NaN"),
        ("colors", "inf", "colors contains NaN or inf"),
        ("means", "shape", r"means must be \[B, N, 3\]"),
        ("scales", "shape", r"scales must be \[2, 4, 3\]"),
        ("opacities", "shape", r"opacities must be \[2, 4\]"),
        ("scales", "low", "scales must be > 0"),
        ("quats", "high", "quats must have unit norm"),
        ("opacities", "low", r"opacities must lie in \[0, 1\]"),
        ("opacities", "high", r"opacities must lie in \[0, 1\]"),
        ("colors", "high", r"colors must lie in \[0, 1\]"),
        ("colors", "int", "colors must be a floating-point tensor"),
        ("scales", "float64", "scales is torch.float64 but means are torch.float32"),
    ],
)
def test_validation_names_the_field(name: str, how: str, match: str) -> None:
    """Each invalid field gives a ValueError whose message names that field and the problem."""
    with pytest.raises(ValueError, match=match):
        Gaussians(**_corrupt(random_gaussians(2, 4, seed=12), name, how))


def test_select_with_indices_and_masks() -> None:
    """select gathers per scene by [B, K] indices; an equal-count [B, N] mask keeps points in index order."""
    g = random_gaussians(2, 6, seed=13)
    idx = torch.tensor([[5, 0, 2], [1, 1, 4]])
    picked = g.select(idx)
    for name in FIELDS:
        full = getattr(g, name)
        assert torch.equal(getattr(picked, name), torch.stack([full[0, idx[0]], full[1, idx[1]]]))
    assert torch.equal(g.select(idx.to(torch.int32)).means, picked.means)
    mask = torch.tensor([[1, 0, 1, 0, 0, 1], [0, 1, 1, 1, 0, 0]], dtype=torch.bool)
    assert torch.equal(g.select(mask).pack(), g.select(torch.tensor([[0, 2, 5], [1, 2, 3]])).pack())


@pytest.mark.parametrize(
    ("index", "match"),
    [
        (torch.tensor([[0, 1], [1, 0]], dtype=torch.bool), r"must be \[B, N\] = \[2, 6\]"),
        (torch.eye(2, 6, dtype=torch.bool) | torch.tensor([[False] * 5 + [True], [False] * 6]), "same number"),
        (torch.tensor([[0, 6], [1, 2]]), r"index values must lie in \[0, N=6\)"),
        (torch.tensor([[0, 1]]), r"index must be \[B=2, K\]"),
        (torch.zeros(2, 2), "integer or bool"),
    ],
)
def test_select_rejects_bad_indices(index: Tensor, match: str) -> None:
    """Masks of the wrong shape or unequal counts, out-of-range or float indices give a ValueError."""
    with pytest.raises(ValueError, match=match):
        random_gaussians(2, 6).select(index)


def test_cat_on_scenes_and_splats() -> None:
    """cat stacks scenes along dim 0 and Gaussians along dim 1; other dims and empty lists are refused."""
    a, b = random_gaussians(2, 3, seed=14), random_gaussians(2, 5, seed=15)
    along_splats = Gaussians.cat([a, b], dim=1)
    assert along_splats.num_splats == 8 and torch.equal(along_splats.pack(), torch.cat([a.pack(), b.pack()], 1))
    c = random_gaussians(1, 3, seed=16)
    along_scenes = Gaussians.cat([a, c], dim=0)
    assert along_scenes.batch_size == 3 and torch.equal(along_scenes.pack(), torch.cat([a.pack(), c.pack()], 0))
    with pytest.raises(ValueError, match="dim must be 0"):
        Gaussians.cat([a, b], dim=2)
    with pytest.raises(ValueError, match="at least one"):
        Gaussians.cat([])


@pytest.mark.parametrize(
    ("index", "scenes"),
    [(0, [0]), (2, [2]), (-1, [2]), (-3, [0]), (slice(1, None), [1, 2]), ([2, 0], [2, 0]),
     (torch.tensor([True, False, True]), [0, 2])],
)
def test_getitem_selects_scenes(index: int | slice | list[int] | Tensor, scenes: list[int]) -> None:
    """Indexing picks scenes along B and an int keeps the batch dimension."""
    g = random_gaussians(3, 4, seed=17)
    assert torch.equal(g[index].pack(), g.pack()[scenes])


@pytest.mark.parametrize("index", [3, -4])
def test_getitem_out_of_range_raises(index: int) -> None:
    """An int scene index outside [-B, B) raises IndexError instead of returning an empty batch."""
    with pytest.raises(IndexError, match="out of range for B=3"):
        random_gaussians(3, 4)[index]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_to_dtype_converts_every_field(dtype: torch.dtype) -> None:
    """to(dtype) converts all fields and keeps the values up to that dtype's rounding."""
    g = random_gaussians(2, 5, seed=18)
    converted = g.to(dtype=dtype)
    assert converted.dtype == dtype and all(getattr(converted, f).dtype == dtype for f in FIELDS)
    torch.testing.assert_close(converted.pack().float(), g.pack(), rtol=2e-3, atol=1e-3)


def _rotate(quats: Tensor, vectors: Tensor) -> Tensor:
    """Rotate ``[..., 3]`` vectors by ``[..., 4]`` wxyz quaternions as q v q* (Hamilton products)."""

    def mul(p: Tensor, q: Tensor) -> Tensor:
        pw, px, py, pz = p.unbind(-1)
        qw, qx, qy, qz = q.unbind(-1)
        return torch.stack(
            [
                pw * qw - px * qx - py * qy - pz * qz,
                pw * qx + px * qw + py * qz - pz * qy,
                pw * qy - px * qz + py * qw + pz * qx,
                pw * qz + px * qy - py * qx + pz * qw,
            ],
            dim=-1,
        )

    pure = torch.cat([torch.zeros_like(vectors[..., :1]), vectors], dim=-1)
    conjugate = quats * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=quats.dtype)
    return mul(mul(quats, pure), conjugate)[..., 1:]


def test_covariances_match_rotated_axes() -> None:
    """covariances equal sum_i s_i^2 (q e_i q*)(q e_i q*)^T, built from quaternion products."""
    g = random_gaussians(2, 9, seed=19, dtype=torch.float64)
    expected = torch.zeros(2, 9, 3, 3, dtype=torch.float64)
    for i in range(3):
        axis = torch.zeros(2, 9, 3, dtype=torch.float64)
        axis[..., i] = 1.0
        rotated = _rotate(g.quats, axis)
        expected += g.scales[..., i, None, None] ** 2 * rotated[..., :, None] * rotated[..., None, :]
    torch.testing.assert_close(g.covariances(), expected)


def test_quat_to_rotmat_is_a_proper_rotation() -> None:
    """Rotation matrices are orthonormal with det 1, agree with q v q*, and 90 degrees about z maps x to y."""
    quats = random_gaussians(1, 64, seed=20, dtype=torch.float64).quats[0]
    R = quat_to_rotmat(quats)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(64, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))
    vectors = torch.randn(64, 3, generator=torch.Generator().manual_seed(21), dtype=torch.float64)
    torch.testing.assert_close((R @ vectors[..., None])[..., 0], _rotate(quats, vectors))
    quarter_turn = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    torch.testing.assert_close(quat_to_rotmat(quarter_turn) @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]))


@pytest.mark.parametrize("masked", [False, True])
def test_fps_compiled_path_matches_torch_path(masked: bool) -> None:
    """The fpsample path (CPU float32) and the vectorised torch path pick the same sequence."""
    from gwm_gym.splats.fps import _fps_fpsample, _fps_torch

    gen = torch.Generator().manual_seed(3)
    points = torch.rand(3, 700, 3, generator=gen)
    mask = torch.rand(3, 700, generator=gen) > 0.3 if masked else None
    start = torch.tensor([0, 5, 9]) if not masked else mask.float().argmax(dim=1)
    torch.testing.assert_close(_fps_fpsample(points, 300, start, mask), _fps_torch(points, 300, start, mask))
