"""The ``gwm-gym`` command: one subcommand per job, each configured by typed dataclasses (see ``--help``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import tyro

from gwm_gym.data import CollectConfig
from gwm_gym.demo import DemoArgs


@dataclass
class CollectArgs:
    """Options of ``gwm-gym collect``."""

    root: Path = Path("runs/dataset")
    """dataset directory; an existing dataset there is resumed or extended"""
    config: CollectConfig = field(default_factory=CollectConfig)
    """tasks, episodes, workers, capture protocol and exploration"""
    progress: bool = True
    """show a progress bar"""


def collect(args: CollectArgs) -> None:
    """Collect (or resume, or extend) an episode dataset from the real MetaWorld tasks."""
    from gwm_gym.data import collect as run_collect

    manifest = run_collect(args.root, args.config, progress=args.progress)
    successes = sum(r.success for r in manifest.episodes)
    print(f"{args.root}: {len(manifest.episodes)} episodes, {successes} successful")


def demo(args: DemoArgs) -> None:
    """Collect a small dataset and compare real frames to their splat reconstruction (picture, .ply, metrics)."""
    from gwm_gym.demo import run

    metrics = run(args)
    print(json.dumps(metrics, indent=1))
    print(f"wrote {args.out / 'real_vs_splats.png'}, {args.out / 'scene.ply'} and {args.out / 'metrics.json'}")


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``gwm-gym`` console script."""
    tyro.extras.subcommand_cli_from_dict(
        {"collect": collect, "demo": demo},
        prog="gwm-gym",
        description="Gaussian World Model dream environments for Gymnasium.",
        args=argv,
        config=(tyro.conf.OmitArgPrefixes,),
    )


if __name__ == "__main__":
    main()
