"""Tests for one world model of several tasks: training it on two tasks' data, how the task enters its networks, the
dreams of each task, evaluating one task, and what is refused."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY_VAE, tiny_config

import gwm_gym
from gwm_gym.capture.metaworld import METAWORLD_STATE
from gwm_gym.cli import main
from gwm_gym.data import ProtocolConfig, episode_split, open_dataset
from gwm_gym.data.scenes import build_task_scenes
from gwm_gym.models.dit import DiTConfig, condition_dim
from gwm_gym.models.reward import RewardHeadConfig
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.train import train

TASKS = ("reach-v3", "button-press-topdown-v3")


@pytest.fixture(scope="module")
def two_task_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model of reach-v3 and button-press-topdown-v3 (a task embedding), 3 episodes of 8 steps each."""
    root = tmp_path_factory.mktemp("two_tasks")
    train(tiny_config(root, tasks=TASKS))
    return root / "model"


def test_a_two_task_model_records_its_tasks_split_backgrounds_and_bank(two_task_model_path: Path) -> None:
    """The model covers both tasks in order, each network reading the task; each task keeps the split a single-task
    run of it would use, its own background (the render of its own backdrop) and its own starts in the bank."""
    model = gwm_gym.load(two_task_model_path)
    config = model.config
    assert config.tasks == TASKS and config.task == TASKS[0] and config.task_input == "embedding"
    assert config.dit.num_tasks == config.transition.num_tasks == config.reward.num_tasks == 2
    assert not config.reward.latent_input  # the one-hot task tells a head over the state alone which task pays
    training = json.loads((two_task_model_path / "config.json").read_text())["training"]
    train_cfg = tiny_config(two_task_model_path.parent)
    for task in TASKS:
        assert sorted(training["train_episodes"][task] + training["val_episodes"][task]) == [0, 1, 2]
        for index in training["val_episodes"][task]:
            assert episode_split(task, index, train_cfg.val_fraction, train_cfg.seed) == "val"

    views = model.camera.K.shape[0]
    assert model.background.shape[0] == 2 * views
    dataset = open_dataset(two_task_model_path.parent / "data")
    backgrounds = []
    for i, task in enumerate(TASKS):
        scenes = build_task_scenes(dataset, task, config.scenes, progress=False, collected=3)
        torch.testing.assert_close(model.background[i * views : (i + 1) * views], scenes.background)
        backgrounds.append(scenes.background)
    assert (backgrounds[0] - backgrounds[1]).abs().amax() > 0.1  # the tasks' static scenes differ

    assert sorted(set(model.bank_tasks.tolist())) == [0, 1]
    for i, task in enumerate(TASKS):
        starts = model.bank_starts(task)
        assert len(starts) and (model.bank_tasks[starts] == i).all()
        first_obs = [dataset[j].obs[0] for j, r in enumerate(dataset.records)
                     if r.task == task and r.index in training["train_episodes"][task]]
        for obs in model.bank_obs[starts].numpy():
            assert min(np.abs(obs - o).max() for o in first_obs) < 1e-5  # a training episode's start of that task
    with pytest.raises(ValueError, match=r"trained on \['reach-v3', 'button-press-topdown-v3'\], not on 'door"):
        model.bank_starts("door-lock-v3")


def test_the_task_changes_what_each_network_predicts(two_task_model_path: Path) -> None:
    """With the same inputs the transition, the reward head, the DiT and the render give other answers for the other
    task; a missing or out-of-range task is refused with the reason."""
    model = gwm_gym.load(two_task_model_path)
    A, D = model.config.dit.action_history, model.config.dit.action_dim
    obs = model.bank_obs[:1].repeat(2, 1)
    history = torch.full((2, A, D), 0.5)
    task = torch.tensor([0, 1])
    with torch.no_grad():
        next_obs = model.transition(obs, history, task)
        assert not torch.allclose(next_obs[0], next_obs[1])
        rewards = model.reward(None, history[:, :1], None, None, observation=torch.stack([obs, next_obs], 1).float(),
                               task=task).reward
        assert rewards[0, 0] != rewards[1, 0]
        context = model.bank_latents[:1].repeat(2, 1, 1, 1)
        anchors = model.bank_anchors[:1].repeat(2, 1, 1)
        states = model.dynamics_states(obs, next_obs[:1].repeat(2, 1))
        frames = model.predict(context, history, anchors, torch.Generator().manual_seed(0), states, task=task)
        assert not torch.allclose(frames[0], frames[1])
        rgb = model.render(model.decode(context[:, -1]), views=[0], task=task).rgb
        assert (rgb[0] - rgb[1]).abs().amax() > 0.1  # the same foreground over each task's background

    with pytest.raises(ValueError, match="tells 2 tasks apart: pass task"):
        model.transition(obs, history)
    with pytest.raises(ValueError, match=r"must lie in \[0, 2\)"):
        model.transition(obs, history, torch.tensor([0, 2]))
    with pytest.raises(ValueError, match=r"task must be \[B\] = \[2\] long"):
        model.transition(obs, history, torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="covers"):
        model.render(model.decode(context[:, -1]))
    with pytest.raises(ValueError, match="tells 2 tasks apart"):
        model.predict(context, history, anchors, torch.Generator(), states)


def test_dreams_of_each_task_start_from_that_task_and_branch_from_its_twin(two_task_model_path: Path) -> None:
    """A dream of either task runs the one model: bank resets draw that task's starts, a branch from a real twin of
    the task starts at the twin's state, and a twin of the other task or a task the model lacks is refused."""
    model = gwm_gym.load(two_task_model_path)
    for i, task in enumerate(TASKS):
        env = gym.make("GWMDream-MetaWorld-v0", task=task, model=model, obs_mode=("rgb", "state"), start="bank")
        starts = model.bank_obs[model.bank_starts(task)].double().numpy()
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            assert min(np.abs(obs["state"] - s).max() for s in starts) < 1e-6
        obs, reward, *_ = env.step(env.action_space.sample())
        assert obs["rgb"].shape == (64, 64, 3) and np.isfinite(reward)
        assert env.unwrapped._batch.task_ids.tolist() == [i]

        real = gym.make("GWMReal-MetaWorld-v0", task=task, model=model, obs_mode="state")
        real_obs, _ = real.reset(seed=11)
        obs, _ = env.reset(options={"from_real": real})
        np.testing.assert_array_equal(obs["state"], real_obs)
        other = gym.make("GWMReal-MetaWorld-v0", task=TASKS[1 - i], model=model, obs_mode="state")
        other.reset(seed=11)
        with pytest.raises(ValueError, match=f"from_real runs {TASKS[1 - i]}, the dream {task}"):
            env.reset(options={"from_real": other})
        for e in (env, real, other):
            e.close()
    with pytest.raises(ValueError, match=r"trained on \['reach-v3', 'button-press-topdown-v3'\], not on 'door-lock"):
        gym.make("GWMDream-MetaWorld-v0", task="door-lock-v3", model=model)


@pytest.mark.slow
def test_evaluate_scores_one_task_of_a_two_task_model(two_task_model_path: Path, tmp_path: Path) -> None:
    """Evaluation of a model of several tasks needs --task; it then rolls out that task's held-out episodes, and the
    card names the task and the run's tasks."""
    data = two_task_model_path.parent / "data"
    args = ["evaluate", "--model", str(two_task_model_path), "--data", str(data), "--horizon", "3", "--starts", "0",
            "--report-horizons", "1", "3", "--state-horizons", "1", "3", "--no-progress"]
    with pytest.raises(ValueError, match=r"covers \['reach-v3', 'button-press-topdown-v3'\]: pass --task"):
        main([*args, "--out", str(tmp_path / "none")])
    assert not (tmp_path / "none").exists()
    out = tmp_path / "eval"
    main([*args, "--task", TASKS[1], "--out", str(out)])
    result = json.loads((out / "metrics.json").read_text())
    val = json.loads((two_task_model_path / "config.json").read_text())["training"]["val_episodes"][TASKS[1]]
    assert result["rollouts"] == len(val)
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith(f"# gwm-gym world model: {TASKS[1]}")
    assert "--tasks reach-v3 button-press-topdown-v3" in card and "one model of 2 tasks" in card


@pytest.mark.slow
def test_a_scene_only_model_trains_and_dreams_without_task_inputs(two_task_model_path: Path, tmp_path: Path) -> None:
    """With task_input "scene" no network reads the task, so the reward head reads the latents; the model trains on
    the same data and dreams either task."""
    config = replace(tiny_config(two_task_model_path.parent), tasks=TASKS, task_input="scene", out=tmp_path / "scene")
    model = train(config)
    assert model.config.num_tasks == 0 and model.config.dit.num_tasks == 0 and model.config.reward.latent_input
    for task in TASKS:
        env = gym.make("GWMDream-MetaWorld-v0", task=task, model=model, obs_mode="state", start="bank")
        env.reset(seed=0)
        obs, reward, *_ = env.step(env.action_space.sample())
        assert obs.shape == (39,) and np.isfinite(reward)


def test_model_configs_of_several_tasks_are_checked() -> None:
    """Tasks of another family or layout, a first task other than ``task``, repeats, an unknown task input, a network
    without the task count, and a scene-only model whose reward head reads the state alone are refused."""
    protocol = asdict(ProtocolConfig().resolved("reach-v3"))
    base = {"task": "reach-v3", "protocol": protocol, "vae": TINY_VAE}
    with pytest.raises(ValueError, match=r"one family and state layout: \['FetchReach-v4'\]"):
        WorldModelConfig(**base, tasks=("reach-v3", "FetchReach-v4"))
    with pytest.raises(ValueError, match="distinct and begin with task 'reach-v3'"):
        WorldModelConfig(**base, tasks=TASKS[::-1])
    with pytest.raises(ValueError, match="distinct"):
        WorldModelConfig(**base, tasks=("reach-v3", "reach-v3"))
    with pytest.raises(ValueError, match="task_input must be one of"):
        WorldModelConfig(**base, tasks=TASKS, task_input="label")
    C, M = TINY_VAE.latent_dim, TINY_VAE.num_tokens
    with pytest.raises(ValueError, match="every num_tasks must be 2, got {'dit': 0}"):
        WorldModelConfig(**base, tasks=TASKS, dit=DiTConfig(token_dim=C, num_tokens=M,
                                                              state_dim=condition_dim(METAWORLD_STATE)))
    with pytest.raises(ValueError, match="needs a reward head over the latents"):
        WorldModelConfig(**base, tasks=TASKS, task_input="scene",
                         reward=RewardHeadConfig(token_dim=C, action_dim=4, state_dim=39, latent_input=False))
    single = WorldModelConfig(**base)
    assert single.tasks == ("reach-v3",) and single.num_tasks == 0 and single.dit.num_tasks == 0
    with pytest.raises(ValueError, match="task_input must be one of"):
        tiny_config(Path("unused"), tasks=TASKS, task_input="label")
    assert replace(tiny_config(Path("unused"), tasks=TASKS), out=None).out == Path(
        "runs/models/reach-v3+button-press-topdown-v3")


def test_a_run_of_tasks_of_two_families_is_refused_before_collecting(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="one family and state layout"):
        train(tiny_config(tmp_path, tasks=("reach-v3", "FetchReach-v4")))
    assert not (tmp_path / "data").exists()


@pytest.mark.shipped
def test_old_single_task_checkpoints_load_as_models_of_their_task() -> None:
    """A shipped checkpoint written before several tasks existed covers its one task, with the buffers it had."""
    model = gwm_gym.load("reach-v3")
    assert model.config.tasks == ("reach-v3",) and model.config.num_tasks == 0
    assert not hasattr(model, "bank_tasks") and model.background.shape[0] == model.camera.K.shape[0]
    assert model.bank_starts("reach-v3").tolist() == list(range(model.bank_latents.shape[0]))


@pytest.mark.shipped
def test_model_none_takes_the_shipped_checkpoint_that_covers_the_task(
        two_task_model_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With ``model=None`` a task without a checkpoint of its own name dreams on a shipped model of several tasks
    that lists it; a checkpoint named after the task wins; a task none covers is refused with the covered ones."""
    shipped = tmp_path / "checkpoints"
    shipped.mkdir()
    (shipped / "metaworld-two").symlink_to(two_task_model_path)
    monkeypatch.setattr(gwm_gym, "CHECKPOINTS", shipped)
    assert gwm_gym.shipped_tasks() == {task: "metaworld-two" for task in sorted(TASKS)}

    env = gym.make("GWMDream-MetaWorld-v0", task="button-press-topdown-v3", obs_mode="state", start="bank")
    model = env.unwrapped.model
    assert model.config.tasks == TASKS and env.unwrapped._batch.task_ids.tolist() == [1]
    assert env.reset(seed=0)[0].shape == (39,)
    env.close()
    with pytest.raises(ValueError, match=r"no shipped model for 'door-lock-v3'; tasks with a model: "
                                         r"\['button-press-topdown-v3', 'reach-v3'\]"):
        gym.make("GWMDream-MetaWorld-v0", task="door-lock-v3", start="bank")

    (shipped / "reach-v3").symlink_to(Path(gwm_gym.__file__).parent / "checkpoints" / "reach-v3")
    assert gwm_gym.shipped_tasks()["reach-v3"] == "reach-v3"
    assert gwm_gym.shipped_tasks()["button-press-topdown-v3"] == "metaworld-two"

    (shipped / "broken").mkdir()
    (shipped / "broken" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken/config.json is not a gwm-gym checkpoint's"):
        gwm_gym.shipped_tasks()


@pytest.mark.slow
@pytest.mark.shipped
def test_the_shipped_six_task_model_dreams_each_tasks_expert_motion() -> None:
    """``model=None`` runs the shipped model of iVideoGPT's six MetaWorld tasks for each of them: branched from a
    real layout and given the actions the scripted expert takes in the real twin, the dream's own hand is, after 25
    steps, far nearer the real hand than the start is (a dream that stood still would score 1)."""
    from gwm_gym.capture import family_of

    six = ("button-press-topdown-wall-v3", "plate-slide-v3", "hammer-v3", "door-lock-v3", "handle-pull-side-v3",
           "coffee-push-v3")
    assert {task: gwm_gym.shipped_tasks()[task] for task in six} == dict.fromkeys(six, "metaworld-six")
    ratios = []
    for task in six:
        real = gym.make("GWMReal-MetaWorld-v0", task=task, obs_mode="state")
        dream = gym.make("GWMDream-MetaWorld-v0", task=task, obs_mode="state")
        expert = family_of(task).expert(task)
        obs, _ = real.reset(seed=7)
        dreamed, _ = dream.reset(options={"from_real": real})
        np.testing.assert_array_equal(dreamed, obs)
        start = obs[:3].copy()
        for _ in range(25):
            action = np.clip(expert(obs), -1, 1).astype(np.float32)
            obs, *_ = real.step(action)
            dreamed, *_ = dream.step(action)
        ratios.append(np.linalg.norm(dreamed[:3] - obs[:3]) / np.linalg.norm(obs[:3] - start))
        assert np.abs(dreamed[-3:] - obs[-3:]).max() < 1e-6, f"{task}: the dream lost the real goal"
        real.close()
        dream.close()
    assert max(ratios) < 0.6 and np.mean(ratios) < 0.3, dict(zip(six, np.round(ratios, 3)))


def test_fine_tuning_and_the_model_based_loop_refuse_a_model_of_several_tasks(two_task_model_path: Path) -> None:
    from gwm_gym.finetune import check_updatable

    with pytest.raises(ValueError, match=r"covers \['reach-v3', 'button-press-topdown-v3'\]; fine-tuning and the "
                                         "model-based loop update single-task models only"):
        check_updatable(gwm_gym.load(two_task_model_path), "'two'")


def test_an_async_vector_env_dreams_both_tasks_of_one_model(two_task_model_path: Path) -> None:
    """AsyncVectorEnv workers (Gymnasium's default start method) each dream another task of the one model, each
    starting from its own task's bank starts."""
    model = gwm_gym.load(two_task_model_path)
    envs = gym.vector.AsyncVectorEnv([
        lambda task=task: gym.make("GWMDream-MetaWorld-v0", task=task, model=str(two_task_model_path),
                                   obs_mode="state", start="bank")
        for task in TASKS
    ])
    try:
        obs, _ = envs.reset(seed=0)
        for i, task in enumerate(TASKS):
            starts = model.bank_obs[model.bank_starts(task)].double().numpy()
            assert min(np.abs(obs[i] - s).max() for s in starts) < 1e-6
        obs, reward, *_ = envs.step(np.zeros((2, 4), np.float32))
        assert obs.shape == (2, 39) and np.isfinite(reward).all()
    finally:
        envs.close()
