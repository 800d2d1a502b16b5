"""Read and write Gaussians as .ply files in the standard 3D Gaussian Splatting layout.

One file holds one scene of N Gaussians as a ``vertex`` element with float32 properties, binary little-endian,
in the order of :data:`PLY_PROPERTIES`. Values are stored before activation, as splat viewers expect:
opacity as a logit, scales as logs, rotations as quaternions wxyz (``rot_0`` = w), colours as degree-0
spherical-harmonic coefficients ``f_dc = (rgb - 0.5) / SH_C0``; normals and the 45 higher-order SH
coefficients ``f_rest_*`` are written as zeros and ignored on load.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement, PlyParseError

from gwm_gym.atomic import write_atomic
from gwm_gym.splats.gaussians import Gaussians

SH_C0 = 0.28209479177387814
NUM_SH_REST = 45
PLY_PROPERTIES: tuple[str, ...] = (
    "x", "y", "z", "nx", "ny", "nz",
    *(f"f_dc_{i}" for i in range(3)),
    *(f"f_rest_{i}" for i in range(NUM_SH_REST)),
    "opacity",
    *(f"scale_{i}" for i in range(3)),
    *(f"rot_{i}" for i in range(4)),
)
# Properties load_ply needs; normals and f_rest_* may be absent (files with SH degree 0 omit them).
REQUIRED_PROPERTIES: tuple[str, ...] = tuple(
    name for name in PLY_PROPERTIES if not name.startswith(("nx", "ny", "nz", "f_rest_"))
)
# Opacities 0 and 1 have infinite logits; clamping to [eps, 1 - eps] keeps the file finite.
_OPACITY_EPS = 1e-6


def save_ply(path: str | os.PathLike, g: Gaussians, index: int | None = None) -> Path:
    """Write one scene to ``path`` atomically (see :func:`gwm_gym.atomic.write_atomic`).

    Args:
        path: destination file; its folder must exist. An existing file is replaced.
        g: Gaussians with B = 1, or any B when ``index`` is given.
        index: which scene of ``g`` to write; required when B > 1.

    Returns:
        The path written.

    Raises:
        ValueError: ``g`` holds several scenes and no ``index`` is given.
        IndexError: ``index`` is out of range.
        FileNotFoundError: the destination folder does not exist.

    Example:
        >>> save_ply("scene.ply", g[0])  # doctest: +SKIP
    """
    path = Path(path)
    if index is None:
        if g.batch_size != 1:
            raise ValueError(f"save_ply writes one scene, but g has B={g.batch_size}: pass index=")
    else:
        g = g[index]
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")

    # Activations are inverted in float64 so the float32 file keeps full precision.
    means, scales, quats, opacities, colors = (
        t[0].detach().to(device="cpu", dtype=torch.float64) for t in (g.means, g.scales, g.quats, g.opacities, g.colors)
    )
    columns = {
        **{axis: means[:, i] for i, axis in enumerate("xyz")},
        **{f"f_dc_{i}": (colors[:, i] - 0.5) / SH_C0 for i in range(3)},
        "opacity": torch.logit(opacities.clamp(_OPACITY_EPS, 1 - _OPACITY_EPS)),
        **{f"scale_{i}": scales[:, i].log() for i in range(3)},
        **{f"rot_{i}": quats[:, i] for i in range(4)},
    }
    vertices = np.zeros(g.num_splats, dtype=[(name, "<f4") for name in PLY_PROPERTIES])
    for name, column in columns.items():
        vertices[name] = column.numpy()
    ply = PlyData([PlyElement.describe(vertices, "vertex")], text=False, byte_order="<")

    return write_atomic(path, ply.write)


def load_ply(path: str | os.PathLike) -> Gaussians:
    """Read a 3DGS-layout .ply file (binary or ASCII) into float32 CPU Gaussians with B = 1.

    Opacities go through a sigmoid, scales through exp, quaternions are normalised and colours are
    ``clamp(f_dc * SH_C0 + 0.5, 0, 1)``; other properties and elements are ignored.

    Args:
        path: the .ply file.

    Returns:
        Gaussians ``[1, N]``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file and the problem: not a parseable PLY (corrupt or truncated), no ``vertex``
            element, missing properties, non-finite values, a zero quaternion, or scales that under- or
            overflow float32.
    """
    path = Path(path)
    try:
        with open(path, "rb") as stream:
            ply = PlyData.read(stream, mmap=False)
    except (PlyParseError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable PLY file ({exc})") from exc

    names = [element.name for element in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: expected a 'vertex' element, found elements {names}")
    vertex = ply["vertex"]
    present = {prop.name for prop in vertex.properties}
    missing = [name for name in REQUIRED_PROPERTIES if name not in present]
    if missing:
        raise ValueError(f"{path}: the vertex element lacks properties {missing}")

    columns: dict[str, torch.Tensor] = {}
    for name in REQUIRED_PROPERTIES:
        try:
            column = np.asarray(vertex[name], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: property '{name}' is not a numeric scalar ({exc})") from exc
        bad = int((~np.isfinite(column)).sum())
        if bad:
            raise ValueError(f"{path}: property '{name}' has {bad} non-finite values (NaN or inf)")
        columns[name] = torch.from_numpy(column)

    def stack(prefix: str, count: int) -> torch.Tensor:
        return torch.stack([columns[f"{prefix}{i}"] for i in range(count)], dim=-1)

    means = torch.stack([columns[axis] for axis in "xyz"], dim=-1)
    quats = stack("rot_", 4)
    norms = quats.norm(dim=-1, keepdim=True)
    if (norms == 0).any():
        raise ValueError(f"{path}: {int((norms == 0).sum())} vertices have an all-zero rotation rot_0..rot_3")
    values = {
        "means": means,
        "scales": stack("scale_", 3).exp(),
        "quats": quats / norms,
        "opacities": torch.sigmoid(columns["opacity"]),
        "colors": (stack("f_dc_", 3) * SH_C0 + 0.5).clamp(0.0, 1.0),
    }
    values = {name: value.to(torch.float32)[None] for name, value in values.items()}
    try:
        return Gaussians(**values)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
