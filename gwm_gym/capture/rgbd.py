"""One-pass offscreen RGB-D (and segmentation) rendering of MuJoCo cameras, made upright, with their Cameras.

Anti-aliasing is by supersampling: each camera renders s x s samples per pixel in one pass; colour is their
mean and depth the centre sample, so depth stays exact at the pixel centre where back-projection puts it.
(Multisampled GL buffers resolve depth to an off-centre sample, which was measured at 0.6 cm median error.)

Dimensions: C cameras, H x W pixels. A MuJoCo camera frame has x right, y up and z backward; the images and
:class:`~gwm_gym.camera.Camera` poses returned here use OpenCV axes (x right, y down, z forward). A camera whose
image "up" points to world down (MetaWorld's ``corner``) is turned 180 degrees so the world stands upright.
"""

from __future__ import annotations

import atexit
import os
import weakref

import mujoco
import numpy as np
import torch

from gwm_gym.camera import Camera

_MAX_SCENE_GEOMS = 10_000
HIDDEN_SITE_GROUP = 5
"""the site group that goal markers are moved to, which no image draws"""
# A camera is turned 180 degrees when its image up axis points below the horizon by more than this (the
# cosine with world up); top-down views (cosine near 0) keep MuJoCo's orientation.
_UPSIDE_DOWN_COS = -0.1


def _gl_context(width: int, height: int) -> object:
    """An offscreen GL context of the backend named by ``MUJOCO_GL`` (EGL by default), read at creation time."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    # Mesa's llvmpipe renders in the calling thread: forked workers do not hang and 64x64 frames are faster.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    backend = os.environ["MUJOCO_GL"].lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        raise ValueError(f"MUJOCO_GL must be one of egl, osmesa, glfw for offscreen capture, got {backend!r}")
    return GLContext(width, height)


def _close_at_exit(ref: weakref.ref[RGBDRenderer]) -> None:
    renderer = ref()
    if renderer is not None:
        renderer.close()


def camera_id(model: mujoco.MjModel, name: str) -> int:
    """Index of the camera ``name`` in ``model``.

    Raises:
        ValueError: no camera of that name; the message lists the model's cameras.
    """
    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if index < 0:
        names = [model.cam(i).name for i in range(model.ncam)]
        raise ValueError(f"unknown camera {name!r}; available cameras: {names}")
    return index


def is_upside_down(data: mujoco.MjData, cam_id: int) -> bool:
    """Whether camera ``cam_id``'s raw image shows world up pointing down (then it is turned 180 degrees)."""
    up = data.cam_xmat[cam_id].reshape(3, 3)[:, 1]
    return bool(up[2] < _UPSIDE_DOWN_COS)


def upright_cameras(model: mujoco.MjModel, data: mujoco.MjData, cam_ids: list[int], width: int, height: int) -> Camera:
    """Cameras (float64) matching the upright images of ``cam_ids`` in the current ``data`` pose.

    Intrinsics: fx = fy = (H/2)/tan(fovy/2), principal point at the image centre (a 180-degree turn keeps it).
    Extrinsics: from ``cam_xpos`` and ``cam_xmat`` (columns right, up, backward); a turned image negates the
    camera x and y axes.
    """
    K = torch.stack([Camera.intrinsics(float(model.cam_fovy[i]), width, height) for i in cam_ids])  # [C,3,3]
    world_to_cam = torch.zeros(len(cam_ids), 4, 4, dtype=torch.float64)
    for c, i in enumerate(cam_ids):
        right, up, backward = data.cam_xmat[i].reshape(3, 3).T
        flip = -1.0 if is_upside_down(data, i) else 1.0
        R = np.stack([flip * right, -flip * up, -backward])  # rows: OpenCV camera axes in world coordinates
        world_to_cam[c, :3, :3] = torch.from_numpy(R)
        world_to_cam[c, :3, 3] = torch.from_numpy(-R @ data.cam_xpos[i])
        world_to_cam[c, 3, 3] = 1.0
    return Camera(K, world_to_cam, width, height)


class RGBDRenderer:
    """Renders colour and metric depth of several cameras of one model, reading both from a single pass.

    The GL context is created on the first :meth:`render` in the calling process (never before a fork), with
    shadows and reflections off and ``offsamples`` multisamples for anti-aliasing. Un-closed renderers are
    closed at interpreter exit before MuJoCo terminates EGL.

    Args:
        model: the MuJoCo model; its offscreen buffer size and ``vis.quality.offsamples`` are set here.
        width: image width W in pixels.
        height: image height H in pixels.
        supersample: odd s >= 1; s x s samples per pixel (1 = no anti-aliasing).
        hidden_site_group: site group left out of every image (MuJoCo groups 0-5).
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, supersample: int, hidden_site_group: int):
        if supersample < 1 or supersample % 2 == 0:
            raise ValueError(f"supersample must be odd and >= 1 (a sample at the pixel centre), got {supersample}")
        self.model = model
        self.width = width
        self.height = height
        self.supersample = supersample
        self.hidden_site_group = hidden_site_group
        self._pid: int | None = None
        self._gl: object | None = None
        self._context: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self._option = mujoco.MjvOption()
        self._option.sitegroup[hidden_site_group] = 0
        self._option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = 0  # sensor rays (Fetch's laser), not bodies
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._perturb = mujoco.MjvPerturb()
        self._viewport = mujoco.MjrRect(0, 0, width * supersample, height * supersample)
        self._rgb = np.empty((height * supersample, width * supersample, 3), dtype=np.uint8)
        self._depth = np.empty((height * supersample, width * supersample), dtype=np.float32)
        # Metric depth from the reversed-Z depth buffer, with the projection's coefficients in float32 like
        # the GL projection matrix: z = d / (buffer + c).
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._depth_c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._depth_d = float(np.float32(-0.5) * d)

    def _start(self) -> None:
        """Create the GL context, the MuJoCo render context and the scene in this process."""
        s = self.supersample
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width * s)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height * s)
        self.model.vis.quality.offsamples = 0
        self._gl = _gl_context(self.width * s, self.height * s)
        self._gl.make_current()
        self._context = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_50)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # the reversed-Z buffer decoded in __init__
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(self.model, maxgeom=_MAX_SCENE_GEOMS)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._pid = os.getpid()
        # Registered after MuJoCo's EGL shutdown hook (added with the process's first context), so it runs first.
        atexit.register(_close_at_exit, weakref.ref(self))

    def render(
        self, data: mujoco.MjData, cam_ids: list[int], segmentation: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render the cameras ``cam_ids`` at the current ``data`` (kinematics must be up to date).

        Args:
            data: simulation state, after ``mj_forward`` or a step.
            cam_ids: MuJoCo camera indices, C of them.
            segmentation: also render geom ids (a second pass per camera; the centre sample of each pixel).

        Returns:
            ``(rgb [C,H,W,3] uint8, depth [C,H,W] float32 metres along the view axis, segmentation [C,H,W] int32
            geom id or -1 for background and non-geom elements, or None)``, all upright.
        """
        if self._pid != os.getpid():
            self._start()
        self._gl.make_current()
        n = len(cam_ids)
        rgb = np.empty((n, self.height, self.width, 3), dtype=np.uint8)
        depth = np.empty((n, self.height, self.width), dtype=np.float32)
        seg = np.empty((n, self.height, self.width), dtype=np.int32) if segmentation else None
        for c, cam_id in enumerate(cam_ids):
            self._camera.fixedcamid = cam_id
            if c == 0:
                mujoco.mjv_updateScene(
                    self.model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
                )
            else:  # the scene's geoms and lights are shared: only the viewpoint changes
                mujoco.mjv_updateCamera(self.model, data, self._camera, self._scene)
            mujoco.mjr_render(self._viewport, self._scene, self._context)
            mujoco.mjr_readPixels(self._rgb, self._depth, self._viewport, self._context)
            turn = is_upside_down(data, cam_id)
            rgb[c] = self._upright(self._box_mean(self._rgb), turn)
            depth[c] = self._upright(self._centre(self._depth), turn)
            if seg is not None:
                seg[c] = self._upright(self._centre(self._segment()), turn)
        depth = self._depth_d / (depth + self._depth_c)
        return rgb, depth.astype(np.float32), seg

    def _segment(self) -> np.ndarray:
        """Geom id per pixel ``[H, W]`` (GL row order) of the scene as last set up, -1 where no geom."""
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self._viewport, self._scene, self._context)
            mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._context)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        code = self._rgb.astype(np.int32)
        segid = code[..., 0] + (code[..., 1] << 8) + (code[..., 2] << 16)  # 0 = background, else scene index + 1
        lookup = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for i in range(self._scene.ngeom):
            geom = self._scene.geoms[i]
            if geom.segid >= 0 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[geom.segid + 1] = geom.objid
        return lookup[np.clip(segid, 0, self._scene.ngeom)]

    def _box_mean(self, image: np.ndarray) -> np.ndarray:
        """``[H*s, W*s, 3]`` uint8 -> ``[H, W, 3]`` mean of each pixel's s x s samples, rounded."""
        s = self.supersample
        if s == 1:
            return image
        blocks = image.reshape(self.height, s, self.width, s, 3).astype(np.float32)
        return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)

    def _centre(self, image: np.ndarray) -> np.ndarray:
        """``[H*s, W*s]`` -> ``[H, W]`` the sample at each pixel's centre."""
        s = self.supersample
        return image[s // 2 :: s, s // 2 :: s]

    @staticmethod
    def _upright(image: np.ndarray, turn: bool) -> np.ndarray:
        """GL rows run bottom-up: flip them; a turned camera's flip and 180-degree turn leave the columns reversed."""
        return image[:, ::-1] if turn else image[::-1]

    def close(self) -> None:
        """Free the GL resources (only in the process that created them); rendering again starts afresh."""
        if self._gl is not None and self._pid == os.getpid():
            self._gl.make_current()
            self._context.free()
            self._gl.free()
        self._gl = self._context = self._scene = None
        self._pid = None
