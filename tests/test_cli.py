"""Tests for the gwm-gym command: every subcommand has --help, the command list imports none of them, the jobs run on
their configs' threads, importing gwm_gym registers the same Gymnasium IDs without importing gymnasium, and the main
job writes its outputs."""

from __future__ import annotations

import ast
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import tyro

from gwm_gym.cli import COMMANDS, config_class, main
from gwm_gym.data import open_dataset
from gwm_gym.splats import load_ply

HEAVY = ("torch", "stable_baselines3", "gymnasium", "mujoco", "metaworld", "numpy")
"""what ``gwm-gym --help`` and ``import gwm_gym`` leave unimported"""

SLOW_HELP = pytest.mark.slow  # each imports its command (torch) in a fresh process; test_every_command_help covers them


@pytest.mark.parametrize("subcommand", [[], *(pytest.param([name], marks=SLOW_HELP)
                                             for name in ("collect", "demo", "train", "evaluate"))])
def test_help(subcommand: list[str]) -> None:
    """``gwm-gym [sub] --help`` exits 0 and documents the options."""
    result = subprocess.run(
        [sys.executable, "-m", "gwm_gym.cli", *subcommand, "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "usage: gwm-gym" in result.stdout
    if subcommand in (["collect"], ["demo"]):
        assert "--tasks" in result.stdout and "--max-episode-steps" in result.stdout
    if subcommand == ["train"]:
        assert "--vae-stage.steps" in result.stdout and "--dynamics-stage.steps" in result.stdout
    if subcommand == ["evaluate"]:  # the report goes beside the model, never into it
        text = " ".join(result.stdout.replace("│", " ").split())
        assert "--out" in text and "default runs/eval/<model directory name>" in text


@pytest.mark.slow
def test_agent_help_documents_training_and_checkpoints() -> None:
    """``gwm-gym agent --help`` exits 0 and documents the algorithm, the budget, the checkpoints and the output."""
    result = subprocess.run(
        [sys.executable, "-m", "gwm_gym.cli", "agent", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "usage: gwm-gym agent" in result.stdout
    for option in ("--algo", "--obs-mode", "--total-timesteps", "--eval-episodes", "--checkpoint-every", "--out"):
        assert option in result.stdout, option


def test_command_list_names_every_command_and_imports_none() -> None:
    """``gwm-gym --help`` lists every command with its description, and imports neither torch nor SB3, gymnasium,
    MuJoCo, MetaWorld or numpy."""
    script = ("import sys\nfrom gwm_gym.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit as exc:\n"
              "    assert exc.code == 0, exc.code\n"
              f"print('imported:', sorted(m for m in {HEAVY!r} if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "imported: []" in result.stdout, result.stdout
    assert "usage: gwm-gym" in result.stdout
    text = " ".join(result.stdout.split())
    for name, command in COMMANDS.items():
        assert f" {name} {command.description}" in text, name


@pytest.mark.parametrize("argv", [[], ["bogus"]], ids=["none", "unknown"])
def test_no_command_or_an_unknown_one_exits_2_with_the_commands(argv: list[str], capsys: pytest.CaptureFixture) -> None:
    """``gwm-gym`` alone or with a command it lacks exits 2 and names the commands."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "usage: gwm-gym" in err and all(name in err for name in COMMANDS)
    assert ("unknown command 'bogus'" in err) == bool(argv)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_help_parses_and_shows_its_listed_description(name: str, capsys: pytest.CaptureFixture) -> None:
    """``gwm-gym <command> --help`` exits 0 with the command's usage, and the description the command list shows is
    its own help's (the config's docstring)."""
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: gwm-gym {name}" in out
    assert COMMANDS[name].description in " ".join(out.replace("│", " ").split())


def _fields(config: object, prefix: str = "") -> list[str]:
    """The dotted names of every field of a dataclass instance, nested configs' too."""
    names = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        names.append(prefix + f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            names += _fields(value, f"{prefix}{f.name}.")
    return names


REQUIRED = {"export-minari": ["--dataset-id", "gwm-gym/reach-v3/expert-v0", "--out", "minari"]}
"""the flags a command cannot go without"""


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_job_runs_on_its_configs_threads(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A command whose config has ``threads`` (at its top or in its ``config``) sets that many torch threads before
    its job starts; the others leave them."""
    required = REQUIRED.get(name, [])
    threads = [f for f in _fields(tyro.cli(config_class(name), args=required)) if f.rsplit(".", 1)[-1] == "threads"]
    assert threads == ([COMMANDS[name].threads] if COMMANDS[name].threads else [])
    seen = []
    monkeypatch.setitem(COMMANDS, name, COMMANDS[name]._replace(job=lambda *args: seen.append(torch.get_num_threads())))
    torch.set_num_threads(1)
    main([name, *required, *(["--threads", "3"] if threads else [])])
    assert seen == [3 if threads else 1]


REGISTERED = {  # the IDs as hand-registered before they were registered from the families
    "GWMDream-MetaWorld-v0": ("gwm_gym.envs.dream:DreamEnv", "gwm_gym.envs.dream:DreamVectorEnv",
                              {"task": "reach-v3"}),
    "GWMDream-Fetch-v0": ("gwm_gym.envs.goal_dream:GoalDreamEnv", "gwm_gym.envs.goal_dream:GoalDreamVectorEnv",
                          {"task": "FetchReach-v4", "family": "Fetch"}),
    "GWMReal-MetaWorld-v0": ("gwm_gym.envs.real:RealEnv", None, {"task": "reach-v3", "family": "MetaWorld"}),
    "GWMReal-Fetch-v0": ("gwm_gym.envs.real:GoalRealEnv", None, {"task": "FetchReach-v4", "family": "Fetch"}),
}

REGISTRATION = """
import sys
import gwm_gym
print('imported:', sorted(m for m in {heavy!r} if m in sys.modules))
import gymnasium as gym
for spec in gym.registry.values():
    if spec.id.startswith('GWM'):
        print(repr((spec.id, spec.entry_point, spec.vector_entry_point, spec.kwargs, spec.max_episode_steps,
                    spec.order_enforce, spec.disable_env_checker, spec.additional_wrappers)))
"""


def test_importing_gwm_gym_registers_the_ids_once_gymnasium_loads() -> None:
    """``import gwm_gym`` imports no gymnasium (nor numpy, torch); importing gymnasium after it registers the IDs as
    they were registered by hand, and they make envs."""
    result = subprocess.run([sys.executable, "-c", REGISTRATION.format(heavy=HEAVY)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "imported: []"
    specs = {spec[0]: spec[1:] for spec in map(ast.literal_eval, lines[1:])}
    assert specs == {k: (*v, None, True, False, ()) for k, v in REGISTERED.items()}


def test_registered_families_match_the_built_in_ones() -> None:
    """The IDs registered in this process are those of every built-in family, named after it, each defaulting to a
    task of its family (a goal env exactly for a goal-conditioned family); ``env_ids`` names the same."""
    import gymnasium as gym

    from gwm_gym.capture import get_family, goal_conditioned
    from gwm_gym.capture.protocol import BUILTIN_FAMILIES
    from gwm_gym.envs import FAMILY_ENVS, env_ids

    assert {k: (v.entry_point, v.vector_entry_point, v.kwargs) for k, v in gym.registry.items()
            if k.startswith("GWM")} == REGISTERED
    assert list(FAMILY_ENVS) == list(BUILTIN_FAMILIES)
    for name, envs in FAMILY_ENVS.items():
        assert envs.task in get_family(name).tasks() and envs.goal == goal_conditioned(envs.task)
        assert env_ids(envs.task) == (f"GWMDream-{name}-v0", f"GWMReal-{name}-v0")


def test_unknown_task_is_a_clear_error(capsys: pytest.CaptureFixture) -> None:
    """A task that MetaWorld lacks stops the command with a message listing the available tasks."""
    with pytest.raises(SystemExit) as exit_info:
        main(["collect", "--tasks", "reach-v9", "--no-progress"])
    assert exit_info.value.code == 2
    message = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "unknown task(s) ['reach-v9']; available:" in message and "reach-v3" in message


@pytest.mark.slow
def test_demo_writes_video_picture_ply_and_metrics(
    tmp_path: Path, tiny_model_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The main job writes the dream-vs-real video with its metrics, the reconstruction picture, a loadable .ply,
    and a dataset; capture views come back above 30 dB."""
    main(["demo", "--out", str(tmp_path), "--episodes", "1", "--max-episode-steps", "6", "--frame", "4",
          "--model", str(tiny_model_path), "--rollout-steps", "5", "--no-progress"])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["psnr_corner"] > 30 and metrics["psnr_corner2"] > 30 and metrics["psnr_corner3"] > 10
    assert (tmp_path / "real_vs_splats.png").stat().st_size > 10_000
    scene = load_ply(tmp_path / "scene.ply")
    assert scene.num_splats == metrics["foreground_splats"] + metrics["backdrop_splats"]
    assert len(open_dataset(tmp_path / "dataset")) == 1
    assert "real_vs_splats.png" in capsys.readouterr().out
    assert (tmp_path / "dream_vs_real.gif").stat().st_size > 10_000
    assert 0 < metrics["dream_psnr_h5"] < 60 and isinstance(metrics["real_success"], bool)
