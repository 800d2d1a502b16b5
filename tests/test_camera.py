"""Tests for gwm_gym.camera: pinhole projection, back-projection, look-at poses, selection and serialisation."""

from __future__ import annotations

import pytest
import torch

from gwm_gym.camera import Camera


def two_cameras() -> Camera:
    return Camera.cat([
        Camera.look_at([1.0, -1.0, 1.0], [0.0, 0.0, 0.0], 45.0, 16, 12),
        Camera.look_at([-1.5, 0.5, 0.8], [0.1, 0.2, 0.0], 60.0, 16, 12),
    ])


def test_look_at_pose() -> None:
    """The target projects to the image centre, in front of the camera, and world up points up in the image."""
    cam = Camera.look_at([1.0, -2.0, 1.5], [0.2, 0.3, 0.1], 50.0, 32, 24)
    uv, z = cam.project(torch.tensor([[0.2, 0.3, 0.1], [0.2, 0.3, 0.3]], dtype=torch.float64))
    torch.testing.assert_close(uv[0, 0], torch.tensor([16.0, 12.0], dtype=torch.float64))
    assert z[0, 0] > 0 and uv[0, 1, 1] < uv[0, 0, 1]  # higher in the world = smaller image row
    torch.testing.assert_close(cam.position[0], torch.tensor([1.0, -2.0, 1.5], dtype=torch.float64))
    with pytest.raises(ValueError, match="parallel"):
        Camera.look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], 50.0, 8, 8)


def test_unproject_then_project_round_trip() -> None:
    """Back-projecting a depth map and projecting the points again gives the pixel centres and the depths."""
    cam = two_cameras()
    depth = torch.rand(2, 12, 16, dtype=torch.float64) + 0.5
    points = cam.unproject(depth)
    assert points.shape == (2, 12, 16, 3)
    for c in range(2):
        uv, z = cam[c].project(points[c].reshape(-1, 3))
        v, u = torch.meshgrid(torch.arange(12) + 0.5, torch.arange(16) + 0.5, indexing="ij")
        torch.testing.assert_close(uv[0], torch.stack([u, v], -1).reshape(-1, 2).double())
        torch.testing.assert_close(z[0], depth[c].reshape(-1))
    with pytest.raises(ValueError, match="depth must be"):
        cam.unproject(depth[:, :5])


def test_intrinsics_follow_the_field_of_view() -> None:
    """fx = fy = (H/2)/tan(fovy/2) with the principal point at the image centre."""
    K = Camera.intrinsics(90.0, 64, 48)
    torch.testing.assert_close(K, torch.tensor([[24.0, 0, 32], [0, 24, 24], [0, 0, 1]], dtype=torch.float64))


def test_select_cat_dict_and_dtype() -> None:
    """Indexing keeps the camera dimension; cat, to_dict/from_dict and dtype moves round-trip exactly."""
    cam = two_cameras()
    assert len(cam) == 2 and len(cam[1]) == 1 and len(cam[0:2]) == 2
    torch.testing.assert_close(Camera.cat([cam[0], cam[1]]).K, cam.K)
    back = Camera.from_dict(cam.to_dict())
    assert torch.equal(back.K, cam.K) and torch.equal(back.world_to_cam, cam.world_to_cam)
    assert (back.width, back.height) == (16, 12)
    assert cam.to(dtype=torch.float32).K.dtype == torch.float32
    torch.testing.assert_close(cam.cam_to_world @ cam.world_to_cam, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: Camera(torch.eye(3)[None], torch.eye(4)[None].repeat(2, 1, 1), 8, 8),
         "K has 1 cameras but world_to_cam has 2"),
        (lambda: Camera(torch.eye(3)[None], torch.eye(4)[None], 0, 8), "image size"),
        (lambda: Camera.cat([]), "at least one"),
        (lambda: Camera.cat([Camera.look_at([1, 0, 0], [0, 0, 0], 45, 8, 8),
                             Camera.look_at([1, 0, 0], [0, 0, 0], 45, 8, 6)]), "one image size"),
    ],
)
def test_camera_errors(make, message: str) -> None:
    """Inconsistent camera counts, sizes and empty concatenations raise a ValueError naming the problem."""
    with pytest.raises(ValueError, match=message):
        make()
