"""Benchmark: world-model training steps/s per stage, and dream steps/s by batch size and sampling steps.

    python bench/world_model.py                  # the CPU default model (weights do not change the cost)
    python bench/world_model.py --model runs/models/reach-v3

Dream steps/s counts env steps: one batched step of B dreams is B steps. "latent" is the dynamics and reward
head alone; "rgb" adds decoding and rendering the policy view.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch
import tyro
from timing import median_seconds

from gwm_gym.camera import Camera
from gwm_gym.models.edm import edm_loss
from gwm_gym.models.vae import VAELossConfig, vae_loss
from gwm_gym.models.world_model import GaussianWorldModel, WorldModelConfig
from gwm_gym.render import RenderOutput
from gwm_gym.splats import Gaussians
from gwm_gym.train import TrainConfig


@dataclass
class Args:
    model: Path | None = None
    """checkpoint to time; default an untrained model of the CPU default size"""
    batches: tuple[int, ...] = (1, 8, 32)
    """dream batch sizes"""
    sampling_steps: tuple[int, ...] = (1, 3, 5)
    """EDM sampler steps"""
    repeats: int = 5
    """timed repeats (median reported)"""
    threads: int = 2
    """torch threads"""


def default_model() -> GaussianWorldModel:
    defaults = TrainConfig()
    cfg = WorldModelConfig(task="reach-v3", protocol={"max_episode_steps": 100, "action_repeat": 2},
                           scenes=defaults.scenes, vae=defaults.vae)
    cfg = replace(cfg, dit=replace(cfg.dit, width=defaults.dit_width, depth=defaults.dit_depth,
                                   positions=defaults.positions))
    camera = Camera.cat([Camera.look_at([-1.1, -0.4, 0.6], [0, 0.6, 0.1], 45, 64, 64),
                         Camera.look_at([1.3, -0.2, 1.1], [0, 0.6, 0.1], 45, 64, 64)])
    return GaussianWorldModel(cfg, camera, torch.rand(2, 64, 64, 3), bank_size=1)


def scene(batch: int, n: int) -> Gaussians:
    gen = torch.Generator().manual_seed(0)
    means = torch.rand(batch, n, 3, generator=gen) * torch.tensor([1.0, 0.8, 0.6]) + torch.tensor([-0.5, 0.2, 0.0])
    return Gaussians(means,
                     torch.full((batch, n, 3), 0.006), torch.tensor([1.0, 0, 0, 0]).expand(batch, n, 4),
                     torch.full((batch, n), 0.9), torch.rand(batch, n, 3, generator=gen))


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    model = default_model() if args.model is None else GaussianWorldModel.load(args.model)
    cfg, defaults = model.config, TrainConfig()
    M, C, T, A = cfg.vae.num_tokens, cfg.vae.latent_dim, cfg.dit.context_frames, cfg.dit.action_history
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, M={M}, C={C}, "
          f"{cfg.vae.num_tokens * cfg.vae.gaussians_per_token} decoded splats\n")

    gen = torch.Generator().manual_seed(0)
    vae_opt = torch.optim.AdamW(model.vae.parameters())
    B = defaults.vae_stage.batch
    g = scene(B, cfg.scenes.num_gaussians)
    bg = model.background.expand(B, *model.background.shape)
    target = RenderOutput(torch.rand(B, 2, 64, 64, 3), torch.ones(B, 2, 64, 64), torch.ones(B, 2, 64, 64))

    def vae_step() -> None:
        loss = vae_loss(model.vae, g, model.camera, gen, VAELossConfig(render=cfg.scenes.render), background=bg,
                        target=target).total
        vae_opt.zero_grad()
        loss.backward()
        vae_opt.step()

    dit_opt = torch.optim.AdamW(model.denoiser.parameters())
    D = defaults.dynamics_stage.batch
    x, ctx, act, pos = torch.randn(D, M, C), torch.randn(D, T, M, C), torch.randn(D, A, 4), torch.rand(D, M, 3)

    def dit_step() -> None:
        loss = edm_loss(model.denoiser, x, gen, cfg.edm, context=ctx, actions=act, positions=pos)
        dit_opt.zero_grad()
        loss.backward()
        dit_opt.step()

    print("| stage | batch | steps/s |\n|---|---|---|")
    print(f"| vae | {B} | {1 / median_seconds(vae_step, 1, args.repeats):.2f} |")
    print(f"| dynamics | {D} | {1 / median_seconds(dit_step, 1, args.repeats):.2f} |")

    print("\n| obs | batch | sampling steps | dream steps/s |\n|---|---|---|---|")
    for obs in ("latent", "rgb"):
        for b in args.batches:
            for steps in args.sampling_steps:
                fast = replace(cfg, edm=replace(cfg.edm, num_steps=steps))
                model.config = fast
                context, history, anchors = torch.randn(b, T, M, C), torch.randn(b, A, 4), torch.rand(b, M, 3)

                @torch.no_grad()
                def dream_step(context=context, history=history, anchors=anchors, b=b, obs=obs) -> None:
                    nxt = model.predict(context, history, anchors, gen)
                    model.reward(torch.stack([context[:, -1], nxt], 1), history[:, -1:], torch.zeros(b, 1), anchors)
                    if obs == "rgb":
                        model.render(model.decode(nxt))

                print(f"| {obs} | {b} | {steps} | {b / median_seconds(dream_step, 1, args.repeats):.1f} |")
    model.config = cfg


if __name__ == "__main__":
    main(tyro.cli(Args))
