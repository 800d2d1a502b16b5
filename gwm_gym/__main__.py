"""``python -m gwm_gym``: the ``gwm-gym`` command, e.g. under ``torchrun --nproc-per-node 2 -m gwm_gym train``."""

from gwm_gym.cli import main

main()
