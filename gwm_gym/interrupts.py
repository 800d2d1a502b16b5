"""Graceful interrupts of the long jobs: the first SIGINT or SIGTERM asks the job to save at its next step boundary
and stop; a second one ends the process at once.

The command line installs the handlers (:func:`stop_on_signals`) around ``train``, ``finetune``, ``agent`` and
``mbpo`` and hands the job its :class:`StopRequest`; a library call given none never stops early, and library code
installs no handler. Every save goes through :func:`gwm_gym.atomic.write_atomic`, so a process that the second
signal ends, in the middle of a save or not, leaves its last checkpoint whole.

Example:
    >>> with stop_on_signals() as stop:  # doctest: +SKIP
    ...     train(config, stop)  # raises Interrupted after saving, at the step the signal came
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""the signals that stop a job gracefully: Ctrl-C, and what a cluster scheduler sends before it ends a job"""


class Interrupted(KeyboardInterrupt):
    """A job stopped by signal ``signum`` after saving ``saved`` (None: it stopped where nothing was pending, outside
    its step loops or after their last save). A KeyboardInterrupt, so what cleans up after Ctrl-C cleans up after it.
    """

    def __init__(self, signum: int, saved: Path | None) -> None:
        super().__init__(signum, saved)
        self.signum, self.saved = signum, saved

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, as shells report a process a signal ended: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum

    def __str__(self) -> str:
        name = signal.Signals(self.signum).name
        if self.saved is None:
            return f"stopped by {name}; rerun the same command to resume from the last checkpoint"
        return f"stopped by {name}: saved {self.saved}; rerun the same command to resume"


@dataclass
class StopRequest:
    """Whether a job was asked to stop, by which signal; its step loops read it at their boundaries.

    Attributes:
        signum: the signal that asked, or None.
    """

    signum: int | None = None
    _loops: int = field(default=0, repr=False)  # step loops running now, which take the stop at their next boundary

    @property
    def requested(self) -> bool:
        """Whether a stop was asked."""
        return self.signum is not None

    def interrupted(self, saved: Path) -> Interrupted:
        """What a loop raises once it has saved ``saved`` at a boundary (a process of a torchrun job that got no
        signal itself stops with the SIGTERM that torchrun forwards)."""
        return Interrupted(self.signum or signal.SIGTERM, saved)

    @contextmanager
    def at_boundaries(self) -> Iterator[None]:
        """While a step loop runs: a signal waits for its next boundary instead of stopping the job where it is;
        one that came after the loop's last boundary stops the job as it leaves (the loop ends with its last save).

        Raises:
            Interrupted: on leaving, if a stop was asked (``saved`` None: the loop saved at its end).
        """
        self._loops += 1
        try:
            yield
        finally:
            self._loops -= 1
        if self.signum is not None:
            raise Interrupted(self.signum, None)

    def handle(self, signum: int, frame: FrameType | None) -> None:
        """The signal handler: note the stop, give both signals back their default action (a second one ends the
        process at once), and stop the job here unless a step loop takes the stop at its next boundary.

        Raises:
            Interrupted: no step loop is running.
        """
        self.signum = signum
        for other in SIGNALS:
            signal.signal(other, signal.SIG_DFL)
        if not self._loops:
            raise Interrupted(signum, None)
        # os.write, not print: the signal may have come in the middle of a print to the same stream
        os.write(2, f"\n{signal.Signals(signum).name}: saving at the next step boundary, then stopping (send it again "
                    "to stop at once)\n".encode())


@contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Turn the first SIGINT or SIGTERM into a :class:`StopRequest` while active, then put the previous handlers
    back. Off the main thread, where Python cannot install handlers, the request is never set."""
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.signal(s, stop.handle) for s in SIGNALS}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: a handler not set from Python
