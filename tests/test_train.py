"""Tests for gwm-gym train: a tiny end-to-end run, its checkpoint, and resuming it (or refusing to)."""

from __future__ import annotations

import json
import math
import re
import shutil
import signal
import sys
from dataclasses import asdict, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
import tyro
from conftest import SCHEDULE, TINY_VAE, full_disk, signalled, spy_steps, tensorboard_scalars, tiny_config
from torch import Tensor

import gwm_gym
import gwm_gym.train as train_module
import gwm_gym.training.loop as loop_module
import gwm_gym.training.losses as losses_module
import gwm_gym.training.stages as stages_module
from gwm_gym.capture.metaworld import HAND, METAWORLD_STATE, OBS_DIM
from gwm_gym.data import ProtocolConfig, open_dataset
from gwm_gym.data.exploration import ExplorationConfig
from gwm_gym.data.scenes import build_task_scenes
from gwm_gym.distributed import BatchDraw
from gwm_gym.models.dit import condition_dim
from gwm_gym.models.rollout import context_window
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train import STAGES, STATE_FILE, StageConfig, TrainConfig, train
from gwm_gym.train_state import STATE_VERSION, load_state
from gwm_gym.training.validation import MOMENT_STRIDE


def fixture_config(tiny_model_path: Path, out: Path, **changes) -> TrainConfig:
    """The settings of the ``tiny_model_path`` run (its dataset included), writing to ``out``."""
    return replace(tiny_config(tiny_model_path.parent), out=out, **changes)


def assert_same_weights(model: torch.nn.Module, reference: torch.nn.Module) -> None:
    state = model.state_dict()
    for key, value in reference.state_dict().items():
        assert torch.equal(state[key], value), key


def command_line(config: Any, defaults: Any, prefix: str = "") -> list[str]:
    """The options that turn ``defaults`` into ``config`` (nested configs as ``--vae.width``)."""
    argv = []
    for f in fields(config):
        value, default = getattr(config, f.name), getattr(defaults, f.name)
        name = prefix + f.name.replace("_", "-")
        if value == default:
            continue
        if is_dataclass(value):
            argv += command_line(value, default, name + ".")
        elif isinstance(value, bool):
            argv.append(f"--{prefix}{'' if value else 'no-'}{f.name.replace('_', '-')}")
        else:
            argv += [f"--{name}", str(value)]
    return argv


def test_train_writes_checkpoint_with_history(tiny_model_path: Path) -> None:
    """Training writes a loadable checkpoint with its history and split; it keeps the run's diffusion settings."""
    meta = json.loads((tiny_model_path / "config.json").read_text())
    history = meta["training"]["history"]
    assert history["done"] == ["vae", "state", "transition", "dynamics", "reward"]
    assert [h["step"] for h in history["vae"]] == [2, 4] and "val_psnr" in history["vae"][-1]
    assert [h["step"] for h in history["state"]] == [2, 4]
    assert {"val_hand_cm", "val_object_cm", "const_hand_cm", "const_object_cm"} <= history["state"][-1].keys()
    assert meta["heads"] == ["dynamics", "reward", "state", "transition"]
    assert [h["step"] for h in history["dynamics"]] == [2, 4, 6]
    assert meta["training"]["val_episodes"] and meta["training"]["train_episodes"]
    loaded = gwm_gym.load(tiny_model_path)
    assert 1 <= loaded.bank_latents.shape[0] <= 4
    assert loaded.config.task == "reach-v3" and loaded.config.edm == tiny_config(tiny_model_path.parent).edm


def test_every_stage_writes_its_tensorboard_scalars(tiny_model_path: Path) -> None:
    """Each stage's losses, learning rate and speed (every LOG_EVERY steps and at its end) and its validation
    metrics (at each checkpoint) are TensorBoard scalars, the same values as the run's history."""
    scalars = tensorboard_scalars(tiny_model_path / train_module.TENSORBOARD_DIR)
    history = json.loads((tiny_model_path / "config.json").read_text())["training"]["history"]
    for stage in STAGES:
        last = history[stage][-1]
        assert [step for step, _ in scalars[f"{stage}/loss"]] == [last["step"]]  # fewer than LOG_EVERY steps
        assert scalars[f"{stage}/steps_per_s"][0][1] > 0
        validation = [k for k in last if k.startswith("val_")]
        assert validation, stage
        for key in validation:
            assert [step for step, _ in scalars[f"{stage}/{key}"]] == [h["step"] for h in history[stage]]
            assert scalars[f"{stage}/{key}"][-1][1] == pytest.approx(last[key], rel=1e-5, abs=1e-6)
    stage = tiny_config(tiny_model_path.parent).vae_stage
    optimizer = torch.optim.AdamW([torch.zeros(1, requires_grad=True)])
    SCHEDULE(optimizer, stage, stage.steps - 1)  # the learning rate of the last step
    assert scalars["vae/lr"][0][1] == pytest.approx(optimizer.param_groups[0]["lr"], rel=1e-5)
    assert scalars["vae/chamfer"][0][1] == pytest.approx(history["vae"][-1]["chamfer"], rel=1e-5)


def test_rerun_of_finished_run_trains_nothing(tmp_path: Path, tiny_model_path: Path, monkeypatch) -> None:
    """Rerunning a finished run takes no optimiser step and rebuilds the same model; where it lives and how fast it
    runs (out, threads, workers, progress) may change."""
    shutil.copytree(tiny_model_path, tmp_path / "model")
    config = fixture_config(tiny_model_path, tmp_path / "model", threads=1, workers=1)
    steps = spy_steps(monkeypatch, config)
    assert_same_weights(train(config), gwm_gym.load(tiny_model_path))
    assert steps == []


@pytest.mark.slow
def test_resume_mid_stage_continues_at_saved_step_and_matches_uninterrupted(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """A run interrupted in the middle of the dynamics stage resumes at its last saved step, takes exactly the
    remaining steps, and ends with the weights and history of the uninterrupted run (``tiny_model_path``);
    the settings of the not yet started reward stage may change on resume, those of the dynamics may not."""
    config = fixture_config(tiny_model_path, tmp_path / "model")
    steps = spy_steps(monkeypatch, config, stop=("dynamics", 3))
    with pytest.raises(KeyboardInterrupt):
        train(config)
    assert steps == [(stage, s) for stage in ("vae", "state", "transition", "dynamics") for s in range(4)]
    state = torch.load(tmp_path / "model" / STATE_FILE, weights_only=True)
    assert (state["stage"], state["step"]) == ("dynamics", 2)  # saved every 2 steps: step 3 is lost

    with pytest.raises(ValueError, match=r"dynamics_stage\.lr: 0\.001 vs 0\.002"):
        train(replace(config, dynamics_stage=StageConfig(6, 4, 2e-3)))
    later = replace(config, reward_stage=StageConfig(8, 2, 1e-3))
    steps = spy_steps(monkeypatch, later, stop=("dynamics", 2))
    with pytest.raises(KeyboardInterrupt):
        train(later)  # accepted: it resumes the dynamics at step 2
    assert steps == [("dynamics", 2)]

    steps = spy_steps(monkeypatch, config)
    resumed = train(config)
    assert steps == [("dynamics", s) for s in range(2, 6)] + [("reward", s) for s in range(4)]
    assert_same_weights(resumed, gwm_gym.load(tiny_model_path))
    history = json.loads((tmp_path / "model" / "config.json").read_text())["training"]["history"]
    reference = json.loads((tiny_model_path / "config.json").read_text())["training"]["history"]
    for stage in STAGES:
        assert history[stage] == reference[stage], stage


@pytest.mark.slow
def test_a_signal_saves_the_state_at_the_next_step_and_the_rerun_ends_as_an_uninterrupted_run(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """SIGTERM during `gwm-gym train` saves the state at the running stage's next step, names it and exits 143;
    the rerun resumes at that step and ends with the weights and history of an uninterrupted run."""
    longer = dict(dynamics_stage=StageConfig(300, 4, 1e-3), checkpoint_every=25)
    whole = train(fixture_config(tiny_model_path, tmp_path / "whole", **longer))
    config = fixture_config(tiny_model_path, tmp_path / "cut", **longer)
    argv = command_line(config, TrainConfig())
    assert tyro.cli(TrainConfig, args=argv) == config
    code, output = signalled([sys.executable, "-m", "gwm_gym", "train", *argv],
                             lambda text: "dynamics step 25:" in text, signal.SIGTERM, tmp_path / "log")
    path = config.out / STATE_FILE
    assert code == 143, output
    assert f"gwm-gym: stopped by SIGTERM: saved {path}; rerun the same command to resume" in output
    state = load_state(path)
    assert state["stage"] == "dynamics" and 25 <= state["step"] < 300 and state["format_version"] == STATE_VERSION

    steps = spy_steps(monkeypatch, config)
    resumed = train(config)
    assert steps == [("dynamics", s) for s in range(state["step"], 300)] + [("reward", s) for s in range(4)]
    assert_same_weights(resumed, whole)
    history = json.loads((config.out / "config.json").read_text())["training"]["history"]
    reference = json.loads((tmp_path / "whole" / "config.json").read_text())["training"]["history"]
    for stage in STAGES:
        assert history[stage] == reference[stage], stage


@pytest.mark.slow
def test_a_full_disk_at_a_save_keeps_the_last_state_and_the_rerun_loses_nothing(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """Out of space at the save after dynamics step 4: the run stops naming the state file and the cause, the state
    of step 2 stays readable, and the rerun ends with the weights of the uninterrupted run."""
    config = fixture_config(tiny_model_path, tmp_path / "model")

    def schedule(optimizer: torch.optim.Optimizer, stage: StageConfig, step: int) -> None:
        if stage is config.dynamics_stage and step == 3:
            full_disk(monkeypatch)
        SCHEDULE(optimizer, stage, step)

    monkeypatch.setattr(loop_module, "_schedule", schedule)
    path = config.out / STATE_FILE
    with pytest.raises(OSError, match=f"could not write {re.escape(str(path))} \\(No space left on device\\)"):
        train(config)
    monkeypatch.undo()
    state = load_state(path)
    assert (state["stage"], state["step"]) == ("dynamics", 2)
    assert_same_weights(train(config), gwm_gym.load(tiny_model_path))


def test_a_state_of_a_newer_format_is_refused_naming_both_versions(tmp_path: Path, tiny_model_path: Path) -> None:
    """A training state that a newer gwm-gym wrote is refused before any collection, naming its format version and
    the newest read here."""
    out = tmp_path / "model"
    out.mkdir()
    state = torch.load(tiny_model_path / STATE_FILE, weights_only=True)
    assert state["format_version"] == STATE_VERSION == 1
    torch.save({**state, "format_version": 2}, out / STATE_FILE)
    with pytest.raises(ValueError, match=r"format version 2; this gwm_gym \(.*\) reads versions up to 1: upgrade"):
        train(fixture_config(tiny_model_path, out))


def test_resume_refuses_other_settings_and_unreadable_states(tmp_path: Path, tiny_model_path: Path) -> None:
    """A state whose weight-shaping settings differ (another task, more steps of a finished stage) is refused with
    each difference and how to start over; so are a state of other episodes, one without settings and a corrupt
    one."""
    out = tmp_path / "model"
    out.mkdir()
    path = out / STATE_FILE
    shutil.copy(tiny_model_path / STATE_FILE, path)
    other = fixture_config(tiny_model_path, out, task="push-v3", vae_stage=StageConfig(8, 2, 1e-3))
    with pytest.raises(ValueError, match="stored vs requested") as error:
        train(other)
    message = str(error.value)
    assert "  task: 'reach-v3' vs 'push-v3'" in message and "  vae_stage.steps: 4 vs 8" in message
    assert f"delete {path} or choose another --out" in message
    assert "threads" not in message and "out:" not in message

    state = torch.load(path, weights_only=True)
    state["episodes"]["train"].append(99)  # trained on a dataset that held one more episode
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"was trained on other episodes of .* \(stored vs requested\)"):
        train(fixture_config(tiny_model_path, out))
    del state["config"]
    torch.save(state, path)
    with pytest.raises(ValueError, match=f"{re.escape(str(path))} records no run settings.*delete"):
        train(fixture_config(tiny_model_path, out))
    path.write_bytes(b"not a training state")
    with pytest.raises(ValueError, match=f"{re.escape(str(path))} is corrupt"):
        train(fixture_config(tiny_model_path, out))


def test_a_state_from_before_a_setting_existed_resumes_at_its_default(tmp_path: Path, tiny_model_path: Path,
                                                                      monkeypatch) -> None:
    """A state written before settings were added (here without ``dit_heads``, ``preset``, ``transition_gate`` and
    the nested ``exploration.ou_theta``) and before states recorded their format version resumes under their
    defaults, and is refused under other values."""
    out = tmp_path / "model"
    out.mkdir()
    state = torch.load(tiny_model_path / STATE_FILE, weights_only=True)
    del state["format_version"]
    for key in ("dit_heads", "preset", "transition_gate"):
        del state["config"][key]
    del state["config"]["exploration"]["ou_theta"]
    torch.save(state, out / STATE_FILE)
    with pytest.raises(ValueError, match=r"  transition_gate: False vs True"):
        train(fixture_config(tiny_model_path, out, transition_gate=True))
    config = fixture_config(tiny_model_path, out)
    calls = spy_steps(monkeypatch, config)
    train(config)
    assert calls == []  # the finished run, resumed: nothing left to train


def test_bank_holds_the_real_start_observations(tiny_model_path: Path) -> None:
    """Bank start k holds the real observation (goal included) of training episode k's first frame, and a frame-0
    start's previous reward and past actions are 0, as in training."""
    model = gwm_gym.load(tiny_model_path)
    dataset = open_dataset(tiny_model_path.parent / "data")
    first = {r.index: dataset[i].obs[0] for i, r in enumerate(dataset.records) if r.task == "reach-v3"}
    train_episodes = model.meta["training"]["train_episodes"]
    K = model.bank_latents.shape[0]
    expected = torch.stack([torch.from_numpy(first[i]).float() for i in train_episodes[:K]])
    assert model.bank_obs.shape == (K, OBS_DIM) and torch.equal(model.bank_obs, expected)
    assert not model.bank_rewards.any() and not model.bank_actions.any()


@pytest.mark.slow
def test_exploration_sets_how_the_dataset_is_collected_and_must_match_a_dataset_it_extends(tmp_path: Path) -> None:
    """``exploration`` is the behaviour policy of the episodes a run collects (here every one random, each an
    Ornstein-Uhlenbeck process); the model records it, and a run that would extend that dataset with other settings
    is refused before anything is written."""
    random_ou = ExplorationConfig(random_episode_share=1.0, random_process="ou")
    train(replace(tiny_config(tmp_path), episodes=2, exploration=random_ou))
    dataset = open_dataset(tmp_path / "data")
    assert [r.kind for r in dataset.records] == ["random", "random"]
    assert dataset.manifest.exploration == {"seed": 1, **asdict(random_ou)}
    assert gwm_gym.load(tmp_path / "model").meta["training"]["config"]["exploration"] == asdict(random_ou)
    before = (tmp_path / "data" / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="exploration differs.*random_episode_share"):
        train(replace(tiny_config(tmp_path), out=tmp_path / "other"))
    assert (tmp_path / "data" / "manifest.json").read_bytes() == before


def test_zero_state_steps_train_a_model_without_a_state_head(tmp_path: Path, tiny_model_path: Path) -> None:
    """A run with ``state_stage.steps`` 0 (and so no transition steps) trains no state head and no state
    transition; its reward head takes no observation and its DiT no robot state."""
    model = train(fixture_config(tiny_model_path, tmp_path / "model", state_stage=StageConfig(0, 4, 1e-3),
                                 transition_stage=StageConfig(0, 4, 1e-3)))
    assert model.state_head is None and model.config.reward.state_dim == 0
    assert model.transition is None and model.config.transition is None and model.config.dit.state_dim == 0
    loaded = gwm_gym.load(tmp_path / "model")
    assert loaded.heads == ["dynamics", "reward"] and "bank_obs" not in loaded.state_dict()
    assert loaded.meta["training"]["history"]["done"] == list(STAGES)


def test_transition_stage_records_its_validation_and_conditions_the_dit(tiny_model_path: Path) -> None:
    """The transition stage logs its rollout loss and the 1-step hand and object errors of held-out episodes beside
    the constant-state baseline, from each first frame and from every MOMENT_STRIDE-th moment (no 10-step error in
    episodes of 8 steps); its last validation is the saved transition's own error from those frames; the model
    lists the head and its DiT takes the state."""
    meta = json.loads((tiny_model_path / "config.json").read_text())
    log = meta["training"]["history"]["transition"]
    assert [h["step"] for h in log] == [2, 4]
    keys = {"step", "rollout_mse", *(f"{p}{k}_cm_h1" for p in ("", "moment_") for k in
                                     ("val_hand", "const_hand", "val_object", "const_object"))}
    assert log[-1].keys() == keys and all(math.isfinite(v) and v >= 0 for v in log[-1].values())
    assert "transition" in meta["heads"]

    model = gwm_gym.load(tiny_model_path)
    assert model.transition is not None and model.config.dit.state_dim == condition_dim(METAWORLD_STATE) > 0
    A, D = model.config.dit.action_history, model.config.dit.action_dim
    dataset = open_dataset(tiny_model_path.parent / "data")
    val = set(meta["training"]["val_episodes"])
    hand, const, moments = [], [], []
    for episode in (dataset[i] for i, r in enumerate(dataset.records) if r.task == "reach-v3" and r.index in val):
        obs, action = torch.from_numpy(episode.obs).float(), torch.from_numpy(episode.action).float()
        actions = torch.cat([torch.zeros(A - 1, D), action])
        for t in range(0, len(action), MOMENT_STRIDE):  # one step from every MOMENT_STRIDE-th moment
            with torch.no_grad():
                predicted = model.transition(obs[t : t + 1], actions[None, t : t + A])[0]
            moments.append((predicted[HAND] - obs[t + 1, HAND]).norm().item() * 100)
            if t == 0:
                hand.append(moments[-1])
                const.append((obs[0, HAND] - obs[1, HAND]).norm().item() * 100)
    assert len(moments) > len(hand)
    assert log[-1]["val_hand_cm_h1"] == pytest.approx(sum(hand) / len(hand), rel=1e-4)
    assert log[-1]["const_hand_cm_h1"] == pytest.approx(sum(const) / len(const), rel=1e-4)
    assert log[-1]["moment_val_hand_cm_h1"] == pytest.approx(sum(moments) / len(moments), rel=1e-4)
    assert model.transition.net[-1].weight.abs().sum() > 0  # trained off its zero initialisation


def test_presets_set_the_sizes_left_at_their_defaults() -> None:
    """"paper" sets the paper's 512 tokens of 2048 Gaussians and the larger DiT unless a size is given; the model
    it trains is built with them; an unknown preset is named."""
    paper = TrainConfig(preset="paper")
    assert (paper.vae.num_tokens * paper.vae.gaussians_per_token, paper.vae.num_tokens) == (2048, 512)
    assert (paper.dit_width, paper.dit_depth, paper.dit_heads) == (512, 6, 8)
    assert TrainConfig(preset="paper", dit_depth=2).dit_depth == 2
    small = TrainConfig()
    assert (small.vae, small.dit_width, small.dit_depth) == (train_module.PRESETS["cpu-small"].vae, 128, 4)
    built = train_module.world_model_config(paper, ProtocolConfig().resolved("reach-v3"))
    assert (built.vae.num_tokens, built.dit.num_tokens, built.dit.width, built.dit.heads) == (512, 512, 512, 8)
    assert built.transition.ensemble == 1
    protocol = ProtocolConfig().resolved("reach-v3")
    ensembled = train_module.world_model_config(TrainConfig(transition_ensemble=3), protocol)
    assert ensembled.transition.ensemble == 3
    with pytest.raises(ValueError, match=r"preset must be one of \('cpu-small', 'paper'\), got 'huge'"):
        TrainConfig(preset="huge")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"state_stage": StageConfig(0, 4, 1e-3)}, "the state transition needs the state head"),
        ({"transition_horizon": 0}, "transition_horizon must be >= 1"),
        ({"transition_ensemble": 0}, "transition_ensemble must be >= 1, got 0"),
        ({"state_noise": -0.1}, "state_noise >= 0"),
        ({"point_inputs": True, "transition_stage": StageConfig(0, 4, 1e-3)},
         r"point_inputs .* need the state transition \(transition_stage.steps > 0, got 0\)"),
        ({"point_inputs": True, "positions": "index"}, r"and positions 'xyz' \(got 'index'\)"),
    ],
    ids=["without state head", "horizon 0", "no members", "negative noise", "points without transition",
         "points without xyz"],
)
def test_transition_settings_are_checked(tmp_path: Path, changes: dict, message: str) -> None:
    """Transition steps without state-head steps, a horizon below 1, no ensemble member and negative state noise
    are refused."""
    config = tiny_config(tmp_path)
    with pytest.raises(ValueError, match=message):
        replace(config, **changes)


def test_init_takes_the_vae_of_a_checkpoint_and_skips_its_stage(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """``init`` copies the checkpoint's VAE exactly (and so its latent normaliser), takes no VAE step, trains every
    other stage in full and records the checkpoint's path and weights hash."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path)
    steps = spy_steps(monkeypatch, config)
    model = train(config)
    counts = {"state": 4, "transition": 4, "dynamics": 6, "reward": 4}
    assert steps == [(stage, s) for stage, n in counts.items() for s in range(n)]
    init = gwm_gym.load(tiny_model_path)
    loaded = gwm_gym.load(tmp_path / "model")
    for trained in (model, loaded):
        assert_same_weights(trained.vae, init.vae)
        assert torch.equal(trained.normalizer.mean, init.normalizer.mean)
        assert torch.equal(trained.normalizer.std, init.normalizer.std)
    history = loaded.meta["training"]["history"]
    assert history["init"] == {"path": str(tiny_model_path), "weights_sha256": init.weights_sha256,
                               "stages": ["vae"], "continued": []}
    assert history["done"] == list(STAGES) and "vae" not in history


def test_init_stages_take_those_stages_and_train_only_the_rest(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """``init_stages`` copies every module those stages train (the dynamics' change normaliser included) and takes
    no step of them: here only the transition is trained, and it differs from the checkpoint's."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path,
                            init_stages=("vae", "state", "dynamics", "reward"), state_episodes=3)
    steps = spy_steps(monkeypatch, config)
    train(config)
    assert steps == [("transition", s) for s in range(4)]
    init, loaded = gwm_gym.load(tiny_model_path), gwm_gym.load(tmp_path / "model")
    for name in ("vae", "normalizer", "state_head", "denoiser", "delta_normalizer", "reward_head"):
        assert_same_weights(getattr(loaded, name), getattr(init, name))
    assert not torch.equal(loaded.transition.net[-1].weight, init.transition.net[-1].weight)
    assert loaded.meta["training"]["history"]["init"]["stages"] == ["vae", "state", "dynamics", "reward"]


@pytest.mark.slow
def test_init_continue_trains_on_from_the_taken_vae(tmp_path: Path, tiny_model_path: Path, monkeypatch) -> None:
    """``init_continue`` starts the VAE stage from the checkpoint's VAE (not from scratch) and runs its steps; the
    latent normaliser is refitted on the new latents, the taken transition is copied exactly, and the record says
    which stages were trained on."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path,
                            init_stages=("vae", "transition"), init_continue=("vae",))
    init = gwm_gym.load(tiny_model_path)
    started: list[bool] = []
    real_vae_loss = stages_module.vae_loss

    def vae_loss(vae, *args, **kw):
        if not started:  # the weights the stage starts from
            started.append(all(torch.equal(v, init.vae.state_dict()[k]) for k, v in vae.state_dict().items()))
        return real_vae_loss(vae, *args, **kw)

    monkeypatch.setattr(stages_module, "vae_loss", vae_loss)
    steps = spy_steps(monkeypatch, config)
    train(config)
    counts = {"vae": 4, "state": 4, "dynamics": 6, "reward": 4}
    assert steps == [(stage, s) for stage, n in counts.items() for s in range(n)]
    assert started == [True]
    loaded = gwm_gym.load(tmp_path / "model")
    assert any(not torch.equal(v, init.vae.state_dict()[k]) for k, v in loaded.vae.state_dict().items())
    assert not torch.equal(loaded.normalizer.mean, init.normalizer.mean)
    assert_same_weights(loaded.transition, init.transition)
    history = loaded.meta["training"]["history"]
    assert history["init"]["stages"] == ["vae", "transition"] and history["init"]["continued"] == ["vae"]
    # a reward head over the state alone reads no latents, so it may be taken beside a continued VAE
    assert replace(config, init_stages=("vae", "transition", "reward")).init_continue == ("vae",)
    assert [h["step"] for h in history["vae"]][-1] == 4


@pytest.mark.slow
def test_vae_temporal_trains_on_frames_and_their_successors(tmp_path: Path, tiny_model_path: Path,
                                                           monkeypatch) -> None:
    """With ``vae_temporal`` every VAE batch is training frames followed by their successors in the same episode
    under the same anchors, paired row by row; the stage logs the temporal term; a negative weight, or a batch too
    small for a pair, is refused."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, init_stages=("vae",),
                            init_continue=("vae",), vae_temporal=1.0, vae_stage=StageConfig(4, 4, 1e-3))
    calls: list[tuple[Tensor, Tensor, Tensor | None]] = []
    real_vae_loss = stages_module.vae_loss

    def vae_loss(vae, gaussians, *args, anchors=None, pairs=None, **kw):
        calls.append((gaussians.pack(), anchors, pairs))
        return real_vae_loss(vae, gaussians, *args, anchors=anchors, pairs=pairs, **kw)

    monkeypatch.setattr(stages_module, "vae_loss", vae_loss)
    model = train(config)
    scenes = build_task_scenes(open_dataset(config.data), "reach-v3", model.config.scenes, progress=False)
    frame_of = {}
    for episode in scenes.episodes:
        for t, packed in enumerate(episode.foreground):
            frame_of.setdefault(packed.numpy().tobytes(), (episode.index, t))
    trained = [(g, a, p) for g, a, p in calls if p is not None]
    assert len(trained) == 4  # the other calls validate, on single frames
    for packed, anchors, pairs in trained:
        assert pairs.tolist() == [[0, 2], [1, 3]]
        for first, later in pairs.tolist():
            episode, t = frame_of[packed[first].numpy().tobytes()]
            assert frame_of[packed[later].numpy().tobytes()] == (episode, t + 1)
            assert torch.equal(anchors[first], anchors[later])
    history = gwm_gym.load(tmp_path / "model").meta["training"]["history"]["vae"]
    assert all(entry["temporal"] > 0 for entry in history)
    with pytest.raises(ValueError, match="vae_temporal must be >= 0"):
        replace(config, vae_temporal=-0.5)
    with pytest.raises(ValueError, match=r"needs vae_stage.batch >= 2 .* got 1.0 and 1"):
        replace(config, vae_stage=StageConfig(4, 1, 1e-3))


@pytest.mark.slow
def test_vae_foreground_weighs_the_vae_render_loss(tmp_path: Path, tiny_model_path: Path, monkeypatch) -> None:
    """``vae_foreground`` reaches the VAE loss as its foreground weight, with each frame's task background, so the
    loss weighs the pixels that are not the backdrop; a negative weight is refused."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, init_stages=("vae",),
                            init_continue=("vae",), vae_foreground=3.0, vae_stage=StageConfig(2, 2, 1e-3))
    seen: list[tuple[float, Tensor | None]] = []
    real_vae_loss = stages_module.vae_loss

    def vae_loss(vae, gaussians, camera, generator, loss_config, **kw):
        seen.append((loss_config.foreground_weight, kw.get("background")))
        return real_vae_loss(vae, gaussians, camera, generator, loss_config, **kw)

    monkeypatch.setattr(stages_module, "vae_loss", vae_loss)
    model = train(config)
    assert seen and all(weight == 3.0 for weight, _ in seen)
    background = model.background  # [V, H, W, 3]: the task's backdrop render, a single-task model
    assert all(torch.equal(bg[0], background) for _, bg in seen)
    with pytest.raises(ValueError, match="vae_foreground must be >= 0"):
        replace(config, vae_foreground=-1.0)


@pytest.mark.slow
def test_point_inputs_retrain_the_dynamics_placed_relative_to_the_hand_and_object(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """``point_inputs`` trains a DiT with the hand's and object's points (4 for reach-v3), taking every other stage
    from a checkpoint without them; the model loads and dreams in the state mode, in an AsyncVectorEnv worker as
    in this process."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, point_inputs=True,
                            init_stages=("vae", "state", "transition", "reward"))
    steps = spy_steps(monkeypatch, config)
    train(config)
    assert steps == [("dynamics", s) for s in range(6)]
    loaded = gwm_gym.load(tmp_path / "model")
    assert loaded.config.dit.point_inputs == 4 and gwm_gym.load(tiny_model_path).config.dit.point_inputs == 0
    assert loaded.denoiser.network.token_in.in_features == (
        gwm_gym.load(tiny_model_path).denoiser.network.token_in.in_features + 4 * 5)
    def make() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", task="reach-v3", model=str(tmp_path / "model"), obs_mode="state",
                        start="bank")

    actions = np.random.default_rng(0).uniform(-1, 1, size=(3, 2, 4)).astype(np.float32)
    env, envs = make(), gym.vector.AsyncVectorEnv([make, make])  # Gymnasium's default start method
    try:
        obs, _ = env.reset(seed=0)
        vec_obs, _ = envs.reset(seed=0)
        for action in actions:
            obs, reward, *_ = env.step(action[0])
            vec_obs, vec_reward, *_ = envs.step(action)
        assert obs.shape == (39,) and np.isfinite(obs).all() and np.isfinite(reward)
        # a worker process dreams what the same env dreams in this one
        np.testing.assert_allclose(vec_obs[0], obs, rtol=0, atol=1e-6)
        assert vec_reward[0] == pytest.approx(reward, abs=1e-5)
    finally:
        env.close()
        envs.close()


@pytest.mark.slow
def test_context_frames_train_a_dit_that_dreams_from_the_last_three_real_frames(
    tmp_path: Path, tiny_model_path: Path
) -> None:
    """``context_frames=3`` trains a DiT over three past frames and the last two actions, as the state transition
    sees them (every other stage taken); its bank
    starts hold the first frame three times, and a dream branched from the real twin after four real steps predicts
    what the model's rollout gives for the twin's last three frames and actions; taking that DiT into a run of
    two frames is refused."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path,
                            init_stages=("vae", "state", "transition", "reward"), context_frames=3)
    train(config)
    model = gwm_gym.load(tmp_path / "model")
    assert (model.config.dit.context_frames, model.config.dit.action_history) == (3, 2)
    assert model.denoiser.network.frame_embedding.shape[0] == 3
    torch.testing.assert_close(model.bank_latents[:, 1:], model.bank_latents[:, :1].expand(-1, 2, -1, -1))

    real = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=str(tmp_path / "model"))
    dream = gym.make("GWMDream-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=str(tmp_path / "model"))
    rng = np.random.default_rng(2)
    past = rng.uniform(-1, 1, (4, 4)).astype(np.float32)
    latents = [real.reset(seed=3)[0]]
    latents += [real.step(action)[0] for action in past]
    dream.reset(options={"from_real": real})
    generator = torch.Generator()
    generator.set_state(dream.unwrapped._batch.generators[0].get_state())
    action = rng.uniform(-1, 1, 4).astype(np.float32)
    dreamed = dream.step(action)[0]
    context, history = context_window(torch.from_numpy(np.stack(latents)), torch.from_numpy(past), 4, 3, 2)
    np.testing.assert_array_equal(context.numpy(), np.stack(latents[2:]))  # the last three real frames
    np.testing.assert_array_equal(history.numpy(), past[3:])  # with the one to take, two
    with torch.no_grad():
        start = torch.from_numpy(real.unwrapped.last_state).float()[None]
        predicted, _ = model.rollout(context[None], torch.from_numpy(action)[None, None], history[None],
                                     real.unwrapped.anchors, generator, obs=start)
    np.testing.assert_allclose(dreamed, predicted[0, 0].numpy(), atol=1e-5)
    real.close()
    dream.close()
    with pytest.raises(ValueError, match="another dit than this run, so its dynamics stage cannot be taken"):
        train(fixture_config(tiny_model_path, tmp_path / "two", init=tmp_path / "model",
                             init_stages=("vae", "dynamics")))


def test_dynamics_rollout_trains_half_the_batch_from_the_dits_own_context(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """With ``dynamics_rollout`` R = 2, from the stage's second half on (steps 3-5 of 6) the even rows of each batch
    that lie R or more frames into their episode get
    the context the DiT's own 2-step rollout draws from the real window R frames earlier (with that window's real
    actions), and learn the real next frame as a change from the last frame of that rollout; the other rows train as
    before, on the real windows."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, dynamics_rollout=2,
                            init_stages=("vae", "state", "transition", "reward"))
    windows, picks, predicted, losses = [], [], [], []
    real_windows, real_indices = stages_module.padded_windows, BatchDraw.indices
    real_predict, real_loss = GaussianWorldModel.predict, losses_module.edm_loss

    def padded_windows(model, episode):
        windows.append(real_windows(model, episode))
        return windows[-1]

    def indices(self, count, batch):
        picks.append(real_indices(self, count, batch))
        return picks[-1]

    def predict(self, context, history, *args, **kw):
        predicted.append((context, history, real_predict(self, context, history, *args, **kw)))
        return predicted[-1][2]

    def loss(denoiser, x0, generators, edm, **cond):
        losses.append((x0, cond["context"], len(predicted)))
        return real_loss(denoiser, x0, generators, edm, **cond)

    for owner, name, spy in ((stages_module, "padded_windows", padded_windows), (BatchDraw, "indices", indices),
                             (GaussianWorldModel, "predict", predict), (losses_module, "edm_loss", loss)):
        monkeypatch.setattr(owner, name, spy)
    train(config)
    model = gwm_gym.load(tmp_path / "model")
    split = model.meta["training"]
    train_windows = windows[:len(split["train_episodes"])]
    ctx, act, target = (torch.cat([w[i] for w in train_windows]) for i in range(3))
    frame = torch.cat([torch.arange(len(w[0])) for w in train_windows])
    assert len(picks) == len(losses) == 6
    own_rows = 0
    for step, (pick, (x0, context, made)) in enumerate(zip(picks, losses)):
        own = [r for r in range(len(pick)) if step >= 3 and r % 2 == 0 and frame[pick[r]] >= 2]
        rest = [r for r in range(len(pick)) if r not in own]
        last = ctx[pick, -1].clone()
        if own:
            (first_ctx, first_act, first), (second_ctx, second_act, second) = predicted[made - 2:made]
            start = pick[own] - 2
            assert torch.equal(first_ctx, ctx[start]) and torch.equal(first_act, act[start])
            assert torch.equal(second_ctx, torch.cat([ctx[start][:, 1:], first[:, None]], dim=1))
            assert torch.equal(second_act, act[start + 1])
            expected = model.dynamics_context(torch.cat([second_ctx[:, 1:], second[:, None]], dim=1))
            torch.testing.assert_close(context[own], expected)
            last[own] = second
            own_rows += len(own)
        torch.testing.assert_close(context[rest], model.dynamics_context(ctx[pick[rest]]))
        torch.testing.assert_close(x0, model.diffusion_target(target[pick], last))
    assert own_rows >= 2


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"init_stages": ("state",)}, "the VAE among them"),
        ({"init_stages": ("vae", "policy")}, "init_stages must be distinct stages"),
        ({"init_stages": ("vae", "vae")}, "init_stages must be distinct stages"),
        ({"state_episodes": -1}, "state_episodes must be >= 0, got -1"),
        ({"init_continue": ("state",)}, r"init_continue \('state',\) must be among init_stages \('vae',\)"),
        ({"init_stages": ("vae", "state", "transition"), "init_continue": ("vae",)},
         "a continued VAE changes the latents that state read"),
        ({"init_stages": ("vae", "reward"), "init_continue": ("vae",), "reward_latents": True},
         "a continued VAE changes the latents that reward read"),
        ({"tasks": ("reach-v3", "button-press-topdown-v3"), "task_input": "scene", "init_stages": ("vae", "reward"),
          "init_continue": ("vae",)}, "a continued VAE changes the latents that reward read"),
    ],
    ids=["without vae", "unknown stage", "duplicate", "negative state episodes", "continue untaken",
         "continued vae under taken heads",
         "continued vae under a latent reward head", "continued vae under a scene-only multi-task reward head"],
)
def test_init_stage_and_state_episode_settings_are_checked(tmp_path: Path, changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        replace(tiny_config(tmp_path), **changes)


def test_init_stage_with_other_settings_is_refused(tmp_path: Path, tiny_model_path: Path) -> None:
    """Taking the dynamics of a checkpoint whose DiT differs from the run's is refused naming the dit, before
    anything is collected (the run's fresh dataset directory gets no episode)."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, dit_width=32,
                            init_stages=("vae", "dynamics"), data=tmp_path / "fresh")
    with pytest.raises(ValueError, match="has another dit than this run, so its dynamics stage cannot be taken"):
        train(config)
    assert not (tmp_path / "fresh").exists()


def test_transition_trains_on_the_state_episodes_too(tmp_path: Path, tiny_model_path: Path, monkeypatch) -> None:
    """The capture-free state episodes join the transition's training data: its fitted range covers their
    observations, and they come from a seed stream of their own (none starts where a dataset episode does)."""
    from gwm_gym.data import CollectConfig, ProtocolConfig, state_episodes

    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, state_episodes=3,
                            init_stages=("vae", "state", "dynamics", "reward"))
    protocol = ProtocolConfig(max_episode_steps=config.max_episode_steps)
    runs = state_episodes("reach-v3", CollectConfig(episodes=3, seed=config.seed, capture=protocol,
                                                    exploration=config.state_exploration), progress=False)
    assert [r.obs.shape for r in runs] == [(9, OBS_DIM)] * 3 and [r.action.shape for r in runs] == [(8, 4)] * 3
    model = train(config)
    observed = torch.cat([torch.from_numpy(r.obs).float() for r in runs])[:, METAWORLD_STATE.advanced]
    assert (model.transition.low <= observed.min(0).values).all()
    assert (model.transition.high >= observed.max(0).values).all()
    dataset = open_dataset(tiny_model_path.parent / "data")
    starts = {tuple(dataset[i].obs[0].round(6)) for i in range(len(dataset.records))}
    assert not starts & {tuple(r.obs[0].round(6)) for r in runs}


def test_init_of_another_vae_is_refused(tmp_path: Path, tiny_model_path: Path) -> None:
    """A checkpoint whose VAE differs from the run's is refused naming the vae, before anything is trained."""
    config = fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path,
                            vae=replace(TINY_VAE, width=48))
    with pytest.raises(ValueError, match=rf"--init {re.escape(str(tiny_model_path))} has another vae than this run"):
        train(config)
    assert not (tmp_path / "model" / STATE_FILE).exists()


def test_reward_head_of_a_transition_model_reads_the_state_and_trains_on_the_state_episodes(
    tmp_path: Path, tiny_model_path: Path
) -> None:
    """By default a model with a transition gets a reward head over the state alone, fitted on the dataset's and
    the state episodes' real rewards (its last validation is its error on the held-out episodes' real
    observations); ``reward_latents`` gives the head over latents and the previous reward instead."""
    model = gwm_gym.load(tiny_model_path)
    assert not model.config.reward.latent_input and model.reward_head.token_mlp is None
    meta = json.loads((tiny_model_path / "config.json").read_text())
    dataset = open_dataset(tiny_model_path.parent / "data")
    val = set(meta["training"]["val_episodes"])
    errors = []
    for episode in (dataset[i] for i, r in enumerate(dataset.records) if r.task == "reach-v3" and r.index in val):
        obs, action = torch.from_numpy(episode.obs).float()[None], torch.from_numpy(episode.action).float()[None]
        with torch.no_grad():
            out = model.reward(None, action, None, None, observation=obs)
        errors.append((out.reward[0] - torch.from_numpy(episode.reward)).abs())
    assert meta["training"]["history"]["reward"][-1]["val_reward_mae"] == pytest.approx(
        torch.cat(errors).mean().item(), rel=1e-4)
    latent = train(fixture_config(tiny_model_path, tmp_path / "model", init=tiny_model_path, reward_latents=True,
                                  init_stages=("vae", "state", "transition", "dynamics")))
    assert latent.config.reward.latent_input and latent.reward_head.token_mlp is not None
