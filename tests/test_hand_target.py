"""The hand's target: MetaWorld's mocap point, which each action moves by a known rule and the hand follows with a
lag, tracked by a state transition beside the flat state."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import step_async_dreams, tiny_config

import gwm_gym
from gwm_gym.capture import CaptureConfig, HandTarget, family_of
from gwm_gym.capture.metaworld import METAWORLD_STATE
from gwm_gym.data import CollectConfig, ExplorationConfig, ProtocolConfig, open_dataset, state_episodes
from gwm_gym.data.runs import load_run, run_path, save_run
from gwm_gym.distributed import BatchDraw, Processes
from gwm_gym.envs.moments import Moments
from gwm_gym.evaluate import EvaluateConfig, evaluate
from gwm_gym.models.checkpoint import task_episodes
from gwm_gym.models.transition import StateTransition, TransitionConfig
from gwm_gym.train import train
from gwm_gym.training.batches import StateRun, TransitionBatches, action_histories


def target_transition(**kw) -> StateTransition:
    transition = StateTransition(TransitionConfig(4, velocity_input=True, hand_target=True, **kw), METAWORLD_STATE)
    transition.set_hand_target([family_of("reach-v3").hand_target("reach-v3", 2)])
    return transition


@pytest.fixture(scope="module")
def target_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("hand_target_model")
    train(tiny_config(root, transition_hand_target=True))
    return root / "model"


def test_the_rule_moves_the_target_as_the_simulator_moves_its_mocap_point_bounds_included() -> None:
    family = family_of("reach-v3")
    target = family.hand_target("reach-v3", 2)
    assert target.step == pytest.approx(0.02) and target.high[2] == pytest.approx(0.5)
    env = family.make(CaptureConfig(task="reach-v3"))
    transition = target_transition()
    try:
        env.reset(seed=5)
        now = torch.from_numpy(family.target_of(env.get_state().to_arrays()))[None]
        rng = np.random.default_rng(0)
        at_bound = 0
        for t in range(40):  # up first, far past the top bound, then at random
            action = np.array([0.0, 0.0, 1.0, 0.0]) if t < 25 else rng.uniform(-1, 1, 4)
            env.step(action.astype(np.float32))
            now = transition.next_target(now, torch.from_numpy(action)[None])
            real = family.target_of(env.get_state().to_arrays())
            np.testing.assert_allclose(now[0].numpy(), real, atol=1e-6)  # float32 arithmetic
            at_bound += bool(np.isclose(real[2], target.high[2]))
        assert at_bound >= 5
    finally:
        env.close()
    assert family_of("FetchReach-v4").hand_target("FetchReach-v4", 1) is None


def test_a_hand_target_transition_refuses_what_it_cannot_read() -> None:
    obs, history = torch.zeros(2, 39), torch.zeros(2, 2, 4)
    transition = target_transition()
    with pytest.raises(ValueError, match=r"tracks the hand's target \(hand_target\): pass target \[B, 3\]"):
        transition(obs, history)
    with pytest.raises(ValueError, match=r"need target \[B=2, 3\], got \[1, 3\]"):
        transition(obs, history, target=torch.zeros(1, 3))
    plain = StateTransition(TransitionConfig(4, velocity_input=True), METAWORLD_STATE)
    with pytest.raises(ValueError, match="tracks no hand target"):
        plain(obs, history, target=torch.zeros(2, 3))
    unset = StateTransition(TransitionConfig(4, velocity_input=True, hand_target=True), METAWORLD_STATE)
    with pytest.raises(ValueError, match="hand targets were never set: call set_hand_target"):
        unset(obs, history, target=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="need a HandTarget for each of the 1 tasks"):
        unset.set_hand_target([])
    with pytest.raises(ValueError, match="Fetch tasks drive their hand to no target"):
        tiny_config(Path("/nonexistent"), task="FetchReach-v4", transition_hand_target=True)


def test_state_episodes_and_run_files_keep_the_target(tmp_path: Path) -> None:
    config = CollectConfig(tasks=("reach-v3",), episodes=1, seed=3, capture=ProtocolConfig(max_episode_steps=12))
    run = state_episodes("reach-v3", config, progress=False)[0]
    assert run.target.shape == (13, 3)
    hand = run.obs[:, METAWORLD_STATE.hand]
    assert np.abs(run.target - hand).max() < 0.3 and np.abs(run.target[0] - hand[0]).max() < 0.02
    loaded = load_run(save_run(tmp_path, "reach-v3", 0, run))
    np.testing.assert_array_equal(loaded.target, run.target)
    run.target = None  # a run file written before targets were kept
    assert load_run(save_run(tmp_path, "reach-v3", 1, run)).target is None


def test_a_hand_target_model_dreams_with_the_target_of_its_start(target_model: Path) -> None:
    model = gwm_gym.load(target_model)
    assert model.hand_target and model.config.transition.hand_target
    assert torch.isfinite(model.transition.target_step).all()
    bank = model.bank_targets
    hand = model.bank_obs[:, model.layout.hand]
    assert bank.shape == (model.bank_latents.shape[0], 3) and (bank - hand).abs().max() < 0.02  # at a reset

    dream = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="state", start="bank", max_episode_steps=8)
    dream.reset(seed=3)
    batch = dream.unwrapped._batch
    start, target = batch.obs.clone(), batch.target.clone()
    assert any(torch.equal(target[0].float(), row) for row in bank)
    action = np.array([0.5, -1.0, 1.0, 0.0], np.float32)
    dream.step(action)
    a = torch.from_numpy(action)[None].double()
    history = torch.cat([torch.zeros(1, 1, 4, dtype=torch.float64), a[:, None]], dim=1)
    torch.testing.assert_close(batch.obs, model.transition(start, history, None, target))
    torch.testing.assert_close(batch.target, model.transition.next_target(target, a))

    real = gym.make("GWMReal-MetaWorld-v0", model=model, obs_mode="state", capture=False)
    real.reset(seed=1)
    for _ in range(3):
        real.step(np.array([0.0, 1.0, 0.0, 0.0], np.float32))
    branched = gym.make("GWMDream-MetaWorld-v0", model=model, obs_mode="state", max_episode_steps=8)
    branched.reset(seed=0, options={"from_real": real})
    np.testing.assert_array_equal(branched.unwrapped._batch.target[0].numpy(), real.unwrapped.hand_target())

    moments = Moments.of_bank(model, [0])
    moments.target = None
    with pytest.raises(ValueError, match=r"moments need target \[1, 3\]: the model's state transition tracks"):
        moments.check(model, False, 1)


def test_model_based_real_episodes_record_the_target_and_their_moments_hand_it_on(target_model: Path,
                                                                                    tmp_path: Path) -> None:
    from gwm_gym.agents.real_episodes import EpisodeStore, RealEpisodes

    model = gwm_gym.load(target_model)
    runs = []
    env = RealEpisodes(gym.make("GWMReal-MetaWorld-v0", model=model, obs_mode="state", capture=False), seed=0,
                       bonus=0.0, on_episode=runs.append)
    env.reset()
    seen = [env.unwrapped.hand_target()]
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.array([1.0, 0.0, -1.0, 0.0], np.float32))
        seen.append(env.unwrapped.hand_target())
        done = terminated or truncated
    np.testing.assert_array_equal(runs[0].target, np.stack(seen))
    assert not np.allclose(seen[0], seen[-1])  # the target moved with the actions
    store = EpisodeStore(tmp_path, "reach-v3", 1000, model.config.dit)
    store.add(runs[0])
    moments = store.moments(np.array([0, 0]), np.array([0, 5]), captured=False)
    np.testing.assert_array_equal(moments.target.numpy(), runs[0].target[[0, 5]])
    assert load_run(run_path(tmp_path, "reach-v3", 0)).target is not None


def test_finetune_reads_each_dataset_episode_s_target_with_its_states(target_model: Path) -> None:
    from gwm_gym.finetune import task_runs

    dataset = open_dataset(target_model.parent / "data")
    runs = task_runs(target_model.parent / "data", "reach-v3")
    assert len(runs) == len(dataset)
    for (index, run, captured), i in zip(runs, range(len(dataset))):
        episode = dataset[i]
        assert index == episode.index and captured is None
        np.testing.assert_array_equal(run.obs.numpy(), episode.obs.astype(np.float32))
        np.testing.assert_array_equal(run.target.numpy(), episode.state["mocap_pos"][:, 0].astype(np.float32))


def test_evaluate_rolls_a_hand_target_model_out_from_each_start_s_recorded_target(target_model: Path,
                                                                                    tmp_path: Path) -> None:
    config = EvaluateConfig(model=target_model, data=target_model.parent / "data", horizon=4, starts=(0,),
                            report_horizons=(1, 4), state_horizons=(1, 4), progress=False, out=tmp_path / "eval")
    result = evaluate(config)
    model = gwm_gym.load(target_model)
    dataset = open_dataset(target_model.parent / "data")
    val = task_episodes(model.meta["training"]["val_episodes"], "reach-v3")
    errors = []
    for episode in (dataset[i] for i, r in enumerate(dataset.records) if r.index in val):
        obs = torch.from_numpy(episode.obs).float()
        with torch.no_grad():
            states = model.transition.rollout(obs[:1], action_histories(torch.from_numpy(episode.action), 2)[None, :4],
                                              None, torch.from_numpy(episode.state["mocap_pos"][:1, 0]).float())
        errors.append((states[0, :, :3] - obs[1:5, :3]).norm(dim=-1) * 100)
    expected = torch.stack(errors).mean(0)
    assert result["state_errors"]["gwm"]["hand_cm"] == pytest.approx([expected[0].item(), expected[3].item()],
                                                                      rel=1e-4)
    assert "it tracks the point the hand is driven to" in (tmp_path / "eval" / "MODEL_CARD.md").read_text()


@pytest.mark.slow
def test_tracking_the_target_beats_the_flat_state_under_slowly_varying_random_actions() -> None:
    """The same transition trained on the same episodes, with the target and without: after long pushes in one
    direction the flat state does not say how far the hand still travels; the target does."""
    exploration = ExplorationConfig(random_episode_share=1.0, random_process="ou", ou_theta=0.15)

    def episodes(count: int, seed: int) -> list[StateRun]:
        config = CollectConfig(tasks=("reach-v3",), episodes=count, seed=seed, capture=ProtocolConfig(),
                               exploration=exploration)
        return [StateRun.of(run) for run in state_episodes("reach-v3", config, progress=False)]

    training, held_out = episodes(30, 11), episodes(6, 12)
    errors = {}
    for hand_target in (False, True):
        torch.manual_seed(0)
        transition = StateTransition(TransitionConfig(4, width=128, velocity_input=True, hand_target=hand_target),
                                     METAWORLD_STATE)
        if hand_target:
            transition.set_hand_target([HandTarget(0.02, (-0.5, 0.4, 0.05), (0.5, 1.0, 0.5))])
        transition.fit(torch.cat([r.obs[:-1] for r in training]), torch.cat([r.obs[1:] for r in training]))
        batches = TransitionBatches(training, 2, 8)
        optimizer = torch.optim.Adam(transition.parameters(), 1e-3)
        generator = torch.Generator().manual_seed(0)
        for step in range(600):
            loss = batches.loss(transition, 64, BatchDraw(generator, Processes(), step))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            error = []
            for run in held_out:
                for t0 in (0, 25, 50):
                    predicted = transition.rollout(
                        run.obs[t0 : t0 + 1], action_histories(run.action, 2)[None, t0 : t0 + 25], None,
                        run.target[t0 : t0 + 1] if hand_target else None)
                    error.append(float((predicted[0, -1, :3] - run.obs[t0 + 25, :3]).norm()))
        errors[hand_target] = float(np.mean(error))
    assert errors[True] < 0.6 * errors[False], errors


def test_hand_target_dreams_run_in_async_vector_env_workers(target_model: Path) -> None:
    """Real-started dreams in workers (Gymnasium's default start method) match the same dreams in this process."""

    def make() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", model=str(target_model), obs_mode="state", max_episode_steps=8)

    states = step_async_dreams(make)
    here = gym.vector.SyncVectorEnv([make] * 2)
    try:
        expected, _ = here.reset(seed=4)
        for _ in range(2):
            expected, *_ = here.step(np.zeros((2, 4), np.float32))
    finally:
        here.close()
    assert states.shape == (2, 39)
    np.testing.assert_allclose(states, expected, rtol=1e-6, atol=1e-9)
