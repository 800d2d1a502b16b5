"""The model card of an evaluated world model: what it is, its data, its training and the evaluation tables.

:func:`model_card` writes ``MODEL_CARD.md`` from a checkpoint's ``config.json`` and the result of
:func:`gwm_gym.evaluate.evaluate`; :func:`format_table` is its tables, which ``gwm-gym evaluate`` also prints.
"""

from __future__ import annotations

from gwm_gym.capture import family_of
from gwm_gym.eval_summary import METHODS, MOVED_METHODS, STALE_METHODS, STATE_ROWS
from gwm_gym.models.checkpoint import stored_tasks, task_episodes
from gwm_gym.train import STAGES

CARD_METRICS = ("rollouts", "sampling_steps", "report_horizons", "per_horizon", "chamfer_m", "reward_mae",
                "reward_corr", "success_acc", "moved_horizons", "moved_psnr", "stale_share", "state_horizons",
                "by_kind", "driver")
"""the evaluation results a model card reports"""


def model_card(meta: dict, result: dict, task: str | None = None) -> str:
    """Markdown model card: what the model is, its data, its training, and the evaluation table.

    Args:
        meta: the checkpoint's ``config.json`` (``GaussianWorldModel.meta``).
        result: what :func:`gwm_gym.evaluate.evaluate` returns.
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
    task = task or cfg["task"]
    lines = [*_summary_lines(meta, task), *_data_lines(meta, task), *_model_lines(meta, task),
             *_training_lines(training), *_evaluation_lines(result)]
    return "\n".join(lines)


def _summary_lines(meta: dict, task: str) -> list[str]:
    """The card's title and what the model is."""
    cfg, tasks = meta["config"], stored_tasks(meta["config"])
    return [
        f"# gwm-gym world model: {task}",
        "",
        f"Gaussian World Model for {family_of(task).name} `{task}` (package {meta['package_version']}, "
        f"checkpoint format {meta['format_version']}), trained by `gwm-gym train "
        + (f"--task {task}" if len(tasks) == 1 else f"--tasks {' '.join(tasks)}") + "` (its options are in the "
        "model's `config.json`)"
        + ("." if len(tasks) == 1 else f": one model of {len(tasks)} tasks, told apart by "
           + ("a task embedding" if cfg.get("task_input") == "embedding" else "their scenes alone") + "."),
        "",
    ]


def _data_lines(meta: dict, task: str) -> list[str]:
    """The "Data" section: the training and held-out episodes of ``task``, and the state episodes."""
    cfg, training, tasks = meta["config"], meta["training"], stored_tasks(meta["config"])
    tc = training["config"]
    return [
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
    ]


def _model_lines(meta: dict, task: str) -> list[str]:
    """The "Model" section: the VAE, the DiT and its conditioning, the sampler and the heads."""
    cfg = meta["config"]
    vae, dit = cfg["vae"], cfg["dit"]
    layout = family_of(task).state_layout(task)
    conditioned = "hand, gripper and object" if layout.object is not None and set(
        range(layout.dim)[layout.object]) & set(layout.condition) else "hand and gripper"
    return [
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
        + ("; it tracks the point the hand is driven to (the hand's target, from each real start)"
           if (cfg.get("transition") or {}).get("hand_target") else "")
        + ("; the reward head reads the state observations alone" if cfg["reward"].get("latent_input") is False
           else "") + ".",
        "",
    ]


def _training_lines(training: dict) -> list[str]:
    """The "Training" section: each stage's steps (and where a model it started from came from), its minutes and
    its last validation."""
    history, tc = training["history"], training["config"]
    minutes = {k: v / 60 for k, v in history.get("seconds", {}).items()}
    final = {stage: history[stage][-1] for stage in STAGES if history.get(stage)}
    steps = ", ".join(f"{stage} {tc[f'{stage}_stage']['steps']}" for stage in STAGES if f"{stage}_stage" in tc)
    init = history.get("init")
    if init:
        continued = init.get("continued", [])
        taken = ", ".join(s for s in init.get("stages", ["vae"]) if s not in continued)  # older runs: the VAE only
        parts = [f"not retrained: {taken}"] if taken else []
        parts += [f"trained on from it: {', '.join(continued)}"] if continued else []
        steps += f" (taken from {init['path']}, weights {init['weights_sha256'][:12]}, {'; '.join(parts)})"
    return [
        "## Training",
        f"- Steps: {steps}; wall-clock minutes per stage on the training machine: "
        + ", ".join(f"{k} {v:.1f}" for k, v in minutes.items()) + ".",
        "- Last validation: " + "; ".join(f"{k}: " + ", ".join(f"{m} {v:.4g}" for m, v in vals.items() if m != "step")
                                         for k, vals in final.items()) + ".",
        "",
    ]


def _evaluation_lines(result: dict) -> list[str]:
    """The "Evaluation" section: its settings, the tables and the reward scores."""
    return [
        f"## Evaluation ({result['rollouts']} open-loop rollouts on held-out episodes, policy camera, "
        f"{result['sampling_steps']} sampling steps"
        + (" in bfloat16" if result.get("sampling_precision") == "bfloat16" else "")
        + (", {steps} state-guidance steps of {step_size:g}".format(**result["guidance"])
           if (result.get("guidance") or {}).get("steps") else "")
        + (f", the hand's Gaussians carried within {result['carry_hand']:g} m" if result.get("carry_hand") else "")
        + ")",
        "",
        format_table(result),
        "",
        f"Reward MAE {result['reward_mae']:.3f}, reward correlation {result['reward_corr']:.3f}, success accuracy "
        f"{result['success_acc']:.3f}. Made by `gwm-gym evaluate --model <model directory>`.",
        "",
    ]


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


def _driver_text(driver: dict) -> str:
    """The driver of :func:`~gwm_gym.eval_summary.random_driver` in words."""
    theta = driver["ou_theta"]
    ou = "" if theta is None else (f"Ornstein-Uhlenbeck with theta {theta:g} (correlated over about "
                                   f"{1 / theta:.3g} steps)")
    return {"uniform": "uniform in [-1, 1], independent per step", "ou": ou,
            "mixed": f"each run of random steps {ou} or uniform per step, by a coin"}[driver["random_process"]]
