"""The ``gwm-gym`` command: one subcommand per job, each configured by typed dataclasses (see ``--help``).

``gwm-gym`` and ``gwm-gym --help`` list the commands of :data:`COMMANDS`, a static table, and import none of them
(nor torch, gymnasium or MuJoCo); ``gwm-gym <command> ...`` imports that command's config alone and parses it with
tyro. A job whose config has ``threads`` runs on that many torch CPU threads: the command sets them before the job
starts (the library functions never do).

The long jobs (``train``, ``finetune``, ``agent``, ``mbpo``) run under :func:`~gwm_gym.interrupts.stop_on_signals`:
the first SIGINT or SIGTERM saves them at their next step boundary, says where, and exits with 128 + the signal's
number (130, 143); a second one ends the process at once.
"""

from __future__ import annotations

import json
import shutil
import sys
import textwrap
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import import_module
from operator import attrgetter
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from gwm_gym.interrupts import Interrupted, StopRequest, stop_on_signals

if TYPE_CHECKING:  # each command imports its own config when it runs (see COMMANDS)
    import tyro

    from gwm_gym.agents.bc import BCConfig
    from gwm_gym.agents.curves import CurvesArgs
    from gwm_gym.agents.mbpo import MBPOConfig
    from gwm_gym.agents.train import AgentArgs
    from gwm_gym.catalog import ModelsArgs
    from gwm_gym.data import CollectConfig
    from gwm_gym.demo import DemoArgs
    from gwm_gym.evaluate import EvaluateConfig
    from gwm_gym.finetune import FinetuneConfig
    from gwm_gym.minari_export import MinariExportConfig
    from gwm_gym.train import TrainConfig

DESCRIPTION = "Gaussian World Model dream environments for Gymnasium."


def _collect_config() -> CollectConfig:
    from gwm_gym.data import CollectConfig

    return CollectConfig()


@dataclass
class CollectArgs:
    """Collect, resume or extend an episode dataset from the real tasks of one family."""

    root: Path = Path("runs/dataset")
    """dataset directory; an existing dataset there is resumed or extended"""
    config: tyro.conf.OmitArgPrefixes[CollectConfig] = field(default_factory=_collect_config)
    """tasks, episodes, workers, capture protocol and exploration"""
    progress: bool = True
    """show a progress bar"""
    verify: bool = False
    """only check each episode --root lists against its manifest checksum and report the ones not intact, writing
    nothing; exits 1 if any is (a collect repairs collected episodes and quarantines damaged agent ones)"""


def collect(args: CollectArgs) -> None:
    """Collect (or resume, or extend) an episode dataset from the real tasks of one family, or verify one."""
    from gwm_gym.data import collect as run_collect
    from gwm_gym.data import verify_dataset

    if args.verify:
        checks = verify_dataset(args.root)
        flagged = [c for c in checks if c.state != "intact"]
        for check in flagged:
            print(f"{check.record.file}: {check.state}: {check.reason}")
        print(f"{args.root}: {len(checks) - len(flagged)} of {len(checks)} episodes intact")
        if flagged:
            print("`gwm-gym collect` on this root collects damaged episodes again from their seeds, moves damaged "
                  "agent episodes (no seed reproduces them) to quarantine/, and records missing checksums")
            raise SystemExit(1)
        return
    manifest = run_collect(args.root, args.config, progress=args.progress)
    successes = sum(r.success for r in manifest.episodes)
    print(f"{args.root}: {len(manifest.episodes)} episodes, {successes} successful")


def export_minari(args: MinariExportConfig) -> None:
    """Export a dataset's episodes as a Minari dataset (Farama's offline-RL format), lossless."""
    from gwm_gym.minari_export import export_minari as run_export

    dataset = run_export(args)
    print(f"wrote {dataset.total_episodes} episodes ({dataset.total_steps} steps) to {args.target}; open it with "
          f"MINARI_DATASETS_PATH={args.out} and minari.load_dataset({args.dataset_id!r})")


def demo(args: DemoArgs) -> None:
    """Dream rollout beside the real one (video, metrics) and a frame as splats against real (picture, .ply)."""
    from gwm_gym.demo import run

    metrics = run(args)
    print(json.dumps(metrics, indent=1))
    written = [p.name for p in sorted(args.out.iterdir()) if p.is_file()]
    print(f"wrote {', '.join(written)} to {args.out}")


def train(args: TrainConfig, stop: StopRequest) -> None:
    """Collect a task's dataset if needed, then train the world model's VAE, dynamics and reward head (resumable)."""
    import torch.distributed as dist

    from gwm_gym.distributed import Processes
    from gwm_gym.train import train as run_train

    run_train(args, stop)
    if Processes.from_environment(args.device).main:
        print(f"wrote the model to {args.out}")
    if dist.is_initialized():  # under torchrun
        dist.destroy_process_group()


def evaluate(args: EvaluateConfig) -> None:
    """Open-loop rollouts of a trained model on its held-out episodes, with baselines, a plot and a video."""
    from gwm_gym.evaluate import evaluate as run_evaluate
    from gwm_gym.model_card import format_table

    result = run_evaluate(args)
    print(format_table(result))
    print(f"reward MAE {result['reward_mae']:.3f}, correlation {result['reward_corr']:.3f}, "
          f"success accuracy {result['success_acc']:.3f}; wrote {args.out}")


def agent(args: AgentArgs, stop: StopRequest) -> None:
    """Train an SB3 agent (SAC or PPO) in the batched dream, then score it and a random policy in the real twin."""
    from gwm_gym.agents.train import run

    run(args, stop)


def mbpo(args: MBPOConfig, stop: StopRequest) -> None:
    """Model-based SAC with the world model in the loop (MBPO), or the same SAC model-free; resumable."""
    from gwm_gym.agents.mbpo import run_mbpo

    report = run_mbpo(args, stop=stop)
    last, rand = report["agent"], report["random"]
    print(f"{report['method']}: {last['real_steps']} real steps, success {last['success_rate']:.2f}, return "
          f"{last['mean_return']:.1f} on {args.eval_episodes} held-out layouts (random: "
          f"{rand['success_rate']:.2f}, {rand['mean_return']:.1f}); wrote {report['out']}")


def curves(args: CurvesArgs) -> None:
    """Success against real steps of mbpo runs, one line per method with its spread over seeds, and their table."""
    from gwm_gym.agents.curves import run

    run(args)


def finetune(args: FinetuneConfig, stop: StopRequest) -> None:
    """Fine-tune a model's state transition and state reward head on a dataset's real episodes (resumable)."""
    from gwm_gym.finetune import finetune as run_finetune

    result = run_finetune(args, stop)
    print(json.dumps({"before": result["before"], "after": result["after"]}, indent=1))
    print(f"wrote the model to {result['out']}")


def bc(args: BCConfig, stop: StopRequest) -> None:
    """Behaviour cloning on demonstrations, scored with a random policy in the real twin (results.json)."""
    from gwm_gym.agents.bc import bc as run_bc

    result = run_bc(args, stop)
    policy, rand = result["policy"], result["random"]
    print(f"{args.task}, {args.encoder} encoder, {args.demos} demos: real success {policy['success_rate']:.2f} "
          f"(return {policy['mean_return']:.0f}); random {rand['success_rate']:.2f} ({rand['mean_return']:.0f}); "
          f"wrote {args.out}")


def models(args: ModelsArgs) -> None:
    """The world models on this machine, the tasks each covers and its card's headline figures."""
    from dataclasses import asdict

    from gwm_gym.catalog import catalog, format_catalog

    found = catalog()
    if args.json:
        print(json.dumps([asdict(m) for m in found], indent=1, default=str))
        return
    print(format_catalog(found))
    print("A dream of another task: train its model with `gwm-gym train --task <task>` (docs/training.md), then pass "
          "gym.make(..., model=<its out directory>).")


def run_stoppable(job: Callable[[Any, StopRequest], None], args: Any) -> None:
    """Run a long job with its stop request set by the first SIGINT or SIGTERM; once it stops, say where it saved
    and exit with its signal's code.

    Raises:
        SystemExit: 128 + the signal's number, after the job saved and stopped.
    """
    with stop_on_signals() as stop:
        try:
            job(args, stop)
        except Interrupted as exc:
            print(f"gwm-gym: {exc}", file=sys.stderr)
            raise SystemExit(exc.exit_code) from None


class Command(NamedTuple):
    """One ``gwm-gym`` subcommand: where its config is, what it does and the job that runs it."""

    module: str
    """the module defining the config class, imported only when the command runs"""
    config: str
    """the config class's name (tyro parses the command's flags from it)"""
    description: str
    """one line for ``gwm-gym --help``: the config's docstring summary, as the command's own ``--help`` shows it"""
    job: Callable[..., None]
    """runs the parsed config (with a :class:`~gwm_gym.interrupts.StopRequest` where ``stoppable``)"""
    stoppable: bool = False
    """a long job that saves and stops at the first SIGINT or SIGTERM (:func:`run_stoppable`)"""
    threads: str | None = None
    """where the config holds the job's torch CPU thread count (``threads``, ``config.threads``), which the command
    sets before the job starts; None: the config has none"""


COMMANDS: dict[str, Command] = {
    "collect": Command("gwm_gym.cli", "CollectArgs",
                       "Collect, resume or extend an episode dataset from the real tasks of one family.", collect),
    "export-minari": Command("gwm_gym.minari_export", "MinariExportConfig",
                             "Export a dataset's episodes as a Minari dataset (Farama's offline-RL format), lossless.",
                             export_minari),
    "demo": Command("gwm_gym.demo", "DemoArgs", "Run the main job: a dream rollout beside the real one, and a real "
                    "frame as splats (video, picture, .ply).", demo),
    "train": Command("gwm_gym.train", "TrainConfig", "Train a task's world model: collect data if needed, then the "
                     "VAE, state head, dynamics and reward head (resumable).", train, stoppable=True,
                     threads="threads"),
    "evaluate": Command("gwm_gym.evaluate", "EvaluateConfig",
                        "Evaluate a trained world model on its held-out episodes.", evaluate, threads="threads"),
    "agent": Command("gwm_gym.agents.train", "AgentArgs", "Train an SB3 agent in the dream, then evaluate it against "
                     "a random policy in the real twin.", agent, stoppable=True, threads="config.threads"),
    "mbpo": Command("gwm_gym.agents.mbpo", "MBPOConfig", "A model-based (or, without imagination, model-free) SAC run "
                    "in the real task; defaults after iVideoGPT's open MBPO on Meta-World, which GWM follows.", mbpo,
                    stoppable=True, threads="threads"),
    "curves": Command("gwm_gym.agents.curves", "CurvesArgs", "Draw the success curves of mbpo runs (one line per "
                      "method and settings: the IQM over seeds with its 95 % bootstrap interval) and print their "
                      "table.", curves),
    "bc": Command("gwm_gym.agents.bc", "BCConfig", "Behaviour cloning of a MetaWorld task's scripted expert on one "
                  "encoder, scored in the real twin.", bc, stoppable=True, threads="threads"),
    "models": Command("gwm_gym.catalog", "ModelsArgs", "List the world models on this machine (shipped, and fetched "
                      "into the hub cache), the tasks each covers and the headline figures of its model card.",
                      models),
    "finetune": Command("gwm_gym.finetune", "FinetuneConfig", "Fine-tune a model's state transition and state reward "
                        "head on a dataset's real episodes, and its DiT on those captured with their frames "
                        "(resumable).", finetune, stoppable=True, threads="threads"),
}
"""every subcommand, in the order ``--help`` lists them"""


def config_class(name: str) -> type:
    """The config class of command ``name``, importing its module (and what its job needs: torch, ...)."""
    command = COMMANDS[name]
    if command.module == "gwm_gym.cli":  # CollectArgs, here: bind the names its annotations use for tyro to resolve
        global tyro, CollectConfig
        import tyro

        from gwm_gym.data import CollectConfig

        return globals()[command.config]
    return getattr(import_module(command.module), command.config)


def usage() -> str:
    """The command's usage line."""
    return f"usage: gwm-gym [-h] {{{','.join(COMMANDS)}}}"


def command_list() -> str:
    """``gwm-gym --help``: the usage, and every command with its description, wrapped to the terminal."""
    width = max(40, min(shutil.get_terminal_size().columns, 120))
    pad = max(len(name) for name in COMMANDS) + 4
    lines = [usage(), "", DESCRIPTION, "", "commands:"]
    for name, command in COMMANDS.items():
        lines += textwrap.wrap(command.description, width, initial_indent=f"  {name:<{pad - 2}}",
                               subsequent_indent=" " * pad, break_on_hyphens=False)
    lines += ["", "options:", f"  {'-h, --help':<{pad - 2}}show this help message and exit", "",
              "`gwm-gym <command> --help` shows a command's options."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``gwm-gym`` console script.

    Raises:
        SystemExit: 0 after ``--help``; 2 for no command or an unknown one (and for flags tyro refuses); the job's
            own exits (an interrupted long job's 128 + the signal's number).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(command_list())
        raise SystemExit(0)
    if not argv or argv[0] not in COMMANDS:
        problem = "a command is missing" if not argv else f"unknown command {argv[0]!r}"
        print(f"{usage()}\ngwm-gym: {problem}; expected one of {', '.join(COMMANDS)} (`gwm-gym --help` lists "
              "them)", file=sys.stderr)
        raise SystemExit(2)
    import tyro

    name = argv[0]
    command = COMMANDS[name]
    args = tyro.extras.subcommand_cli_from_dict({name: config_class(name)}, prog="gwm-gym", description=DESCRIPTION,
                                                args=argv)
    if command.threads is not None:  # the job's torch CPU threads: set here, never by the library functions
        import torch

        torch.set_num_threads(attrgetter(command.threads)(args))
    if command.stoppable:
        run_stoppable(command.job, args)
    else:
        command.job(args)


if __name__ == "__main__":
    main()
