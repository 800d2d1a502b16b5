"""Behaviour cloning (``gwm-gym bc``): its config, encoders, training windows, policy network and whole job, on a
few short real demonstrations of reach-v3 with the shipped model."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open

import gwm_gym
from gwm_gym.agents.bc import RESULTS_FILE, BCConfig, bc, demonstrations, fit_policy, make_encoder, training_windows
from gwm_gym.agents.bc_policy import (
    BCPolicy,
    PolicyConfig,
    PolicyInputs,
    PolicyObservation,
    load_policy,
    save_policy,
    state_dims,
    state_parts,
    with_seen_state,
)
from gwm_gym.data import Episode
from gwm_gym.envs import REAL_ID
from gwm_gym.interrupts import Interrupted, StopRequest
from gwm_gym.models.world_model import GaussianWorldModel

STEPS = 6
"""agent steps of every demonstration and evaluation episode here"""


def tiny(root: Path, **kw) -> BCConfig:
    """A bc run of a few seconds on the demonstrations at ``root / "demos"``."""
    return BCConfig(**{"demos": 2, "episode_steps": STEPS, "steps": 30, "batch": 16, "eval_episodes": 2,
                       "out": root / "run", "data": root / "demos", "progress": False, "device": "cpu", **kw})


@pytest.fixture(scope="module")
def model() -> GaussianWorldModel:
    """The shipped reach-v3 model."""
    return gwm_gym.load("reach-v3")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory whose ``demos`` holds two expert demonstrations of reach-v3, collected once per module."""
    root = tmp_path_factory.mktemp("bc")
    demonstrations(tiny(root), gwm_gym.load("reach-v3"))
    return root


@pytest.fixture(scope="module")
def demos(workdir: Path, model: GaussianWorldModel) -> list[Episode]:
    """The two demonstrations."""
    return demonstrations(tiny(workdir), model)[0]


@pytest.mark.parametrize(("kw", "message"), [
    ({"encoder": "resnet"}, "encoder must be one of"),
    ({"task": "no-such-task-v3"}, "no-such-task-v3"),
    ({"task": "FetchReach-v4"}, "MetaWorld"),
    ({"demos": 0}, "demos must be >= 1"),
    ({"pool": "flatten"}, "'flatten' for the vae encoder"),
    ({"state": "everything"}, "state must be one of"),
    ({"eval_episodes": 0}, "eval_episodes must be >= 1"),
])
def test_config_refuses(kw: dict, message: str) -> None:
    """A setting out of range is refused with a message that names it."""
    with pytest.raises(ValueError, match=message):
        BCConfig(**kw)


def test_policy_config_refuses_unknown_head() -> None:
    """An unknown head is refused with the heads listed."""
    with pytest.raises(ValueError, match=r"head must be one of \('mlp', 'transformer'\)"):
        PolicyConfig(head="lstm")


@pytest.mark.parametrize(("encoder", "pool", "shape", "dtype"), [
    ("gwm", "max_mean", (256,), torch.float32),   # 2 W, W = 128
    ("gwm", "mean", (128,), torch.float32),
    ("vae", "max_mean", (32,), torch.float32),    # 2 C, C = 16
    ("vae", "flatten", (1024,), torch.float32),   # M C, M = 64
    ("cnn", "max_mean", (64, 64, 3), torch.uint8),
])
def test_encoder_shapes(encoder: str, pool: str, shape: tuple, dtype: torch.dtype, workdir: Path,
                        model: GaussianWorldModel, demos: list[Episode]) -> None:
    """Each encoder gives every step of a demonstration its documented shape and dtype."""
    enc = make_encoder(tiny(workdir, encoder=encoder, pool=pool), model)
    frames = enc.episode(demos[0])
    assert enc.shape == shape
    assert frames.shape == (STEPS, *shape) and frames.dtype == dtype
    assert torch.isfinite(frames.float()).all()


def twin_episode(env: gym.Env, actions: np.ndarray) -> tuple[Episode, np.ndarray]:
    """An episode of the twin under ``actions`` (its frames as a dataset records them) and the policy inputs
    ``[T, ...]`` that ``env`` (a :class:`PolicyObservation`) gave at its steps."""
    twin, frames, states, inputs = env.unwrapped, [], [], []
    obs, _ = env.reset(seed=3)
    for action in [*actions, None]:
        frames.append(twin.last_frame)
        states.append(twin.last_state)
        if action is not None:
            inputs.append(obs["frame"])
            obs, *_ = env.step(action)
    T = len(actions)
    episode = Episode(task="reach-v3", index=0, seed=3, kind="expert", layout=np.asarray(twin.real.layout),
                      camera=frames[0].camera, rgb=np.stack([f.rgb for f in frames]),
                      depth=np.stack([f.depth for f in frames]), action=actions, reward=np.zeros(T, np.float32),
                      success=np.zeros(T, bool), obs=np.stack(states), behaviour=np.zeros(T, np.int8))
    return episode, np.stack(inputs)


@pytest.mark.slow
@pytest.mark.parametrize("encoder", ["gwm", "vae", "cnn"])
def test_twin_gives_the_training_inputs(encoder: str, workdir: Path, model: GaussianWorldModel) -> None:
    """The real twin's observation, through the encoder, is what the encoder makes of the same frames in a dataset:
    the policy is scored on the inputs it was trained on."""
    config = tiny(workdir, encoder=encoder)
    enc = make_encoder(config, model)
    env = PolicyObservation(gym.make(REAL_ID, task="reach-v3", model=model, obs_mode=enc.obs_mode), enc,
                            state_dims(model.layout, config.state, config.goal))
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 4)).astype(np.float32)
    episode, inputs = twin_episode(env, actions)
    torch.testing.assert_close(enc.episode(episode), torch.from_numpy(inputs), atol=1e-4, rtol=1e-4)


def test_state_dims_and_seen_state(model: GaussianWorldModel, demos: list[Episode]) -> None:
    """"robot" gives the hand and gripper of both halves; the GWM then reads the objects off the frames (the
    simulator's hand and gripper kept), and under "dit" everything from the simulator."""
    robot = state_dims(model.layout, "robot", goal=True)
    assert robot == [0, 1, 2, 3, 18, 19, 20, 21, 36, 37, 38]
    assert state_parts(model.layout, robot) == ["hand", "gripper", "previous hand", "previous gripper", "goal"]
    assert state_dims(model.layout, "dit", goal=False) == list(range(36))
    assert state_dims(model.layout, "none", goal=False) == []
    obs = torch.from_numpy(demos[0].obs[:2])
    latents = torch.randn(2, model.config.vae.num_tokens, model.config.vae.latent_dim)
    anchors = torch.rand(2, model.config.vae.num_tokens, 3)
    seen = with_seen_state(model, obs, latents, anchors, robot)
    assert torch.equal(seen[:, robot], obs[:, robot])
    assert not torch.equal(seen[:, 4:7], obs[:, 4:7])  # the object as the state head reads it
    torch.testing.assert_close(seen[:, 4:18], seen[:, 22:36])
    assert with_seen_state(model, obs, latents, anchors, list(range(36))) is obs


def test_training_windows_pad_with_the_first_step() -> None:
    """Each step's window is its last H steps, the episode's first repeated before its start (as Gymnasium's
    FrameStackObservation pads after a reset), never reaching into the previous episode."""
    windows = training_windows([3, 2], history=2)
    assert windows.tolist() == [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4]]


@pytest.mark.slow
@pytest.mark.parametrize(("encoder", "head"), [("gwm", "mlp"), ("vae", "transformer"), ("cnn", "mlp")])
def test_bc_fits_better_than_the_mean_action(encoder: str, head: str, workdir: Path, model: GaussianWorldModel,
                                             demos: list[Episode]) -> None:
    """A few hundred steps on two demonstrations fit their actions far better than their mean action does."""
    config = tiny(workdir, encoder=encoder, steps=300, batch=32, lr=3e-3,
                  policy=PolicyConfig(head=head, history=3 if head == "transformer" else 1, width=64))
    enc = make_encoder(config, model)
    dims = state_dims(model.layout, config.state, config.goal)
    frames = torch.cat([enc.episode(d) for d in demos])
    states = torch.from_numpy(np.concatenate([d.obs[:-1, dims] for d in demos])).float()
    actions = torch.from_numpy(np.concatenate([d.action for d in demos]))
    torch.manual_seed(0)
    policy = BCPolicy(config.policy, PolicyInputs(enc.shape, len(dims), 4)).fit_inputs(frames, states)
    fit = fit_policy(policy, frames, states, actions, training_windows([STEPS] * 2, config.policy.history), config)
    assert fit["mse"] < 0.3 * fit["mean_action_mse"], fit


def test_stop_request_ends_training(tmp_path: Path) -> None:
    """A stop request (the command's SIGINT or SIGTERM) ends training after the step it came in, naming what stays."""
    policy = BCPolicy(PolicyConfig(width=16, layers=1), PolicyInputs((8,), 2, 4))
    frames, states, actions = torch.randn(10, 8), torch.randn(10, 2), torch.rand(10, 4)
    with pytest.raises(Interrupted) as stopped:
        fit_policy(policy, frames, states, actions, training_windows([10], 1), tiny(tmp_path, steps=1000),
                   StopRequest(signal.SIGTERM), tmp_path / "demos")
    assert stopped.value.saved == tmp_path / "demos" and stopped.value.exit_code == 143


@pytest.mark.parametrize(("frame", "head"), [((32,), "transformer"), ((64, 64, 3), "mlp")])
def test_policy_round_trip(frame: tuple, head: str, tmp_path: Path) -> None:
    """A saved policy (safetensors, no pickle) loads back with its config and gives identical actions."""
    torch.manual_seed(0)
    config = PolicyConfig(head=head, history=2, width=32, layers=1, cnn_features=16)
    policy = BCPolicy(config, PolicyInputs(frame, 5, 4))
    image = len(frame) == 3
    frames = torch.randint(0, 256, (3, 2, *frame), dtype=torch.uint8) if image else torch.randn(3, 2, *frame)
    states = torch.randn(3, 2, 5)
    policy.fit_inputs(frames.flatten(0, 1), states.flatten(0, 1)).eval()
    path = save_policy(policy, tmp_path / "policy.safetensors", {"encoder": "vae"})
    with safe_open(path, "pt") as f:  # a safetensors file: a JSON header and raw tensors
        assert "state_mean" in f.keys()
    loaded, extra = load_policy(path)
    assert extra == {"encoder": "vae"} and loaded.config == config and loaded.inputs == policy.inputs
    assert torch.equal(loaded.act(frames, states), policy.act(frames, states))


def test_transformer_attends_only_to_the_past() -> None:
    """Changing step k of the history changes the transformer's actions at k and later, never before k."""
    torch.manual_seed(0)
    policy = BCPolicy(PolicyConfig(head="transformer", history=5, width=32, layers=2), PolicyInputs((8,), 3, 4)).eval()
    frames, states = torch.randn(2, 5, 8), torch.randn(2, 5, 3)
    changed_frames, changed_states = frames.clone(), states.clone()
    changed_frames[:, 3] += 1.0
    changed_states[:, 3] -= 1.0
    with torch.no_grad():
        before, after = policy(frames, states), policy(changed_frames, changed_states)
    torch.testing.assert_close(after[:, :3], before[:, :3], atol=1e-6, rtol=0)
    assert (after[:, 3:] - before[:, 3:]).abs().amax() > 1e-3


@pytest.mark.slow
def test_bc_writes_results(workdir: Path) -> None:
    """The whole job on tiny settings writes the documented results.json beside a loadable policy, the policy and
    the random policy scored on the same held-out layouts."""
    config = tiny(workdir, encoder="cnn")
    report = bc(config)
    written = json.loads((config.out / RESULTS_FILE).read_text())
    assert written == json.loads(json.dumps(report))
    assert set(written) == {"task", "encoder", "head", "policy", "random", "train", "demos", "features", "sees",
                            "eval_seeds", "seconds", "files", "config"}
    for side in ("policy", "random"):
        assert set(written[side]) == {"success_rate", "mean_return", "returns", "successes"}
        assert len(written[side]["returns"]) == config.eval_episodes
    assert set(written["seconds"]) == {"collect", "encode", "train", "eval", "random", "total"}
    assert set(written["sees"]) == {"heads", "goal_in_frames", "gwm", "vae", "cnn"}
    assert written["sees"]["heads"]["state_dims"] == state_dims(gwm_gym.load("reach-v3").layout, "robot", True)
    assert written["demos"]["episodes"] == 2 and written["features"]["shape"] == [64, 64, 3]
    policy, extra = load_policy(config.out / written["files"]["policy"])
    assert extra["bc"]["encoder"] == "cnn" and policy.inputs.frame == (64, 64, 3)
    assert len(written["eval_seeds"]) == config.eval_episodes
