"""Tests for gwm_gym.models.world_model: composition, determinism, and checkpoints with their errors."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import full_disk
from safetensors.torch import load_file, save_file

import gwm_gym
from gwm_gym.atomic import TEMP_SUFFIX
from gwm_gym.camera import Camera
from gwm_gym.capture.metaworld import CURRENT, GOAL, METAWORLD_STATE, OBS_DIM, PREVIOUS, STATE_DIM
from gwm_gym.data.collection import ProtocolConfig
from gwm_gym.envs.compare import expert_policy
from gwm_gym.models.dit import DiT, DiTConfig, condition_dim, point_count
from gwm_gym.models.edm import Denoiser
from gwm_gym.models.guidance import GuidanceConfig
from gwm_gym.models.reward import RewardHeadConfig
from gwm_gym.models.state import StateHeadConfig
from gwm_gym.models.transition import TransitionConfig
from gwm_gym.models.vae import GaussianVAEConfig
from gwm_gym.models.world_model import CONFIG_FILE, WEIGHTS_FILE, GaussianWorldModel, state_dict_sha256
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.splats import Gaussians

M, C, N = 8, 4, 64


def metaworld_transition(**options: object) -> TransitionConfig:
    """A state transition config fitting MetaWorld's layout (4-dim actions, the velocity input), with ``options``."""
    return TransitionConfig(**{"action_dim": 4, "velocity_input": True, **options})


def tiny_model(bank: int = 3, state: bool = True, transition: bool = False, points: bool = False,
               **transition_options) -> GaussianWorldModel:
    """A random tiny model; ``state=False`` builds one as trained before state heads existed, ``transition=True``
    one with a (small, untrained) state transition and a state-conditioned DiT (see :func:`tiny_transition_model`),
    and ``points=True`` with a DiT that also places its tokens relative to the hand and object."""
    torch.manual_seed(0)
    config = WorldModelConfig(
        task="reach-v3",
        protocol=asdict(ProtocolConfig(width=16, height=12).resolved("reach-v3")),
        vae=GaussianVAEConfig(num_tokens=M, gaussians_per_token=4, latent_dim=C, width=32, heads=2,
                              encoder_layers=1, decoder_layers=1),
        dit=DiTConfig(token_dim=C, num_tokens=M, width=24, depth=1, heads=2, positions="xyz",
                      state_dim=condition_dim(METAWORLD_STATE) if transition else 0,
                      point_inputs=point_count(METAWORLD_STATE) if points else 0),
        **({} if state else {"state": None}),
        **({"transition": metaworld_transition(width=16, depth=1, **transition_options)} if transition else {}),
    )
    camera = Camera.cat([Camera.look_at([1.0, -1.0, 1.0], [0.0, 0.0, 0.0], 45.0, 16, 12),
                         Camera.look_at([-1.0, -1.0, 1.0], [0.0, 0.0, 0.0], 45.0, 16, 12)])
    model = GaussianWorldModel(config, camera, torch.rand(2, 12, 16, 3), bank_size=bank)
    model.bank_latents.normal_()
    model.normalizer.mean.fill_(0.1)
    return model


def scene(batch: int = 2) -> Gaussians:
    gen = torch.Generator().manual_seed(1)
    return Gaussians(
        means=torch.rand(batch, N, 3, generator=gen) * 0.4 - 0.2,
        scales=torch.full((batch, N, 3), 0.02),
        quats=torch.tensor([1.0, 0, 0, 0]).expand(batch, N, 4),
        opacities=torch.full((batch, N), 0.9),
        colors=torch.rand(batch, N, 3, generator=gen),
    )


def test_encode_decode_render_predict_shapes() -> None:
    """Encode gives normalised [B, M, C] latents with anchors; decode and render give full frames, of every view
    or of the views asked for."""
    model = tiny_model()
    latents, anchors = model.encode(scene())
    assert latents.shape == (2, M, C) and anchors.shape == (2, M, 3)
    out = model.render(model.decode(latents))
    assert out.rgb.shape == (2, 2, 12, 16, 3)
    second = model.render(model.decode(latents), views=[1])  # one view alone, as the dreams' policy frames
    assert second.rgb.shape == (2, 1, 12, 16, 3)
    torch.testing.assert_close(second.rgb[:, 0], out.rgb[:, 1])
    torch.testing.assert_close(second.depth[:, 0], out.depth[:, 1])
    context = torch.stack([latents, latents], dim=1)
    history = torch.zeros(2, 2, 4)
    a = model.predict(context, history, anchors, torch.Generator().manual_seed(5))
    b = model.predict(context, history, anchors, torch.Generator().manual_seed(5))
    c = model.predict(context, history, anchors, torch.Generator().manual_seed(6))
    assert a.shape == (2, M, C) and torch.equal(a, b) and not torch.equal(a, c)


def test_save_load_round_trip(tmp_path: Path) -> None:
    """A saved model loads with identical tensors, config and outputs; gwm_gym.load accepts the path."""
    model = tiny_model()
    model.save(tmp_path / "ckpt", extra={"note": "test"})
    loaded = gwm_gym.load(tmp_path / "ckpt")
    assert loaded.config == model.config and loaded.meta["note"] == "test"
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    latents, _ = model.encode(scene())
    torch.testing.assert_close(loaded.render(loaded.decode(latents)).rgb, model.render(model.decode(latents)).rgb)
    assert not list((tmp_path / "ckpt").glob(f"*{TEMP_SUFFIX}"))


def test_load_errors(tmp_path: Path) -> None:
    """Missing files, another format version, corrupt JSON or weights, and missing or extra tensors are named."""
    with pytest.raises(FileNotFoundError, match="not a shipped model"):
        gwm_gym.load(tmp_path / "nowhere")
    path = tiny_model().save(tmp_path / "ckpt")
    meta = json.loads((path / CONFIG_FILE).read_text())
    (path / CONFIG_FILE).write_text(json.dumps({**meta, "format_version": 0}))
    with pytest.raises(ValueError, match="format version 0"):
        GaussianWorldModel.load(path)
    (path / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="config.json is corrupt"):
        GaussianWorldModel.load(path)
    (path / CONFIG_FILE).write_text(json.dumps(meta))
    tensors = {k: v.clone() for k, v in load_file(path / WEIGHTS_FILE).items()}  # not mmapped: the file changes
    weights = (path / WEIGHTS_FILE).read_bytes()
    (path / WEIGHTS_FILE).write_bytes(weights[: len(weights) // 2])
    with pytest.raises(ValueError, match="model.safetensors is corrupt"):
        GaussianWorldModel.load(path)
    removed = next(k for k in tensors if k.startswith("vae."))
    save_file({**{k: v for k, v in tensors.items() if k != removed}, "extra.weight": torch.zeros(1)},
              path / WEIGHTS_FILE)
    with pytest.raises(ValueError, match=rf"missing \['{removed}'\], unexpected \['extra.weight'\]"):
        GaussianWorldModel.load(path)
    (path / WEIGHTS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        GaussianWorldModel.load(path)


def test_a_checkpoint_of_a_newer_format_is_refused_naming_both_versions(tmp_path: Path) -> None:
    """A checkpoint a newer gwm-gym wrote (format version 2) is refused, naming its version and the one read here."""
    path = tiny_model().save(tmp_path / "ckpt")
    meta = json.loads((path / CONFIG_FILE).read_text())
    (path / CONFIG_FILE).write_text(json.dumps({**meta, "format_version": 2}))
    with pytest.raises(ValueError, match=r"format version 2 .* reads version 1; upgrade gwm-gym to load it"):
        GaussianWorldModel.load(path)


def test_a_checkpoint_save_on_a_full_disk_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch) -> None:
    """A save over a checkpoint that runs out of space after the weights, at the config, names the config and the
    cause and leaves the previous checkpoint whole: its weights and config still match and load."""
    model = tiny_model()
    path = model.save(tmp_path / "ckpt")
    before = GaussianWorldModel.load(path).weights_sha256
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    full_disk(monkeypatch, room=(path / WEIGHTS_FILE).stat().st_size + 10)  # room for the new weights alone
    with pytest.raises(OSError, match=f"could not write {path / CONFIG_FILE} \\(No space left on device\\)"):
        model.save(path)
    assert GaussianWorldModel.load(path).weights_sha256 == before != model.weights_sha256
    assert not list(path.glob(f"*{TEMP_SUFFIX}"))


def test_config_must_share_the_vae_tokens() -> None:
    """A dynamics config with another token count than the VAE is refused."""
    with pytest.raises(ValueError, match="must use the VAE's tokens"):
        WorldModelConfig(task="reach-v3", protocol={}, vae=GaussianVAEConfig(num_tokens=8, latent_dim=4),
                         dit=DiTConfig(token_dim=4, num_tokens=16))


def test_residual_target_round_trip() -> None:
    """The diffusion target of a transition maps back to the next frame; zero change maps to copying."""
    model = tiny_model()
    model.delta_normalizer.std.fill_(0.02)
    last, nxt = torch.randn(3, M, C), torch.randn(3, M, C)
    torch.testing.assert_close(model.to_frame(model.diffusion_target(nxt, last), last), nxt)
    torch.testing.assert_close(model.to_frame(model.diffusion_target(last, last), last), last)
    assert model.diffusion_target(nxt, last).std() > 10 * (nxt - last).std()  # changes are scaled up to unit size


def test_dynamics_context_is_the_normalised_changes_then_the_last_frame() -> None:
    """With delta_context the DiT sees (x_1 - x_0) / delta std * sigma_data, ..., then x_{T-1} itself;
    without it the window as it is."""
    model = tiny_model()
    model.delta_normalizer.std.fill_(0.02)
    window = torch.randn(2, 3, M, C)
    out = model.dynamics_context(window)
    assert out.shape == window.shape
    torch.testing.assert_close(out[:, :2], (window[:, 1:] - window[:, :-1]) / 0.02 * 0.5)
    torch.testing.assert_close(out[:, 2], window[:, 2])
    model.config = replace(model.config, delta_context=False)
    assert torch.equal(model.dynamics_context(window), window)


def test_rollout_steps_predict_and_shifts_the_window() -> None:
    """``rollout`` is ``predict`` applied H times, each prediction pushed into the context and the actions
    taken in order: the same generator seed gives exactly the hand-stepped frames."""
    model = tiny_model()
    latents, anchors = model.encode(scene())
    context = torch.stack([latents, latents + 0.1], dim=1)
    past, actions = torch.rand(2, 1, 4), torch.rand(2, 3, 4)
    frames, observed = model.rollout(context, actions, past, anchors, torch.Generator().manual_seed(3))
    assert frames.shape == (2, 3, M, C) and observed is None  # no observation given: no state tracked
    gen, window, history = torch.Generator().manual_seed(3), context, torch.cat([past, actions], dim=1)
    for h in range(3):
        nxt = model.predict(window, history[:, h : h + 2], anchors, gen)
        torch.testing.assert_close(frames[:, h], nxt, rtol=0, atol=0)
        window = torch.stack([window[:, 1], nxt], dim=1)


def test_configs_without_the_context_options_load_as_the_older_architecture(tmp_path: Path) -> None:
    """A checkpoint saved before ``delta_context``, ``stack_context`` and ``stack_actions`` existed loads with
    them off and predicts exactly as before."""
    model = tiny_model()
    dit = replace(model.config.dit, stack_context=False, stack_actions=False)
    model.config = replace(model.config, delta_context=False, dit=dit)
    model.denoiser = Denoiser(DiT(model.config.dit), model.config.edm.sigma_data)
    model.save(tmp_path)
    meta = json.loads((tmp_path / CONFIG_FILE).read_text())
    del meta["config"]["delta_context"], meta["config"]["dit"]["stack_context"], meta["config"]["dit"]["stack_actions"]
    (tmp_path / CONFIG_FILE).write_text(json.dumps(meta))
    loaded = GaussianWorldModel.load(tmp_path)
    assert not (loaded.config.delta_context or loaded.config.dit.stack_context or loaded.config.dit.stack_actions)
    context, anchors = torch.randn(2, 2, M, C), torch.rand(2, M, 3)
    args = (context, torch.zeros(2, 2, 4), anchors)
    torch.testing.assert_close(loaded.predict(*args, torch.Generator().manual_seed(1)),
                               model.eval().predict(*args, torch.Generator().manual_seed(1)))


def copy_checkpoint(source: Path, tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    """A private copy of a checkpoint directory (to alter) and its config.json."""
    path = Path(shutil.copytree(source, tmp_path / "ckpt"))
    return path, json.loads((path / CONFIG_FILE).read_text())


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_weights_are_refused_naming_the_tensors(tiny_model_path: Path, tmp_path: Path, value: float) -> None:
    """A checkpoint whose weights hold NaN or inf (here in two tensors) is refused, naming exactly those."""
    path, _ = copy_checkpoint(tiny_model_path, tmp_path)
    model = GaussianWorldModel.load(path)
    name = next(k for k, _ in model.named_parameters() if k.startswith("vae."))
    with torch.no_grad():
        model.get_parameter(name).view(-1)[0] = value
        model.bank_latents.view(-1)[-1] = value
    model.save(path)  # with its own (matching) hash: the values alone are the problem
    with pytest.raises(ValueError, match=rf"holds NaN or inf values in \['bank_latents', '{name}'\]$"):
        GaussianWorldModel.load(path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        pytest.param(lambda p: p.pop("supersample"), r" has missing keys \['supersample'\] and unknown keys \[\]",
                     id="missing"),
        pytest.param(lambda p: p.update(fps=30), r" has missing keys \[\] and unknown keys \['fps'\]", id="unknown"),
        pytest.param(lambda p: p.update(width="64"), r"\.width must be int, got '64'", id="mistyped"),
        pytest.param(lambda p: p.update(cameras="corner"), r"\.cameras must be a list, got 'corner'", id="not-a-list"),
        pytest.param(lambda p: p.update(supersample=2), r": supersample must be odd", id="invalid"),
    ],
)
def test_malformed_protocols_are_refused_naming_the_keys(
    tiny_model_path: Path, tmp_path: Path, edit: Any, message: str
) -> None:
    """A protocol with a missing, unknown, mistyped or invalid setting is refused on load, not in gym.make."""
    path, meta = copy_checkpoint(tiny_model_path, tmp_path)
    edit(meta["config"]["protocol"])
    (path / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=rf"config.json is malformed: config\.protocol{message}"):
        GaussianWorldModel.load(path)


def set_path(meta: dict[str, Any], dotted: str, value: Any) -> None:
    """Set (or with ``...`` delete) the entry at a dotted path of a config.json."""
    *parents, key = dotted.split(".")
    for name in parents:
        meta = meta[name]
    if value is ...:
        del meta[key]
    else:
        meta[key] = value


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("config", [], r"config must be a JSON object, got \[\]"),
        ("config.vae", 5, r"config.vae must be a JSON object, got 5"),
        ("config.scenes", None, r"config.scenes must be a JSON object, got None"),
        ("config.dit.width", "big", r"config.dit.width must be int, got 'big'"),
        ("config.dit.width", 128.0, r"config.dit.width must be int, got 128.0"),
        ("config.dit.positions", "polar", r"config.dit.positions must be one of \['index', 'xyz'\], got 'polar'"),
        ("config.dit.heads", 5, r"config.dit: width 24 must be a multiple of heads 5"),
        ("config.residual", "yes", r"config.residual must be bool, got 'yes'"),
        ("config.task", 3, r"config.task must be str, got 3"),
        ("config.edm.num_steps", True, r"config.edm.num_steps must be int, got True"),
        ("config.edm.sigma_data", math.nan, r"config.edm.sigma_data must be a finite number, got nan"),
        ("config.scenes.reconstruct.workspace", [0, 1], r"config.scenes.reconstruct.workspace must be a JSON object"),
        ("config.scenes.reconstruct.workspace.low", [0, 0], r"workspace.low must be a list of 3 items, got \[0, 0\]"),
        ("config.scenes.reconstruct.num_gaussians", "all", r"reconstruct.num_gaussians must be int, got 'all'"),
        ("config.scenes.render.backend", None, r"config.scenes.render.backend must be str, got None"),
        ("config.vae.depth", 3, r"config.vae has missing keys \[\] and unknown keys \['depth'\]"),
        ("config.vae.width", ..., r"config.vae has missing keys \['width'\] and unknown keys \[\]"),
        ("config.edm", ..., r"config has missing keys \['edm'\] and unknown keys \[\]"),
        ("image_size", [64], r"image_size must be a list of 2 items, got \[64\]"),
        ("bank_size", 4.5, r"bank_size must be int, got 4.5"),
        ("bank_size", -1, r"need image_size >= 1 and bank_size >= 0"),
        ("weights_sha256", 7, r"weights_sha256 must be str, got 7"),
        ("config.state.queries", 0, r"config.state: token_dim, width, depth and queries must be >= 1"),
        ("config.reward.state_dim", 7, r"config: reward.state_dim must be 0 or 39, the state of reach-v3"),
        ("config.state.state_dim", 39, r"config: state.state_dim must be 18, the current state of reach-v3"),
        ("heads", "state", r"heads must be a list, got 'state'"),
    ],
)
def test_malformed_config_fields_are_refused_naming_the_field(
    tiny_model_path: Path, tmp_path: Path, field: str, value: Any, message: str
) -> None:
    """Every kind of malformed config.json field (wrong type, invalid value, unknown or missing key) gives a
    ValueError naming the file and the field's path."""
    path, meta = copy_checkpoint(tiny_model_path, tmp_path)
    set_path(meta, field, value)
    (path / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=rf"config.json is malformed: .*{message}"):
        GaussianWorldModel.load(path)


def test_changed_weights_are_refused_by_their_hash(tiny_model_path: Path, tmp_path: Path) -> None:
    """Weights rewritten behind the config's back (one value changed, names and shapes intact) are refused."""
    path, meta = copy_checkpoint(tiny_model_path, tmp_path)
    tensors = {k: v.clone() for k, v in load_file(path / WEIGHTS_FILE).items()}
    name = next(k for k in tensors if k.startswith("reward_head."))
    tensors[name].view(-1)[0] += 1e-3
    save_file(tensors, path / WEIGHTS_FILE)
    with pytest.raises(ValueError, match=r"does not match its config \(changed or corrupted\).*"
                                         rf"records weights_sha256 {meta['weights_sha256']}"):
        GaussianWorldModel.load(path)


def test_config_without_a_hash_still_loads(tiny_model_path: Path, tmp_path: Path) -> None:
    """A checkpoint written before weights_sha256 existed loads, and its hash is computed from its weights."""
    path, meta = copy_checkpoint(tiny_model_path, tmp_path)
    recorded = meta.pop("weights_sha256")
    (path / CONFIG_FILE).write_text(json.dumps(meta))
    assert GaussianWorldModel.load(path).weights_sha256 == recorded


def test_weights_sha256_follows_the_weights(tmp_path: Path) -> None:
    """The hash is the same for a model, its checkpoint and the reloaded model, is the canonical hash of the
    weights, and changes when a weight changes in place or the model is replaced by another."""
    model = tiny_model()
    fresh = model.weights_sha256
    assert fresh == state_dict_sha256(model.state_dict())
    model.save(tmp_path)
    meta = json.loads((tmp_path / CONFIG_FILE).read_text())
    loaded = GaussianWorldModel.load(tmp_path)
    assert meta["weights_sha256"] == loaded.weights_sha256 == model.weights_sha256 == fresh
    assert state_dict_sha256(load_file(tmp_path / WEIGHTS_FILE)) == fresh
    loaded.normalizer.mean.add_(1.0)
    assert loaded.weights_sha256 == state_dict_sha256(loaded.state_dict()) != fresh
    other = tiny_model()
    other.bank_rewards.fill_(1.0)
    assert other.weights_sha256 != fresh


@pytest.mark.parametrize("name", ["reach-v3", "button-press-topdown-v3"])
@pytest.mark.shipped
def test_shipped_models_load_with_their_recorded_hash(name: str) -> None:
    """Each shipped checkpoint records weights_sha256, and its weights match it."""
    meta = json.loads((gwm_gym.CHECKPOINTS / name / CONFIG_FILE).read_text())
    model = gwm_gym.load(name)
    assert len(meta["weights_sha256"]) == 64
    assert model.weights_sha256 == meta["weights_sha256"] == state_dict_sha256(model.state_dict())


@pytest.mark.parametrize("state", [True, False], ids=["state-head", "no-state-head"])
def test_config_and_checkpoint_round_trip_with_and_without_a_state_head(tmp_path: Path, state: bool) -> None:
    """The config survives to_dict/from_dict and a checkpoint with or without a state head; config.json lists the
    model's heads, and the bank holds the start observations exactly when there is a state head."""
    model = tiny_model(state=state)
    assert WorldModelConfig.from_dict(json.loads(json.dumps(model.config.to_dict()))) == model.config
    heads = ["dynamics", "reward", "state"] if state else ["dynamics", "reward"]
    assert model.heads == heads and model.config.reward.state_dim == (OBS_DIM if state else 0)
    if state:
        model.bank_obs.uniform_()
    model.save(tmp_path)
    assert json.loads((tmp_path / CONFIG_FILE).read_text())["heads"] == heads
    loaded = GaussianWorldModel.load(tmp_path)
    assert loaded.config == model.config and (loaded.state_head is None) == (not state)
    assert ("bank_obs" in loaded.state_dict()) == state
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_checkpoint_from_before_state_heads_loads_without_one(tmp_path: Path) -> None:
    """A config.json without ``state``, ``reward.state_dim`` and ``heads`` (written before state heads existed)
    loads with no state head and a reward head without the observation input, rewards as before, and asking it
    for a state says that it has no state head."""
    model = tiny_model(state=False).eval()
    model.save(tmp_path)
    meta = json.loads((tmp_path / CONFIG_FILE).read_text())
    del meta["config"]["state"], meta["config"]["reward"]["state_dim"], meta["heads"]
    (tmp_path / CONFIG_FILE).write_text(json.dumps(meta))
    loaded = GaussianWorldModel.load(tmp_path)
    assert loaded.state_head is None and loaded.config.reward.state_dim == 0 and loaded.heads == ["dynamics", "reward"]
    latents, anchors = torch.randn(2, 3, M, C), torch.rand(2, M, 3)
    args = (latents, torch.rand(2, 2, 4), torch.rand(2, 2), anchors)
    torch.testing.assert_close(loaded.reward(*args).reward, model.reward(*args).reward)
    with pytest.raises(ValueError, match=r"this model has no state head \(checkpoint trained before state heads "
                                         r"existed\); retrain it with `gwm-gym train`"):
        loaded.predict_state(latents[:, 0], anchors)


def test_observations_shift_the_predicted_state_and_carry_the_goal() -> None:
    """The dream's observations of a frame sequence hold each frame's predicted state, the previous frame's as
    the previous half (the frame itself at an episode start, or the given previous state), and the goal."""
    model = tiny_model()
    latents, anchors, goal = torch.randn(2, 4, M, C), torch.rand(2, M, 3), torch.rand(2, 3)
    obs = model.observations(latents, anchors, goal)
    assert obs.shape == (2, 4, OBS_DIM)
    for t in range(4):
        torch.testing.assert_close(obs[:, t, CURRENT], model.predict_state(latents[:, t], anchors))
    torch.testing.assert_close(obs[:, 1:, PREVIOUS], obs[:, :-1, CURRENT])
    torch.testing.assert_close(obs[:, 0, PREVIOUS], obs[:, 0, CURRENT])
    assert torch.equal(obs[..., GOAL], goal[:, None].expand(2, 4, 3))
    previous = torch.rand(2, 18)
    assert torch.equal(model.observations(latents, anchors, goal, previous)[:, 0, PREVIOUS], previous)


def test_state_and_reward_configs_must_fit_together() -> None:
    """A reward head taking the observation needs a state head, the observation and the state head's output must
    be the task's (MetaWorld's 39 and 18 dims, FetchReach's 13 and 10), and the state head must read the VAE's
    tokens."""
    vae = GaussianVAEConfig(num_tokens=8, latent_dim=4)
    with pytest.raises(ValueError, match="reward.state_dim 39 needs a state head"):
        WorldModelConfig(task="reach-v3", protocol={}, vae=vae, state=None,
                         reward=RewardHeadConfig(token_dim=4, action_dim=4, state_dim=OBS_DIM))
    with pytest.raises(ValueError, match="reward.state_dim must be 0 or 39, the state of reach-v3, got 7"):
        WorldModelConfig(task="reach-v3", protocol={}, vae=vae,
                         reward=RewardHeadConfig(token_dim=4, action_dim=4, state_dim=7))
    with pytest.raises(ValueError, match="state.state_dim must be 10, the current state of FetchReach-v4, got 18"):
        WorldModelConfig(task="FetchReach-v4", protocol={}, vae=vae,
                         state=StateHeadConfig(token_dim=4, state_dim=STATE_DIM))
    with pytest.raises(ValueError, match="must use the VAE's tokens"):
        WorldModelConfig(task="reach-v3", protocol={}, vae=vae, state=StateHeadConfig(token_dim=16,
                                                                                      state_dim=STATE_DIM))


def test_heads_that_do_not_match_the_config_are_refused(tmp_path: Path) -> None:
    """A config.json whose ``heads`` list disagrees with its config is refused, naming both."""
    path = tiny_model().save(tmp_path)
    meta = json.loads((path / CONFIG_FILE).read_text())
    (path / CONFIG_FILE).write_text(json.dumps({**meta, "heads": ["dynamics", "reward"]}))
    with pytest.raises(ValueError, match=r"heads \['dynamics', 'reward'\] do not match the config's "
                                         r"\['dynamics', 'reward', 'state'\]"):
        GaussianWorldModel.load(path)


@pytest.mark.parametrize("task", ["button-press-topdown-v3", "reach-v3"])
@pytest.mark.shipped
def test_shipped_state_dream_follows_the_scripted_expert(task: str) -> None:
    """The shipped button-press-topdown-v3 and reach-v3 models have every head; in their state dream (bank starts,
    no simulator) MetaWorld's scripted expert, reading the dream's own observation, solves the task: success
    within 100 steps, the hand over the button (at the goal), and a return far above random actions' on the same
    starts."""
    model = gwm_gym.load(task)
    assert model.heads == ["dynamics", "reward", "state", "transition"]
    env = gym.make("GWMDream-MetaWorld-v0", task=task, model=model, obs_mode="state", start="bank")
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
    expert, rng = expert_policy(task), np.random.default_rng(0)
    # the hand's xy over the button's (1 cm), or the hand within reach-v3's success radius of the goal (5 cm)
    hand, target, radius = {"button-press-topdown-v3": (slice(0, 2), slice(4, 6), 0.01),
                            "reach-v3": (slice(0, 3), GOAL, 0.05)}[task]

    def episode(seed: int, act: Any) -> tuple[float, bool, np.ndarray]:
        obs, _ = env.reset(seed=seed)
        ret, success = 0.0, False
        for _ in range(100):
            obs, reward, _, _, info = env.step(act(obs))
            ret, success = ret + reward, success or bool(info["success"])
        return ret, success, obs

    for seed in (0, 1):
        ret, success, obs = episode(seed, lambda obs: expert({"state": obs}))
        random_ret, random_success, _ = episode(seed, lambda obs: rng.uniform(-1, 1, 4).astype(np.float32))
        assert success and not random_success
        assert np.linalg.norm(obs[hand] - obs[target]) < radius
        assert ret > 5 * random_ret > 0


def random_obs(batch: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``[batch, 39]`` observations with hand, gripper, object and goal spread like MetaWorld's (metres)."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(batch, OBS_DIM, dtype=dtype)
    obs[:, :7] = torch.tensor([0.0, 0.6, 0.2, 0.5, 0.0, 0.7, 0.02], dtype=dtype) + 0.1 * torch.randn(
        batch, 7, generator=gen, dtype=dtype)
    obs[:, PREVIOUS] = obs[:, CURRENT] + 0.01 * torch.randn(batch, 18, generator=gen, dtype=dtype)
    obs[:, GOAL] = torch.rand(batch, 3, generator=gen, dtype=dtype)
    return obs


def tiny_transition_model(bank: int = 3, points: bool = False) -> GaussianWorldModel:
    """:func:`tiny_model` with a state transition, its statistics fitted to random observations and its output
    layer and the whole DiT perturbed, so that both the state and the states' effect on the frames are nontrivial."""
    model = tiny_model(bank, transition=True, points=points)
    obs = random_obs(64, seed=11)
    model.transition.fit(obs, obs + 0.02 * torch.randn(64, OBS_DIM, generator=torch.Generator().manual_seed(12),
                                                       dtype=obs.dtype))
    gen = torch.Generator().manual_seed(13)
    with torch.no_grad():
        for p in [*model.transition.net[-1].parameters(), *model.denoiser.parameters()]:
            p.add_(0.1 * torch.randn(p.shape, generator=gen))
    return model


def transition_inputs(model: GaussianWorldModel) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A two-frame context ``[2, 2, M, C]``, action history ``[2, 2, 4]``, anchors and a float64 observation."""
    latents, anchors = model.encode(scene())
    context = torch.stack([latents, latents + 0.1], dim=1).detach()
    history = torch.rand(2, 2, 4, generator=torch.Generator().manual_seed(2)) * 2 - 1
    return context, history, anchors.detach(), random_obs(2, seed=3)


def test_config_has_a_transition_by_default_with_a_state_head() -> None:
    """The default config has a state transition seeing the DiT's actions and a DiT conditioned on the robot
    state; an explicit DiT without state input, or no state head, means no transition."""
    vae = GaussianVAEConfig(num_tokens=M, latent_dim=C)
    default = WorldModelConfig(task="reach-v3", protocol={}, vae=vae)
    assert default.heads == ["dynamics", "reward", "state", "transition"]
    assert condition_dim(METAWORLD_STATE) == 2 * 7 and default.dit.state_dim == condition_dim(METAWORLD_STATE)
    assert default.transition == TransitionConfig(action_dim=default.dit.action_dim,
                                                  action_history=default.dit.action_history, velocity_input=True)
    plain = WorldModelConfig(task="reach-v3", protocol={}, vae=vae, dit=DiTConfig(token_dim=C, num_tokens=M))
    assert plain.transition is None and plain.heads == ["dynamics", "reward", "state"]
    stateless = WorldModelConfig(task="reach-v3", protocol={}, vae=vae, state=None)
    assert stateless.transition is None and stateless.dit.state_dim == 0 and stateless.heads == ["dynamics", "reward"]
    # with a transition the reward is a function of the state alone; without one the head reads the latents too
    assert not default.reward.latent_input and plain.reward.latent_input and stateless.reward.latent_input
    dit = DiTConfig(token_dim=C, num_tokens=M, action_history=3, state_dim=condition_dim(METAWORLD_STATE))
    history3 = WorldModelConfig(task="reach-v3", protocol={}, vae=vae, dit=dit)
    assert history3.transition == metaworld_transition(action_history=3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"transition": metaworld_transition(), "dit": DiTConfig(token_dim=C, num_tokens=M)},
         r"dit.state_dim must be 14 with a transition and 0 without, got 0"),
        ({"transition": None, "dit": DiTConfig(token_dim=C, num_tokens=M, state_dim=condition_dim(METAWORLD_STATE))},
         r"dit.state_dim must be 14 with a transition and 0 without, got 14 \(transition None\)"),
        ({"transition": metaworld_transition(), "dit": DiTConfig(token_dim=C, num_tokens=M, state_dim=7)},
         r"dit.state_dim must be 14 .*got 7"),
        ({"state": None, "dit": DiTConfig(token_dim=C, num_tokens=M, state_dim=condition_dim(METAWORLD_STATE))},
         r"dit.state_dim must be 14 with a transition and 0 without, got 14"),
        ({"state": None, "transition": metaworld_transition()}, r"a state transition needs a state head"),
        ({"transition": metaworld_transition(action_history=3)}, r"transition must see the DiT's actions \(A=2, D=4\)"),
        ({"transition": metaworld_transition(action_dim=3)}, r"transition must see the DiT's actions \(A=2, D=4\)"),
        ({"transition": metaworld_transition(), "dit": DiTConfig(token_dim=C, num_tokens=M, positions="xyz",
                                                             state_dim=14, point_inputs=2)},
         r"dit.point_inputs must be 0, or 4 \(the hand and object of reach-v3, at two frames\) .*got 2"),
        ({"transition": None, "dit": DiTConfig(token_dim=C, num_tokens=M, positions="xyz", point_inputs=4)},
         r"dit.point_inputs must be 0, or 4 .* with a state transition, got 4"),
    ],
    ids=["transition-without-dit-states", "dit-states-without-transition", "wrong-state-dim",
         "dit-states-without-state-head", "transition-without-state-head", "other-history", "other-action-size",
         "other-point-count", "points-without-transition"],
)
def test_transition_and_dit_state_input_must_fit_together(kwargs: dict[str, Any], message: str) -> None:
    """A transition needs a state head, the DiT's actions and a DiT conditioned on MetaWorld's condition states; a
    DiT conditioned on states needs a transition."""
    with pytest.raises(ValueError, match=message):
        WorldModelConfig(task="reach-v3", protocol={}, vae=GaussianVAEConfig(num_tokens=M, latent_dim=C), **kwargs)


def test_dynamics_states_are_the_normalised_condition_of_both_observations() -> None:
    """The DiT's state input is hand, gripper and object of the last and the next observation, normalised by the
    transition's statistics, as float32; a model without a transition has none."""
    model = tiny_transition_model()
    obs, nxt = random_obs(3, seed=4), random_obs(3, seed=5)
    states = model.dynamics_states(obs, nxt)
    assert states.shape == (3, condition_dim(METAWORLD_STATE)) and states.dtype == torch.float32
    CONDITION = list(METAWORLD_STATE.condition)
    mean, std = model.transition.mean[CONDITION].double(), model.transition.std[CONDITION].double()
    expected = torch.cat([(obs[:, CONDITION] - mean) / std, (nxt[:, CONDITION] - mean) / std], dim=1)
    torch.testing.assert_close(states, expected.float())
    assert states.abs().max() < 10  # the fitted statistics make them unit-scale
    with pytest.raises(ValueError, match="this model has no state transition; its dynamics take no states"):
        tiny_model().dynamics_states(obs, nxt)


def test_dream_step_advances_the_state_then_draws_the_frame_conditioned_on_it() -> None:
    """With a transition, ``dream_step`` advances a float64 observation by the transition (goal kept bit for bit)
    and draws the frame that ``predict`` draws, under the same seed, given the states of both observations."""
    model = tiny_transition_model().eval()
    context, history, anchors, obs = transition_inputs(model)
    with torch.no_grad():
        frame, nxt = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
        assert nxt.shape == (2, OBS_DIM) and nxt.dtype == torch.float64 and frame.shape == (2, M, C)
        assert torch.equal(nxt, model.transition(obs, history))
        assert torch.equal(nxt[:, GOAL], obs[:, GOAL]) and not torch.allclose(nxt[:, CURRENT], obs[:, CURRENT])
        states = model.dynamics_states(obs, nxt)
        expected = model.predict(context, history, anchors, torch.Generator().manual_seed(4), states=states)
        torch.testing.assert_close(frame, expected, rtol=0, atol=0)
        # the states matter: conditioning on the state staying put draws another frame from the same noise
        still = model.predict(context, history, anchors, torch.Generator().manual_seed(4),
                              states=model.dynamics_states(obs, obs))
        assert not torch.allclose(frame, still, atol=1e-4)


def test_sample_spread_is_the_spread_of_the_drawn_frame_and_more_draws_from_each_rows_generator() -> None:
    """``sample_spread`` of a frame and 2 more draws is the mean standard deviation of the 3 frames that
    ``predict`` draws, row b's extra draws coming one after the other from its own generator; the drawn frame
    itself counts (a frame far from the draws spreads more)."""
    model = tiny_transition_model().eval()
    context, history, anchors, obs = transition_inputs(model)
    with torch.no_grad():
        frame, nxt = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
        spread = model.sample_spread(frame, context, history, anchors,
                                     [torch.Generator().manual_seed(s) for s in (7, 8)], 2, obs, nxt)
        states = model.dynamics_states(obs, nxt)
        for b, seed in enumerate((7, 8)):
            generator = torch.Generator().manual_seed(seed)
            rows = slice(b, b + 1)
            more = [model.predict(context[rows], history[rows], anchors[rows], generator, states[rows])
                    for _ in range(2)]
            expected = torch.stack([frame[rows], *more]).std(dim=0).mean()
            torch.testing.assert_close(spread[b], expected)
        assert spread.shape == (2,) and (spread > 0).all()
        far = model.sample_spread(frame + 5, context, history, anchors,
                                  [torch.Generator().manual_seed(s) for s in (7, 8)], 2, obs, nxt)
        assert (far > spread).all()


def test_each_network_draws_its_initial_weights_from_a_seed_of_its_own() -> None:
    """Under one seed, a model whose DiT takes more inputs starts every other network (VAE, state head, transition,
    reward head) at the same weights; the DiTs differ, and another seed changes everything."""
    plain, pointed = tiny_model(transition=True), tiny_model(transition=True, points=True)
    torch.manual_seed(1)
    other = GaussianWorldModel(plain.config, plain.camera, plain.background.clone())
    for name in ("vae", "state_head", "transition", "reward_head"):
        for (key, a), b in zip(getattr(plain, name).state_dict().items(),
                               getattr(pointed, name).state_dict().values()):
            assert torch.equal(a, b), f"{name}.{key}"
        assert any(not torch.equal(a, c) for a, c in zip(getattr(plain, name).parameters(),
                                                          getattr(other, name).parameters())), name
    blocks = [(a, b) for a, b in zip(plain.denoiser.parameters(), pointed.denoiser.parameters()) if a.shape == b.shape]
    assert any(not torch.equal(a, b) for a, b in blocks)


def test_dream_step_places_the_tokens_relative_to_the_hand_and_object_of_both_states(tmp_path: Path) -> None:
    """A DiT with point inputs gets the hand and object xyz of the last and the next observation (float32, metres);
    ``dream_step`` draws the frame ``predict`` draws given those points, the points matter, and they survive a
    save and load. A DiT without them gets none."""
    model = tiny_transition_model(points=True).eval()
    context, history, anchors, obs = transition_inputs(model)
    nxt = model.transition(obs, history)
    points = model.dynamics_points(obs, nxt)
    expected = torch.stack([obs[:, 0:3], obs[:, 4:7], nxt[:, 0:3], nxt[:, 4:7]], dim=1).float()
    assert points.dtype == torch.float32 and torch.equal(points, expected)
    assert tiny_transition_model().dynamics_points(obs, nxt) is None
    with torch.no_grad():
        frame, _ = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
        states = model.dynamics_states(obs, nxt)
        same = model.predict(context, history, anchors, torch.Generator().manual_seed(4), states, points=points)
        torch.testing.assert_close(frame, same, rtol=0, atol=0)
        elsewhere = model.predict(context, history, anchors, torch.Generator().manual_seed(4), states,
                                  points=points + torch.tensor([0.1, 0.0, 0.0]))
        assert not torch.allclose(frame, elsewhere, atol=1e-4)
        model.save(tmp_path)
        loaded = GaussianWorldModel.load(tmp_path).eval()
        assert loaded.config.dit.point_inputs == 4
        torch.testing.assert_close(loaded.dream_step(context, history, anchors, torch.Generator().manual_seed(4),
                                                     obs)[0], frame)


def test_dream_step_without_a_transition_reads_the_state_off_the_frame() -> None:
    """Without a transition (older checkpoints) the next frame is drawn unconditioned and its current state read
    by the state head, the previous half being the last observation's current one; no observation, no state."""
    model = tiny_model().eval()
    context, history, anchors, obs = transition_inputs(model)
    with torch.no_grad():
        frame, nxt = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
        torch.testing.assert_close(frame, model.predict(context, history, anchors, torch.Generator().manual_seed(4)),
                                   rtol=0, atol=0)
        assert nxt.dtype == torch.float64
        torch.testing.assert_close(nxt[:, CURRENT], model.predict_state(frame, anchors).double())
        assert torch.equal(nxt[:, PREVIOUS], obs[:, CURRENT]) and torch.equal(nxt[:, GOAL], obs[:, GOAL])
        assert model.dream_step(context, history, anchors, torch.Generator(), None)[1] is None


def test_rollout_with_a_transition_steps_dream_step_and_returns_the_observations() -> None:
    """``rollout(..., obs=)`` returns the frames and the observations ``[B, H, 39]`` of ``dream_step`` stepped by
    hand under the same seed, each step's observation fed into the next; without obs it is refused."""
    model = tiny_transition_model().eval()
    context, _, anchors, obs = transition_inputs(model)
    gen = torch.Generator().manual_seed(6)
    past, actions = torch.rand(2, 1, 4, generator=gen), torch.rand(2, 3, 4, generator=gen)
    with torch.no_grad():
        frames, observed = model.rollout(context, actions, past, anchors, torch.Generator().manual_seed(3), obs=obs)
        assert frames.shape == (2, 3, M, C) and observed.shape == (2, 3, OBS_DIM)
        assert observed.dtype == torch.float64
        gen, window, history, current = torch.Generator().manual_seed(3), context, torch.cat([past, actions], 1), obs
        for h in range(3):
            frame, current = model.dream_step(window, history[:, h : h + 2], anchors, gen, current)
            torch.testing.assert_close(frames[:, h], frame, rtol=0, atol=0)
            torch.testing.assert_close(observed[:, h], current, rtol=0, atol=0)
            window = torch.stack([window[:, 1], frame], dim=1)
        assert torch.equal(observed[..., GOAL], obs[:, None, GOAL].expand(2, 3, 3))
        assert not torch.allclose(observed[:, 0, CURRENT], observed[:, -1, CURRENT])
    with pytest.raises(ValueError, match="conditioned on the robot state: pass obs"):
        model.rollout(context, actions, past, anchors, torch.Generator().manual_seed(3))


def test_checkpoint_round_trip_with_a_transition(tmp_path: Path) -> None:
    """A model with a transition survives to_dict/from_dict and save/load: config.json lists the transition head,
    every tensor (the transition's statistics included) is kept, and the dream steps exactly as before."""
    model = tiny_transition_model().eval()
    assert WorldModelConfig.from_dict(json.loads(json.dumps(model.config.to_dict()))) == model.config
    model.save(tmp_path)
    assert json.loads((tmp_path / CONFIG_FILE).read_text())["heads"] == ["dynamics", "reward", "state", "transition"]
    loaded = GaussianWorldModel.load(tmp_path)
    assert loaded.config == model.config and loaded.transition is not None
    assert {"transition.mean", "transition.std", "transition.delta_mean", "transition.delta_std"} <= set(
        loaded.state_dict())
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    context, history, anchors, obs = transition_inputs(model)
    with torch.no_grad():
        ours = model.dream_step(context, history, anchors, torch.Generator().manual_seed(8), obs)
        theirs = loaded.dream_step(context, history, anchors, torch.Generator().manual_seed(8), obs)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_gated_transition_round_trips_and_older_transitions_load_ungated(tmp_path: Path) -> None:
    """A transition with a still gate and the change-scaled loss keeps its gate's weights and options through
    save/load; a config.json written before those options loads as without them."""
    model = tiny_model(transition=True, still_gate=True, loss_scale="change").eval()
    obs = random_obs(64, seed=11)
    model.transition.fit(obs, obs + 0.02)
    model.save(tmp_path / "gated")
    loaded = GaussianWorldModel.load(tmp_path / "gated")
    assert loaded.config.transition.still_gate and loaded.config.transition.loss_scale == "change"
    gate = {k for k in model.state_dict() if k.startswith("transition.gate.")}
    assert gate and all(torch.equal(loaded.state_dict()[k], model.state_dict()[k]) for k in gate)
    tiny_transition_model().save(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / CONFIG_FILE).read_text())
    del meta["config"]["transition"]["still_gate"], meta["config"]["transition"]["loss_scale"]
    (tmp_path / "old" / CONFIG_FILE).write_text(json.dumps(meta))
    old = GaussianWorldModel.load(tmp_path / "old")
    assert not old.config.transition.still_gate and old.config.transition.loss_scale == "state"
    assert old.transition.gate is None


def test_checkpoint_from_before_the_transition_loads_without_one(tmp_path: Path) -> None:
    """A config.json without ``transition``, ``dit.state_dim`` and ``reward.latent_input`` (written before the state
    transition existed) loads with no transition, an unconditioned DiT and a reward head over latents, and predicts
    as before; the same edit to a checkpoint
    whose DiT is state-conditioned is refused, since its DiT would need a transition."""
    model = tiny_model().eval()
    model.save(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / CONFIG_FILE).read_text())
    del meta["config"]["transition"], meta["config"]["dit"]["state_dim"], meta["config"]["reward"]["latent_input"]
    (tmp_path / "old" / CONFIG_FILE).write_text(json.dumps(meta))
    loaded = GaussianWorldModel.load(tmp_path / "old")
    assert loaded.transition is None and loaded.config.transition is None and loaded.config.dit.state_dim == 0
    assert loaded.config.reward.latent_input
    assert loaded.config == model.config and loaded.heads == ["dynamics", "reward", "state"]
    context, history, anchors, _ = transition_inputs(model)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict(context, history, anchors, torch.Generator().manual_seed(1)),
                                   model.predict(context, history, anchors, torch.Generator().manual_seed(1)))

    tiny_transition_model().save(tmp_path / "new")
    meta = json.loads((tmp_path / "new" / CONFIG_FILE).read_text())
    del meta["config"]["transition"], meta["heads"]
    (tmp_path / "new" / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"config.json is malformed: .*dit.state_dim must be 14 with a transition"):
        GaussianWorldModel.load(tmp_path / "new")


def test_configs_without_guidance_load_with_it_off(tmp_path: Path) -> None:
    """A checkpoint written before state guidance existed loads with it off and dreams as before."""
    model = tiny_transition_model().eval()
    model.save(tmp_path)
    meta = json.loads((tmp_path / CONFIG_FILE).read_text())
    del meta["config"]["guidance"]
    (tmp_path / CONFIG_FILE).write_text(json.dumps(meta))
    loaded = GaussianWorldModel.load(tmp_path).eval()
    assert loaded.config.guidance == GuidanceConfig(steps=0)
    context, history, anchors, obs = transition_inputs(model)
    with torch.no_grad():
        dreamt = [m.dream_step(context, history, anchors, torch.Generator().manual_seed(1), obs)
                  for m in (loaded, model)]
    torch.testing.assert_close(dreamt[0], dreamt[1])


def test_guided_dream_step_pulls_the_frames_hand_to_the_transitions() -> None:
    """With state guidance the dream step's frame is its unguided frame after the guidance steps, and the state head
    reads its hand closer to the new state's; the state itself is the same; ``guidance=`` replaces the model's; its
    sample spread compares it with draws guided alike."""
    model = tiny_transition_model().eval()
    context, history, anchors, obs = transition_inputs(model)
    guidance = GuidanceConfig(steps=5, step_size=0.05, tolerance=1e-3)
    with torch.no_grad():
        plain, nxt = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
        guided, nxt2 = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs,
                                        guidance=guidance)
        model.config = replace(model.config, guidance=guidance)
        own, _ = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)

        def hand_distance(frame: torch.Tensor) -> torch.Tensor:
            return (model.predict_state(frame, anchors)[:, :3] - nxt[:, :3].float()).norm(dim=-1)

    torch.testing.assert_close(nxt2, nxt)
    torch.testing.assert_close(guided, model.guided(plain, anchors, nxt, guidance))
    torch.testing.assert_close(own, guided)
    assert (hand_distance(guided) < hand_distance(plain)).all()
    with torch.inference_mode():  # as a user may step a dream
        inferred, _ = model.dream_step(context, history, anchors, torch.Generator().manual_seed(4), obs)
    torch.testing.assert_close(inferred, guided)
    with torch.no_grad():  # the spread of a guided frame is over draws guided alike, each from its row's generator
        spread = model.sample_spread(guided, context, history, anchors,
                                     [torch.Generator().manual_seed(s) for s in (7, 8)], 2, obs, nxt)
        states = model.dynamics_states(obs, nxt)
        for b, seed in enumerate((7, 8)):
            generator, rows = torch.Generator().manual_seed(seed), slice(b, b + 1)
            more = [model.guided(model.predict(context[rows], history[rows], anchors[rows], generator, states[rows]),
                                 anchors[rows], nxt[rows], guidance) for _ in range(2)]
            torch.testing.assert_close(spread[b], torch.stack([guided[rows], *more]).std(dim=0).mean())
    with pytest.raises(ValueError, match="guidance pulls the frames to the state transition's hand: it needs"):
        WorldModelConfig(task="reach-v3", protocol={}, vae=GaussianVAEConfig(num_tokens=M, latent_dim=C),
                         transition=None, guidance=guidance)
