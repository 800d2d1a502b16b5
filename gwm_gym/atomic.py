"""The one atomic file write of the package: a unique temporary sibling, fsync, rename into place, cleanup.

Every file gwm-gym writes (checkpoints, training state, episode files, manifests, metrics, reports, cards,
figures) goes through :func:`write_atomic` (or :func:`write_all_atomic` for files that belong together), so a
reader never sees half a file, two writers never share a temporary name, and a write that fails (a full disk) leaves
the destination as it was and raises one OSError that names it and the cause.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Mapping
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
        OSError: the write failed for a reason of the system (a full disk, say: ``errno.ENOSPC``); the message names
            ``path`` and the cause, the temporary file is removed and ``path`` is left as it was.
        Whatever else ``write`` raises, with the same cleanup.
    """
    return write_all_atomic({path: write})[0]


def write_all_atomic(files: Mapping[str | os.PathLike, Callable[[IO[bytes]], Any]]) -> list[Path]:
    """:func:`write_atomic` of several files that belong together (a checkpoint's weights and config): each is written
    to its temporary sibling and synced before any is renamed into place, in the order given, so a write that fails
    leaves every destination as it was.

    Returns:
        The destinations as Paths.

    Raises:
        As :func:`write_atomic`; the OSError names the file whose write failed.
    """
    paths = [Path(p) for p in files]
    temps: list[str] = []
    path = paths[0]
    try:
        for path, write in zip(paths, files.values()):
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, temp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=TEMP_SUFFIX)
            temps.append(temp)
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(temp, 0o644)  # mkstemp makes files private; these are ordinary files
        for path, temp in zip(paths, temps):
            os.replace(temp, path)
    except BaseException as exc:
        for temp in temps:
            Path(temp).unlink(missing_ok=True)
        cause = _os_error(exc) if isinstance(exc, Exception) else None  # an interrupt stays an interrupt
        if cause is None:
            raise
        message = f"could not write {path} ({cause.strerror or cause}); it is left as it was"
        # with its errno, OSError gives the subclass of the cause (PermissionError for EACCES, ...)
        raise (OSError(message) if cause.errno is None else OSError(cause.errno, message)) from exc
    for directory in dict.fromkeys(p.parent for p in paths):
        _sync_directory(directory)
    return paths


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda f: f.write(data))


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | os.PathLike, value: Any, **dumps: Any) -> Path:
    """Write ``json.dumps(value, **dumps)`` to ``path`` atomically (see :func:`write_atomic`)."""
    return write_text_atomic(path, json.dumps(value, **dumps))


def _os_error(exc: BaseException | None) -> OSError | None:
    """The OSError that ``exc`` is or arose from (torch.save, for one, turns a failed write into a RuntimeError)."""
    while exc is not None and not isinstance(exc, OSError):
        exc = exc.__cause__ or exc.__context__
    return exc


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
