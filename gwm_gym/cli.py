"""The ``gwm-gym`` command: one subcommand per job, each configured by typed dataclasses (see ``--help``).

The long jobs (``train``, ``finetune``, ``agent``, ``mbpo``) run under :func:`~gwm_gym.interrupts.stop_on_signals`:
the first SIGINT or SIGTERM saves them at their next step boundary, says where, and exits with 128 + the signal's
number (130, 143); a second one ends the process at once.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro

from gwm_gym.agents.curves import CurvesArgs
from gwm_gym.agents.mbpo import MBPOConfig
from gwm_gym.agents.train import AgentArgs
from gwm_gym.data import CollectConfig
from gwm_gym.demo import DemoArgs
from gwm_gym.evaluate import EvaluateConfig
from gwm_gym.finetune import FinetuneConfig
from gwm_gym.interrupts import Interrupted, StopRequest, stop_on_signals
from gwm_gym.minari_export import MinariExportConfig
from gwm_gym.train import TrainConfig


@dataclass
class CollectArgs:
    """Collect, resume or extend an episode dataset from the real MetaWorld tasks."""

    root: Path = Path("runs/dataset")
    """dataset directory; an existing dataset there is resumed or extended"""
    config: tyro.conf.OmitArgPrefixes[CollectConfig] = field(default_factory=CollectConfig)
    """tasks, episodes, workers, capture protocol and exploration"""
    progress: bool = True
    """show a progress bar"""
    verify: bool = False
    """only check each episode --root lists against its manifest checksum and report the ones not intact, writing
    nothing; exits 1 if any is (a collect repairs collected episodes and quarantines damaged agent ones)"""


def collect(args: CollectArgs) -> None:
    """Collect (or resume, or extend) an episode dataset from the real MetaWorld tasks, or verify one."""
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
    from gwm_gym.evaluate import format_table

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


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``gwm-gym`` console script."""
    jobs = {"collect": (CollectArgs, collect), "export-minari": (MinariExportConfig, export_minari),
            "demo": (DemoArgs, demo), "train": (TrainConfig, train),
            "evaluate": (EvaluateConfig, evaluate), "agent": (AgentArgs, agent), "mbpo": (MBPOConfig, mbpo),
            "curves": (CurvesArgs, curves), "finetune": (FinetuneConfig, finetune)}
    args = tyro.extras.subcommand_cli_from_dict(
        {name: kind for name, (kind, _) in jobs.items()},
        prog="gwm-gym",
        description="Gaussian World Model dream environments for Gymnasium.",
        args=argv,
    )
    job = next(run for kind, run in jobs.values() if isinstance(args, kind))
    if job in (train, finetune, agent, mbpo):
        run_stoppable(job, args)
    else:
        job(args)


if __name__ == "__main__":
    main()
