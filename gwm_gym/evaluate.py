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

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwm_gym import CHECKPOINTS
from gwm_gym.atomic import write_atomic, write_json_atomic, write_text_atomic
from gwm_gym.config_json import with_given
from gwm_gym.data import AGENT_INDEX_START, Dataset, open_dataset
from gwm_gym.data.scenes import EpisodeScenes, TaskScenes, build_task_scenes
from gwm_gym.device import resolve_device
from gwm_gym.envs.compare import write_video
from gwm_gym.envs.dream import side_by_side
from gwm_gym.eval_summary import METHODS, MOVED_METHODS, STALE_METHODS, RolloutScores, random_driver, summarise
from gwm_gym.metrics import masked_squared_error, moved_mask, psnr, ssim, stale_pixels
from gwm_gym.model_card import model_card
from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.checkpoint import task_episodes
from gwm_gym.models.memory import memory_composite
from gwm_gym.models.rollout import context_window
from gwm_gym.models.state import position_errors
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import Gaussians

Encodings = dict[int, tuple[Tensor, Tensor]]
"""episode index -> (normalised latents [L, M, C] of all its frames, anchors [M, 3])"""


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
    """EDM sampler steps; default the model's own"""
    sampling_precision: str | None = None
    """the DiT calls' arithmetic, "float32" or "bfloat16" (``EDMConfig.precision``); default the model's own"""
    guidance_steps: int | None = None
    """state-guidance steps per dream step (``GuidanceConfig.steps``; 0: none); default the model's own"""
    guidance_step_size: float | None = None
    """the size of a state-guidance step (``GuidanceConfig.step_size``); default the model's own"""
    carry_hand: float | None = None
    """radius (metres) of the start frame's Gaussians around the hand that the dream carries with its predicted
    hand (``WorldModelConfig.carry_hand``; 0: none); default the model's own"""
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
            horizon, or the model was not made by ``gwm-gym train`` (see :func:`~gwm_gym.model_card.model_card`);
            nothing is written then.
    """
    device = resolve_device(config.device)
    model = _load_model(config, device)
    task = model.config.task if config.task is None else config.task
    task_id = torch.tensor([model.task_index(task)], device=device)
    dataset = open_dataset(config.data)
    scenes = build_task_scenes(dataset, task, model.config.scenes, progress=config.progress).to(device)
    jobs = _rollout_jobs(config, model, task, dataset, scenes)
    kind_of = {r.index: r.kind for r in dataset.records if r.task == task}
    generator = torch.Generator().manual_seed(config.seed)
    encoded: Encodings = {}
    rollouts: list[RolloutScores] = []
    gif_frames = None
    for episode, t0 in tqdm(jobs, desc=f"evaluate {task}", disable=not config.progress):
        scores, frames = _score_rollout(model, episode, t0, config.horizon, encoded, generator, task_id,
                                        kind_of[episode.index])
        rollouts.append(scores)
        gif_frames = frames if gif_frames is None else gif_frames

    result = summarise(rollouts, config.horizon, config.report_horizons, config.state_horizons)
    result["driver"] = random_driver(dataset.manifest.exploration)
    result["sampling_steps"] = model.config.edm.num_steps
    result["sampling_precision"] = model.config.edm.precision
    result["guidance"] = asdict(model.config.guidance)
    result["carry_hand"] = model.config.carry_hand
    card = model_card(model.meta, result, task)  # whole, or an error before anything is written
    _write_report(Path(config.out), result, card, gif_frames, task)
    return result


# ------------------------------------------------------------------------------------------ the model and its rollouts

def _load_model(config: EvaluateConfig, device: torch.device) -> GaussianWorldModel:
    """The model with the sampler and guidance settings of ``config``.

    Raises:
        ValueError: the model records no held-out episodes (not made by ``gwm-gym train``), or covers several tasks
            and ``config.task`` is unset.
    """
    model = GaussianWorldModel.load(config.model, device=device)
    edm = with_given(model.config.edm, num_steps=config.sampling_steps, precision=config.sampling_precision)
    guidance = with_given(model.config.guidance, steps=config.guidance_steps, step_size=config.guidance_step_size)
    model.config = with_given(model.config, edm=edm, guidance=guidance, carry_hand=config.carry_hand)
    if "val_episodes" not in model.meta.get("training", {}):
        raise ValueError(f"{config.model} records no held-out episodes; only a model made by `gwm-gym train` "
                         "can be evaluated")
    if config.task is None and len(model.config.tasks) > 1:
        raise ValueError(f"{config.model} covers {list(model.config.tasks)}: pass --task, one of them")
    return model


def _rollout_jobs(config: EvaluateConfig, model: GaussianWorldModel, task: str, dataset: Dataset,
                  scenes: TaskScenes) -> list[tuple[EpisodeScenes, int]]:
    """``(episode, t0)`` of every rollout: each start of ``config.starts`` that leaves ``horizon`` steps in each
    held-out episode of ``task`` (the model's, or with ``episodes="all"`` every collected one of ``dataset``).

    Raises:
        ValueError: ``episodes="all"`` on a dataset of the training data's seed, no held-out episode in the dataset,
            or no start leaving room for the horizon.
    """
    training = model.meta["training"]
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
    H = config.horizon
    jobs = [(e, t0) for e in held_out for t0 in config.starts if t0 + H <= e.action.shape[0]]
    if not jobs:
        raise ValueError(f"no start of {config.starts} leaves {H} steps in a held-out episode "
                         f"(lengths {sorted({e.action.shape[0] for e in held_out})}); lower --starts or --horizon")
    return jobs


def _score_rollout(model: GaussianWorldModel, episode: EpisodeScenes, t0: int, H: int, encoded: Encodings,
                   generator: torch.Generator, task_id: Tensor, kind: str,
                   ) -> tuple[RolloutScores, tuple[Tensor, Tensor]]:
    """The open-loop rollout of H steps from frame ``t0`` of ``episode`` under its recorded actions, scored against
    its real frames; also its ``(real, dream)`` policy-camera frames ``[H, h, w, 3]`` (for the GIF).

    ``encoded`` keeps each episode's latents, encoded at its first rollout, for every start of that episode.
    """
    if episode.index not in encoded:
        anchors = model.episode_anchors(episode.foreground, episode.obs.float())
        latents = model.normalizer.normalize(model.encode_frames(episode.foreground, anchors,
                                                                 obs=episode.obs.float()))
        encoded[episode.index] = latents, anchors
    latents, anchors = encoded[episode.index]
    predicted, dream_obs = _dream(model, episode, t0, H, latents, anchors, generator, task_id)
    frame_scores, frames = _frame_scores(model, episode, t0, H, latents, anchors, predicted, dream_obs, task_id)
    scores = RolloutScores(**frame_scores, states=_state_errors(model, episode, t0, H, anchors, predicted, dream_obs),
                           **_reward_scores(model, episode, t0, H, latents, anchors, predicted, dream_obs, task_id),
                           kind=kind)
    return scores, frames


def _dream(model: GaussianWorldModel, episode: EpisodeScenes, t0: int, H: int, latents: Tensor, anchors: Tensor,
           generator: torch.Generator, task_id: Tensor) -> tuple[Tensor, Tensor | None]:
    """The model's H frames from the real context at ``t0`` under the recorded actions: ``(latents [H, M, C],
    states [1, H, S] or None without a state head)``."""
    context, past = context_window(latents, episode.action, t0, model.config.dit.context_frames,
                                   model.config.dit.action_history)
    actions = episode.action[t0 : t0 + H][None]
    start_obs = episode.obs[t0 : t0 + 1].float() if model.state_head is not None else None
    target = episode_start_target(model, episode, t0)
    predicted, dream_obs = model.rollout(context[None], actions, past[None], anchors[None], generator, obs=start_obs,
                                         task=task_id, target=target)
    return predicted[0], dream_obs


def episode_start_target(model: GaussianWorldModel, episode: EpisodeScenes, t0: int) -> Tensor | None:
    """``[1, 3]`` the hand's target at frame ``t0`` of ``episode`` for a model that tracks it (None otherwise).

    Raises:
        ValueError: the model tracks it and the episode was recorded without it.
    """
    if not model.hand_target:
        return None
    if episode.target is None:
        raise ValueError(f"episode {episode.index} of {episode.task} holds no hand targets, which this model's state "
                         "transition tracks: collect the data again with this gwm_gym")
    return episode.target[t0 : t0 + 1].to(model.device)


def _frame_scores(model: GaussianWorldModel, episode: EpisodeScenes, t0: int, H: int, latents: Tensor,
                  anchors: Tensor, predicted: Tensor, dream_obs: Tensor | None, task_id: Tensor,
                  ) -> tuple[dict[str, Any], tuple[Tensor, Tensor]]:
    """The ``images``, ``moved``, ``stale`` and ``chamfer`` scores of :class:`~gwm_gym.eval_summary.RolloutScores`
    of every method's policy-camera frames against the real ones, and the ``(real, dream)`` frames ``[H, h, w, 3]``.
    """
    real = episode.rgb[t0 : t0 + H + 1, 0].float() / 255  # [H+1, h, w, 3] policy camera
    real_depth = episode.depth[t0 : t0 + H + 1, 0]
    obs = episode.obs.float()
    carried = None if dream_obs is None else model.carried_splats(episode.foreground[t0 : t0 + 1], obs[t0 : t0 + 1])
    decoded = model.decode(predicted, anchors, None if dream_obs is None else dream_obs[0], carried)  # H scenes
    tasks = task_id.expand(H)
    render = model.render(decoded, views=[0], task=tasks)  # the policy camera, the one scored
    truth = model.decode(latents[t0 + 1 : t0 + H + 1], anchors, obs[t0 + 1 : t0 + H + 1], carried)
    vae_render = model.render(truth, views=[0], task=tasks)
    start = model.decode(latents[t0 : t0 + 1], anchors, obs[t0 : t0 + 1], carried)
    start_render = model.render(start, views=[0], task=task_id).rgb[:, 0].clamp(0, 1)
    memory = memory_composite(render.rgb[:, 0].clamp(0, 1), start_render, real[:1])
    images = {"gwm": render.rgb[:, 0], "gwm_memory": memory, "vae": vae_render.rgb[:, 0],
              "copy_last": real[:1].expand(H, -1, -1, -1)}
    depths = {"gwm": render.depth[:, 0], "gwm_memory": render.depth[:, 0], "vae": vae_render.depth[:, 0],
              "copy_last": real_depth[:1].expand(H, -1, -1)}
    max_depth = model.config.scenes.reconstruct.max_depth
    foreground = (real_depth[1:] < max_depth) & ((render.alpha[:, 0] > 0.5) | (vae_render.alpha[:, 0] > 0.5))
    scores = {}
    for m in METHODS:
        image = images[m].clamp(0, 1)
        error = (depths[m].clamp(max=max_depth) - real_depth[1:]).abs()
        scores[m] = {"psnr": psnr(image, real[1:]), "ssim": ssim(image, real[1:]),
                     "depth_error": torch.stack([e[f].median() if f.any() else e.new_tensor(0.0)
                                                 for e, f in zip(error, foreground)])}
    mask = moved_mask(real[1:], real[0])
    own = decoded.num_splats - (0 if carried is None else carried.shape[1])  # the decoded ones, not the carried
    target = Gaussians.unpack(episode.foreground[t0 + 1 : t0 + H + 1])
    return {"images": scores,
            "moved": {m: masked_squared_error(images[m].clamp(0, 1), real[1:], mask) for m in MOVED_METHODS},
            "stale": {m: stale_pixels(images[m].clamp(0, 1), real[1:], real[0]) for m in STALE_METHODS},
            "chamfer": chamfer_distance(decoded.means[:, :own], target.means, target_mask=target.opacities > 0),
            }, (real[1:], render.rgb[:, 0].clamp(0, 1))


def _state_errors(model: GaussianWorldModel, episode: EpisodeScenes, t0: int, H: int, anchors: Tensor,
                  predicted: Tensor, dream_obs: Tensor | None) -> dict[str, tuple[Tensor, Tensor]] | None:
    """The hand and object errors ``[H]`` (cm) of the dream's state, of the state head's reading of its frames and
    of the start state held (see :data:`~gwm_gym.eval_summary.STATE_ROWS`); None without a state head."""
    if model.state_head is None:
        return None
    real_state = episode.obs[t0 + 1 : t0 + H + 1].float()
    shown = model.predict_state(predicted, anchors[None].expand(H, -1, -1))
    layout, held = model.layout, episode.obs[t0].float().expand(H, -1)
    return {"gwm": position_errors(dream_obs[0], real_state, layout),
            "shown": position_errors(shown, real_state, layout),
            "constant": position_errors(held, real_state, layout)}


def _reward_scores(model: GaussianWorldModel, episode: EpisodeScenes, t0: int, H: int, latents: Tensor,
                   anchors: Tensor, predicted: Tensor, dream_obs: Tensor | None, task_id: Tensor) -> dict[str, Tensor]:
    """The ``reward``, ``true_reward`` and ``success_hit`` ``[H]`` of the reward head on the dream's frames, its
    recurrent state warmed up on the real transition into ``t0``."""
    warm = max(0, t0 - 1)  # the context transition warms the LSTM up; then the model's own predictions
    prev_true = torch.cat([episode.reward.new_zeros(1), episode.reward])
    actions = episode.action[t0 : t0 + H][None]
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
    return {"reward": torch.stack(rewards), "true_reward": episode.reward[t0 : t0 + H],
            "success_hit": (torch.stack(logits) > 0) == episode.success[t0 : t0 + H]}


# ------------------------------------------------------------------------------------------ writing

def _write_report(out: Path, result: dict, card: str, gif_frames: tuple[Tensor, Tensor], task: str) -> None:
    """``metrics.json``, ``metrics.png``, ``rollout.gif`` (the first rollout, real | dream | error) and
    ``MODEL_CARD.md`` in ``out``."""
    write_json_atomic(out / "metrics.json", result, indent=1)
    _plot(result, out / "metrics.png", task)
    real_u8, dream_u8 = ((f * 255).round().byte().cpu().numpy() for f in gif_frames)
    write_video(np.stack([side_by_side(a, b) for a, b in zip(real_u8, dream_u8)]), out / "rollout.gif", fps=4)
    write_text_atomic(out / "MODEL_CARD.md", card)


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
