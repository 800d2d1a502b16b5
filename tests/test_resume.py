"""Tests for gwm_gym.resume: a config class declares the settings a resume may change, once, and every check reads
them from it."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from gwm_gym.finetune import FinetuneConfig
from gwm_gym.resume import resume_free, resume_free_fields
from gwm_gym.train import TrainConfig
from gwm_gym.train_state import run_record


@resume_free("out", "progress")
@dataclass
class RunConfig:
    """A run with two resume-free settings."""

    steps: int = 10
    out: str = "runs/x"
    progress: bool = True


def test_the_declared_fields_are_read_from_a_config_and_from_its_class() -> None:
    """``resume_free_fields`` gives the declared names, in order, for an instance and for the class alike."""
    assert resume_free_fields(RunConfig()) == resume_free_fields(RunConfig) == ("out", "progress")


@pytest.mark.parametrize(
    ("declare", "message"),
    [
        (lambda: resume_free("out", "speed")(RunConfig), r"RunConfig has no fields \['speed'\]"),
        (lambda: resume_free("out")(type("Plain", (), {})), r"put it above @dataclass on Plain"),
        (lambda: resume_free_fields(type("Undeclared", (), {})()), r"Undeclared declares no resume-free fields"),
    ],
)
def test_unknown_fields_undecorated_dataclasses_and_undeclared_configs_are_refused(declare, message: str) -> None:
    """A name that is no field, a decorated class that is no dataclass and a config that declared nothing each
    raise a TypeError naming the class."""
    with pytest.raises(TypeError, match=message):
        declare()


@pytest.mark.parametrize(
    ("config", "free"),
    [
        (TrainConfig, ("out", "progress", "threads", "workers", "tensorboard", "device", "precision")),
        (FinetuneConfig, ("out", "threads", "progress", "checkpoint_every", "steps", "device")),
    ],
)
def test_the_package_configs_declare_the_settings_their_resumes_ignore(config: type, free: tuple[str, ...]) -> None:
    """The train and finetune configs declare where the run lives and how fast it goes (and finetune's steps)."""
    assert resume_free_fields(config) == free


def test_a_train_run_record_leaves_out_the_declared_fields() -> None:
    """``run_record`` (the settings stored in ``train_state.pt``) holds every TrainConfig field but the declared
    ones."""
    record = run_record(TrainConfig())
    assert not set(record) & set(resume_free_fields(TrainConfig))
    assert {"seed", "vae_stage", "scenes", "data"} <= set(record)
