"""Tests for gwm_gym.capture.protocol: the task-family registry and the family-resolved capture config."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from gwm_gym.capture import CaptureConfig, all_tasks, families, family_of, get_family, one_family, register_family
from gwm_gym.capture import protocol as registry
from gwm_gym.capture.fetch import FetchFamily
from gwm_gym.data import CollectConfig, ProtocolConfig


def test_builtin_families_and_their_tasks() -> None:
    """MetaWorld and Fetch are registered, each task belongs to exactly one, and the lookup names it."""
    assert [f.name for f in families()][:2] == ["MetaWorld", "Fetch"]
    assert family_of("reach-v3").name == "MetaWorld" and family_of("FetchPush-v4").name == "Fetch"
    assert get_family("Fetch").tasks() == ("FetchPickAndPlace-v4", "FetchPush-v4", "FetchReach-v4", "FetchSlide-v4")
    tasks = all_tasks()
    assert len(tasks) == len(set(tasks)) == 54
    with pytest.raises(ValueError, match="unknown task 'FetchReach-v3'; available: assembly-v3.*FetchReach-v4"):
        family_of("FetchReach-v3")
    with pytest.raises(ValueError, match="unknown task family 'Robosuite'; registered: \\['Fetch', 'MetaWorld'\\]"):
        get_family("Robosuite")


def test_one_family_and_registration_refuse_mixing() -> None:
    """A task list spanning two families, or a new family claiming another's task, is refused by name."""
    assert one_family(("FetchReach-v4", "FetchPush-v4")).name == "Fetch"
    with pytest.raises(ValueError, match="several families"):
        one_family(("reach-v3", "FetchReach-v4"))
    with pytest.raises(ValueError, match="a dataset holds tasks of one family"):
        CollectConfig(tasks=("reach-v3", "FetchReach-v4"))
    with pytest.raises(ValueError, match="shares tasks with 'Fetch'"):
        register_family(_Family(name="Copy", names=("FetchReach-v4",)))
    assert [f.name for f in families()] == ["MetaWorld", "Fetch"]


@dataclass(frozen=True)
class _Family(FetchFamily):
    """Fetch's implementation under other task names: a family as a user would add one."""

    names: tuple[str, ...] = ()

    def tasks(self) -> tuple[str, ...]:
        return self.names


def test_a_registered_family_is_found_by_every_lookup() -> None:
    """A family added with register_family serves family_of, all_tasks and CaptureConfig like the built-in ones."""
    family = _Family(name="FetchCopy", default_task="FetchReachCopy-v0", names=("FetchReachCopy-v0",),
                     max_episode_steps=20)
    register_family(family)
    try:
        assert family_of("FetchReachCopy-v0") is family and "FetchReachCopy-v0" in all_tasks()
        assert CaptureConfig(task="FetchReachCopy-v0").max_episode_steps == 20
    finally:
        registry._FAMILIES.pop("FetchCopy")


@pytest.mark.parametrize(
    ("task", "cameras", "repeat", "steps", "state_dim"),
    [("reach-v3", ("corner", "corner2"), 2, 100, 39), ("FetchReach-v4", ("external_camera_0", "side"), 1, 50, 13),
     ("FetchPush-v4", ("external_camera_0", "side"), 1, 50, 28)],
)
def test_capture_defaults_come_from_the_family(task: str, cameras: tuple, repeat: int, steps: int,
                                               state_dim: int) -> None:
    """Settings left to the family take its values, given ones are kept, and a collection records them resolved."""
    config = CaptureConfig(task=task)
    assert (config.cameras, config.action_repeat, config.max_episode_steps) == (cameras, repeat, steps)
    assert CaptureConfig(task=task, max_episode_steps=7).max_episode_steps == 7
    recorded = CollectConfig(tasks=(task,), capture=ProtocolConfig(max_episode_steps=5)).protocol()
    assert tuple(recorded["cameras"]) == cameras
    assert (recorded["action_repeat"], recorded["max_episode_steps"]) == (repeat, 5)
    assert family_of(task).state_layout(task).dim == state_dim
