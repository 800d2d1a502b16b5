"""A dataset's frames as reconstructed splat scenes: fixed-size foregrounds per frame, one static backdrop per task.

Dimensions: E episodes, F frames per episode, T = F - 1 steps, N foreground Gaussians per frame, C cameras,
H x W pixels, A action dims, S state dims.

Everything outside the workspace (table, walls, floor, the robot's pedestal) is static within a task, so
the backdrops of frames spread over the dataset are merged into one (each frame's backdrop misses what the
arm hides; the merge fills those holes) and rendered once per camera. A foreground render composited over
that image is the full frame; its rasterization cost is the foreground's alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwm_gym.camera import Camera
from gwm_gym.capture import family_of
from gwm_gym.data.dataset import Dataset
from gwm_gym.data.episode import Episode
from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig
from gwm_gym.render import RenderConfig, rasterize
from gwm_gym.splats import Gaussians


@dataclass(frozen=True)
class SceneConfig:
    """How frames become scenes.

    Attributes:
        num_gaussians: N, foreground Gaussians per frame (farthest point sampled, or padded transparent).
        reconstruct: the pixel-aligned reconstructor (its own ``num_gaussians`` is replaced by N, and a workspace
            bound it leaves None is the task's family's).
        backdrop_frames: frames spread evenly over the task's episodes whose backdrops are merged.
        backdrop_voxel: merged backdrop keeps one Gaussian per cube of this edge, metres.
        render: rasterizer options for every render of these scenes (no eps2d: see gwm_gym.reconstruct).
    """

    num_gaussians: int = 2048
    reconstruct: ReconstructConfig = field(default_factory=ReconstructConfig)
    backdrop_frames: int = 16
    backdrop_voxel: float = 0.004
    render: RenderConfig = field(default_factory=lambda: RenderConfig(eps2d=0.0))

    def __post_init__(self) -> None:
        if self.num_gaussians < 1 or self.backdrop_frames < 1 or self.backdrop_voxel <= 0:
            raise ValueError(
                "num_gaussians and backdrop_frames must be >= 1 and backdrop_voxel > 0, got "
                f"{self.num_gaussians}, {self.backdrop_frames}, {self.backdrop_voxel}"
            )


@dataclass
class EpisodeScenes:
    """One episode as scenes.

    Attributes:
        task: its task.
        index: episode number within its task (agent episodes from ``AGENT_INDEX_START`` up).
        foreground: ``[F, N, 14]`` float32 packed Gaussians (transparent rows are padding).
        rgb: ``[F, C, H, W, 3]`` uint8 real frames.
        depth: ``[F, C, H, W]`` float32 real depth, metres.
        action: ``[T, A]`` float32. reward: ``[T]`` float32. success: ``[T]`` bool.
        obs: ``[F, S]`` float32 the task's flat state with the goal (laid out by its family's
            :class:`~gwm_gym.capture.StateLayout`).
        target: ``[F, 3]`` float32 the hand's target at each frame (the family's
            :class:`~gwm_gym.capture.HandTarget`), None for a family without one.
    """

    task: str
    index: int
    foreground: Tensor
    rgb: Tensor
    depth: Tensor
    action: Tensor
    reward: Tensor
    success: Tensor
    obs: Tensor
    target: Tensor | None = None

    def to(self, device: torch.device | str) -> EpisodeScenes:
        """The episode with every tensor on ``device``."""
        return EpisodeScenes(self.task, self.index, *(None if getattr(self, f.name) is None
                                                      else getattr(self, f.name).to(device) for f in fields(self)[2:]))


@dataclass
class TaskScenes:
    """Every episode of one task as scenes, with the task's static backdrop.

    Attributes:
        task: task name.
        camera: the C capture cameras (float32), the same for every episode.
        backdrop: merged static Gaussians, B = 1.
        background: ``[C, H, W, 3]`` float32 render of the backdrop over the sky colour: what every
            foreground render is composited over.
        sky: ``[3]`` sky colour.
        episodes: the episodes, in dataset order (by index: collected ones, then agent ones).
    """

    task: str
    camera: Camera
    backdrop: Gaussians
    background: Tensor
    sky: Tensor
    episodes: list[EpisodeScenes]

    def to(self, device: torch.device | str) -> TaskScenes:
        """The scenes with every tensor on ``device`` (a training device holds the whole dataset)."""
        return TaskScenes(self.task, self.camera.to(device), self.backdrop.to(device), self.background.to(device),
                          self.sky.to(device), [e.to(device) for e in self.episodes])


def merge_backdrops(backdrops: list[Gaussians], voxel: float) -> Gaussians:
    """One Gaussian per occupied voxel of edge ``voxel`` (the first in list order), over all backdrops."""
    merged = Gaussians.cat(backdrops, dim=1)
    cells = torch.floor(merged.means[0].double() / voxel).long()  # [N, 3]
    _, inverse = torch.unique(cells, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), merged.num_splats, dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(merged.num_splats), reduce="amin")
    return merged.select(first.sort().values[None])


def episode_target(episode: Episode) -> Tensor | None:
    """``[F, 3]`` float32 the hand's target at each frame of ``episode`` (None for a family without one)."""
    target = family_of(episode.task).target_of(episode.state)
    return None if target is None else torch.from_numpy(target).float()


def build_task_scenes(
    dataset: Dataset,
    task: str,
    config: SceneConfig = SceneConfig(),
    progress: bool = True,
    *,
    collected: int | None = None,
) -> TaskScenes:
    """Reconstruct every frame of ``task``'s collected episodes and all its agent episodes in ``dataset``.

    Args:
        dataset: the opened dataset.
        task: task name.
        config: how frames become scenes.
        progress: show a tqdm bar of frames.
        collected: use the collected episodes ``0 .. collected - 1`` only; None uses every collected episode.
            Agent episodes (indices from ``AGENT_INDEX_START`` up) are always all used, after the collected ones.

    Raises:
        ValueError: the dataset has no episode of ``task`` (the message lists its tasks), or its episodes
            were captured with different cameras.
    """
    indices = [
        i
        for i, r in enumerate(dataset.records)
        if r.task == task and (collected is None or r.kind == "agent" or r.index < collected)
    ]
    if not indices:
        raise ValueError(f"the dataset has no episode of {task!r}; it holds {dataset.tasks}")
    recon = PixelAlignedReconstructor(replace(config.reconstruct.for_task(task), num_gaussians=config.num_gaussians))
    total_frames = sum(dataset.records[i].steps + 1 for i in indices)
    backdrop_at = set(np.linspace(0, total_frames - 1, config.backdrop_frames).round().astype(int).tolist())
    episodes, backdrops, skies, camera, frame_number = [], [], [], None, 0
    bar = tqdm(total=total_frames, unit="frame", desc=f"reconstruct {task}", disable=not progress)
    for i in indices:
        episode: Episode = dataset[i]
        if camera is None:
            camera = episode.camera
        elif camera.to_dict() != episode.camera.to_dict():
            raise ValueError(f"episode {episode.index} of {task} has other cameras than the first episode")
        foreground = []
        for t in range(episode.num_frames):
            scene = recon(episode.rgb[t], episode.depth[t], episode.camera)
            foreground.append(scene.foreground.pack()[0])
            if frame_number in backdrop_at:
                backdrops.append(scene.backdrop)
                skies.append(scene.background)
            frame_number += 1
            bar.update(1)
        episodes.append(
            EpisodeScenes(
                task=task,
                index=episode.index,
                foreground=torch.stack(foreground),
                rgb=torch.from_numpy(episode.rgb),
                depth=torch.from_numpy(episode.depth),
                action=torch.from_numpy(episode.action).float(),
                reward=torch.from_numpy(episode.reward).float(),
                success=torch.from_numpy(episode.success),
                obs=torch.from_numpy(episode.obs).float(),
                target=episode_target(episode),
            )
        )
    bar.close()
    camera = camera.to(dtype=torch.float32)
    backdrop = merge_backdrops(backdrops, config.backdrop_voxel)
    sky = torch.stack(skies).median(dim=0).values
    background = rasterize(backdrop, camera, sky, config.render).rgb[0]
    return TaskScenes(task, camera, backdrop, background, sky, episodes)
