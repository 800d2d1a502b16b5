"""Tests for gwm-gym evaluate: the report of the tiny model, written to its own directory, never into the model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_config

import gwm_gym
from gwm_gym import evaluate as evaluate_module
from gwm_gym.atomic import TEMP_SUFFIX
from gwm_gym.capture.metaworld import HAND, OBJECT1_POS
from gwm_gym.cli import main
from gwm_gym.data import open_dataset
from gwm_gym.eval_summary import STALE_METHODS, STATE_ROWS, random_driver
from gwm_gym.evaluate import EvaluateConfig, evaluate
from gwm_gym.metrics import stale_pixels
from gwm_gym.model_card import format_table, model_card


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a directory)."""
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


@pytest.mark.slow
def test_evaluate_writes_report_and_card_to_out_only(tmp_path: Path, tiny_model_path: Path, capsys) -> None:
    """Evaluation reports every method at every horizon and writes metrics, plot, video and a complete model card to
    ``--out``, leaving the model directory byte-identical; a card is refused without a training record or a metric."""
    before = tree(tiny_model_path)
    out = tmp_path / "eval"
    main(["evaluate", "--model", str(tiny_model_path), "--data", str(tiny_model_path.parent / "data"),
          "--out", str(out), "--horizon", "3", "--starts", "0", "2", "--report-horizons", "1", "3", "--no-progress"])
    assert tree(tiny_model_path) == before
    result = json.loads((out / "metrics.json").read_text())
    assert set(result["per_horizon"]) == {"gwm", "gwm_memory", "copy_last", "vae"}
    for metrics in result["per_horizon"].values():
        assert all(len(v) == 3 for v in metrics.values())
    assert result["per_horizon"]["copy_last"]["psnr"][0] > 20  # the real frame t0 is a fair guess of t0 + 1
    assert (out / "rollout.gif").stat().st_size > 1000 and (out / "metrics.png").stat().st_size > 1000
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith("# gwm-gym world model: reach-v3") and format_table(result) in card
    assert "Reward MAE" in card and not list(out.glob("*" + TEMP_SUFFIX))
    assert "| gwm | psnr |" in capsys.readouterr().out

    meta = json.loads((tiny_model_path / "config.json").read_text())
    with pytest.raises(ValueError, match=r"lacks \['reward_mae'\]"):
        model_card(meta, {k: v for k, v in result.items() if k != "reward_mae"})
    with pytest.raises(ValueError, match="records no `gwm-gym train` run"):
        model_card({**meta, "training": {"val_episodes": [0]}}, result)


@pytest.mark.parametrize("where", ["model", "inside model", "shipped checkpoints"])
def test_evaluate_refuses_out_in_a_model(tiny_model_path: Path, where: str) -> None:
    """An output directory that is the model, lies inside it, or lies in the package's checkpoints is refused."""
    out = {"model": tiny_model_path, "inside model": tiny_model_path / "eval",
           "shipped checkpoints": gwm_gym.CHECKPOINTS / "reach-v3" / "eval"}[where]
    with pytest.raises(ValueError, match="evaluation never writes into a model, choose another --out"):
        EvaluateConfig(model=tiny_model_path, out=out)


def test_evaluate_refuses_state_horizons_below_one(tiny_model_path: Path) -> None:
    """A state horizon below 1 is refused naming the option."""
    with pytest.raises(ValueError, match=r"state_horizons \(0, 5\) must be >= 1"):
        EvaluateConfig(model=tiny_model_path, out=tiny_model_path.parent / "eval", state_horizons=(0, 5))


def test_evaluate_default_out_is_outside_the_model(tiny_model_path: Path, capsys) -> None:
    """The default output directory is runs/eval/<model directory name>, for a shipped model too; the command
    stops with the refusal when --out is the model."""
    assert EvaluateConfig(model=tiny_model_path).out == Path("runs/eval") / tiny_model_path.name
    assert EvaluateConfig(model=gwm_gym.CHECKPOINTS / "reach-v3").out == Path("runs/eval/reach-v3")
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--model", str(tiny_model_path), "--out", str(tiny_model_path), "--no-progress"])
    assert exit_info.value.code == 2
    assert "evaluation never writes into a model" in " ".join(capsys.readouterr().err.replace("│", " ").split())


@pytest.mark.slow
def test_evaluate_reports_moved_region_psnr_and_state_errors(tmp_path: Path, tiny_model_path: Path,
                                                             monkeypatch) -> None:
    """The moved-region PSNR of copy_last pools the squared errors of every rollout's moved pixels as a hand
    computation does, the stale share of every other method pools its dream's pixels nearer the start frame than
    the real one over the same moved pixels, the driver of the uniform dataset is named, and the state errors (cm)
    come at each requested horizon within the rollout beside the constant-state baseline, split by episode kind (a
    kind without held-out episodes reported as none)."""
    calls = []  # (pred, real, start) as evaluate scores them: per rollout, one call per method of STALE_METHODS

    def recording(pred: torch.Tensor, target: torch.Tensor, start: torch.Tensor):
        calls.append((pred.double().numpy(), target.double().numpy(), start.double().numpy()))
        return stale_pixels(pred, target, start)

    monkeypatch.setattr(evaluate_module, "stale_pixels", recording)
    out = tmp_path / "eval"
    H, starts = 4, (0, 2, 4)
    main(["evaluate", "--model", str(tiny_model_path), "--data", str(tiny_model_path.parent / "data"),
          "--out", str(out), "--horizon", str(H), "--starts", *map(str, starts), "--report-horizons", "1", "4",
          "--state-horizons", "1", "2", "4", "9", "--no-progress"])
    result = json.loads((out / "metrics.json").read_text())
    val = json.loads((tiny_model_path / "config.json").read_text())["training"]["val_episodes"]
    dataset = open_dataset(tiny_model_path.parent / "data")
    episodes = [dataset[i] for i, r in enumerate(dataset.records) if r.task == "reach-v3" and r.index in val]
    sse, pixels, constant_hand = np.zeros(H), np.zeros(H), np.zeros(H)
    for episode in episodes:
        for t0 in starts:
            real = episode.rgb[t0 : t0 + H + 1, 0].astype(np.float64) / 255
            change = real[1:] - real[0]
            mask = np.abs(change).max(axis=-1) > 0.1
            sse += ((change**2).sum(axis=-1) * mask).sum(axis=(1, 2))
            pixels += mask.sum(axis=(1, 2))
            hand = episode.obs[t0 : t0 + H + 1, :3]
            constant_hand += np.linalg.norm(hand[1:] - hand[0], axis=-1) * 100
    assert result["moved_horizons"] == [1, 4] and result["moved_psnr"]["pixels"] == [pixels[0], pixels[3]]
    expected = [10 * math.log10(3 * pixels[h - 1] / sse[h - 1]) for h in (1, 4)]
    assert result["moved_psnr"]["copy_last"] == pytest.approx(expected)
    assert all(math.isfinite(v) for m in ("gwm", "gwm_memory", "vae") for v in result["moved_psnr"][m])

    assert set(result["stale_share"]) == set(STALE_METHODS) == {"gwm", "gwm_memory", "vae"}  # copy_last: 1
    for j, m in enumerate(STALE_METHODS):
        scored = calls[j :: len(STALE_METHODS)]
        stale, moved = np.zeros(H), np.zeros(H)
        for pred, real, start in scored:
            mask = np.abs(real - start).max(axis=-1) > 0.1
            nearer = np.linalg.norm(pred - start, axis=-1) < np.linalg.norm(pred - real, axis=-1)
            stale += (mask & nearer).sum(axis=(1, 2))
            moved += mask.sum(axis=(1, 2))
        assert len(scored) == len(episodes) * len(starts) and moved.tolist() == pixels.tolist(), m
        assert result["stale_share"][m] == pytest.approx([stale[h - 1] / moved[h - 1] for h in (1, 4)]), m
    assert result["by_kind"]["expert"]["stale_share"] == result["stale_share"]
    assert result["driver"] == {"random_process": "uniform", "ou_theta": None}

    assert result["state_horizons"] == [1, 2, 4]
    errors = result["state_errors"]
    n = len(episodes) * len(starts)
    assert errors["constant"]["hand_cm"] == pytest.approx([constant_hand[h - 1] / n for h in (1, 2, 4)], rel=1e-4)
    for who in STATE_ROWS:
        for key in ("hand_cm", "object_cm"):
            assert len(errors[who][key]) == 3 and all(0 <= v < 100 and math.isfinite(v) for v in errors[who][key])
    assert result["by_kind"]["expert"]["state_errors"] == errors and result["by_kind"]["random"] is None
    card = (out / "MODEL_CARD.md").read_text()
    assert "| constant (start state held) | hand |" in card and "Held-out episodes of kind random: none." in card
    assert "| gwm | stale share |" in card and "| vae | stale share |" in card and "copy_last | stale" not in card
    assert "Random actions of the data (random episodes and random segments): uniform in [-1, 1], " in card


@pytest.mark.parametrize(("exploration", "driver", "words"), [
    ({"seed": 0}, {"random_process": "uniform", "ou_theta": None}, "uniform in [-1, 1], independent per step"),
    ({"random_process": "ou"}, {"random_process": "ou", "ou_theta": 0.15},
     "Ornstein-Uhlenbeck with theta 0.15 (correlated over about 6.67 steps)"),
    ({"random_process": "ou", "ou_theta": 0.5}, {"random_process": "ou", "ou_theta": 0.5},
     "Ornstein-Uhlenbeck with theta 0.5 (correlated over about 2 steps)"),
    ({"random_process": "mixed", "ou_theta": 0.5}, {"random_process": "mixed", "ou_theta": 0.5},
     "each run of random steps Ornstein-Uhlenbeck with theta 0.5 (correlated over about 2 steps) or uniform"),
])
def test_random_driver_names_the_process_and_theta_of_a_manifest(exploration: dict, driver: dict, words: str) -> None:
    """A manifest's exploration gives its random driver, a setting it lacks at its legacy value (uniform, theta
    0.15), and the table names it in words."""
    assert random_driver(exploration) == driver
    moved_psnr = {"gwm": [None], "gwm_memory": [None], "copy_last": [None], "vae": [None], "pixels": [0]}
    result = {"rollouts": 1, "report_horizons": [1], "per_horizon": {}, "chamfer_m": [0.0], "moved_horizons": [1],
              "moved_psnr": moved_psnr, "stale_share": {m: [None] for m in STALE_METHODS}, "state_errors": None,
              "state_horizons": [], "by_kind": {}, "driver": driver}
    assert f"Random actions of the data (random episodes and random segments): {words}" in format_table(result)


def test_evaluate_of_a_model_without_state_head_reports_no_state_errors(
    tmp_path: Path, tiny_model_path: Path, stateless_model_path: Path
) -> None:
    """A model without a state head reports no state errors, and its card says why; the image metrics remain."""
    data = tiny_config(tiny_model_path.parent).data
    result = evaluate(EvaluateConfig(model=stateless_model_path, data=data, out=tmp_path / "eval", horizon=2,
                                     starts=(0,), report_horizons=(1, 2), progress=False, threads=1))
    assert result["state_errors"] is None and result["by_kind"]["expert"]["state_errors"] is None
    assert len(result["moved_psnr"]["copy_last"]) == 2
    assert "No state errors: the model has no state head." in (tmp_path / "eval" / "MODEL_CARD.md").read_text()


def test_evaluate_of_a_transition_model_reports_the_dreams_own_and_the_shown_state(
    tmp_path: Path, tiny_model_path: Path
) -> None:
    """For a model with a state transition the "gwm" state row is the state the dream carries, the transition's
    open loop from the real start under the episode's actions (recomputed here), beside the state head's reading of
    the dream's frames ("shown") and the start held constant; the card has each row and lists every stage's steps."""
    H, starts = 3, (0, 4)
    result = evaluate(EvaluateConfig(model=tiny_model_path, data=tiny_model_path.parent / "data", out=tmp_path / "eval",
                                     horizon=H, starts=starts, report_horizons=(1, H), state_horizons=(1, H),
                                     progress=False, threads=1))
    errors = result["state_errors"]
    assert set(errors) == set(STATE_ROWS) == {"gwm", "shown", "constant"}

    model = gwm_gym.load(tiny_model_path)
    A, D = model.config.dit.action_history, model.config.dit.action_dim
    val = model.meta["training"]["val_episodes"]
    dataset = open_dataset(tiny_model_path.parent / "data")
    episodes = [dataset[i] for i, r in enumerate(dataset.records) if r.task == "reach-v3" and r.index in val]
    hand, obj = np.zeros(H), np.zeros(H)
    for episode in episodes:
        obs = torch.from_numpy(episode.obs).float()
        taken = torch.cat([torch.zeros(A - 1, D), torch.from_numpy(episode.action).float()])  # zeros before a_0
        for t0 in starts:
            histories = torch.stack([taken[t0 + k : t0 + k + A] for k in range(H)])[None]  # a_{t-A+1..t}, t = t0 + k
            with torch.no_grad():
                predicted = model.transition.rollout(obs[t0 : t0 + 1], histories)[0]
            real = obs[t0 + 1 : t0 + H + 1]
            hand += ((predicted[:, HAND] - real[:, HAND]).norm(dim=-1) * 100).numpy()
            obj += ((predicted[:, OBJECT1_POS] - real[:, OBJECT1_POS]).norm(dim=-1) * 100).numpy()
    n = len(episodes) * len(starts)
    assert errors["gwm"]["hand_cm"] == pytest.approx([hand[0] / n, hand[H - 1] / n], rel=1e-4)
    assert errors["gwm"]["object_cm"] == pytest.approx([obj[0] / n, obj[H - 1] / n], rel=1e-4, abs=1e-6)
    assert errors["shown"]["hand_cm"] != pytest.approx(errors["gwm"]["hand_cm"])  # read off the frames instead

    card = (tmp_path / "eval" / "MODEL_CARD.md").read_text()
    for label in STATE_ROWS.values():
        assert f"| {label} | hand |" in card and f"| {label} | object |" in card
    assert "- Steps: vae 4, state 4, transition 4, dynamics 6, reward 4; " in card
    assert ("; the state transition also reads the arm's motion within the last step; the reward head reads the "
            "state observations alone.") in card
    assert "- The state transition also trained on 2 capture-free state episodes (exploration" in card


@pytest.mark.slow
def test_evaluate_with_guidance_steps_guides_the_dream_and_records_it(tmp_path: Path, tiny_model_path: Path) -> None:
    """``guidance_steps`` and ``guidance_step_size`` evaluate the dream with that state guidance (its frames move,
    its states do not); the metrics and the card record the guidance."""
    runs = {}
    for steps in (0, 2):
        runs[steps] = evaluate(EvaluateConfig(model=tiny_model_path, data=tiny_model_path.parent / "data",
                                              out=tmp_path / f"eval{steps}", horizon=3, starts=(0,),
                                              report_horizons=(1, 3), state_horizons=(1, 3), guidance_steps=steps,
                                              guidance_step_size=0.03, progress=False, threads=1))
    assert runs[2]["guidance"] == {"steps": 2, "step_size": 0.03, "tolerance": 0.01}
    assert runs[0]["guidance"]["steps"] == 0
    assert runs[2]["per_horizon"]["gwm"]["psnr"] != runs[0]["per_horizon"]["gwm"]["psnr"]
    assert runs[2]["state_errors"]["gwm"] == runs[0]["state_errors"]["gwm"]
    cards = {steps: (tmp_path / f"eval{steps}" / "MODEL_CARD.md").read_text() for steps in runs}
    assert "2 state-guidance steps of 0.03" in cards[2] and "state-guidance" not in cards[0]
