"""The one atomic file write of the package: a unique temporary sibling, fsync, rename into place, cleanup.

Every file gwm-gym writes (checkpoints, training state, episode files, manifests, metrics, reports, cards,
figures) goes through :func:`write_atomic`, so a reader never sees half a file and two writers never share a
temporary name.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

TEMP_SUFFIX = ".tmp"
"""Suffix of every temporary file; ``<name>.<random>.tmp`` beside its destination."""


def write_atomic(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(file)`` on a fresh temporary sibling of ``path``, sync it, then rename it onto ``path``.

    Args:
        path: the destination; its parent directory is created if needed.
        write: writes the whole content to the binary file object it is given.

    Returns:
        ``path`` as a Path.

    Raises:
        Whatever ``write`` raises; the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(temp, 0o644)  # mkstemp makes files private; these are ordinary files
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    _sync_directory(path.parent)
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda f: f.write(data))


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | os.PathLike, value: Any, **dumps: Any) -> Path:
    """Write ``json.dumps(value, **dumps)`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_text_atomic(path, json.dumps(value, **dumps))


def _sync_directory(directory: Path) -> None:
    """Make the rename itself durable (a no-op where directories cannot be opened, as on Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
