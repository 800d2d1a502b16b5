"""The main job on a small default: a dream rollout beside the real one, and a frame as splats against real.

Writes ``<out>/dream_vs_real.gif`` (real | dream | error, the scripted expert driving the real twin and the
same actions fed to the dream, which never sees a real frame after the reset) when the task has a model,
``<out>/dataset`` (a small collection, resumable), ``<out>/real_vs_splats.png`` (real | splat render | error
for both capture views and a novel view), ``<out>/scene.ply`` (the splats, for any 3DGS viewer) and
``<out>/metrics.json``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro

from gwm_gym.atomic import write_atomic, write_json_atomic
from gwm_gym.camera import Camera
from gwm_gym.data import CollectConfig, collect, load_episode

NOVEL_VIEW = "corner3"


@dataclass
class DemoArgs:
    """Run the main job: a dream rollout beside the real one, and a real frame as splats (video, picture, .ply)."""

    out: Path = Path("runs/demo")
    """output directory (the dataset goes to <out>/dataset)"""
    collect: tyro.conf.OmitArgPrefixes[CollectConfig] = field(
        default_factory=lambda: CollectConfig(tasks=("reach-v3",), episodes=2)
    )
    """the dataset to collect"""
    frame: int = 40
    """which frame of the first episode to reconstruct"""
    model: str | None = None
    """world model for the dream rollout: shipped name or checkpoint; default the task's shipped model"""
    rollout_steps: int = 100
    """agent steps of the dream-vs-real rollout"""
    carry_hand: float | None = None
    """radius (m) of the start frame's Gaussians the dream carries with its hand (``gym.make(..., carry_hand=)``);
    default the model's own (0 in the shipped models)"""
    progress: bool = True
    """show progress bars"""


def run(args: DemoArgs) -> dict[str, float]:
    """Run the demo; returns the metrics it writes to ``metrics.json``."""
    from gwm_gym.capture import MetaWorldTask, SimState
    from gwm_gym.metrics import psnr
    from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig
    from gwm_gym.render import RenderConfig, rasterize
    from gwm_gym.splats import save_ply

    args.out.mkdir(parents=True, exist_ok=True)
    manifest = collect(args.out / "dataset", args.collect, progress=args.progress)
    record = manifest.episodes[0]
    episode = load_episode(args.out / "dataset" / record.file)
    t = min(args.frame, episode.num_frames - 1)

    # The novel view comes from the real task restored to the recorded state of frame t.
    env = MetaWorldTask(args.collect.capture.for_task(record.task))
    env.reset(seed=record.seed)
    env.set_state(SimState.from_arrays({k: v[t] for k, v in episode.state.items()}))
    novel = env.capture(cameras=(NOVEL_VIEW,))
    env.close()

    recon = PixelAlignedReconstructor(ReconstructConfig().for_task(record.task))
    scene = recon(episode.rgb[t], episode.depth[t], episode.camera)
    views = [*args.collect.capture.for_task(record.task).cameras, NOVEL_VIEW]
    camera = Camera.cat([episode.camera, novel.camera]).to(dtype=torch.float32)
    out = rasterize(scene.scene(), camera, scene.background, RenderConfig(eps2d=0.0))
    real = torch.from_numpy(np.concatenate([episode.rgb[t], novel.rgb])).float() / 255
    rendered = out.rgb[0].clamp(0, 1)
    metrics = {f"psnr_{v}": round(psnr(rendered[c], real[c]).item(), 2) for c, v in enumerate(views)}
    metrics["foreground_splats"] = scene.foreground.num_splats
    metrics["backdrop_splats"] = scene.backdrop.num_splats

    save_ply(args.out / "scene.ply", scene.scene())
    _figure(args.out / "real_vs_splats.png", real, rendered, views, metrics, f"{record.task}, frame {t}")
    metrics.update(_dream_vs_real(args, record.task))
    write_json_atomic(args.out / "metrics.json", {"collect": asdict(args.collect), **metrics}, indent=1, default=str)
    return metrics


def _dream_vs_real(args: DemoArgs, task: str) -> dict[str, float]:
    """The side-by-side rollout video and its metrics, or nothing when the task has no model."""
    import gymnasium as gym

    import gwm_gym
    from gwm_gym.envs.compare import compare_rollout, expert_policy, write_video

    shipped = gwm_gym.shipped_tasks()
    if args.model is None and task not in shipped:
        print(f"no world model for {task} (tasks with a shipped model: {list(shipped)}); skipping the dream rollout")
        return {}
    kw = {"task": task, "model": args.model, "render_mode": "rgb_array"}
    real = gym.make("GWMReal-MetaWorld-v0", **kw)
    dream = gym.make("GWMDream-MetaWorld-v0", **kw, carry_hand=args.carry_hand)
    result = compare_rollout(real, dream, expert_policy(task), args.rollout_steps, seed=args.collect.seed)
    real.close()
    write_video(result.frames, args.out / "dream_vs_real.gif", fps=real.metadata["render_fps"] // 4)
    horizons = [h for h in (1, 5, 10, 20, 50, 100) if h <= len(result.psnr)]
    return {
        **{f"dream_psnr_h{h}": round(float(result.psnr[h - 1]), 2) for h in horizons},
        "dream_psnr_mean": round(float(result.psnr.mean()), 2),
        "real_return": round(float(result.real_reward.sum()), 2),
        "dream_return": round(float(result.dream_reward.sum()), 2),
        "real_success": bool(result.real_success.any()),
        "dream_success": bool(result.dream_success.any()),
    }


def _figure(
    path: Path, real: torch.Tensor, rendered: torch.Tensor, views: list[str], metrics: dict, title: str
) -> None:
    """Rows of real | splats | |error| per view, saved as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(views), 3, figsize=(6.6, 2.3 * len(views)), squeeze=False)
    for row, view in enumerate(views):
        error = (rendered[row] - real[row]).abs().mean(-1)
        panels = [(real[row], f"real {view}"), (rendered[row], f"splats ({metrics[f'psnr_{view}']:.1f} dB)"),
                  (error, "|error|")]
        for col, (image, label) in enumerate(panels):
            ax = axes[row, col]
            ax.imshow(image.numpy(), cmap="magma" if col == 2 else None, vmin=0, vmax=1 if col < 2 else 0.5)
            ax.set_title(label + (" (novel)" if view == NOVEL_VIEW and col == 0 else ""), fontsize=8)
            ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
