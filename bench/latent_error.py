"""Benchmark: where a model's one-step latent error lies. For every frame of a dataset's episodes (of the model's task,
by episode kind), the squared error per latent token of copying the last frame and of the DiT's one-step sample
(real context, real states), grouped by the distance of the token's anchor from the hand: whether the DiT solves the
tokens at the hand and leaves the rest, or removes the same share everywhere; and the frames grouped by how far the
hand is from the nearest anchor (whether the DiT errs more where no token lies near the arm, as once the arm has
left the start frame that placed the anchors). Then what the sample depends on: the same one-step error with the
robot states (and points) of both frames moved by ``--shift-cm`` along x (where the arm is), with the target frame's
state held at the last context frame's (how it moves), and with the actions zeroed; a DiT that uses its states errs
more when they are moved or held. Per latent channel, its share of copy-last's error, the share of that the DiT
leaves (a channel whose change the DiT cannot predict keeps about 1) and the VAE's posterior standard deviation in
units of the channel's change per frame (the decoder is trained to tolerate noise of that size, so above about 1 the
frames' changes there are not what it needs). Last, the one-step error of the sample after ``--guidance-steps`` of
state guidance to the real target frame's hand (:mod:`gwm_gym.models.guidance`, the model's step size and
tolerance), as a guided dream takes its step.

    python bench/latent_error.py --model runs/models/reach-v3-vae --data runs/eval_data [--sampling-steps 1]
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import tyro

from gwm_gym.data import open_dataset
from gwm_gym.data.scenes import EpisodeScenes, build_task_scenes
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats.gaussians import Gaussians
from gwm_gym.training.batches import dynamics_condition, padded_windows


@dataclass
class Args:
    model: Path
    """checkpoint directory of a model with a state transition"""
    data: Path = Path("runs/eval_data")
    """dataset whose episodes of the model's task are scored"""
    bins_cm: tuple[float, ...] = (0, 20, 40, 60)
    """lower edges of the anchor-to-hand distance groups (cm)"""
    nearest_bins_cm: tuple[float, ...] = (0, 10, 20, 30)
    """lower edges of the groups of frames by the hand's distance from its nearest anchor (cm)"""
    seed: int = 0
    """sampler seed"""
    sampling_steps: int | None = None
    """sampler steps of the DiT's one-step sample (None: the model's own)"""
    shift_cm: float = 10.0
    """how far the probe moves the hand and object of both states the DiT is given (cm, along x)"""
    guidance_steps: int = 5
    """state-guidance steps of the guided one-step sample"""


def scored_episodes(path: Path, data: Path) -> tuple[GaussianWorldModel, list[EpisodeScenes], dict[int, str]]:
    """The model at ``path`` (one with a state transition, whose DiT takes states), the episodes of its task in
    ``data`` and each episode's kind by index."""
    model = GaussianWorldModel.load(path).eval()
    if model.transition is None:
        raise ValueError(f"{path} has no state transition: its DiT takes no states")
    dataset = open_dataset(data)
    scenes = build_task_scenes(dataset, model.config.task, model.config.scenes, progress=False)
    return model, scenes.episodes, {r.index: r.kind for r in dataset.records if r.task == model.config.task}


@torch.no_grad()
def main(args: Args) -> None:
    torch.set_num_threads(1)
    model, episodes, kind_of = scored_episodes(args.model, args.data)
    episodes_of = Counter(kind_of[e.index] for e in episodes)
    edges = torch.tensor([*args.bins_cm, float("inf")]) / 100
    nearest_edges = torch.tensor([*args.nearest_bins_cm, float("inf")]) / 100
    frames: dict[str, torch.Tensor] = {}  # kind -> [3, bins]: copy-last error, DiT error, frame count
    generator = torch.Generator().manual_seed(args.seed)
    task = torch.tensor([model.task_index(model.config.task)])
    edm = None if args.sampling_steps is None else replace(model.config.edm, num_steps=args.sampling_steps)
    sums: dict[str, torch.Tensor] = {}  # kind -> [3, bins]: copy-last error, DiT error, token count
    channels: dict[str, torch.Tensor] = {}  # kind -> [3, C]: copy-last error, DiT error, posterior std of the
    # episodes' first frames (normalised units), per latent channel
    probes: dict[str, torch.Tensor] = {}  # kind -> [4]: squared error with the states moved, held, actions zeroed,
    # and of the guided sample
    guidance = replace(model.config.guidance, steps=args.guidance_steps)
    for episode in episodes:
        anchors = model.episode_anchors(episode.foreground, episode.obs.float())
        episode.latents = model.encode_frames(episode.foreground, anchors, obs=episode.obs.float())
        context, history, target = padded_windows(model, episode)
        obs = episode.obs.float()
        positions = anchors.expand(len(context), -1, -1)

        def sample(obs: torch.Tensor, history: torch.Tensor, next_obs: torch.Tensor | None = None,
                   context: torch.Tensor = context, positions: torch.Tensor = positions) -> torch.Tensor:
            states = torch.stack([obs[:-1], obs[1:] if next_obs is None else next_obs], dim=1)
            return model.predict(context, history, positions, generator, edm=edm,
                                 **dynamics_condition(model, states, task.expand(len(states))))

        predicted = sample(obs, history)
        moved = obs.clone()
        moved[:, model.layout.hand.start] += args.shift_cm / 100
        if model.layout.object is not None:
            moved[:, model.layout.object.start] += args.shift_cm / 100
        probe = probes.setdefault(kind_of[episode.index], torch.zeros(4, dtype=torch.float64))
        for i, probed in enumerate((sample(moved, history), sample(obs, history, obs[:-1]),
                                    sample(obs, torch.zeros_like(history)),
                                    model.guided(predicted, positions, obs[1:], guidance))):
            probe[i] += (probed - target).square().mean(-1).sum().double()
        distance = (anchors[None] - obs[1:, None, :3]).norm(dim=-1)  # [T, M] anchor to the target frame's hand
        group = torch.bucketize(distance, edges, right=True) - 1
        nearest = torch.bucketize(distance.min(dim=1).values, nearest_edges, right=True) - 1  # [T]
        part = sums.setdefault(kind_of[episode.index], torch.zeros(3, len(args.bins_cm), dtype=torch.float64))
        by_frame = frames.setdefault(kind_of[episode.index], torch.zeros(3, len(args.nearest_bins_cm),
                                                                         dtype=torch.float64))
        copy_error, dit_error = (context[:, -1] - target).square(), (predicted - target).square()  # [T, M, C]
        errors = (copy_error.mean(-1), dit_error.mean(-1),
                  torch.ones_like(distance))  # [T, M] each: per token; their means over M are per frame
        for row, error in enumerate(errors):
            part[row].index_add_(0, group.flatten(), error.flatten().double())
            by_frame[row].index_add_(0, nearest, error.mean(dim=1).double())
        per_channel = channels.setdefault(kind_of[episode.index], torch.zeros(3, target.shape[-1], dtype=torch.float64))
        per_channel[0] += copy_error.sum((0, 1)).double()
        per_channel[1] += dit_error.sum((0, 1)).double()
        logvar = model.vae.encode(Gaussians.unpack(episode.foreground[:1]), anchors=anchors[None]).logvar[0]
        per_channel[2] += ((0.5 * logvar).exp() / model.normalizer.std * model.normalizer.sigma_data).mean(0).double()
    for kind, part in sorted(sums.items()):
        copy_total, dit_total = part[0].sum(), part[1].sum()
        print(f"{kind}: one-step MSE copy-last {copy_total / part[2].sum():.3g}, DiT {dit_total / part[2].sum():.3g} "
              f"({dit_total / copy_total:.2f} of copy-last); states moved {args.shift_cm:g} cm "
              f"{probes[kind][0] / copy_total:.2f}, target state held {probes[kind][1] / copy_total:.2f}, actions "
              f"zeroed {probes[kind][2] / copy_total:.2f}; guided ({args.guidance_steps} steps) "
              f"{probes[kind][3] / copy_total:.2f}")
        for b, low in enumerate(args.bins_cm):
            high = f"{args.bins_cm[b + 1]:g}" if b + 1 < len(args.bins_cm) else "inf"
            print(f"  anchor {low:g}-{high} cm from the hand: {part[2, b]:.0f} tokens, copy-last "
                  f"{part[0, b] / part[2, b]:.3g} ({part[0, b] / copy_total:.0%} of its error), DiT "
                  f"{part[1, b] / part[2, b]:.3g} ({part[1, b] / part[0, b]:.2f} of copy-last)")
        copy_c, dit_c, spread_c = channels[kind]
        rms = (copy_c / part[2].sum()).sqrt()  # a frame's change per channel, root mean square over its tokens
        print("  latent channels by their share of copy-last's error: share, DiT / copy-last, posterior std / RMS "
              "change\n    " + ", ".join(f"{c}: {copy_c[c] / copy_c.sum():.0%} {dit_c[c] / copy_c[c]:.2f} "
                                      f"{spread_c[c] / episodes_of[kind] / rms[c]:.2f}"
                                      for c in copy_c.argsort(descending=True)))
        by_frame = frames[kind]
        for b, low in enumerate(args.nearest_bins_cm):
            high = f"{args.nearest_bins_cm[b + 1]:g}" if b + 1 < len(args.nearest_bins_cm) else "inf"
            if by_frame[2, b]:
                print(f"  hand {low:g}-{high} cm from its nearest anchor: {by_frame[2, b]:.0f} frames, copy-last "
                      f"{by_frame[0, b] / by_frame[2, b]:.3g}, DiT {by_frame[1, b] / by_frame[0, b]:.2f} of copy-last")


if __name__ == "__main__":
    main(tyro.cli(Args))
