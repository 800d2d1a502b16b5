"""Tests for the task-family seam as the generic code sees it: a family registered here (not built in) gives its
workspace, state layout and action size to the reconstruction, the training config and the model's heads, and no
generic config holds a built-in family's value as a silent default."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch

from gwm_gym.camera import Camera
from gwm_gym.capture import CaptureConfig, Frame, StateLayout, families, get_family, register_family
from gwm_gym.capture import protocol as registry
from gwm_gym.data import ProtocolConfig
from gwm_gym.envs.observations import FramePipeline
from gwm_gym.models.dit import DiTConfig
from gwm_gym.models.reward import RewardHead, RewardHeadConfig
from gwm_gym.models.state import StateHeadConfig, position_errors
from gwm_gym.models.transition import StateTransition, TransitionConfig
from gwm_gym.models.vae import GaussianVAEConfig
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig, Workspace
from gwm_gym.training.config import TrainConfig, world_model_config

REACH, PUSH = "toy-reach-v0", "toy-push-v0"
TOY_BOX = ((-0.2, -0.1, 0.0), (0.2, 0.1, 0.5))
"""the toy family's workspace, metres: a small box that MetaWorld's and Fetch's do not equal"""
# hand xyz, gripper, object xyz | goal xyz: no previous part, so its transition takes no velocity input
TOY_PUSH = StateLayout(dim=10, current=slice(0, 7), goal=slice(7, 10), hand=slice(0, 3), gripper=slice(3, 4),
                       object=slice(4, 7), condition=tuple(range(7)))
TOY_REACH = StateLayout(dim=7, current=slice(0, 4), goal=slice(4, 7), hand=slice(0, 3), gripper=slice(3, 4),
                        object=None, condition=(0, 1, 2, 3))


@dataclass(frozen=True)
class ToyFamily:
    """A third family as a user would add one: its own tasks, cameras, 3-dim actions, workspace and layouts. The
    generic code under test never makes its envs."""

    name: str = "Toy"
    default_task: str = REACH
    cameras: tuple[str, ...] = ("front", "side")
    action_repeat: int = 1
    max_episode_steps: int = 20
    action_dim: int = 3
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = TOY_BOX

    def tasks(self) -> tuple[str, ...]:
        return PUSH, REACH

    def state_layout(self, task: str) -> StateLayout:
        return TOY_PUSH if task == PUSH else TOY_REACH

    def make(self, config: CaptureConfig, render_mode: str | None = None) -> Any:
        raise NotImplementedError("the toy family has no simulator")

    def expert(self, task: str) -> Callable[[np.ndarray], np.ndarray]:
        raise ValueError(f"the toy family has no scripted expert for {task!r}")

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> Any:
        raise NotImplementedError("the toy family has no simulator")

    def hand_target(self, task: str, action_repeat: int) -> None:
        return None

    def target_of(self, arrays: dict[str, np.ndarray]) -> None:
        return None


@pytest.fixture
def toy() -> Iterator[ToyFamily]:
    family = ToyFamily()
    register_family(family)
    try:
        yield family
    finally:
        registry._FAMILIES.pop(family.name)


def plane_frame(views: int = 1) -> Frame:
    """``views`` copies of a 16 x 12 view of the plane y = 0 from 1 m in front, whose points reach past the toy box
    on every side and lie partly in MetaWorld's."""
    camera = Camera.cat([Camera.look_at([0.0, -1.0, 0.25], [0.0, 0.0, 0.25], 60.0, 16, 12)] * views)
    rgb = np.random.default_rng(0).integers(0, 256, (views, 12, 16, 3), dtype=np.uint8)
    return Frame(rgb, np.ones((views, 12, 16), np.float32), camera)


def tiny_train_config(task: str) -> TrainConfig:
    vae = GaussianVAEConfig(num_tokens=8, gaussians_per_token=4, latent_dim=4, width=32, heads=2, encoder_layers=1,
                            decoder_layers=1)
    return TrainConfig(task=task, vae=vae, dit_width=24, dit_depth=1, dit_heads=2)


def test_the_reconstruction_crops_to_the_family_workspace(toy: ToyFamily) -> None:
    """A workspace left to the family becomes the toy's box wherever the task is known (a given bound is kept), and
    the reconstructor keeps exactly the points inside it, which MetaWorld's larger box would not."""
    box = Workspace(*TOY_BOX)
    assert Workspace.of_task(PUSH) == Workspace().for_task(REACH) == ReconstructConfig().for_task(PUSH).workspace == box
    assert Workspace(low=(-0.1, -0.1, 0.1)).for_task(PUSH) == Workspace((-0.1, -0.1, 0.1), TOY_BOX[1])
    assert TrainConfig(task=PUSH).scenes.reconstruct.workspace == box
    frame = plane_frame()
    scene = PixelAlignedReconstructor(ReconstructConfig().for_task(PUSH))(frame.rgb, frame.depth, frame.camera)
    assert box.contains(scene.foreground.means[0]).all() and not box.contains(scene.backdrop.means[0]).any()
    metaworld = Workspace.of_task(get_family("MetaWorld").default_task)
    assert scene.foreground.num_splats > 0 and metaworld.contains(scene.backdrop.means[0]).any()


def test_the_model_takes_the_family_layout_and_action_size(toy: ToyFamily) -> None:
    """The training config builds a model of the toy task whose state head, state transition and reward head are
    sized by the toy's layout and 3-dim actions (no velocity input: the layout has no previous part), whose scenes
    use the toy's workspace, and whose networks step and score toy states."""
    config = tiny_train_config(PUSH)
    model_config = world_model_config(config, ProtocolConfig(width=16, height=12).resolved(PUSH))
    assert model_config.layout == TOY_PUSH and model_config.scenes.reconstruct.workspace == Workspace(*TOY_BOX)
    assert model_config.dit.action_dim == model_config.transition.action_dim == model_config.reward.action_dim == 3
    assert (model_config.state.state_dim, model_config.reward.state_dim) == (7, 10)
    assert not model_config.transition.velocity_input
    frame = plane_frame(views=2)
    torch.manual_seed(0)
    model = GaussianWorldModel(model_config, frame.camera, torch.rand(2, 12, 16, 3))
    assert model.layout is model.transition.layout is model.reward_head.layout is TOY_PUSH

    generator = torch.Generator().manual_seed(0)
    obs = torch.rand(32, 10, generator=generator)
    model.transition.fit(obs, obs + 0.01 * torch.randn(32, 10, generator=generator))
    history = torch.rand(4, model_config.dit.action_history, 3, generator=generator) * 2 - 1
    nxt = model.transition(obs[:4], history)
    assert nxt.shape == (4, 10) and torch.equal(nxt[:, TOY_PUSH.goal], obs[:4, TOY_PUSH.goal])
    hand, obj = position_errors(nxt, obs[:4], model.layout)
    assert hand.shape == obj.shape == (4,) and (obj > 0).all()
    out = model.reward_head(None, history[:, None, -1].expand(4, 5, 3), None, None,
                            observation=obs[:24].reshape(4, 6, 10))
    assert out.reward.shape == out.success_logit.shape == (4, 5)

    foreground = FramePipeline(model).foreground(frame)
    assert foreground.num_splats == config.scenes.num_gaussians
    assert Workspace(*TOY_BOX).contains(foreground.means[0]).all()


def test_a_layout_without_previous_part_or_objects_is_served(toy: ToyFamily) -> None:
    """The reach layout (no object, no previous part) gives a transition over its 4 current dims, a reward head over
    its one relation (hand to goal) and zero object errors."""
    layout = toy.state_layout(REACH)
    transition = StateTransition(TransitionConfig(action_dim=3, width=16, depth=1, velocity_input=False), layout)
    assert transition.advanced.tolist() == [0, 1, 2, 3]
    head = RewardHead(RewardHeadConfig(token_dim=4, action_dim=3, width=8, state_dim=7, latent_input=False), layout)
    assert head.observation_mlp[0].in_features == 7 + 4  # one offset and its length
    _, obj = position_errors(torch.rand(2, 7), torch.rand(2, 7), layout)
    assert torch.equal(obj, torch.zeros(2))
    with pytest.raises(ValueError, match="velocity_input needs a state layout with a previous part"):
        StateTransition(TransitionConfig(action_dim=3, velocity_input=True), layout)


def test_generic_configs_leave_the_family_values_to_the_caller() -> None:
    """The state head's size, the transition's and reward head's action size and velocity input, and the layout of
    each network must be given; a workspace left unset stays unset until a task fills it; the one documented default
    that remains, the DiT's action size, is the first built-in family's."""
    with pytest.raises(TypeError, match="state_dim"):
        StateHeadConfig(token_dim=4)
    with pytest.raises(TypeError, match="action_dim"):
        TransitionConfig(velocity_input=True)
    with pytest.raises(TypeError, match="velocity_input"):
        TransitionConfig(action_dim=4)
    with pytest.raises(TypeError, match="action_dim"):
        RewardHeadConfig(token_dim=4)
    with pytest.raises(TypeError, match="layout"):
        StateTransition(TransitionConfig(action_dim=4, velocity_input=False))
    with pytest.raises(TypeError, match="layout"):
        RewardHead(RewardHeadConfig(token_dim=4, action_dim=4))
    assert not ReconstructConfig().workspace.resolved
    assert DiTConfig(token_dim=4, num_tokens=8).action_dim == families()[0].action_dim


@pytest.mark.parametrize("name", ["MetaWorld", "Fetch"])
def test_a_builtin_family_action_size_is_its_tasks(name: str) -> None:
    """Each built-in family's ``action_dim`` is the size of its real tasks' actions."""
    family = get_family(name)
    env = family.make(CaptureConfig(task=family.default_task))
    try:
        assert env.action_space.shape == (family.action_dim,)
    finally:
        env.close()
