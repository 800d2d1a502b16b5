"""Tests for gwm_gym.models.transition: the state transition's statistics, shapes, rollouts and learning."""

from __future__ import annotations

import re
from functools import partial

import pytest
import torch
from torch import Tensor, nn

from gwm_gym.capture.metaworld import (
    CURRENT,
    GOAL,
    GRIPPER,
    HAND,
    METAWORLD_STATE,
    OBJECT1_POS,
    OBJECT1_QUAT,
    OBS_DIM,
    PREVIOUS,
)
from gwm_gym.models.transition import LOSS_SCALE_MIN, StateTransition, TransitionConfig

A, D = 2, 4  # action history, action size
STATE_HALVES = slice(CURRENT.start, PREVIOUS.stop)
"""the current and previous halves of MetaWorld's observation, which its transition advances"""
HAND_SCALE = 0.02
"""metres the hand moves per unit of action in the synthetic system"""


def random_obs(n: int, gen: torch.Generator, dtype: torch.dtype = torch.float32) -> Tensor:
    """``[n, 39]`` plausible MetaWorld observations: hand, gripper, one object on the table, goal; the previous
    half equal to the current one (as after a reset), the second object absent (zeros)."""
    obs = torch.zeros(n, OBS_DIM, dtype=dtype)
    obs[:, HAND] = torch.tensor([0.0, 0.6, 0.2], dtype=dtype) + 0.1 * torch.randn(n, 3, generator=gen, dtype=dtype)
    obs[:, GRIPPER] = torch.rand(n, generator=gen, dtype=dtype)
    obs[:, OBJECT1_POS] = torch.tensor([0.0, 0.7, 0.02], dtype=dtype) + 0.05 * torch.randn(
        n, 3, generator=gen, dtype=dtype) * torch.tensor([1.0, 1.0, 0.0], dtype=dtype)
    obs[:, OBJECT1_QUAT] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype)
    obs[:, PREVIOUS] = obs[:, CURRENT]
    obs[:, GOAL] = torch.tensor([0.1, 0.8, 0.1], dtype=dtype) + 0.05 * torch.randn(n, 3, generator=gen, dtype=dtype)
    return obs


def true_step(obs: Tensor, history: Tensor) -> Tensor:
    """The synthetic system: the hand moves by HAND_SCALE times the last action's first 3 dims, the gripper
    halfway towards the opening its 4th dim commands, the object stays; the previous half is the midpoint
    (the state one simulator step of two before the frame); the goal is carried."""
    action = history[:, -1]
    current = obs[:, CURRENT].clone()
    current[:, HAND] += HAND_SCALE * action[:, :3]
    current[:, GRIPPER] = 0.5 * current[:, GRIPPER] + 0.25 * (action[:, 3] + 1)
    previous = 0.5 * (obs[:, CURRENT] + current)
    return torch.cat([current, previous, obs[:, GOAL]], dim=1)


def episodes(n: int, K: int, gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """``n`` open-loop stretches of the system: start ``obs [n, 39]``, histories ``[n, K, A, D]`` (step k's
    actions, shifted by one per step) and the true observations ``[n, K, 39]``."""
    obs = random_obs(n, gen)
    actions = torch.rand(n, K + A - 1, D, generator=gen) * 2 - 1
    histories = actions.unfold(1, A, 1).transpose(-1, -2)  # [n, K, A, D]
    truth, current = [], obs
    for k in range(K):
        current = true_step(current, histories[:, k])
        truth.append(current)
    return obs, histories, torch.stack(truth, dim=1)


def transition(**options: object) -> StateTransition:
    """A transition over MetaWorld's layout with the test's action sizes and, unless ``options`` say otherwise, the
    velocity input."""
    config = TransitionConfig(**{"action_dim": D, "action_history": A, "velocity_input": True, **options})
    return StateTransition(config, METAWORLD_STATE)


def small(width: int = 64, depth: int = 2) -> StateTransition:
    return transition(width=width, depth=depth)


def randomized_last_layer(model: StateTransition, std: float = 0.1) -> StateTransition:
    """The model with its zero-initialised output layer perturbed, so that it predicts more than the mean change."""
    gen = torch.Generator().manual_seed(7)
    last: nn.Linear = model.net[-1]
    with torch.no_grad():
        last.weight.copy_(std * torch.randn(last.weight.shape, generator=gen))
        last.bias.copy_(std * torch.randn(last.bias.shape, generator=gen))
    return model


def trained(model: StateTransition, draw, steps: int) -> StateTransition:
    """The model after ``steps`` AdamW steps (lr 3e-3) of ``rollout_loss`` on the batches ``draw()`` gives."""
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(steps):
        loss = model.rollout_loss(*draw())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def fitted(model: StateTransition, seed: int = 0) -> StateTransition:
    """The model with statistics fitted to one-step transitions of the synthetic system."""
    obs, histories, truth = episodes(256, 1, torch.Generator().manual_seed(seed))
    return model.fit(obs, truth[:, 0])


@pytest.mark.parametrize("kwargs", [{"action_dim": 0}, {"action_history": 0}, {"width": 0}, {"depth": 0},
                                    {"ensemble": 0}])
def test_config_rejects_sizes_below_one(kwargs: dict) -> None:
    """Each size of the config must be at least 1."""
    with pytest.raises(ValueError, match=">= 1"):
        TransitionConfig(**{"action_dim": D, "velocity_input": True, **kwargs})


def test_fit_sets_the_statistics_of_both_halves_and_of_the_change() -> None:
    """``fit`` stores the mean and (floored) std of the observations' two halves and of the change from the
    current state to the next halves, in the module's dtype, and returns the module."""
    gen = torch.Generator().manual_seed(0)
    obs, histories, truth = episodes(500, 1, gen)
    obs, nxt = obs.double(), truth[:, 0].double()  # float64 data into a float32 module
    model = small()
    assert model.fit(obs, nxt, min_std=1e-3) is model
    halves = obs[:, :36]
    change = nxt[:, :36] - torch.cat([obs[:, CURRENT], obs[:, CURRENT]], dim=1)
    assert model.mean.dtype == model.std.dtype == torch.float32
    torch.testing.assert_close(model.mean, halves.mean(0).float())
    torch.testing.assert_close(model.std, halves.std(0).clamp_min(1e-3).float())
    torch.testing.assert_close(model.delta_mean, change.mean(0).float())
    torch.testing.assert_close(model.delta_std, change.std(0).clamp_min(1e-3).float())
    torch.testing.assert_close(model.low, torch.minimum(halves.amin(0), nxt[:, :36].amin(0)).float())
    torch.testing.assert_close(model.high, torch.maximum(halves.amax(0), nxt[:, :36].amax(0)).float())
    # the fixed quaternion and the missing second object have no spread: their std is the floor, not 0
    assert (model.std[7:18] == 1e-3).all() and (model.delta_std[4:18] == 1e-3).all()
    assert (model.std[HAND] > 0.05).all() and (model.delta_std[HAND] > 0.5 * HAND_SCALE).all()


@pytest.mark.parametrize(
    ("obs_shape", "next_shape"),
    [((8, 39), (8, 38)), ((8, 38), (8, 38)), ((1, 39), (1, 39)), ((2, 8, 39), (2, 8, 39)), ((8, 39), (7, 39))],
)
def test_fit_refuses_bad_shapes_naming_them(obs_shape: tuple[int, ...], next_shape: tuple[int, ...]) -> None:
    """Transitions not shaped ``[N >= 2, 39]`` alike are refused with both shapes in the message."""
    model = small()
    message = f"need obs and next_obs [N >= 2, 39], got {list(obs_shape)} and {list(next_shape)}"
    with pytest.raises(ValueError, match=re.escape(message)):
        model.fit(torch.zeros(obs_shape), torch.zeros(next_shape))
    assert (model.mean == 0).all() and (model.std == 1).all()  # nothing was set


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_fit_refuses_nonfinite_transitions(value: float) -> None:
    """A NaN or inf in either tensor is refused and leaves the statistics untouched."""
    obs, histories, truth = episodes(16, 1, torch.Generator().manual_seed(0))
    nxt = truth[:, 0].clone()
    nxt[3, 5] = value
    model = small()
    with pytest.raises(ValueError, match="NaN or inf"):
        model.fit(obs, nxt)
    with pytest.raises(ValueError, match="NaN or inf"):
        model.fit(nxt, obs)
    assert (model.delta_mean == 0).all() and (model.delta_std == 1).all()


def test_forward_shape_goal_and_dtype() -> None:
    """``forward`` returns ``[B, 39]`` in the input's dtype, with the goal copied bit for bit; float64 and float32
    inputs give the same prediction up to float32 precision."""
    model = randomized_last_layer(fitted(small()))
    gen = torch.Generator().manual_seed(1)
    obs = random_obs(5, gen, dtype=torch.float64)
    history = torch.rand(5, A, D, generator=gen, dtype=torch.float64) * 2 - 1
    out = model(obs, history)
    assert out.shape == (5, OBS_DIM) and out.dtype == torch.float64
    assert torch.equal(out[:, GOAL], obs[:, GOAL])
    out32 = model(obs.float(), history.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out.float(), out32)
    assert not torch.allclose(out[:, HAND], obs[:, HAND], atol=1e-4)  # the state moved (not a vacuous copy)


@pytest.mark.parametrize(
    ("obs_shape", "history_shape"),
    [((3, 38), (3, A, D)), ((3, 39, 1), (3, A, D)), ((3, 39), (3, A + 1, D)), ((3, 39), (3, A, D - 1)),
     ((3, 39), (2, A, D))],
)
def test_forward_refuses_wrong_shapes_naming_them(obs_shape: tuple[int, ...], history_shape: tuple[int, ...]) -> None:
    """Observations or action histories that do not fit the config are refused, naming both and their shapes."""
    model = small()
    message = f"need obs [B, 39] and history [B, A={A}, D={D}], got {list(obs_shape)} and {list(history_shape)}"
    with pytest.raises(ValueError, match=re.escape(message)):
        model(torch.zeros(obs_shape), torch.zeros(history_shape))


def test_fresh_model_predicts_the_mean_change() -> None:
    """With its zero-initialised output layer a fitted model predicts current state + mean change for both
    halves, whatever the actions."""
    model = fitted(small())
    gen = torch.Generator().manual_seed(2)
    obs = random_obs(6, gen)
    history = torch.rand(6, A, D, generator=gen) * 2 - 1
    out = model(obs, history)
    expected = torch.cat([obs[:, CURRENT], obs[:, CURRENT]], dim=1) + model.delta_mean
    torch.testing.assert_close(out[:, STATE_HALVES], expected)
    torch.testing.assert_close(model(obs, -history), out)
    assert model.delta_mean[HAND].abs().max() < 0.01  # centred actions: the hand moves little on average
    assert model.delta_mean[GRIPPER].abs() > 0  # but the statistics are really used


def test_rollout_equals_stepping_forward_by_hand() -> None:
    """``rollout`` feeds each prediction back as the next step's observation with step k's history."""
    model = randomized_last_layer(fitted(small()))
    obs, histories, _ = episodes(4, 5, torch.Generator().manual_seed(3))
    out = model.rollout(obs, histories)
    assert out.shape == (4, 5, OBS_DIM)
    current = obs
    for k in range(5):
        current = model(current, histories[:, k])
        torch.testing.assert_close(out[:, k], current, rtol=0, atol=0)
    assert not torch.allclose(out[:, 0], out[:, -1])


def test_rollout_loss_is_the_scaled_error_of_both_halves() -> None:
    """The loss divides each dim's error by its data std floored at LOSS_SCALE_MIN and ignores the goal."""
    model = randomized_last_layer(fitted(small()))
    obs, histories, truth = episodes(8, 3, torch.Generator().manual_seed(4))
    scale = model.std.clamp_min(LOSS_SCALE_MIN)
    assert (scale[7:18] == LOSS_SCALE_MIN).all()  # the fixed dims are floored, not divided by 1e-3
    expected = ((model.rollout(obs, histories)[..., :36] - truth[..., :36]) / scale).square().mean()
    torch.testing.assert_close(model.rollout_loss(obs, histories, truth), expected)
    wrong_goal = truth.clone()
    wrong_goal[..., GOAL] += 1.0
    torch.testing.assert_close(model.rollout_loss(obs, histories, wrong_goal), expected)


def test_training_through_rollouts_learns_the_open_loop_dynamics() -> None:
    """Trained with ``rollout_loss`` over 4-step rollouts, the transition predicts 6 steps open loop far better
    than assuming the state stays where it is, at every step, for the hand, the gripper and the previous half."""
    torch.manual_seed(0)
    model = trained(fitted(small(width=64, depth=2)), partial(episodes, 64, 4, torch.Generator().manual_seed(10)), 300)

    obs, histories, truth = episodes(512, 6, torch.Generator().manual_seed(99))
    with torch.no_grad():
        pred = model.rollout(obs, histories)
    still = torch.cat([obs[:, CURRENT], obs[:, CURRENT], obs[:, GOAL]], dim=1)[:, None].expand_as(truth)
    for dims in (HAND, slice(GRIPPER, GRIPPER + 1), PREVIOUS):
        mse = (pred[..., dims] - truth[..., dims]).square().flatten(2).mean(dim=(0, 2))  # [K]
        baseline = (still[..., dims] - truth[..., dims]).square().flatten(2).mean(dim=(0, 2))
        assert (baseline > 1e-5).all()  # the system really moves
        assert (mse < 0.05 * baseline).all(), (dims, mse, baseline)
    hand_cm = (pred[..., HAND] - truth[..., HAND]).norm(dim=-1).mean() * 100
    assert hand_cm < 0.5  # staying put is 3.4 cm off on average over the 6 steps
    assert torch.equal(pred[..., GOAL], truth[..., GOAL])


def test_predictions_stay_within_the_range_of_the_training_observations() -> None:
    """However hard the actions push, both predicted halves stay within the fitted ``[low, high]`` (the real hand
    stops at MetaWorld's mocap bounds), while an unfitted model is unbounded."""
    model = randomized_last_layer(fitted(small()))
    gen = torch.Generator().manual_seed(7)
    obs = random_obs(8, gen)
    push = torch.ones(8, A, D)
    current = obs
    for _ in range(200):  # far more steps than any training window, all pushing the same way
        current = model(current, push)
    halves = current[:, STATE_HALVES].float()
    assert ((halves >= model.low) & (halves <= model.high)).all()
    assert torch.isinf(small().low).all() and torch.isinf(small().high).all()


def lagged_step(obs: Tensor, history: Tensor) -> Tensor:
    """A system with momentum: the hand moves by its motion within the last step (current minus previous half)
    times 1.6, plus HAND_SCALE times the last action; the previous half is the midpoint; all else stays."""
    current = obs[:, CURRENT].clone()
    motion = 1.6 * (obs[:, HAND] - obs[:, STATE_HALVES][:, 18:21]) + HAND_SCALE * history[:, -1, :3]
    current[:, HAND] += motion
    previous = obs[:, CURRENT].clone()
    previous[:, HAND] += 0.5 * motion
    return torch.cat([current, previous, obs[:, GOAL]], dim=1)


def lagged_transitions(n: int, gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """``n`` one-step transitions of :func:`lagged_step` from states already in motion."""
    obs = random_obs(n, gen)
    obs[:, 18:21] = obs[:, HAND] - 0.005 * torch.randn(n, 3, generator=gen)  # the previous half's hand
    history = torch.rand(n, A, D, generator=gen) * 2 - 1
    return obs, history, lagged_step(obs, history)


@pytest.mark.parametrize("velocity_input", [True, False])
def test_velocity_input_is_the_motion_within_the_step(velocity_input: bool) -> None:
    """The first layer sees the normalised halves, with ``velocity_input`` also the current minus the previous
    half divided by the previous half's change spread, then the actions."""
    model = fitted(small())
    model.config = TransitionConfig(action_dim=D, action_history=A, width=64, depth=2, velocity_input=velocity_input)
    model.net[0] = nn.Linear(36 + (18 if velocity_input else 0) + A * D, 64)
    seen = []
    model.net[0].register_forward_hook(lambda module, inputs, output: seen.append(inputs[0]))
    obs, history, _ = lagged_transitions(5, torch.Generator().manual_seed(2))
    model(obs, history)
    parts = [(obs[:, STATE_HALVES] - model.mean) / model.std]
    if velocity_input:
        parts.append((obs[:, CURRENT] - obs[:, PREVIOUS]) / model.delta_std[18:].clamp_min(1e-3))
    torch.testing.assert_close(seen[0], torch.cat([*parts, history.flatten(1)], dim=1))


def test_velocity_input_learns_momentum_that_the_halves_alone_do_not() -> None:
    """On a system whose next move carries the motion within the last step, the same budget of training leaves
    the transition with the velocity input at under a fifth of the one-step hand error of one fed the halves alone."""
    errors = {}
    for velocity_input in (True, False):
        torch.manual_seed(0)
        model = transition(width=64, depth=2, velocity_input=velocity_input)
        obs, _, truth = lagged_transitions(512, torch.Generator().manual_seed(1))
        model.fit(obs, truth)
        opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
        gen = torch.Generator().manual_seed(10)
        for _ in range(300):
            obs, history, truth = lagged_transitions(64, gen)
            loss = model.rollout_loss(obs, history[:, None], truth[:, None])
            opt.zero_grad()
            loss.backward()
            opt.step()
        obs, history, truth = lagged_transitions(512, torch.Generator().manual_seed(99))
        with torch.no_grad():
            errors[velocity_input] = (model(obs, history)[:, HAND] - truth[:, HAND]).norm(dim=1).mean().item()
    assert errors[True] < 0.2 * errors[False], errors


def pushing_episodes(n: int, K: int, gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`episodes` of a system whose object moves with the hand in x and y only in the steps whose action's
    4th dim exceeds 0.5 (a push, a quarter of the steps), and stays exactly where it is in all others."""
    obs = random_obs(n, gen)
    actions = torch.rand(n, K + A - 1, D, generator=gen) * 2 - 1
    histories = actions.unfold(1, A, 1).transpose(-1, -2)
    truth, current = [], obs
    for k in range(K):
        action = histories[:, k, -1]
        following = true_step(current, histories[:, k])
        push = (action[:, 3:] > 0.5) * HAND_SCALE * action[:, :3] * torch.tensor([1.0, 1.0, 0.0])
        following[:, OBJECT1_POS] = current[:, OBJECT1_POS] + push
        following[:, PREVIOUS] = 0.5 * (current[:, CURRENT] + following[:, CURRENT])
        current = following
        truth.append(current)
    return obs, histories, torch.stack(truth, dim=1)


def test_change_scale_divides_each_error_by_the_spread_of_its_change() -> None:
    """loss_scale="change": the rollout loss is the error in units of each dim's one-step change spread."""
    model = transition(width=64, depth=2, loss_scale="change")
    model = randomized_last_layer(fitted(model))
    obs, histories, truth = episodes(8, 3, torch.Generator().manual_seed(4))
    expected = ((model.rollout(obs, histories)[..., :36] - truth[..., :36]) / model.delta_std).square().mean()
    torch.testing.assert_close(model.rollout_loss(obs, histories, truth), expected)
    with pytest.raises(ValueError, match=r"loss_scale must be one of \('state', 'change'\), got 'value'"):
        TransitionConfig(action_dim=D, velocity_input=True, loss_scale="value")


@pytest.mark.slow
def test_still_gate_keeps_an_untouched_object_still() -> None:
    """Trained alike on a system whose object moves only when pushed, the transition with a still gate moves the
    object far less in the steps nothing pushes it than the one without, and follows the pushes as well."""
    results = {}
    for gate in (False, True):
        torch.manual_seed(0)
        model = transition(width=64, depth=2, still_gate=gate, loss_scale="change")
        obs, histories, truth = pushing_episodes(512, 1, torch.Generator().manual_seed(0))
        model.fit(obs, truth[:, 0])
        trained(model, partial(pushing_episodes, 64, 3, torch.Generator().manual_seed(10)), 600)
        obs, histories, truth = pushing_episodes(2000, 1, torch.Generator().manual_seed(99))
        with torch.no_grad():
            moved = (model(obs, histories[:, 0]) - obs)[:, OBJECT1_POS].norm(dim=1)
            error = (model(obs, histories[:, 0]) - truth[:, 0])[:, OBJECT1_POS].norm(dim=1)
        pushed = histories[:, 0, -1, 3] > 0.5
        results[gate] = (moved[~pushed].mean().item(), error[pushed].mean().item())
    (drift, push_error), (gated_drift, gated_push_error) = results[False], results[True]
    assert gated_drift < 0.7 * drift, results  # 0.53 here
    assert gated_push_error < push_error, results


def test_an_ensemble_steps_by_its_members_mean_and_trains_each_through_its_own_rollouts() -> None:
    """Three members: the step is the mean of the members' unclamped changes, the loss the mean of each member's
    own rollout loss, the disagreement the largest per-dim std of their changes; one member reports zeros."""
    torch.manual_seed(0)
    model = fitted(transition(width=32, depth=2, ensemble=3))
    assert sum(p.numel() for p in model.parameters()) == 3 * sum(p.numel() for p in small(32).parameters())
    obs, histories, truth = episodes(16, 3, torch.Generator().manual_seed(1))
    model.low.fill_(-torch.inf)
    model.high.fill_(torch.inf)
    members = [model._step(obs, histories[:, 0], None, member=e)[0] for e in range(3)]
    torch.testing.assert_close(model(obs, histories[:, 0]), torch.stack(members).mean(0))
    changes = torch.stack([m[:, :36] - obs[:, :18].repeat(1, 2) for m in members])
    torch.testing.assert_close(model.disagreement(obs, histories[:, 0]), changes.std(0).amax(1))
    per_member = []
    for e in range(3):
        scale = model.std.clamp_min(LOSS_SCALE_MIN)
        predicted = model._rollout(obs, histories, None, member=e)[0]
        per_member.append(((predicted[..., :36] - truth[..., :36]) / scale).square().mean())
    torch.testing.assert_close(model.rollout_loss(obs, histories, truth), torch.stack(per_member).mean())
    assert torch.equal(small().disagreement(obs, histories[:, 0]), torch.zeros(16))


@pytest.mark.slow
def test_trained_members_agree_on_the_data_and_disagree_off_it() -> None:
    """Trained on the synthetic system with actions in [-1, 1], five members agree closely there, and disagree
    many times more under actions far outside it (where a policy exploiting the model would go)."""
    torch.manual_seed(0)
    model = fitted(transition(width=64, depth=2, ensemble=5))
    trained(model, partial(episodes, 64, 2, torch.Generator().manual_seed(10)), 200)
    obs, histories, _ = episodes(256, 1, torch.Generator().manual_seed(99))
    with torch.no_grad():
        seen = model.disagreement(obs, histories[:, 0])
        unseen = model.disagreement(obs, 4 * histories[:, 0].sign())
    assert unseen.median() > 10 * seen.median(), (unseen.median(), seen.median())  # 22-39x over 3 seeds
