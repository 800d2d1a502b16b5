"""``gwm-gym evaluate``: open-loop rollouts on held-out episodes against the real frames, and baselines.

Dimensions: S rollouts (held-out episode x start), H horizon, M tokens, C channels, V cameras, H x W pixels.

From each start frame t0 the model gets the real context (frames t0-1, t0, or frame 0 twice at t0 = 0)
and then only the recorded actions; its H predicted frames are decoded, rendered over the static background
and compared with the real frames t0+1..t0+H of the policy camera. ``copy_last`` shows frame t0 for every
horizon; ``vae`` decodes the real frame t0+h (the VAE's reconstruction: the best a perfect dynamics could
reach with this decoder); ``gwm_memory`` is the prediction seen through the appearance memory (the real
frame t0 wherever the model predicts no change, see :mod:`gwm_gym.models.memory`), as the dream env shows it.
Depth error is the median absolute error (metres, depths clipped at the far limit) over pixels that are
foreground in the real frame and covered by the prediction or the VAE reconstruction.

Whole-frame PSNR hides a dream that stays still, because most pixels never change: the moved-region PSNR scores
only the pixels that the real task changed since the start frame (:func:`gwm_gym.metrics.moved_mask`), pooling
the squared errors of every rollout's moved pixels at each horizon. Beside it, the stale share: of those moved
pixels, the share where the dream is nearer the start frame than the real frame (:func:`gwm_gym.metrics.stale_pixels`,
pooled the same way), the part of the real motion the dream did not draw. A model with a state head also reports the
hand and object position errors (cm) of its predicted state against the real one, beside the real start state
held constant. All are split by the held-out episode's kind (scripted expert or random actions), and the report
names the driver of the dataset's random actions (uniform, or Ornstein-Uhlenbeck and its theta, from the manifest),
which tells apart the same model scored on data of slow and of fast random actions.

Everything it writes (``metrics.json``, ``metrics.png``, ``rollout.gif``, ``MODEL_CARD.md``) goes to the output
directory, never into the model it reads: a shipped model's card is a copy of that file placed by hand.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from gwm_gym import CHECKPOINTS
from gwm_gym.atomic import write_atomic, write_json_atomic, write_text_atomic
from gwm_gym.capture import family_of
from gwm_gym.data import AGENT_INDEX_START, open_dataset
from gwm_gym.data.exploration import LEGACY_EXPLORATION
from gwm_gym.data.scenes import build_task_scenes
from gwm_gym.device import resolve_device
from gwm_gym.envs.compare import write_video
from gwm_gym.envs.dream import side_by_side
from gwm_gym.metrics import masked_squared_error, moved_mask, pooled_psnr, psnr, ssim, stale_pixels
from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.memory import memory_composite
from gwm_gym.models.rollout import context_window
from gwm_gym.models.state import position_errors
from gwm_gym.models.world_model import GaussianWorldModel, stored_tasks
from gwm_gym.splats import Gaussians
from gwm_gym.train import STAGES

METHODS = ("gwm", "gwm_memory", "copy_last", "vae")
CARD_METRICS = ("rollouts", "sampling_steps", "report_horizons", "per_horizon", "chamfer_m", "reward_mae",
                "reward_corr", "success_acc", "moved_horizons", "moved_psnr", "stale_share", "state_horizons",
                "by_kind", "driver")
"""the evaluation results a model card reports"""
MOVED_METHODS = ("gwm", "gwm_memory", "copy_last", "vae")
"""the methods scored on the moved region (``vae``: the ceiling of any dynamics decoded by this VAE)"""
STALE_METHODS = ("gwm", "gwm_memory", "vae")
"""the methods whose stale share is reported: those of :data:`MOVED_METHODS` but ``copy_last``, which shows the start
frame itself and so is stale on every moved pixel (share 1) by construction"""
STATE_ROWS = {"gwm": "gwm (the dream's state)", "shown": "shown (state head on the dream's frames)",
              "constant": "constant (start state held)"}
"""the state errors reported: the dream's own state (its state transition's, or the state head's reading of its
frames for models without one), the state head's reading of the dream's frames (where the arm is drawn), and the
start state held constant"""
KINDS = ("expert", "random")
"""the held-out episodes' behaviour kinds every moved-region and state metric is split by"""


@dataclass
class EvaluateConfig:
    """Evaluate a trained world model on its held-out episodes."""

    model: Path = Path("runs/models/reach-v3")
    """checkpoint directory"""
    task: str | None = None
    """the task to roll out, one of the model's; default its only task (a model of several needs it)"""
    data: Path = Path("runs/data")
    """the dataset it was trained on (its held-out episodes are listed in the checkpoint), or, with ``--episodes
    all``, a dataset collected apart from it"""
    episodes: str = "val"
    """which episodes of ``data`` to roll out: "val" (the model's held-out episodes) or "all" (every collected
    episode of the task: for a dataset collected with another seed than the training data, e.g. one with
    Ornstein-Uhlenbeck random episodes, ``gwm-gym collect --random-process ou``)"""
    out: Path | None = None
    """output directory of metrics, plot, video and model card; default runs/eval/<model directory name> (with a
    ``task``: runs/eval/<model directory name>/<task>); never the model directory, inside it, or inside the package's
    shipped checkpoints"""
    horizon: int = 50
    """open-loop steps per rollout"""
    starts: tuple[int, ...] = (0, 25, 50)
    """start frames t0 of the rollouts in every held-out episode"""
    report_horizons: tuple[int, ...] = (1, 5, 10, 20)
    """horizons listed in the table (the moved-region PSNR also at 25 when within the horizon)"""
    state_horizons: tuple[int, ...] = (1, 5, 10, 25, 50)
    """horizons of the state errors; those beyond ``horizon`` are not reported"""
    seed: int = 0
    """sampler seed"""
    sampling_steps: int | None = None
    """EDM sampler steps; default the model's own (3)"""
    guidance_steps: int | None = None
    """state-guidance steps per dream step (``GuidanceConfig.steps``; 0: none); default the model's own"""
    guidance_step_size: float | None = None
    """the size of a state-guidance step (``GuidanceConfig.step_size``); default the model's own"""
    threads: int = 2
    """torch CPU threads"""
    device: str = "auto"
    """where the model, the episodes and the rollouts live (auto, cpu, cuda, cuda:N)"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self) -> None:
        if self.out is None:
            self.out = Path("runs/eval") / Path(self.model).resolve().name / (self.task or "")
        _check_out(Path(self.model), Path(self.out))
        if any(h < 1 or h > self.horizon for h in self.report_horizons):
            raise ValueError(f"report_horizons {self.report_horizons} must lie in [1, horizon={self.horizon}]")
        if any(h < 1 for h in self.state_horizons):
            raise ValueError(f"state_horizons {self.state_horizons} must be >= 1")
        if self.episodes not in ("val", "all"):
            raise ValueError(f"episodes must be 'val' or 'all', got {self.episodes!r}")


@torch.no_grad()
def evaluate(config: EvaluateConfig) -> dict:
    """Run the rollouts; write ``metrics.json``, ``metrics.png``, ``rollout.gif`` (real | dream | error) and
    ``MODEL_CARD.md`` to ``config.out``.

    Raises:
        ValueError: no held-out episode of the model is in ``config.data``, no start leaves room for the
            horizon, or the model was not made by ``gwm-gym train`` (see :func:`model_card`); nothing is
            written then.
    """
    device = resolve_device(config.device)
    model = GaussianWorldModel.load(config.model, device=device)
    if config.sampling_steps is not None:
        model.config = replace(model.config, edm=replace(model.config.edm, num_steps=config.sampling_steps))
    guidance = {"steps": config.guidance_steps, "step_size": config.guidance_step_size}
    guidance = {k: v for k, v in guidance.items() if v is not None}
    if guidance:
        model.config = replace(model.config, guidance=replace(model.config.guidance, **guidance))
    training = model.meta.get("training", {})
    if "val_episodes" not in training:
        raise ValueError(f"{config.model} records no held-out episodes; only a model made by `gwm-gym train` "
                         "can be evaluated")
    if config.task is None and len(model.config.tasks) > 1:
        raise ValueError(f"{config.model} covers {list(model.config.tasks)}: pass --task, one of them")
    task = model.config.task if config.task is None else config.task
    task_id = torch.tensor([model.task_index(task)], device=device)
    dataset = open_dataset(config.data)
    scenes = build_task_scenes(dataset, task, model.config.scenes, progress=config.progress).to(device)
    val = task_episodes(training["val_episodes"], task)
    if config.episodes == "all":
        seed = training.get("config", {}).get("seed")
        if dataset.manifest.exploration.get("seed") == seed:
            raise ValueError(f"{config.data} was collected with seed {seed}, as {config.model}'s training data, so "
                             "its episodes are the training layouts; --episodes all needs a dataset collected with "
                             "another --seed")
        held_out = [e for e in scenes.episodes if e.index < AGENT_INDEX_START]
    else:
        held_out = [e for e in scenes.episodes if e.index in set(val)]
    if not held_out:
        raise ValueError(f"none of the held-out episodes {val} of {task} is in {config.data}")
    generator = torch.Generator().manual_seed(config.seed)
    H = config.horizon
    per_step = {m: {k: [] for k in ("psnr", "ssim", "depth_error")} for m in METHODS}
    chamfer, reward_pred, reward_true, success_hit = [], [], [], []
    # per rollout: (sse, pixels) [H] of every moved-region method, (stale, moved) pixels [H] of every stale-share
    # method, and (hand, object) errors [H] in cm
    moved: list[dict[str, tuple[torch.Tensor, torch.Tensor]]] = []
    stale: list[dict[str, tuple[torch.Tensor, torch.Tensor]]] = []
    state_errors: list[dict[str, tuple[torch.Tensor, torch.Tensor]]] = []
    kind_of = {r.index: r.kind for r in dataset.records if r.task == task}
    gif_frames = None
    jobs = [(e, t0) for e in held_out for t0 in config.starts if t0 + H <= e.action.shape[0]]
    if not jobs:
        raise ValueError(f"no start of {config.starts} leaves {H} steps in a held-out episode "
                         f"(lengths {sorted({e.action.shape[0] for e in held_out})}); lower --starts or --horizon")
    encoded: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # episode index -> (normalised latents, anchors)
    for episode, t0 in tqdm(jobs, desc=f"evaluate {task}", disable=not config.progress):
        real = episode.rgb[t0 : t0 + H + 1, 0].float() / 255  # [H+1, h, w, 3] policy camera
        real_depth = episode.depth[t0 : t0 + H + 1, 0]
        if episode.index not in encoded:  # every start of an episode shares one encoding of all its frames
            anchors = model.episode_anchors(episode.foreground, episode.obs.float())
            latents = model.normalizer.normalize(model.encode_frames(episode.foreground, anchors,
                                                                     obs=episode.obs.float()))
            encoded[episode.index] = latents, anchors
        latents, anchors = encoded[episode.index]
        context, past = context_window(latents, episode.action, t0, model.config.dit.context_frames,
                                       model.config.dit.action_history)
        context, past = context[None], past[None]
        actions = episode.action[t0 : t0 + H][None]
        start_obs = episode.obs[t0 : t0 + 1].float() if model.state_head is not None else None
        predicted, dream_obs = model.rollout(context, actions, past, anchors[None], generator, obs=start_obs,
                                             task=task_id)
        predicted = predicted[0]

        decoded = model.decode(predicted, anchors, None if dream_obs is None else dream_obs[0])  # H scenes
        tasks = task_id.expand(H)
        render = model.render(decoded, views=[0], task=tasks)  # the policy camera, the one scored
        truth = model.decode(latents[t0 + 1 : t0 + H + 1], anchors, episode.obs[t0 + 1 : t0 + H + 1].float())
        vae_render = model.render(truth, views=[0], task=tasks)
        start = model.decode(latents[t0 : t0 + 1], anchors, episode.obs[t0 : t0 + 1].float())
        start_render = model.render(start, views=[0], task=task_id).rgb[:, 0].clamp(0, 1)
        memory = memory_composite(render.rgb[:, 0].clamp(0, 1), start_render, real[:1])
        images = {"gwm": render.rgb[:, 0], "gwm_memory": memory, "vae": vae_render.rgb[:, 0],
                  "copy_last": real[:1].expand(H, -1, -1, -1)}
        depths = {"gwm": render.depth[:, 0], "gwm_memory": render.depth[:, 0], "vae": vae_render.depth[:, 0],
                  "copy_last": real_depth[:1].expand(H, -1, -1)}
        max_depth = model.config.scenes.reconstruct.max_depth
        foreground = (real_depth[1:] < max_depth) & (
            (render.alpha[:, 0] > 0.5) | (vae_render.alpha[:, 0] > 0.5))
        for m in METHODS:
            image = images[m].clamp(0, 1)
            per_step[m]["psnr"].append(psnr(image, real[1:]))
            per_step[m]["ssim"].append(ssim(image, real[1:]))
            error = (depths[m].clamp(max=max_depth) - real_depth[1:]).abs()
            per_step[m]["depth_error"].append(torch.stack([e[f].median() if f.any() else e.new_tensor(0.0)
                                                           for e, f in zip(error, foreground)]))
        mask = moved_mask(real[1:], real[0])
        moved.append({m: masked_squared_error(images[m].clamp(0, 1), real[1:], mask) for m in MOVED_METHODS})
        stale.append({m: stale_pixels(images[m].clamp(0, 1), real[1:], real[0]) for m in STALE_METHODS})
        if model.state_head is not None:
            real_state = episode.obs[t0 + 1 : t0 + H + 1].float()
            shown = model.predict_state(predicted, anchors[None].expand(H, -1, -1))
            layout, held = model.layout, episode.obs[t0].float().expand(H, -1)
            state_errors.append({"gwm": position_errors(dream_obs[0], real_state, layout),
                                 "shown": position_errors(shown, real_state, layout),
                                 "constant": position_errors(held, real_state, layout)})
        target = Gaussians.unpack(episode.foreground[t0 + 1 : t0 + H + 1])
        chamfer.append(chamfer_distance(decoded.means, target.means, target_mask=target.opacities > 0))

        warm = max(0, t0 - 1)  # the context transition warms the LSTM up; then the model's own predictions
        prev_true = torch.cat([episode.reward.new_zeros(1), episode.reward])
        # A state-conditioned reward head sees the observations the dream knows: up to t0 the real ones (with a
        # state transition) or the state head's predictions of the real frames, then the rollout's.
        obs_real = obs_dream = None
        if model.config.reward.state_dim:
            if model.transition is not None:
                obs_real = episode.obs.float()
            else:
                goal = episode.obs[:1, model.layout.goal].to(latents)
                obs_real = model.observations(latents[None], anchors[None], goal)[0]
            obs_dream = torch.cat([obs_real[t0 : t0 + 1], dream_obs[0]])[None]
        state = None
        if t0 > 0:
            state = model.reward(latents[warm : t0 + 1][None], episode.action[warm:t0][None],
                                 prev_true[warm:t0][None], anchors[None],
                                 observation=None if obs_real is None else obs_real[None, warm : t0 + 1],
                                 task=task_id).state
        frames = torch.cat([latents[t0 : t0 + 1], predicted])[None]
        previous = prev_true[t0 : t0 + 1].clone()
        rewards, logits = [], []
        for h in range(H):
            out = model.reward(frames[:, h : h + 2], actions[:, h : h + 1], previous[None], anchors[None], state,
                               observation=None if obs_dream is None else obs_dream[:, h : h + 2], task=task_id)
            state, previous = out.state, out.reward[0]
            rewards.append(out.reward[0, 0])
            logits.append(out.success_logit[0, 0])
        reward_pred.append(torch.stack(rewards))
        reward_true.append(episode.reward[t0 : t0 + H])
        success_hit.append((torch.stack(logits) > 0) == episode.success[t0 : t0 + H])
        if gif_frames is None:
            gif_frames = (real[1:], render.rgb[:, 0].clamp(0, 1))

    result = _summarise(per_step, chamfer, reward_pred, reward_true, success_hit, config, len(jobs))
    kinds = [kind_of[e.index] for e, _ in jobs]
    result.update(_summarise_moved_and_state(moved, stale, state_errors if model.state_head is not None else None,
                                             kinds, config))
    result["driver"] = random_driver(dataset.manifest.exploration)
    result["sampling_steps"] = model.config.edm.num_steps
    result["guidance"] = asdict(model.config.guidance)
    card = model_card(model.meta, result, task)  # whole, or an error before anything is written
    out = Path(config.out)
    write_json_atomic(out / "metrics.json", result, indent=1)
    _plot(result, out / "metrics.png", task)
    real_u8, dream_u8 = ((f * 255).round().byte().cpu().numpy() for f in gif_frames)
    write_video(np.stack([side_by_side(a, b) for a, b in zip(real_u8, dream_u8)]), out / "rollout.gif", fps=4)
    write_text_atomic(out / "MODEL_CARD.md", card)
    return result


def _check_out(model: Path, out: Path) -> None:
    """Refuse an output directory that would write into the model or into the package's shipped checkpoints.

    Raises:
        ValueError: ``out`` is ``model``, lies inside it, or lies inside :data:`gwm_gym.CHECKPOINTS`.
    """
    target = out.resolve()
    protected_dirs = ((model.resolve(), "the model directory"), (CHECKPOINTS.resolve(), "the shipped checkpoints"))
    for protected, what in protected_dirs:
        if target == protected or protected in target.parents:
            raise ValueError(f"--out {out} lies in {what} {protected}; evaluation never writes into a model, "
                             "choose another --out")


def task_episodes(record: list[int] | dict[str, list[int]], task: str) -> list[int]:
    """``task``'s episodes of a run's recorded ``train_episodes`` or ``val_episodes`` (one list per task for a run of
    several, see :func:`gwm_gym.train.episode_record`)."""
    return record.get(task, []) if isinstance(record, dict) else record


def model_card(meta: dict, result: dict, task: str | None = None) -> str:
    """Markdown model card: what the model is, its data, its training, and the evaluation table.

    Args:
        meta: the checkpoint's ``config.json`` (``GaussianWorldModel.meta``).
        result: what :func:`evaluate` returns.
        task: the task evaluated; default the model's first.

    Raises:
        ValueError: ``meta`` records no ``gwm-gym train`` run, or ``result`` lacks a metric of
            :data:`CARD_METRICS`, a method of :data:`METHODS` or any rollout.
    """
    cfg, training = meta["config"], meta.get("training", {})
    if "max_episode_steps" not in training.get("config", {}):
        raise ValueError("the model records no `gwm-gym train` run, so no model card can describe its training")
    missing = [k for k in CARD_METRICS if result.get(k) is None]
    missing += [m for m in METHODS if m not in result.get("per_horizon", {})]
    if missing or not result["rollouts"]:
        raise ValueError(f"the evaluation lacks {missing or 'rollouts'}; a model card needs every metric")
    history, tc = training["history"], training["config"]
    minutes = {k: v / 60 for k, v in history.get("seconds", {}).items()}
    vae, dit = cfg["vae"], cfg["dit"]
    final = {stage: history[stage][-1] for stage in STAGES if history.get(stage)}
    steps = ", ".join(f"{stage} {tc[f'{stage}_stage']['steps']}" for stage in STAGES if f"{stage}_stage" in tc)
    init = history.get("init")
    if init:
        continued = init.get("continued", [])
        taken = ", ".join(s for s in init.get("stages", ["vae"]) if s not in continued)  # older runs: the VAE only
        parts = [f"not retrained: {taken}"] if taken else []
        parts += [f"trained on from it: {', '.join(continued)}"] if continued else []
        steps += f" (taken from {init['path']}, weights {init['weights_sha256'][:12]}, {'; '.join(parts)})"
    task = task or cfg["task"]
    tasks = stored_tasks(cfg)
    layout = family_of(task).state_layout(task)
    conditioned = "hand, gripper and object" if layout.object is not None and set(
        range(layout.dim)[layout.object]) & set(layout.condition) else "hand and gripper"
    lines = [
        f"# gwm-gym world model: {task}",
        "",
        f"Gaussian World Model for {family_of(task).name} `{task}` (package {meta['package_version']}, "
        f"checkpoint format {meta['format_version']}), trained by `gwm-gym train "
        + (f"--task {task}" if len(tasks) == 1 else f"--tasks {' '.join(tasks)}") + "` (its options are in the "
        "model's `config.json`)"
        + ("." if len(tasks) == 1 else f": one model of {len(tasks)} tasks, told apart by "
           + ("a task embedding" if cfg.get("task_input") == "embedding" else "their scenes alone") + "."),
        "",
        "## Data",
        f"- {len(task_episodes(training['train_episodes'], task))} training and "
        f"{len(task_episodes(training['val_episodes'], task))} held-out episodes"
        + (f" of {task}," if len(tasks) > 1 else "") + " of "
        f"{cfg['protocol']['max_episode_steps']} agent steps (scripted expert with exploration noise and off-expert "
        f"segments), collected with seed {tc['seed']}"
        + (f" (exploration {tc['exploration']})" if "exploration" in tc else "") + f"; protocol {cfg['protocol']}.",
        *([f"- The state transition also trained on {tc['state_episodes']} capture-free state episodes "
           f"(exploration {tc['state_exploration']}) from a seed stream of their own."]
          if tc.get("state_episodes") and cfg.get("transition") else []),
        "",
        "## Model",
        f"- VAE: {vae['num_tokens']} tokens x {vae['latent_dim']} channels, {vae['gaussians_per_token']} Gaussians "
        f"per token, width {vae['width']}; DiT width {dit['width']}, depth {dit['depth']}, RoPE over "
        f"{dit['positions']}, {dit['context_frames']} context frames"
        + (f", the offsets of {dit['point_inputs']} tracked points from each token's anchor"
           if dit.get("point_inputs") else "")
        + f"; EDM sampler {cfg['edm']['sampler']}, {cfg['edm']['num_steps']} steps; heads "
        f"{', '.join(meta.get('heads', ['dynamics', 'reward']))}"
        + (f" (the DiT conditioned on {dit['state_dim']} robot-state values: {conditioned} of the last "
           "and the next frame, the next one from the state transition)" if dit.get("state_dim") else "")
        + ("; the state transition also reads the arm's motion within the last step"
           if (cfg.get("transition") or {}).get("velocity_input") else "")
        + ("; the reward head reads the state observations alone" if cfg["reward"].get("latent_input") is False
           else "") + ".",
        "",
        "## Training",
        f"- Steps: {steps}; wall-clock minutes per stage on the training machine: "
        + ", ".join(f"{k} {v:.1f}" for k, v in minutes.items()) + ".",
        "- Last validation: " + "; ".join(f"{k}: " + ", ".join(f"{m} {v:.4g}" for m, v in vals.items() if m != "step")
                                         for k, vals in final.items()) + ".",
        "",
        f"## Evaluation ({result['rollouts']} open-loop rollouts on held-out episodes, policy camera, "
        f"{result['sampling_steps']} sampling steps"
        + (", {steps} state-guidance steps of {step_size:g}".format(**result["guidance"])
           if (result.get("guidance") or {}).get("steps") else "") + ")",
        "",
        format_table(result),
        "",
        f"Reward MAE {result['reward_mae']:.3f}, reward correlation {result['reward_corr']:.3f}, success accuracy "
        f"{result['success_acc']:.3f}. Made by `gwm-gym evaluate --model <model directory>`.",
        "",
    ]
    return "\n".join(lines)


def _summarise(per_step, chamfer, reward_pred, reward_true, success_hit, config, rollouts) -> dict:
    table = {}
    for m, metrics in per_step.items():
        table[m] = {k: torch.stack(v).mean(0).tolist() for k, v in metrics.items()}  # [H] mean over rollouts
    rp, rt = torch.cat(reward_pred).cpu(), torch.cat(reward_true).cpu()
    corr = float(np.corrcoef(rp.numpy(), rt.numpy())[0, 1]) if rt.std() > 0 and rp.std() > 0 else float("nan")
    return {
        "rollouts": rollouts,
        "sampling_steps": None,
        "guidance": None,
        "horizon": config.horizon,
        "report_horizons": list(config.report_horizons),
        "per_horizon": table,
        "chamfer_m": torch.stack(chamfer).mean(0).tolist(),
        "reward_mae": float((rp - rt).abs().mean()),
        "reward_corr": corr,
        "success_acc": float(torch.cat(success_hit).float().mean()),
    }


def _summarise_moved_and_state(moved: list[dict], stale: list[dict], state_errors: list[dict] | None,
                               kinds: list[str], config: EvaluateConfig) -> dict:
    """The moved-region PSNR, the stale share and the state errors over all rollouts and over each kind's.

    Args:
        moved: per rollout, ``{method: (sse [H], pixels [H])}``.
        stale: per rollout, ``{method: (stale pixels [H], moved pixels [H])}`` of :data:`STALE_METHODS`.
        state_errors: per rollout, ``{"gwm" | "shown" | "constant": (hand [H], object [H])}`` in cm (see
            :data:`STATE_ROWS`); None: no state head.
        kinds: per rollout, its episode's kind.
        config: the run's settings (horizon, report and state horizons).
    """
    H = config.horizon
    moved_hs = sorted({*config.report_horizons, *([25] if 25 <= H else [])})
    state_hs = sorted({h for h in config.state_horizons if h <= H})

    def summary(rows: list[int]) -> dict:
        pooled: dict[str, list] = {}
        for m in MOVED_METHODS:
            sse = torch.stack([moved[i][m][0] for i in rows]).sum(0)
            pixels = torch.stack([moved[i][m][1] for i in rows]).sum(0)
            pooled[m] = [_finite_or_none(pooled_psnr(sse, pixels)[h - 1]) for h in moved_hs]
        pooled["pixels"] = [int(pixels[h - 1]) for h in moved_hs]  # the same mask for every method
        shares = {}
        for m in STALE_METHODS:
            n_stale, n_moved = (torch.stack([stale[i][m][j] for i in rows]).sum(0).double() for j in (0, 1))
            share = n_stale / n_moved  # NaN where no pixel moved
            shares[m] = [_finite_or_none(share[h - 1]) for h in moved_hs]
        states = None
        if state_errors is not None:
            states = {}
            for who in STATE_ROWS:
                hand, obj = (torch.stack([state_errors[i][who][j] for i in rows]).mean(0) for j in (0, 1))
                states[who] = {"hand_cm": [float(hand[h - 1]) for h in state_hs],
                               "object_cm": [float(obj[h - 1]) for h in state_hs]}
        return {"rollouts": len(rows), "moved_psnr": pooled, "stale_share": shares, "state_errors": states}

    everything = summary(list(range(len(moved))))
    by_kind = {}
    for kind in dict.fromkeys([*KINDS, *sorted(set(kinds))]):
        rows = [i for i, k in enumerate(kinds) if k == kind]
        by_kind[kind] = summary(rows) if rows else None  # None: no held-out episode of this kind
    return {"moved_horizons": moved_hs, "moved_psnr": everything["moved_psnr"],
            "stale_share": everything["stale_share"], "state_horizons": state_hs,
            "state_errors": everything["state_errors"], "by_kind": by_kind}


def _finite_or_none(value: torch.Tensor) -> float | None:
    """A PSNR or share as a JSON number: None where no pixel moved (NaN), +inf stays a float."""
    return None if value.isnan() else float(value)


def random_driver(exploration: dict) -> dict:
    """What drove the random actions of a dataset, from its manifest's ``exploration`` (a setting it lacks at its
    :data:`~gwm_gym.data.exploration.LEGACY_EXPLORATION` value): ``{"random_process": "uniform" | "ou" | "mixed",
    "ou_theta": float, or None for "uniform"}``."""
    settings = {**LEGACY_EXPLORATION, **exploration}
    process = settings["random_process"]
    return {"random_process": process, "ou_theta": None if process == "uniform" else settings["ou_theta"]}


def _driver_text(driver: dict) -> str:
    """The driver of :func:`random_driver` in words."""
    theta = driver["ou_theta"]
    ou = "" if theta is None else (f"Ornstein-Uhlenbeck with theta {theta:g} (correlated over about "
                                   f"{1 / theta:.3g} steps)")
    return {"uniform": "uniform in [-1, 1], independent per step", "ou": ou,
            "mixed": f"each run of random steps {ou} or uniform per step, by a coin"}[driver["random_process"]]


def _moved_and_state_tables(part: dict, moved_hs: list[int], state_hs: list[int]) -> list[str]:
    """Markdown rows of one part (all rollouts or one kind's): moved-region PSNR and stale share, then the state
    errors."""
    lines = ["| method | moved region | " + " | ".join(f"h={h}" for h in moved_hs) + " |",
             "|---|---|" + "---|" * len(moved_hs)]
    for m in MOVED_METHODS:
        rows = [("psnr (dB)", part["moved_psnr"][m], ".4g")]
        rows += [("stale share", part["stale_share"][m], ".3f")] if m in STALE_METHODS else []
        for name, values, spec in rows:
            lines.append(f"| {m} | {name} | " + " | ".join("-" if v is None else format(v, spec) for v in values)
                         + " |")
    lines.append("| (moved pixels) | count | " + " | ".join(str(n) for n in part["moved_psnr"]["pixels"]) + " |")
    lines.append("")
    if part["state_errors"] is None:
        lines.append("No state errors: the model has no state head.")
    elif not state_hs:
        lines.append("No state errors: no state horizon lies within the rollout horizon.")
    else:
        lines += ["| state | error (cm) | " + " | ".join(f"h={h}" for h in state_hs) + " |",
                  "|---|---|" + "---|" * len(state_hs)]
        for who, label in STATE_ROWS.items():
            for k, name in (("hand_cm", "hand"), ("object_cm", "object")):
                lines.append(f"| {label} | {name} | " + " | ".join(f"{v:.3g}" for v in part["state_errors"][who][k])
                             + " |")
    return lines


def format_table(result: dict) -> str:
    """Markdown tables: PSNR / SSIM / depth error at the report horizons for every method, then the driver of the
    random actions and the moved-region PSNR, stale share and state errors (or why there are none) of all rollouts
    and of each episode kind's."""
    hs = result["report_horizons"]
    lines = ["| method | metric | " + " | ".join(f"h={h}" for h in hs) + " |", "|---|---|" + "---|" * len(hs)]
    for m, metrics in result["per_horizon"].items():
        for k, values in metrics.items():
            lines.append(f"| {m} | {k} | " + " | ".join(f"{values[h - 1]:.4g}" for h in hs) + " |")
    lines.append("| gwm | chamfer (m) | " + " | ".join(f"{result['chamfer_m'][h - 1]:.4g}" for h in hs) + " |")
    moved_hs, state_hs = result["moved_horizons"], result["state_horizons"]
    driver = _driver_text(result["driver"])
    lines += ["", f"Random actions of the data (random episodes and random segments): {driver}.", "",
              f"All {result['rollouts']} rollouts, pixels the real task changed since the start frame (errors and "
              "counts pooled over rollouts; stale: the dream nearer the start frame than the real frame):", ""]
    lines += _moved_and_state_tables(result, moved_hs, state_hs)
    for kind, part in result["by_kind"].items():
        if part is None:
            lines += ["", f"Held-out episodes of kind {kind}: none."]
        else:
            lines += ["", f"Held-out episodes of kind {kind}: {part['rollouts']} rollouts.", ""]
            lines += _moved_and_state_tables(part, moved_hs, state_hs)
    return "\n".join(lines)


def _plot(result: dict, path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = ("psnr", "ssim", "depth_error")
    fig, axes = plt.subplots(1, len(metrics), figsize=(11, 3))
    horizons = np.arange(1, result["horizon"] + 1)
    for ax, k in zip(axes, metrics):
        for m, values in result["per_horizon"].items():
            ax.plot(horizons, values[k], label=m)
        ax.set_xlabel("horizon (agent steps)")
        ax.set_title(k)
    axes[0].legend()
    fig.suptitle(f"{task}: open-loop rollouts on held-out episodes ({result['rollouts']})")
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)
