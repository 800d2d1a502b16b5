"""Benchmark: world-model training steps/s per stage, and dream steps/s by batch size and sampling steps (the dream
envs' batched step and observation, :class:`~gwm_gym.envs.dream_batch.DreamBatch`).

    python bench/world_model.py                  # the CPU default model (weights do not change the cost)
    python bench/world_model.py --model runs/models/reach-v3

Dream steps/s counts env steps: one batched step of B dreams is B steps. "latent" is the dynamics and reward
head alone; "rgb" adds decoding and rendering the policy view.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import tyro
from timing import median_seconds

from gwm_gym.camera import Camera
from gwm_gym.device import resolve_device
from gwm_gym.envs.dream_batch import DreamBatch
from gwm_gym.models.edm import edm_loss
from gwm_gym.models.vae import VAELossConfig, vae_loss
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.render import RenderOutput
from gwm_gym.splats import Gaussians
from gwm_gym.training.config import TrainConfig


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
    device: str = "cpu"
    """where the model, the batches and the dreams live (cpu, cuda, cuda:N, auto)"""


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


def training_steps(model: GaussianWorldModel, vae_batch: int, dit_batch: int,
                   gen: torch.Generator) -> tuple[Callable[[], None], Callable[[], None]]:
    """One AdamW step of the VAE on ``vae_batch`` random scenes, and one of the DiT on ``dit_batch`` random
    latents (and robot states, for a state-conditioned DiT), on the model's device; each step waits for the
    device to finish."""
    cfg, dev = model.config, model.device
    M, C, T, A = cfg.vae.num_tokens, cfg.vae.latent_dim, cfg.dit.context_frames, cfg.dit.action_history
    g = scene(vae_batch, cfg.scenes.num_gaussians).to(dev)
    bg = model.background.expand(vae_batch, *model.background.shape)
    shape = (vae_batch, 2, *model.background.shape[1:3])
    target = RenderOutput(torch.rand(*shape, 3, device=dev), torch.ones(shape, device=dev),
                          torch.ones(shape, device=dev))
    sync = torch.cuda.synchronize if dev.type == "cuda" else lambda: None
    vae_opt, dit_opt = torch.optim.AdamW(model.vae.parameters()), torch.optim.AdamW(model.denoiser.parameters())

    def vae_step() -> None:
        loss = vae_loss(model.vae, g, model.camera, gen, VAELossConfig(render=cfg.scenes.render), background=bg,
                        target=target).total
        vae_opt.zero_grad()
        loss.backward()
        vae_opt.step()
        sync()

    D = dit_batch
    x, ctx, act, pos = (torch.randn(D, M, C, device=dev), torch.randn(D, T, M, C, device=dev),
                        torch.randn(D, A, 4, device=dev), torch.rand(D, M, 3, device=dev))
    states = {"states": torch.randn(D, cfg.dit.state_dim, device=dev)} if cfg.dit.state_dim else {}

    def dit_step() -> None:
        loss = edm_loss(model.denoiser, x, gen, cfg.edm, context=ctx, actions=act, positions=pos, **states)
        dit_opt.zero_grad()
        loss.backward()
        dit_opt.step()
        sync()

    return vae_step, dit_step


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    model = default_model() if args.model is None else GaussianWorldModel.load(args.model)
    model.to(resolve_device(args.device))
    cfg, defaults = model.config, TrainConfig()
    M, C = cfg.vae.num_tokens, cfg.vae.latent_dim
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {model.device}, M={M}, C={C}, "
          f"{cfg.vae.num_tokens * cfg.vae.gaussians_per_token} decoded splats\n")

    gen = torch.Generator().manual_seed(0)
    B, D = defaults.vae_stage.batch, defaults.dynamics_stage.batch
    vae_step, dit_step = training_steps(model, B, D, gen)

    print("| stage | batch | steps/s |\n|---|---|---|")
    print(f"| vae | {B} | {1 / median_seconds(vae_step, 1, args.repeats):.2f} |")
    print(f"| dynamics | {D} | {1 / median_seconds(dit_step, 1, args.repeats):.2f} |")

    print("\n| obs | batch | sampling steps | dream steps/s |\n|---|---|---|---|")
    for obs in ("latent", "rgb"):
        for b in args.batches:
            for steps in args.sampling_steps:
                dreams = DreamBatch(model, b, obs, render=False, sampling_steps=steps)  # what the dream envs step
                dreams.reset(np.arange(b), [np.random.default_rng(k) for k in range(b)])
                actions = torch.rand(b, cfg.dit.action_dim, device=model.device) * 2 - 1

                def dream_step(dreams=dreams, actions=actions) -> None:
                    dreams.step(actions)
                    dreams.observe()

                print(f"| {obs} | {b} | {steps} | {b / median_seconds(dream_step, 1, args.repeats):.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
