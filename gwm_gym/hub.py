"""Checkpoints from the Hugging Face Hub: ``org/name`` or ``org/name@revision`` (a branch, tag or commit; pin a
commit to load the same weights every time), fetched once into the local Hugging Face cache (``HF_HUB_CACHE``) and
read from there afterwards, offline too (``HF_HUB_OFFLINE=1``). Only a checkpoint's own files are fetched: its
``config.json``, its safetensors weights and its model card, never a pickle.
"""

from __future__ import annotations

import re
from pathlib import Path

from gwm_gym.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE

CARD_FILE = "MODEL_CARD.md"
HUB_FILES = (CONFIG_FILE, WEIGHTS_FILE, CARD_FILE)
"""what is fetched of a hub repository"""
_HUB_ID = re.compile(r"(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?:@(?P<revision>[\w./-]+))?")


def hub_reference(name: str) -> tuple[str, str | None] | None:
    """``(repo_id, revision)`` of a name of the form ``org/name[@revision]``, else None (revision None: the
    repository's default branch)."""
    match = _HUB_ID.fullmatch(name)
    return None if match is None else (match["repo"], match["revision"])


def hub_checkpoint(repo_id: str, revision: str | None = None) -> Path:
    """The local directory of a hub checkpoint's files, fetched into the cache if they are not there yet.

    Raises:
        FileNotFoundError: the repository or revision is neither in the cache nor reachable; the message names it
            and the cache.
    """
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    from gwm_gym import __version__

    try:
        path = snapshot_download(repo_id, revision=revision, allow_patterns=list(HUB_FILES), library_name="gwm-gym",
                                 library_version=__version__)
    except (HfHubHTTPError, LocalEntryNotFoundError, OSError, ValueError) as exc:
        shown = repo_id + (f"@{revision}" if revision else "")
        raise FileNotFoundError(f"hub checkpoint {shown!r} is neither in the local cache ({constants.HF_HUB_CACHE}) "
                                f"nor reachable on the hub: {exc}") from exc
    return Path(path)
