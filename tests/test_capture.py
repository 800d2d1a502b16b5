"""Tests for gwm_gym.capture: the MetaWorld protocol, RGB-D capture geometry, and exact state restore."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from gwm_gym.capture import CaptureConfig, MetaWorldTask, Pose, SimState, family_of, list_tasks
from gwm_gym.capture.metaworld import (
    CURRENT,
    GOAL,
    GRIPPER,
    HAND,
    METAWORLD_PRIVATE,
    METAWORLD_STATE,
    METAWORLD_TESTED,
    OBJECT1_POS,
    OBJECT1_QUAT,
    OBJECT2_POS,
    OBJECT2_QUAT,
    OBS_DIM,
    PREVIOUS,
    STATE_DIM,
)


@pytest.fixture(scope="module")
def reach() -> MetaWorldTask:
    env = MetaWorldTask(CaptureConfig(task="reach-v3", max_episode_steps=40), render_mode="rgb_array")
    yield env
    env.close()


def test_state_layout_names_metaworld_observation() -> None:
    """The named parts tile the 18 state dims in MetaWorld's order, and the family's layout puts the current state,
    the previous frame's and the goal at CURRENT, PREVIOUS and GOAL of the 39 dims."""
    parts = [HAND, slice(GRIPPER, GRIPPER + 1), OBJECT1_POS, OBJECT1_QUAT, OBJECT2_POS, OBJECT2_QUAT]
    assert [i for part in parts for i in range(STATE_DIM)[part]] == list(range(STATE_DIM))
    assert family_of("push-v3").state_layout("push-v3") is METAWORLD_STATE
    current, previous, goal = torch.rand(2, 5, 18), torch.rand(2, 5, 18), torch.rand(2, 5, 3)
    obs = METAWORLD_STATE.assemble(current, previous, goal)
    assert obs.shape == (2, 5, OBS_DIM)
    assert torch.equal(obs[..., CURRENT], current) and torch.equal(obs[..., PREVIOUS], previous)
    assert torch.equal(obs[..., GOAL], goal)
    message = r"need current \[\.\.\., 18\].*39 dims, got \[\[2, 5, 18\], \[2, 5, 18\], \[2, 3\]\]"
    with pytest.raises(ValueError, match=message):
        METAWORLD_STATE.assemble(current, previous, goal[:, 0])


def test_list_tasks_is_mt1() -> None:
    """Every one of MetaWorld's 50 v3 tasks is available by name."""
    tasks = list_tasks()
    assert len(tasks) == 50
    assert {"reach-v3", "push-v3", "button-press-topdown-v3", "pick-place-v3"} <= set(tasks)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "reach-v2"}, "unknown task 'reach-v2'; available: assembly-v3"),
        ({"cameras": ()}, "cameras is empty"),
        ({"cameras": ("corner", "corner")}, "duplicates"),
        ({"width": 0}, "width and height"),
        ({"action_repeat": 0}, "action_repeat"),
    ],
)
def test_capture_config_errors(kwargs: dict, message: str) -> None:
    """Bad protocol settings are refused with a message naming the setting."""
    with pytest.raises(ValueError, match=message):
        CaptureConfig(**kwargs)


def test_unknown_camera_lists_cameras() -> None:
    """A camera the model lacks is refused at construction, naming the ones it has."""
    with pytest.raises(ValueError, match=r"unknown camera 'nope'; available cameras: \['topview', 'corner'"):
        MetaWorldTask(CaptureConfig(cameras=("corner", "nope")))


def test_passes_gymnasium_env_checker(reach: MetaWorldTask) -> None:
    """Spaces, seeding and the step API satisfy Gymnasium's checker (MetaWorld's own stale space does not)."""
    check_env(reach, skip_render_check=True)


def test_reset_observation_and_fresh_layouts(reach: MetaWorldTask) -> None:
    """The 39-dim observation carries the goal; each seed draws its own layout and the same seed repeats it."""
    layouts = []
    for seed in range(6):
        obs, info = reach.reset(seed=seed)
        assert obs.shape == (39,) and obs.dtype == np.float64 and reach.observation_space.contains(obs)
        np.testing.assert_array_equal(info["state"], obs)
        np.testing.assert_allclose(obs[36:], reach.layout[3:], atol=1e-12)  # reach's goal is layout[3:]
        layouts.append(reach.layout)
    assert len({tuple(np.round(v, 9)) for v in layouts}) == 6
    reach.reset(seed=3)
    np.testing.assert_array_equal(reach.layout, layouts[3])


def test_step_reward_success_truncation_and_errors() -> None:
    """Steps sum rewards over the repeat, truncate at the protocol horizon and refuse bad actions or a done env."""
    env = MetaWorldTask(CaptureConfig(max_episode_steps=3, action_repeat=2))
    env.reset(seed=0)
    for t in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert isinstance(reward, float) and 0.0 <= reward <= 20.0  # two repeats of a reward in [0, 10]
        assert terminated is False and truncated == (t == 2)
        assert isinstance(info["success"], bool) and info["state"].shape == (39,)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    for bad, message in [
        (np.zeros(3), r"shape \(4,\)"),
        (np.array([0, np.nan, 0, 0]), "NaN or inf"),
        (np.array([0, np.inf, 0, 0]), "NaN or inf"),
        (np.array(["a", "b", "c", "d"]), "numeric"),
    ]:
        with pytest.raises(ValueError, match=message):
            env.step(bad)
    env.close()


def test_out_of_bounds_actions_are_clipped() -> None:
    """An action beyond [-1, 1] acts exactly like its clipped value, as the real task does."""
    env = MetaWorldTask(CaptureConfig(max_episode_steps=5))
    env.reset(seed=1)
    start = env.get_state()
    big, _, _, _, _ = env.step(np.array([3.0, -2.0, 1.5, 0.0]))
    env.set_state(start)
    clipped, _, _, _, _ = env.step(np.array([1.0, -1.0, 1.0, 0.0]))
    np.testing.assert_allclose(big, clipped, atol=1e-12, rtol=0)  # restore resets solver warm-starts
    env.close()


def test_capture_shapes_and_render(reach: MetaWorldTask) -> None:
    """Capture gives upright uint8 RGB, metric float32 depth and cameras; render() is the policy view."""
    reach.reset(seed=0)
    frame = reach.capture()
    assert frame.rgb.shape == (2, 64, 64, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (2, 64, 64) and frame.depth.dtype == np.float32
    assert len(frame.camera) == 2 and frame.segmentation is None
    assert np.isfinite(frame.depth).all() and frame.depth.min() > 0.3
    np.testing.assert_array_equal(reach.render(), frame.rgb[0])
    # Upright: the floor (far, low in the world) fills the bottom rows more than the top rows.
    seg = reach.capture(segmentation=True).segmentation[0]
    floor = reach.model.geom("floor").id
    assert (seg[-8:] == floor).mean() > (seg[:8] == floor).mean()


def test_back_projected_table_lies_on_its_plane(reach: MetaWorldTask) -> None:
    """Depth and cameras are metric and consistent: table-top pixels back-project onto the table plane (< 1 cm)."""
    reach.reset(seed=0)
    frame = reach.capture(cameras=("corner", "corner2", "corner3"), segmentation=True)
    table = next(i for i in range(reach.model.ngeom) if reach.model.geom_size[i][0] == pytest.approx(0.7)
                 and reach.model.geom_size[i][2] == pytest.approx(0.027))
    top = reach.data.geom_xpos[table][2] + reach.model.geom_size[table][2]
    half = reach.model.geom_size[table][:2]
    points = frame.camera.unproject(torch.from_numpy(frame.depth).double())  # [C,H,W,3]
    seg = torch.from_numpy(frame.segmentation)
    centre = torch.from_numpy(reach.data.geom_xpos[table][:2])
    inside = ((points[..., :2] - centre).abs() < torch.from_numpy(half) - 0.02).all(-1)  # away from the rim
    on_table = (seg == table) & inside
    assert on_table.sum() > 500
    error = (points[on_table][:, 2] - top).abs()
    assert error.max() < 0.01, f"max distance to the table plane {error.max():.4f} m"


def test_hide_goal_removes_the_goal_marker() -> None:
    """With hide_goal the red goal sphere of reach-v3 is absent; without it, it is drawn."""
    frames = {}
    for hide in (True, False):
        env = MetaWorldTask(CaptureConfig(hide_goal=hide, cameras=("topview",)))
        env.reset(seed=0)
        frames[hide] = env.capture().rgb[0].astype(int)
        env.close()
    changed = np.abs(frames[True] - frames[False]).sum(-1) > 30
    assert 0 < changed.sum() < 200  # a small sphere, nothing else
    assert (frames[False][changed][:, 0] > frames[False][changed][:, 1] + 40).mean() > 0.8  # red


@pytest.mark.parametrize("task", ["reach-v3", "push-v3"])
def test_restored_state_replays_exactly(task: str) -> None:
    """After set_state a fresh env replays the same actions to the same observations, rewards and frames."""
    rng = np.random.default_rng(0)
    env = MetaWorldTask(CaptureConfig(task=task, max_episode_steps=40))
    env.reset(seed=5)
    for _ in range(10):
        env.step(rng.uniform(-1, 1, 4))
    state = SimState.from_arrays(env.get_state().to_arrays())
    actions = rng.uniform(-1, 1, (20, 4))
    reference = [env.step(a) for a in actions]
    last_frame = env.capture()
    env.close()

    twin = MetaWorldTask(CaptureConfig(task=task, max_episode_steps=40))
    twin.reset(seed=99)  # another layout first: restore must bring back the recorded one
    twin.set_state(state)
    for a, (obs, reward, _, truncated, info) in zip(actions, reference):
        obs2, reward2, _, truncated2, info2 = twin.step(a)
        np.testing.assert_allclose(obs2, obs, atol=1e-10, rtol=0)
        assert reward2 == pytest.approx(reward, abs=1e-10) and truncated2 == truncated
        assert info2["success"] == info["success"]
    frame = twin.capture()
    np.testing.assert_array_equal(frame.rgb, last_frame.rgb)
    np.testing.assert_allclose(frame.depth, last_frame.depth, atol=1e-5)
    twin.close()


@pytest.mark.parametrize(("task", "hide_goal"), [("reach-v3", True), ("push-v3", True), ("FetchPush-v4", True),
                                               ("FetchReach-v4", False)])
def test_capture_of_a_kept_pose_is_the_capture_of_its_moment(task: str, hide_goal: bool) -> None:
    """``capture(pose=p)`` of a pose kept at an earlier step gives that step's capture bit for bit (images, depth,
    cameras), and capturing it leaves the simulation exactly where it was: the next steps match an env that never
    captured."""
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (12, 4))
    envs = [family_of(task).make(CaptureConfig(task=task, max_episode_steps=40, hide_goal=hide_goal)) for _ in "ab"]
    for env in envs:
        env.reset(seed=3)
    poses, frames = [envs[0].pose()], [envs[0].capture()]
    for a in actions[:8]:
        envs[0].step(a)
        envs[1].step(a)
        poses.append(envs[0].pose())
        frames.append(envs[0].capture())
    for pose, frame in reversed(list(zip(poses, frames))):
        again = envs[0].capture(pose=pose)
        np.testing.assert_array_equal(again.rgb, frame.rgb)
        np.testing.assert_array_equal(again.depth, frame.depth)
        torch.testing.assert_close(again.camera.world_to_cam, frame.camera.world_to_cam, rtol=0, atol=0)
    np.testing.assert_array_equal(envs[0].capture(envs[0].config.cameras[:1], pose=poses[2]).rgb, frames[2].rgb[:1])
    for a in actions[8:]:
        (obs, reward, *_), (obs2, reward2, *_) = (env.step(a) for env in envs)
        np.testing.assert_array_equal(*(o["observation"] if isinstance(o, dict) else o for o in (obs, obs2)))
        assert reward == reward2
    with pytest.raises(ValueError, match="pose is of another model"):
        envs[0].capture(pose=Pose(np.zeros(3), poses[0].mocap_pos, poses[0].mocap_quat))
    for env in envs:
        env.close()


def test_set_state_of_another_task_is_refused() -> None:
    """A state from a task with other joints fails with a message naming both shapes."""
    env = MetaWorldTask(CaptureConfig(task="reach-v3"))
    env.reset(seed=0)
    state = env.get_state()
    state.qpos = np.zeros(3)
    with pytest.raises(ValueError, match="state is of another task"):
        env.set_state(state)
    env.close()


@pytest.mark.parametrize("attribute", ["_freeze_rand_vec", "_last_rand_vec", "_partially_observable"])
def test_missing_metaworld_private_attribute_is_named(monkeypatch: pytest.MonkeyPatch, attribute: str) -> None:
    """A MetaWorld env lacking a private attribute the task relies on is refused, naming it, the version and range."""
    from importlib.metadata import version

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    class Renamed(ALL_V3_ENVIRONMENTS["reach-v3"]):
        """reach-v3 as a release that renamed one private attribute would build it."""

        def __init__(self) -> None:
            super().__init__()
            delattr(self, attribute)

    assert attribute in METAWORLD_PRIVATE
    monkeypatch.setitem(ALL_V3_ENVIRONMENTS, "reach-v3", Renamed)
    expected = rf"metaworld {re.escape(version('metaworld'))} lacks .*\['{attribute}'\].*{re.escape(METAWORLD_TESTED)}"
    with pytest.raises(RuntimeError, match=expected):
        MetaWorldTask(CaptureConfig(task="reach-v3"))
