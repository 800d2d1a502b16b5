"""Where a model's frames lose against the real policy camera: the input splats' own render, and the VAE's.

For every held-out frame of the given datasets (every ``--every``-th frame of each episode) it renders, on the
policy camera over the model's background, (1) the reconstructed foreground Gaussians the VAE is trained on
(the scene ceiling: no latent model can beat it) and (2) their VAE reconstruction (encoded with the episode's
first-frame anchors, as the dream does), and scores both against the real frame: whole-frame PSNR, PSNR on the
pixels that moved since the episode's first frame and on the rest, and the moved pixels' stale share
(:func:`gwm_gym.metrics.stale_pixels`). Medians of per-frame PSNR, pooled errors for the regions. With ``--carry R
...`` also (3) the VAE reconstruction with the episode's first-frame Gaussians within R metres of the hand drawn at
each frame's real hand (:mod:`gwm_gym.models.carry`; the best a carried gripper can add), one row per radius.

    python bench/vae_ceiling.py --model reach-v3 --data runs/eval_data runs/eval_data_uniform
    python bench/vae_ceiling.py --model reach-v3 --data runs/data_mixed --episode-every 6 --carry 0.05 0.1 0.13 0.2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

import gwm_gym
from gwm_gym.data.dataset import open_dataset
from gwm_gym.data.scenes import build_task_scenes
from gwm_gym.metrics import masked_squared_error, moved_mask, pooled_psnr, psnr, stale_pixels
from gwm_gym.models.carry import place
from gwm_gym.splats import Gaussians


@torch.no_grad()
def score(model, data: Path, every: int, episode_every: int = 1, carry: tuple[float, ...] = ()) -> dict:
    """The renders' scores on every ``every``-th frame of every ``episode_every``-th of ``data``'s episodes of the
    model's task."""
    task = model.config.tasks[0]
    scenes = build_task_scenes(open_dataset(data), task, model.config.scenes, progress=False)
    names = ("scene", "vae") + tuple(f"vae+carry{r:g}" for r in carry)
    rows = {k: {"psnr": [], "moved": [0.0, 0], "still": [0.0, 0], "stale": [0, 0]} for k in names}
    for episode in scenes.episodes[::episode_every]:
        frames = list(range(every, episode.foreground.shape[0], every))
        real = episode.rgb[:, 0].float() / 255
        start, target = real[0], real[frames]
        moved = moved_mask(target, start)
        obs = episode.obs.float()
        anchors = model.episode_anchors(episode.foreground, obs)
        foreground = Gaussians.unpack(episode.foreground[frames])
        latents = model.encode_frames(episode.foreground[frames], anchors, obs=obs[frames])
        decoded = model.vae.decode(latents, model.frame_anchors(anchors.expand(len(frames), -1, -1), obs[frames]))
        renders = {"scene": model.render(foreground, views=[0]).rgb[:, 0].clamp(0, 1),
                   "vae": model.render(decoded, views=[0]).rgb[:, 0].clamp(0, 1)}
        hand = obs[frames][:, model.layout.hand]
        for radius in carry:
            carried = model.carried_splats(episode.foreground[:1], obs[:1], radius)
            both = Gaussians.cat([decoded, place(carried.expand(len(frames), -1, -1), hand)])
            renders[f"vae+carry{radius:g}"] = model.render(both, views=[0]).rgb[:, 0].clamp(0, 1)
        for name, image in renders.items():
            row = rows[name]
            row["psnr"] += psnr(image, target).tolist()
            for region, mask in (("moved", moved), ("still", ~moved)):
                sse, pixels = masked_squared_error(image, target, mask)
                row[region][0] += float(sse.sum())
                row[region][1] += int(pixels.sum())
            stale, count = stale_pixels(image, target, start)
            row["stale"][0] += int(stale.sum())
            row["stale"][1] += int(count.sum())
    out = {}
    for name, row in rows.items():
        region = {k: float(pooled_psnr(torch.tensor(row[k][0]), torch.tensor(row[k][1]))) for k in ("moved", "still")}
        out[name] = {"psnr_median": float(torch.tensor(row["psnr"]).median()), **{f"{k}_psnr": v
                     for k, v in region.items()}, "stale_share": row["stale"][0] / max(row["stale"][1], 1),
                     "frames": len(row["psnr"])}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", required=True, help="shipped model names or checkpoint directories")
    parser.add_argument("--data", nargs="+", type=Path, required=True, help="held-out datasets of the model's task")
    parser.add_argument("--every", type=int, default=5, help="score every n-th frame of each episode")
    parser.add_argument("--episode-every", type=int, default=1, help="score every n-th episode of each dataset")
    parser.add_argument("--carry", type=float, nargs="*", default=[], help="radii (m) of carried hand splats to score")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the scores here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {}
    for name in args.model:
        model = gwm_gym.load(name)
        for data in args.data:
            began = time.perf_counter()
            scores = score(model, data, args.every, args.episode_every, tuple(args.carry))
            result[f"{name} | {data}"] = scores
            for kind, s in scores.items():
                print(f"{name:>28} {str(data):>26} {kind:>12}: whole {s['psnr_median']:.2f} dB, moved "
                      f"{s['moved_psnr']:.2f}, still {s['still_psnr']:.2f}, stale {s['stale_share']:.3f} "
                      f"({s['frames']} frames, {time.perf_counter() - began:.0f} s)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
