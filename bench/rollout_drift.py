"""Benchmark: where an open-loop dream loses the region of the frame that moved. For the held-out rollouts that
``gwm-gym evaluate`` scores (every episode of a dataset of the model's task, starts 0, 25 and 50, by episode kind),
the moved-region PSNR at each horizon of

- ``dream``: the dream's rollout (its own frames and the state transition's states fed back), as evaluate's;
- ``real_states``: the same rollout with the DiT given the real states instead of the transition's;
- ``one_step``: at every horizon one step from the real context (real frames, states and actions);
- ``vae``: the real frames through the VAE (the ceiling) and ``start``: the start frame re-shown.

A dream near ``one_step`` loses nothing to its own feedback; one near ``real_states`` loses nothing to the
transition. The DiT's frames of every column are guided as the model's dream guides them (``config.guidance``;
none in a model without it), so the columns compare alike.

    python bench/rollout_drift.py --model runs/models/reach-v3-c4 --data runs/eval_data
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from latent_error import scored_episodes

from gwm_gym.data import AGENT_INDEX_START
from gwm_gym.evaluate import episode_start_target
from gwm_gym.metrics import masked_squared_error, moved_mask, pooled_psnr
from gwm_gym.models.rollout import autoregressive_rollout, context_window
from gwm_gym.training.batches import dynamics_condition

METHODS = ("dream", "real_states", "one_step", "vae", "start")


@dataclass
class Args:
    model: Path
    """checkpoint directory of a model with a state transition"""
    data: Path = Path("runs/eval_data")
    """dataset whose episodes of the model's task are rolled out (one collected apart from the training data)"""
    horizon: int = 25
    """open-loop steps per rollout"""
    starts: tuple[int, ...] = (0, 25, 50)
    """start frames of the rollouts in every episode"""
    report: tuple[int, ...] = (1, 5, 10, 25)
    """horizons printed"""
    seed: int = 0
    """sampler seed"""


@torch.no_grad()
def main(args: Args) -> None:
    torch.set_num_threads(1)
    model, episodes, kind_of = scored_episodes(args.model, args.data)
    cfg, H = model.config.dit, args.horizon
    generator = torch.Generator().manual_seed(args.seed)
    task = torch.tensor([model.task_index(model.config.task)])
    pooled: dict[tuple[str, str], list[torch.Tensor]] = {}  # (kind, method) -> [summed squared error, pixels]
    for episode in (e for e in episodes if e.index < AGENT_INDEX_START):
        anchors = model.episode_anchors(episode.foreground, episode.obs.float())
        latents = model.normalizer.normalize(model.encode_frames(episode.foreground, anchors, obs=episode.obs.float()))
        obs = episode.obs.float()

        def predict(window: torch.Tensor, history: torch.Tensor, t: int, anchors: torch.Tensor = anchors,
                    obs: torch.Tensor = obs) -> torch.Tensor:
            """The DiT's next frame after frame t, given the real states of frames t and t + 1 (guided to the real
            hand as the model's dream guides its frames)."""
            frame = model.predict(window, history, anchors[None], generator,
                                  **dynamics_condition(model, obs[None, t : t + 2], task))
            return model.guided(frame, anchors[None], obs[None, t + 1], model.config.guidance)

        for t0 in (t for t in args.starts if t + H <= episode.action.shape[0]):
            real = episode.rgb[t0 : t0 + H + 1, 0].float() / 255
            context, past = (x[None] for x in context_window(latents, episode.action, t0, cfg.context_frames,
                                                            cfg.action_history))
            actions = episode.action[t0 : t0 + H][None]
            step = iter(range(t0, t0 + H))
            dream, dream_obs = model.rollout(context, actions, past, anchors[None], generator, obs=obs[t0 : t0 + 1],
                                             task=task, target=episode_start_target(model, episode, t0))
            frames = {
                "dream": dream[0],
                "real_states": autoregressive_rollout(lambda w, h, step=step: predict(w, h, next(step)), context,
                                                      actions, past)[0],
                "vae": latents[t0 + 1 : t0 + H + 1],
            }
            one_step = []
            for t in range(t0, t0 + H):
                window, earlier = context_window(latents, episode.action, t, cfg.context_frames, cfg.action_history)
                history = torch.cat([earlier, episode.action[t : t + 1]])[None]
                one_step.append(predict(window[None], history, t)[0])
            frames["one_step"] = torch.stack(one_step)
            # hand tokens decode at the dream's own states in the dream, at the real ones elsewhere
            states = {m: dream_obs[0] if m == "dream" and dream_obs is not None else obs[t0 + 1 : t0 + H + 1]
                      for m in frames}
            images = {m: model.render(model.decode(f, anchors, states[m]), views=[0]).rgb[:, 0].clamp(0, 1)
                      for m, f in frames.items()}
            images["start"] = real[:1].expand(H, -1, -1, -1)
            mask = moved_mask(real[1:], real[0])
            for method, image in images.items():
                sse, pixels = masked_squared_error(image, real[1:], mask)
                total = pooled.setdefault((kind_of[episode.index], method), [0, 0])
                total[0], total[1] = total[0] + sse, total[1] + pixels
    print(f"moved-region PSNR (dB) of {args.model} at h = {', '.join(map(str, args.report))}")
    for kind in sorted({k for k, _ in pooled}):
        for method in METHODS:
            psnr = pooled_psnr(*pooled[kind, method])
            print(f"  {kind:7s} {method:12s}" + "".join(f" {psnr[h - 1].item():6.2f}" for h in args.report))


if __name__ == "__main__":
    main(tyro.cli(Args))
