"""Tests for gwm_gym.models.dit and gwm_gym.models.rollout: the latent DiT, training windows and rollouts."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import Tensor, nn

from gwm_gym.models.dit import (
    POINT_RADII,
    POINT_SCALE,
    DiT,
    DiTConfig,
    apply_rope,
    point_features,
    rope,
    rope_frequencies,
)
from gwm_gym.models.edm import Denoiser, EDMConfig, edm_loss, sample
from gwm_gym.models.rollout import StepFn, autoregressive_rollout, dynamics_windows

M, C, D = 4, 2, 2  # tokens, channels, action size of the toy problems


def toy_next(context: Tensor, history: Tensor) -> Tensor:
    """Deterministic toy dynamics: constant velocity from the context plus an action push with momentum.

    Args: context ``[B, T, M, C]``, history ``[B, A, D]`` with D = C. Returns ``[B, M, C]``.
    """
    last, first = context[:, -1], context[:, 0]
    return last + 0.5 * (last - first) + 0.5 * history[:, -1, None] - 0.25 * history[:, 0, None]


def toy_batch(n: int, gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """Random two-frame contexts ``[n, 2, M, C]``, action histories ``[n, 2, D]`` and their next frames."""
    context = 0.5 * torch.randn(n, 2, M, C, generator=gen)
    history = torch.rand(n, 2, D, generator=gen) * 2 - 1
    return context, history, toy_next(context, history)


def randomized(net: DiT, std: float = 0.1) -> DiT:
    """The network with every parameter perturbed, so the adaLN-Zero gates and output layer are nonzero."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(std * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return net


def dit_inputs(cfg: DiTConfig, B: int = 3, seed: int = 0, dtype: torch.dtype = torch.float32) -> dict[str, Tensor]:
    """Random inputs of the right shapes for ``cfg`` (positions only for ``"xyz"``)."""
    gen = torch.Generator().manual_seed(seed)
    inputs = {
        "x": torch.randn(B, cfg.num_tokens, cfg.token_dim, generator=gen, dtype=dtype),
        "c_noise": torch.randn(B, generator=gen, dtype=dtype),
        "context": torch.randn(B, cfg.context_frames, cfg.num_tokens, cfg.token_dim, generator=gen, dtype=dtype),
        "actions": torch.randn(B, cfg.action_history, cfg.action_dim, generator=gen, dtype=dtype),
    }
    if cfg.positions == "xyz":
        inputs["positions"] = torch.rand(B, cfg.num_tokens, 3, generator=gen, dtype=dtype)
    return inputs


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"width": 30, "heads": 4}, "multiple of heads"),
        ({"width": 12, "heads": 4}, "head width 3"),
        ({"width": 16, "heads": 4, "positions": "xyz"}, "head width 4"),
        ({"positions": "polar"}, "index"),
        ({"depth": 0}, "depth"),
        ({"dropout": 1.0}, "dropout"),
        ({"mlp_ratio": 0.0}, "mlp_ratio"),
    ],
)
def test_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    """Each invalid DiTConfig raises a ValueError that names the problem."""
    with pytest.raises(ValueError, match=message):
        DiTConfig(token_dim=C, num_tokens=M, **kwargs)


def test_action_history_defaults_to_the_context_length() -> None:
    """With no action_history the model sees one action per context frame."""
    assert DiTConfig(token_dim=C, num_tokens=M, context_frames=3).action_history == 3


@pytest.mark.parametrize("positions", ["index", "xyz"])
def test_adaln_zero_init_makes_the_network_output_zero(positions: str) -> None:
    """At init F is exactly 0 (zero gates and output layer), so the denoiser starts as c_skip x."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, width=24, depth=2, heads=2, positions=positions)
    out = DiT(cfg)(**dit_inputs(cfg))
    assert out.shape == (3, M, C)
    assert (out == 0).all()


@pytest.mark.parametrize("positions", ["index", "xyz"])
def test_a_precomputed_context_memory_gives_the_same_output_at_every_noise_level(positions: str) -> None:
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, context_frames=3, width=24, depth=2, heads=2,
                    positions=positions)
    net = randomized(DiT(cfg)).eval()
    inputs = dit_inputs(cfg)
    memory = net.context_memory(inputs["context"], inputs.get("positions"))
    assert len(memory) == cfg.depth
    assert [tuple(t.shape) for t in memory[0]] == [(3, cfg.heads, 3 * M, cfg.head_dim)] * 2
    for c_noise in (-1.0, 0.0, 0.4):
        inputs["c_noise"] = torch.full((3,), c_noise)
        torch.testing.assert_close(net(**inputs, context_memory=memory), net(**inputs), rtol=0, atol=0)
    other = dit_inputs(cfg, seed=1)  # another context's memory changes the output: the cache is read
    stale = net.context_memory(other["context"], inputs.get("positions"))
    assert (net(**inputs, context_memory=stale) - net(**inputs)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="one entry per block"):
        net(**inputs, context_memory=memory[:1])


@pytest.mark.parametrize("name", ["x", "c_noise", "context", "actions", "positions"])
def test_wrong_input_shapes_name_the_input(name: str) -> None:
    """A mis-shaped input raises a ValueError naming it, instead of a broadcasting error deep inside."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, width=24, heads=2, positions="xyz")
    inputs = dit_inputs(cfg)
    inputs[name] = inputs[name][..., :1]
    with pytest.raises(ValueError, match=name):
        DiT(cfg)(**inputs)


def test_positions_are_required_exactly_for_xyz_rope() -> None:
    """Anchor positions are required for 3-D RoPE and refused for index RoPE."""
    xyz = DiTConfig(token_dim=C, num_tokens=M, width=24, heads=2, positions="xyz")
    with pytest.raises(ValueError, match="required"):
        DiT(xyz)(**{k: v for k, v in dit_inputs(xyz).items() if k != "positions"})
    index = DiTConfig(token_dim=C, num_tokens=M, width=24, heads=2)
    with pytest.raises(ValueError, match="must be None"):
        DiT(index)(**dit_inputs(index), positions=torch.zeros(3, M, 3))


def test_every_norm_is_rmsnorm_with_a_learnable_scale() -> None:
    """The DiT normalises with RMSNorm only, each with a trainable elementwise scale."""
    net = DiT(DiTConfig(token_dim=C, num_tokens=M, width=24, heads=2))
    norms = [m for m in net.modules() if isinstance(m, (nn.RMSNorm, nn.LayerNorm))]
    assert norms and all(isinstance(m, nn.RMSNorm) and m.weight.requires_grad for m in norms)


@pytest.mark.parametrize("positions", ["index", "xyz"])
def test_rope_scores_depend_only_on_relative_position(positions: str) -> None:
    """After RoPE the query-key dot product is unchanged when both positions shift by the same offset."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, width=48, heads=4, positions=positions)
    freqs = rope_frequencies(cfg).double()
    P = freqs.shape[0]
    gen = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 1, 1, 5, cfg.head_dim, generator=gen, dtype=torch.float64)
    pos_q, pos_k = torch.rand(2, 1, 5, P, generator=gen, dtype=torch.float64) * 3
    shift = torch.randn(1, 1, P, generator=gen, dtype=torch.float64)

    def scores(offset: Tensor) -> Tensor:
        return apply_rope(q, rope(pos_q + offset, freqs)) @ apply_rope(k, rope(pos_k + offset, freqs)).transpose(-1, -2)

    torch.testing.assert_close(scores(shift), scores(torch.zeros_like(shift)))
    torch.testing.assert_close(apply_rope(q, rope(pos_q, freqs)).norm(dim=-1), q.norm(dim=-1))


def test_xyz_dit_is_translation_invariant_and_token_permutation_equivariant() -> None:
    """With 3-D RoPE only relative anchor positions matter and tokens carry no index: shifting every anchor
    leaves the output unchanged; permuting tokens (target, each context frame and anchors) permutes it."""
    cfg = DiTConfig(token_dim=C, num_tokens=6, width=24, depth=2, heads=2, positions="xyz", xyz_max_frequency=20)
    net = randomized(DiT(cfg)).double()
    inputs = dit_inputs(cfg, dtype=torch.float64)
    out = net(**inputs)
    assert out.abs().mean() > 1e-3  # the check below is not vacuous

    shifted = dict(inputs, positions=inputs["positions"] + torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64))
    torch.testing.assert_close(net(**shifted), out)

    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    permuted = dict(inputs, x=inputs["x"][:, perm], context=inputs["context"][:, :, perm],
                    positions=inputs["positions"][:, perm])
    torch.testing.assert_close(net(**permuted), out[:, perm])


def test_index_dit_tells_tokens_apart() -> None:
    """With index RoPE the token order is information: a permutation does not just permute the output."""
    cfg = DiTConfig(token_dim=C, num_tokens=6, width=24, depth=2, heads=2)
    net = randomized(DiT(cfg)).double()
    inputs = dit_inputs(cfg, dtype=torch.float64)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    permuted = dict(inputs, x=inputs["x"][:, perm], context=inputs["context"][:, :, perm])
    assert not torch.allclose(net(**permuted), net(**inputs)[:, perm], atol=1e-6)


@pytest.mark.parametrize("stack_actions", [True, False])
def test_stacked_actions_reach_the_tokens_without_the_action_attention(stack_actions: bool) -> None:
    """With the action cross-attention cut, the output still depends on the actions exactly when they are
    stacked on the tokens."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, depth=2, heads=2, stack_actions=stack_actions)
    net = randomized(DiT(cfg))
    with torch.no_grad():
        for block in net.blocks:
            block.action_attn.proj.weight.zero_()
            block.action_attn.proj.bias.zero_()
    inputs = dit_inputs(cfg)
    change = (net(**dict(inputs, actions=inputs["actions"] + 1)) - net(**inputs)).abs().max().item()
    assert (change > 1e-3) if stack_actions else (change == 0)


def test_gradients_reach_every_parameter_once_the_gates_open() -> None:
    """After two optimiser steps (adaLN-Zero opens the output layer, then the gates) every parameter learns."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, depth=2, heads=2)
    denoiser = Denoiser(DiT(cfg))
    opt = torch.optim.Adam(denoiser.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        context, history, target = toy_batch(8, gen)
        opt.zero_grad()
        edm_loss(denoiser, target, gen, EDMConfig(), context=context, actions=history).backward()
        opt.step()
    dead = [name for name, p in denoiser.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead


@pytest.mark.parametrize("T, A", [(2, 2), (1, 3), (3, 1)])
def test_dynamics_windows_align_frames_and_actions(T: int, A: int) -> None:
    """Window k holds frames t-T+1..t, actions a_{t-A+1..t} and target x_{t+1}, episode-major."""
    B, L = 2, 6
    t_frame = torch.arange(L, dtype=torch.float32)
    frames = (100 * torch.arange(B)[:, None] + t_frame)[:, :, None, None].expand(B, L, M, C)  # value = 100 b + t
    actions = (100 * torch.arange(B)[:, None] + t_frame[:-1] + 0.5)[:, :, None].expand(B, L - 1, D)
    context, history, target = dynamics_windows(frames, actions, T, A)
    K = L - max(T, A)
    assert context.shape == (B * K, T, M, C) and history.shape == (B * K, A, D) and target.shape == (B * K, M, C)
    for b in range(B):
        for k in range(K):
            t = max(T, A) - 1 + k
            row = b * K + k
            assert context[row, :, 0, 0].tolist() == [100 * b + s for s in range(t - T + 1, t + 1)]
            assert history[row, :, 0].tolist() == [100 * b + s + 0.5 for s in range(t - A + 1, t + 1)]
            assert target[row, 0, 0].item() == 100 * b + t + 1


def test_dynamics_windows_reject_episodes_too_short() -> None:
    """An episode with no full window raises instead of returning an empty batch."""
    with pytest.raises(ValueError, match="no window"):
        dynamics_windows(torch.zeros(1, 2, M, C), torch.zeros(1, 1, D), context_frames=2, action_history=2)


def sampler(denoiser: Callable[..., Tensor], edm: EDMConfig, generator: torch.Generator) -> StepFn:
    """The one-step model of a denoiser: sample x_{t+1} given the window and the action history."""

    def step(window: Tensor, history: Tensor) -> Tensor:
        return sample(denoiser, tuple(window[:, -1].shape), edm, generator, context=window, actions=history)

    return step


def true_episode(context: Tensor, past_actions: Tensor, actions: Tensor) -> Tensor:
    """Frames x_{t+1..t+H} of the toy dynamics, stepped exactly: ``[B, H, M, C]``."""
    window, all_actions, A = context, torch.cat([past_actions, actions], dim=1), past_actions.shape[1] + 1
    frames = []
    for h in range(actions.shape[1]):
        frames.append(toy_next(window, all_actions[:, h : h + A]))
        window = torch.cat([window[:, 1:], frames[-1][:, None]], dim=1)
    return torch.stack(frames, dim=1)


@pytest.mark.parametrize("T, A", [(2, 2), (1, 1), (3, 2)])
def test_rollout_with_an_oracle_denoiser_reproduces_the_true_dynamics(T: int, A: int) -> None:
    """With a denoiser that returns the true next frame, the batched rollout equals the true episode:
    context shifting and action alignment are right, and the last Euler step lands on D exactly."""
    B, H = 5, 4
    gen = torch.Generator().manual_seed(0)
    context = torch.randn(B, T, M, C, generator=gen)
    past_actions, actions = torch.randn(B, A - 1, D, generator=gen), torch.randn(B, H, D, generator=gen)

    def oracle(x: Tensor, sigma: Tensor, context: Tensor, actions: Tensor) -> Tensor:
        return toy_next(context, actions)

    frames = autoregressive_rollout(sampler(oracle, EDMConfig(), torch.Generator()), context, actions, past_actions)
    torch.testing.assert_close(frames, true_episode(context, past_actions, actions))


def test_rollout_is_deterministic_for_a_generator_state() -> None:
    """The same generator seed reproduces a rollout through a stochastic (untrained, randomised) model."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, heads=2)
    denoiser = Denoiser(randomized(DiT(cfg))).eval()
    context, history, _ = toy_batch(3, torch.Generator().manual_seed(0))
    actions = torch.rand(3, 4, D)

    def run(seed: int) -> Tensor:
        step = sampler(denoiser, EDMConfig(), torch.Generator().manual_seed(seed))
        return autoregressive_rollout(step, context, actions, history[:, :1])

    torch.testing.assert_close(run(1), run(1), rtol=0, atol=0)
    assert not torch.allclose(run(1), run(2))


def test_rollout_rejects_mismatched_actions() -> None:
    """Future and past actions of different sizes raise a ValueError naming both shapes."""
    with pytest.raises(ValueError, match="past_actions"):
        autoregressive_rollout(lambda window, history: window[:, -1], torch.zeros(2, 2, M, C), torch.zeros(2, 3, D),
                               torch.zeros(2, 1, D + 1))


@pytest.mark.parametrize("stacked", [True, False], ids=["stacked", "cross-attention-only"])
@pytest.mark.slow
def test_tiny_dit_learns_toy_latent_dynamics(stacked: bool) -> None:
    """A tiny DiT trained with the EDM loss predicts the toy dynamics with the 3-step Euler sampler, one step
    and in a 3-step autoregressive rollout, well below the error of copying the last frame, whether the
    context and actions reach the target tokens stacked on them and by cross-attention or by cross-attention
    alone."""
    torch.manual_seed(0)
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=32, depth=2, heads=2, stack_context=stacked,
                    stack_actions=stacked)
    denoiser = Denoiser(DiT(cfg))
    edm = EDMConfig()
    opt = torch.optim.Adam(denoiser.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(400):
        context, history, target = toy_batch(32, gen)
        loss = edm_loss(denoiser, target, gen, edm, context=context, actions=history)
        opt.zero_grad()
        loss.backward()
        opt.step()
    denoiser.eval()

    context, history, target = toy_batch(512, torch.Generator().manual_seed(123))
    pred = sample(denoiser, tuple(target.shape), edm, torch.Generator().manual_seed(5), context=context,
                  actions=history)
    mse, copy_mse = (pred - target).square().mean().item(), (context[:, -1] - target).square().mean().item()
    assert copy_mse > 0.2  # the baseline: the dynamics move the tokens (target variance is about 0.73)
    assert mse < 0.25 * copy_mse

    actions = torch.rand(512, 3, D, generator=torch.Generator().manual_seed(9)) * 2 - 1
    truth = true_episode(context, history[:, 1:], actions)
    rollout = autoregressive_rollout(sampler(denoiser, edm, torch.Generator().manual_seed(6)), context, actions,
                                     history[:, 1:])
    rollout_mse = (rollout - truth).square().mean(dim=(0, 2, 3))  # [H]
    copy_rollout_mse = (context[:, -1:] - truth).square().mean(dim=(0, 2, 3))
    # Errors compound through the momentum term (it doubles a deviation of the last frame), so later horizons
    # get a looser bound; a model that ignored the actions or the context would not beat copying at all.
    assert rollout_mse[0] < 0.25 * copy_rollout_mse[0]
    assert (rollout_mse < 0.6 * copy_rollout_mse).all()


S = 14  # robot-state conditioning dims of the tests below


def state_inputs(cfg: DiTConfig, B: int = 3, seed: int = 0) -> dict[str, Tensor]:
    """:func:`dit_inputs` plus a random ``states [B, S]``."""
    states = torch.randn(B, cfg.state_dim, generator=torch.Generator().manual_seed(seed + 1))
    return {**dit_inputs(cfg, B, seed), "states": states}


def test_state_conditioned_dit_requires_states_of_its_size() -> None:
    """With ``state_dim`` the states are required and must be ``[B, S]``; the errors name them."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, heads=2, state_dim=S)
    net = DiT(cfg)
    with pytest.raises(ValueError, match=rf"states \[B, {S}\] are required when config.state_dim is {S}"):
        net(**dit_inputs(cfg))
    inputs = state_inputs(cfg)
    with pytest.raises(ValueError, match=rf"states must be \[3, {S}\] .*got \[3, {S - 1}\]"):
        net(**dict(inputs, states=inputs["states"][:, 1:]))
    with pytest.raises(ValueError, match=rf"states must be \[3, {S}\] .*got \[2, {S}\]"):
        net(**dict(inputs, states=inputs["states"][:2]))
    out = net(**inputs)
    assert out.shape == (3, M, C) and (out == 0).all()  # adaLN-Zero still makes F exactly 0 at init


def test_dit_without_state_conditioning_refuses_states() -> None:
    """A DiT with ``state_dim`` 0 refuses states instead of ignoring them."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, heads=2)
    with pytest.raises(ValueError, match="states must be None when config.state_dim is 0"):
        DiT(cfg)(**dit_inputs(cfg), states=torch.zeros(3, S))


def test_config_rejects_a_negative_state_dim() -> None:
    """A negative state size is refused."""
    with pytest.raises(ValueError, match="state_dim must be >= 0"):
        DiTConfig(token_dim=C, num_tokens=M, state_dim=-1)


@pytest.mark.parametrize("stack_actions", [True, False])
def test_states_reach_the_tokens_stacked_and_through_the_action_attention(stack_actions: bool) -> None:
    """The output depends on the states through the action cross-attention (the state token) and, when stacked,
    directly on the tokens: with that attention cut it depends on them exactly when they are stacked."""
    cfg = DiTConfig(token_dim=C, num_tokens=M, action_dim=D, width=24, depth=2, heads=2, stack_actions=stack_actions,
                    state_dim=S)
    net = randomized(DiT(cfg))
    inputs = state_inputs(cfg)
    moved = dict(inputs, states=inputs["states"] + 1)
    assert (net(**moved) - net(**inputs)).abs().max().item() > 1e-3
    # each sample is conditioned on its own states: moving the others' leaves the first sample's output
    per_sample = (net(**dict(inputs, states=torch.cat([inputs["states"][:1], moved["states"][1:]]))) - net(**inputs))
    assert per_sample[0].abs().max().item() < 1e-6 and per_sample[1:].abs().max().item() > 1e-3
    with torch.no_grad():
        for block in net.blocks:
            block.action_attn.proj.weight.zero_()
            block.action_attn.proj.bias.zero_()
    change = (net(**moved) - net(**inputs)).abs().max().item()
    assert (change > 1e-3) if stack_actions else (change == 0)


# ---------------------------------------------------------------- tracked points placed relative to the anchors


def test_point_features_are_offsets_and_proximities_from_each_anchor() -> None:
    """Per token and point: (point - anchor) / POINT_SCALE, then exp(-d^2 / 2 r^2) for each radius, points in order."""
    anchors = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]])
    points = torch.tensor([[[0.1, 0.0, 0.0], [1.0, 2.0, 3.0]]])
    features = point_features(anchors, points)
    assert features.shape == (1, 2, 2 * (3 + len(POINT_RADII)))
    d2 = 0.01
    near = torch.tensor([0.1 / POINT_SCALE, 0, 0, *(torch.exp(torch.tensor(-d2 / (2 * r**2))) for r in POINT_RADII)])
    torch.testing.assert_close(features[0, 0, :5], near)
    torch.testing.assert_close(features[0, 1, 5:], torch.tensor([0.0, 0, 0, 1, 1]))  # the point sits on the anchor
    far = torch.tensor([1.0, 2.0, 3.0]) / POINT_SCALE
    torch.testing.assert_close(features[0, 0, 5:8], far)
    assert features[0, 0, 8:].max() < 1e-20  # 3.7 m away: no proximity left


def test_points_need_xyz_positions_and_are_required_exactly_when_configured() -> None:
    """point_inputs need anchor positions; a DiT with them refuses missing or misshapen points, one without
    refuses points."""
    with pytest.raises(ValueError, match="point_inputs need positions 'xyz'"):
        DiTConfig(token_dim=C, num_tokens=M, point_inputs=2)
    with pytest.raises(ValueError, match="point_inputs must be >= 0"):
        DiTConfig(token_dim=C, num_tokens=M, positions="xyz", point_inputs=-1)
    cfg = DiTConfig(token_dim=C, num_tokens=M, width=24, depth=1, heads=2, positions="xyz", point_inputs=2)
    net, inputs = DiT(cfg), dit_inputs(cfg)
    with pytest.raises(ValueError, match=r"points \[B, 2, 3\] are required when config.point_inputs is 2"):
        net(**inputs)
    with pytest.raises(ValueError, match=r"points must be \[3, 2, 3\] .*got \[3, 3, 3\]"):
        net(**inputs, points=torch.zeros(3, 3, 3))
    plain = DiT(DiTConfig(token_dim=C, num_tokens=M, width=24, depth=1, heads=2, positions="xyz"))
    with pytest.raises(ValueError, match="points must be None when config.point_inputs is 0"):
        plain(**inputs, points=torch.zeros(3, 2, 3))


def test_points_place_the_tokens_relative_to_them_and_nothing_else() -> None:
    """The output moves with the points, per sample, but shifting every anchor and point together changes nothing
    (only offsets reach the network); the points reach it without the action attention, stacked on the tokens."""
    cfg = DiTConfig(token_dim=C, num_tokens=6, width=24, depth=2, heads=2, positions="xyz", xyz_max_frequency=20,
                    point_inputs=2)
    net = randomized(DiT(cfg)).double()
    with torch.no_grad():
        for block in net.blocks:
            block.action_attn.proj.weight.zero_()
            block.action_attn.proj.bias.zero_()
    inputs = dit_inputs(cfg, dtype=torch.float64)
    inputs["points"] = torch.rand(3, 2, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    out = net(**inputs)
    shift = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    torch.testing.assert_close(net(**dict(inputs, positions=inputs["positions"] + shift,
                                          points=inputs["points"] + shift)), out)
    moved = inputs["points"].clone()
    moved[1:, 0] += 0.05  # the first point of every sample but the first moves by 5 cm
    change = net(**dict(inputs, points=moved)) - out
    assert change[0].abs().max() < 1e-12 and change[1:].abs().max() > 1e-3
