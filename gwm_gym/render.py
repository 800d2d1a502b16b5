"""Differentiable 3D Gaussian splat rasterizer: a tiled PyTorch path, gsplat's CUDA path, an all-pairs reference.

Dimensions: B scenes, N Gaussians per scene, C cameras, H x W pixels, I = B * C images, K tiles per image,
P = tile_size**2 pixels per tile, A active tiles, D Gaussians per depth chunk.

Maths (3DGS / EWA splatting): camera-space covariance W Sigma W^T, screen covariance
J W Sigma W^T J^T + eps2d * I with the perspective Jacobian J at the Gaussian centre (its x/z and y/z clamped
to 1.3 times the half field of view, as 3DGS and gsplat do, so splats far outside the image stay bounded),
alpha_i = min(alpha_max, opacity_i * exp(-0.5 d^T Sigma2d^-1 d)) at pixel centres (u + 0.5, v + 0.5), skipped
below alpha_min, composited front to back in camera-z order: colour = sum_i c_i alpha_i T_i. A pixel stops
before the first splat that would take its transmittance below min_transmittance.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from gwm_gym.camera import Camera
from gwm_gym.splats import Gaussians

BACKENDS = ("auto", "torch", "gsplat")
_FOV_MARGIN = 0.3  # Jacobian evaluated at most 30 % of the half field of view beyond the image edge
_BIN_MARGIN = 1e-3  # pixels added to each splat's bounding box so rounding never drops a pixel it reaches
_GSPLAT_CONSTANTS = {"alpha_min": 1 / 255, "alpha_max": 0.999, "min_transmittance": 1e-4}  # compiled in gsplat


@dataclass(frozen=True)
class RenderConfig:
    """Rasterizer options.

    Attributes:
        tile_size: tile edge in pixels for binning (torch path) and gsplat's tiles.
        depth_chunk: Gaussians composited per step of the torch path, front to back. Both only schedule the same
            maths (the frames agree to float rounding); 4 and 16 drew a dream's 64x64 frames fastest of the
            settings ``bench/render_tiles.py`` compares, forward and backward.
        min_transmittance: a pixel stops before the splat that would take its transmittance below this.
        eps2d: low-pass dilation added to the screen covariance, pixels^2.
        near: Gaussians with camera z below this are culled, metres.
        alpha_min: per-splat alpha below this is skipped.
        alpha_max: per-splat alpha is clamped to this, < 1.
        backend: ``"auto"`` (gsplat when installed and the tensors are on CUDA, else torch), ``"torch"`` or
            ``"gsplat"``.
    """

    tile_size: int = 4
    depth_chunk: int = 16
    min_transmittance: float = 1e-4
    eps2d: float = 0.3
    near: float = 0.01
    alpha_min: float = 1 / 255
    alpha_max: float = 0.999
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.tile_size < 1 or self.depth_chunk < 1:
            raise ValueError(f"tile_size and depth_chunk must be >= 1, got {self.tile_size}, {self.depth_chunk}")
        if not 0 <= self.min_transmittance < 1:
            raise ValueError(f"min_transmittance must lie in [0, 1), got {self.min_transmittance}")
        if self.eps2d < 0 or self.near <= 0:
            raise ValueError(f"eps2d must be >= 0 and near > 0, got {self.eps2d}, {self.near}")
        if not 0 <= self.alpha_min < self.alpha_max < 1:
            raise ValueError(f"need 0 <= alpha_min < alpha_max < 1, got {self.alpha_min}, {self.alpha_max}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")


@dataclass
class RenderOutput:
    """Rendered images.

    Attributes:
        rgb: ``[B, C, H, W, 3]`` in [0, 1], composited over the background.
        depth: ``[B, C, H, W]`` expected camera z in metres, sum(w_i z_i) / alpha where alpha > 0, else 0.
        alpha: ``[B, C, H, W]`` accumulated opacity in [0, 1].
    """

    rgb: Tensor
    depth: Tensor
    alpha: Tensor


def rasterize(
    gaussians: Gaussians,
    camera: Camera,
    background: Tensor | None = None,
    config: RenderConfig = RenderConfig(),
) -> RenderOutput:
    """Render every scene from every camera, differentiably in all Gaussian parameters.

    Args:
        gaussians: B scenes of N Gaussians (world coordinates, metres).
        camera: C cameras on the Gaussians' device; its matrices are cast to the Gaussians' dtype.
        background: rgb ``[3]`` or image ``[B, C, H, W, 3]`` in the Gaussians' dtype and device; black if None.
        config: rasterizer options; ``config.backend`` picks the path.

    Returns:
        :class:`RenderOutput` with ``[B, C, H, W, ...]`` tensors.

    Raises:
        ValueError: Gaussian fields of mixed dtypes, camera or background on another device, a background of
            the wrong shape or dtype, or ``backend="gsplat"`` with CPU tensors or constants gsplat cannot use.
        ImportError: ``backend="gsplat"`` without gsplat installed.

    Example:
        >>> cam = Camera.look_at(eye=[0, -1.0, 0], target=[0, 0, 0], fovy_deg=60, width=32, height=24)
        >>> g = Gaussians.unpack(torch.tensor([[0, 0, 0, .05, .05, .05, 1, 0, 0, 0, .9, 1, 0, 0]]))
        >>> out = rasterize(g, cam, config=RenderConfig(backend="torch"))
        >>> out.rgb.shape, out.alpha.shape
        (torch.Size([1, 1, 24, 32, 3]), torch.Size([1, 1, 24, 32]))
    """
    camera, background = _check_inputs(gaussians, camera, background)
    with torch.autocast(gaussians.device.type, enabled=False):  # projections in the Gaussians' dtype, not bf16
        if _choose_backend(gaussians, config) == "gsplat":
            rgb, depth, alpha = _rasterize_gsplat(gaussians, camera, config)
        else:
            rgb, depth, alpha = _rasterize_tiles(gaussians, camera, config)
        return _composite(rgb, depth, alpha, background)


def rasterize_reference(
    gaussians: Gaussians,
    camera: Camera,
    background: Tensor | None = None,
    config: RenderConfig = RenderConfig(),
) -> RenderOutput:
    """All-pairs reference of :func:`rasterize`: every pixel against every Gaussian, one full depth sort.

    Same arguments, maths and output; ``config.tile_size``, ``depth_chunk`` and ``backend`` are unused.
    Memory grows as B * C * H * W * N: meant for tests and as the baseline in ``bench/render.py``.
    """
    camera, background = _check_inputs(gaussians, camera, background)
    B = gaussians.batch_size
    H, W = camera.height, camera.width
    rot, trans = camera.world_to_cam[:, :3, :3], camera.world_to_cam[:, :3, 3]  # [C,3,3], [C,3]
    cam_pts = torch.einsum("cij,bnj->bcni", rot, gaussians.means) + trans[None, :, None]  # [B,C,N,3]
    z = cam_pts[..., 2]
    visible = z > config.near
    z = torch.where(visible, z, torch.ones_like(z))
    fx, fy, cx, cy = (camera.K[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))  # [C,1]
    uv = torch.stack([fx * cam_pts[..., 0] / z + cx, fy * cam_pts[..., 1] / z + cy], dim=-1)  # [B,C,N,2]
    margin_x, margin_y = _FOV_MARGIN * W / (2 * fx), _FOV_MARGIN * H / (2 * fy)
    tx = z * (cam_pts[..., 0] / z).clamp(-(cx / fx + margin_x), (W - cx) / fx + margin_x)
    ty = z * (cam_pts[..., 1] / z).clamp(-(cy / fy + margin_y), (H - cy) / fy + margin_y)
    jac = torch.zeros(*z.shape, 2, 3, dtype=z.dtype, device=z.device)  # [B,C,N,2,3]
    jac[..., 0, 0], jac[..., 0, 2] = fx / z, -fx * tx / z**2
    jac[..., 1, 1], jac[..., 1, 2] = fy / z, -fy * ty / z**2
    jw = jac @ rot[None, :, None]  # [B,C,N,2,3]
    cov2d = jw @ gaussians.covariances()[:, None] @ jw.transpose(-1, -2)
    cov2d = cov2d + config.eps2d * torch.eye(2, dtype=z.dtype, device=z.device)
    precision = torch.linalg.inv(cov2d)  # [B,C,N,2,2]

    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    pixels = torch.stack([u, v], dim=-1).reshape(-1, 2).to(z)  # [HW,2]
    d = pixels[None, None, :, None] - uv[:, :, None]  # [B,C,HW,N,2]
    maha = torch.einsum("bcpni,bcnij,bcpnj->bcpn", d, precision, d)
    alpha = (gaussians.opacities[:, None, None] * torch.exp(-0.5 * maha)).clamp(max=config.alpha_max)
    alpha = torch.where((alpha >= config.alpha_min) & visible[:, :, None], alpha, torch.zeros_like(alpha))

    order = torch.argsort(torch.where(visible, z, torch.inf), dim=-1, stable=True)  # [B,C,N]
    alpha = alpha.gather(-1, order[:, :, None].expand(-1, -1, H * W, -1))
    colors = gaussians.colors[:, None].expand(-1, len(camera), -1, -1).gather(2, order[..., None].expand(-1, -1, -1, 3))
    trans_after = torch.cumprod(1 - alpha, dim=-1)  # [B,C,HW,N] transmittance after each splat
    trans_before = torch.cat([torch.ones_like(alpha[..., :1]), trans_after[..., :-1]], dim=-1)
    alive = trans_after >= config.min_transmittance  # a prefix along N: transmittance only falls
    weights = torch.where(alive, alpha * trans_before, torch.zeros_like(alpha))
    rgb = torch.einsum("bcpn,bcnk->bcpk", weights, colors)
    depth_sum = torch.einsum("bcpn,bcn->bcp", weights, z.gather(-1, order))
    acc = 1 - torch.where(alive, 1 - alpha, torch.ones_like(alpha)).prod(dim=-1)
    shape = (B, len(camera), H, W)
    return _composite(rgb.reshape(*shape, 3), depth_sum.reshape(shape), acc.reshape(shape), background)


def _check_inputs(gaussians: Gaussians, camera: Camera, background: Tensor | None) -> tuple[Camera, Tensor | None]:
    """Validate devices, dtypes and the background; return the camera in the Gaussians' dtype."""
    dtypes = {name: getattr(gaussians, name).dtype for name in ("means", "scales", "quats", "opacities", "colors")}
    if len(set(dtypes.values())) > 1:
        raise ValueError(f"all Gaussian fields must share one dtype, got {dtypes}")
    if camera.K.device != gaussians.device or camera.world_to_cam.device != gaussians.device:
        raise ValueError(f"camera is on {camera.K.device} but the Gaussians are on {gaussians.device}")
    camera = camera.to(dtype=gaussians.dtype)
    if background is None:
        return camera, None
    image_shape = (gaussians.batch_size, len(camera), camera.height, camera.width, 3)
    if tuple(background.shape) not in ((3,), image_shape):
        raise ValueError(f"background must be [3] or {list(image_shape)}, got {list(background.shape)}")
    if background.device != gaussians.device or background.dtype != gaussians.dtype:
        raise ValueError(
            f"background is {background.dtype} on {background.device}, "
            f"the Gaussians are {gaussians.dtype} on {gaussians.device}"
        )
    return camera, background


def _choose_backend(gaussians: Gaussians, config: RenderConfig) -> str:
    """Resolve ``config.backend`` to ``"torch"`` or ``"gsplat"``."""
    gsplat_constants = all(math.isclose(getattr(config, k), v) for k, v in _GSPLAT_CONSTANTS.items())
    if config.backend == "auto":
        usable = gaussians.device.type == "cuda" and gsplat_constants
        return "gsplat" if usable and importlib.util.find_spec("gsplat") is not None else "torch"
    if config.backend == "gsplat":
        if gaussians.device.type != "cuda":
            raise ValueError(f"backend='gsplat' needs CUDA tensors, the Gaussians are on {gaussians.device}")
        if not gsplat_constants:
            raise ValueError(f"backend='gsplat' has fixed {_GSPLAT_CONSTANTS}, the config differs")
    return config.backend


def _composite(rgb: Tensor, depth_sum: Tensor, alpha: Tensor, background: Tensor | None) -> RenderOutput:
    """Normalise depth by alpha and lay the premultiplied colour over the background."""
    depth = depth_sum / torch.where(alpha > 0, alpha, torch.ones_like(alpha))
    if background is not None:
        rgb = rgb + (1 - alpha[..., None]) * background
    return RenderOutput(rgb=rgb, depth=depth, alpha=alpha)


def _project(gaussians: Gaussians, camera: Camera, config: RenderConfig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Screen-space splats for every image.

    Returns:
        ``means2d [B,C,N,2]`` pixels, ``cov2d [B,C,N,3]`` (xx, xy, yy, pixels^2, dilated by eps2d),
        ``z [B,C,N]`` camera depth in metres (1 where culled), ``visible [B,C,N]`` bool (z > near).
    """
    W, H = camera.width, camera.height
    rot, trans = camera.world_to_cam[:, :3, :3], camera.world_to_cam[:, :3, 3]
    x, y, z = (torch.einsum("cij,bnj->bcni", rot, gaussians.means) + trans[None, :, None]).unbind(-1)
    visible = z > config.near
    z = torch.where(visible, z, torch.ones_like(z))  # culled splats get a harmless depth, so no inf gradients
    fx, fy, cx, cy = (camera.K[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))  # [C,1]
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    lim_x, lim_y = _FOV_MARGIN * W / (2 * fx), _FOV_MARGIN * H / (2 * fy)
    xz = (x / z).clamp(-(cx / fx + lim_x), (W - cx) / fx + lim_x)
    yz = (y / z).clamp(-(cy / fy + lim_y), (H - cy) / fy + lim_y)
    # Rows of J W: J = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]] at the clamped centre.
    row_u = (fx / z)[..., None] * (rot[None, :, None, 0] - xz[..., None] * rot[None, :, None, 2])  # [B,C,N,3]
    row_v = (fy / z)[..., None] * (rot[None, :, None, 1] - yz[..., None] * rot[None, :, None, 2])
    sigma = gaussians.covariances()[:, None]  # [B,1,N,3,3]
    su, sv = (sigma @ row_u[..., None]).squeeze(-1), (sigma @ row_v[..., None]).squeeze(-1)
    cov2d = torch.stack(
        [(row_u * su).sum(-1) + config.eps2d, (row_v * su).sum(-1), (row_v * sv).sum(-1) + config.eps2d], dim=-1
    )
    return means2d, cov2d, z, visible


def _bin(
    means2d: Tensor, cov2d: Tensor, z: Tensor, visible: Tensor, opacities: Tensor, width: int, height: int,
    config: RenderConfig,
) -> tuple[Tensor, Tensor, Tensor]:
    """Assign splats to tiles by the box where their alpha can reach alpha_min; order each tile front to back.

    Args:
        means2d: ``[I, N, 2]``; cov2d: ``[I, N, 3]``; z, visible, opacities: ``[I, N]``.

    Returns:
        ``splat_ids [L_total]`` flat indices into I * N, grouped by tile and depth-sorted inside each tile;
        ``tile_start [I * K]`` and ``tile_count [I * K]`` locating each tile's run in ``splat_ids``.
    """
    I, N = z.shape  # noqa: E741 - I counts images (B x C), the module's dimension name
    ts = config.tile_size
    tiles_x, tiles_y = -(-width // ts), -(-height // ts)
    # alpha >= alpha_min needs d^T Sigma^-1 d <= 2 ln(opacity / alpha_min): an ellipse, boxed per axis.
    usable = visible & (opacities > 0) & (opacities >= config.alpha_min)
    if config.alpha_min > 0:
        q = (2 * torch.log(opacities / config.alpha_min)).clamp(min=0)
    else:
        q = torch.full_like(z, torch.inf)
    reach_x = torch.sqrt(q * cov2d[..., 0]) + _BIN_MARGIN
    reach_y = torch.sqrt(q * cov2d[..., 2]) + _BIN_MARGIN

    def pixel_span(centre: Tensor, reach: Tensor, size: int) -> tuple[Tensor, Tensor]:
        lo = torch.ceil((centre - reach - 0.5).clamp(-1, size)).long().clamp(min=0)
        hi = torch.floor((centre + reach - 0.5).clamp(-1, size)).long().clamp(max=size - 1)
        return lo, hi

    u_lo, u_hi = pixel_span(means2d[..., 0], reach_x, width)
    v_lo, v_hi = pixel_span(means2d[..., 1], reach_y, height)
    usable &= (u_lo <= u_hi) & (v_lo <= v_hi)
    tx_lo, ty_lo = u_lo // ts, v_lo // ts
    span_x = torch.where(usable, u_hi // ts - tx_lo + 1, 0)
    span_y = torch.where(usable, v_hi // ts - ty_lo + 1, 0)

    order = torch.argsort(torch.where(usable, z, torch.inf), dim=1, stable=True)  # [I,N] front to back
    flat = (order + torch.arange(I, device=z.device)[:, None] * N).reshape(-1)  # sorted flat splat ids
    counts = (span_x * span_y).reshape(-1)[flat]
    src = torch.repeat_interleave(flat, counts)  # one entry per (splat, tile) pair
    local = torch.arange(src.numel(), device=z.device) - torch.repeat_interleave(counts.cumsum(0) - counts, counts)
    sx = span_x.reshape(-1)[src]
    tile_x = tx_lo.reshape(-1)[src] + local % sx
    tile_y = ty_lo.reshape(-1)[src] + local // sx
    tile_key = (src // N) * (tiles_x * tiles_y) + tile_y * tiles_x + tile_x
    splat_ids = src[torch.argsort(tile_key, stable=True)]  # stable: depth order survives inside each tile
    tile_count = torch.bincount(tile_key, minlength=I * tiles_x * tiles_y)
    return splat_ids, tile_count.cumsum(0) - tile_count, tile_count


def _rasterize_tiles(gaussians: Gaussians, camera: Camera, config: RenderConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Tiled front-to-back compositing in depth chunks; returns premultiplied rgb, sum(w z) and alpha."""
    B, N, C = gaussians.batch_size, gaussians.num_splats, len(camera)
    H, W, ts = camera.height, camera.width, config.tile_size
    I, tiles_x, tiles_y, P = B * C, -(-W // ts), -(-H // ts), ts * ts  # noqa: E741 - I counts images (B x C)
    K = tiles_x * tiles_y
    dev, dtype = gaussians.device, gaussians.dtype

    means2d, cov2d, z, visible = _project(gaussians, camera, config)
    opacities = gaussians.opacities[:, None].expand(B, C, N)
    det = cov2d[..., 0] * cov2d[..., 2] - cov2d[..., 1] ** 2
    conic = torch.stack([cov2d[..., 2], -cov2d[..., 1], cov2d[..., 0]], dim=-1) / det[..., None]  # Sigma2d^-1
    colors = gaussians.colors[:, None].expand(B, C, N, 3)
    # Per splat and image: u, v, conic (3), opacity, r, g, b, z, 1 (the last channel accumulates alpha).
    table = torch.cat(
        [means2d, conic, opacities[..., None], colors, z[..., None], torch.ones_like(z[..., None])], dim=-1
    ).reshape(I * N, 11)
    with torch.no_grad():
        splat_ids, tile_start, tile_count = _bin(
            means2d.reshape(I, N, 2), cov2d.reshape(I, N, 3), z.reshape(I, N), visible.reshape(I, N),
            opacities.reshape(I, N), W, H, config,
        )

    # The exponent is a quadratic in tile-local pixel coordinates (u, v in [0, tile_size]), so for every
    # (tile, splat) pair it is one row of 6 coefficients times the 6 monomials below: one matmul per chunk.
    offsets = torch.arange(P, device=dev)
    local_u, local_v = (offsets % ts).to(dtype) + 0.5, (offsets // ts).to(dtype) + 0.5
    monomials = torch.stack([local_u**2, local_u * local_v, local_v**2, local_u, local_v, torch.ones_like(local_u)])
    tile = torch.arange(K, device=dev)
    origin_u, origin_v = ((tile % tiles_x) * ts).to(dtype), ((tile // tiles_x) * ts).to(dtype)  # [K]
    outside = (origin_u[:, None] + local_u >= W) | (origin_v[:, None] + local_v >= H)  # [K,P]
    log_alpha_max = math.log(config.alpha_max)
    log_alpha_min = math.log(config.alpha_min) if config.alpha_min > 0 else -math.inf
    log_min_trans = math.log(config.min_transmittance) if config.min_transmittance > 0 else -math.inf

    active = torch.nonzero(tile_count > 0).squeeze(1)  # [A] tiles with work left
    log_trans = torch.zeros(active.numel(), P, dtype=dtype, device=dev)  # log transmittance across chunks
    done = outside[active % K]  # [A,P] pixels that composite nothing more
    slot = torch.arange(config.depth_chunk, device=dev)
    contributions, contributed_tiles = [], []
    chunk = 0
    while active.numel() > 0:
        position = chunk * config.depth_chunk + slot  # [D]
        in_list = position[None] < tile_count[active, None]  # [A,D]
        splat = table[splat_ids[(tile_start[active, None] + position).clamp(max=splat_ids.numel() - 1)]]
        mu = splat[..., 0] - origin_u[active % K, None]  # [A,D] centre relative to the tile origin
        mv = splat[..., 1] - origin_v[active % K, None]
        ixx, ixy, iyy = splat[..., 2], splat[..., 3], splat[..., 4]
        constant = torch.log(splat[..., 5]) - 0.5 * (ixx * mu**2 + 2 * ixy * mu * mv + iyy * mv**2)
        constant = torch.where(in_list, constant, -torch.inf)  # padding slots get alpha 0
        coef = torch.stack([-0.5 * ixx, -ixy, -0.5 * iyy, ixx * mu + ixy * mv, ixy * mu + iyy * mv, constant], -1)
        log_alpha = coef @ monomials  # [A,D,P] log(opacity) - 0.5 d^T Sigma2d^-1 d
        alpha = torch.exp(log_alpha.clamp(max=log_alpha_max))
        alpha = torch.where(log_alpha >= log_alpha_min, alpha, torch.zeros_like(alpha))
        log_keep = torch.log1p(-alpha)  # log(1 - alpha), finite as alpha <= alpha_max < 1
        log_after = log_keep.cumsum(1)
        with torch.no_grad():  # a prefix along D, as transmittance only falls
            alive = (log_trans[:, None] + log_after >= log_min_trans) & ~done[:, None]
        weights = torch.where(alive, alpha * torch.exp(log_trans[:, None] + log_after - log_keep), 0.0)
        contributions.append(torch.bmm(weights.transpose(1, 2), splat[..., 6:]))  # [A,P,5] rgb, sum w z, alpha
        contributed_tiles.append(active)
        log_trans = log_trans + (log_keep * alive).sum(1)
        done = done | ~alive[:, -1]
        chunk += 1
        more = (tile_count[active] > chunk * config.depth_chunk) & ~done.all(1)
        active, log_trans, done = active[more], log_trans[more], done[more]

    acc = torch.zeros(I * K, P, 5, dtype=dtype, device=dev)
    if contributions:
        acc = acc.index_add(0, torch.cat(contributed_tiles), torch.cat(contributions))
    image = acc.reshape(B, C, tiles_y, tiles_x, ts, ts, 5).permute(0, 1, 2, 4, 3, 5, 6)
    image = image.reshape(B, C, tiles_y * ts, tiles_x * ts, 5)[:, :, :H, :W]
    return image[..., :3], image[..., 3], image[..., 4]


def _rasterize_gsplat(gaussians: Gaussians, camera: Camera, config: RenderConfig) -> tuple[Tensor, Tensor, Tensor]:
    """gsplat's CUDA rasterizer, one scene per call (every gsplat release takes unbatched Gaussians).

    The background is composited by :func:`rasterize` for both paths, so gsplat renders over black.
    """
    try:
        import gsplat
    except ImportError as err:
        raise ImportError("backend='gsplat' needs the gsplat package: pip install gsplat") from err
    viewmats, Ks = camera.world_to_cam.float().contiguous(), camera.K.float().contiguous()
    rgb, depth, alpha = [], [], []
    for b in range(gaussians.batch_size):
        renders, alphas, _ = gsplat.rasterization(
            means=gaussians.means[b].float().contiguous(),
            quats=gaussians.quats[b].float().contiguous(),
            scales=gaussians.scales[b].float().contiguous(),
            opacities=gaussians.opacities[b].float().contiguous(),
            colors=gaussians.colors[b].float().contiguous(),
            viewmats=viewmats,
            Ks=Ks,
            width=camera.width,
            height=camera.height,
            near_plane=config.near,
            eps2d=config.eps2d,
            packed=False,
            tile_size=config.tile_size,
            render_mode="RGB+ED",
        )  # renders [C,H,W,4] (rgb, expected depth), alphas [C,H,W,1]
        rgb.append(renders[..., :3])
        alpha.append(alphas[..., 0])
        depth.append(renders[..., 3] * alphas[..., 0])  # back to sum(w z); _composite divides by alpha again
    dtype = gaussians.dtype
    return torch.stack(rgb).to(dtype), torch.stack(depth).to(dtype), torch.stack(alpha).to(dtype)
