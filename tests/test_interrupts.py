"""Tests for gwm_gym.interrupts: the first SIGINT or SIGTERM waits for a step boundary, a second ends the process at
once, and the handlers come back afterwards (each job's own stop is tested with the job)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gwm_gym.interrupts import Interrupted, StopRequest, stop_on_signals

SECOND_SIGNAL = """
import sys, time
from gwm_gym.atomic import write_atomic
from gwm_gym.interrupts import stop_on_signals

def slow(f):
    f.write(b"half of the new checkpoint")
    print("writing", flush=True)
    time.sleep(60)

write_atomic(sys.argv[1], lambda f: f.write(b"the last checkpoint"))
with stop_on_signals() as stop, stop.at_boundaries():
    write_atomic(sys.argv[1], slow)  # a step whose save takes a minute
"""


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_the_first_signal_waits_for_a_boundary_and_the_handlers_come_back(signum: int, code: int) -> None:
    """Inside a step loop the first signal only sets the request and gives both signals their default action; the
    loop's end then stops with the signal's exit code; afterwards the previous handlers are back."""
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with stop_on_signals() as stop:
        with pytest.raises(Interrupted) as stopped:
            with stop.at_boundaries():
                os.kill(os.getpid(), signum)
                time.sleep(0.1)  # the handler runs in here, and the loop goes on
                assert stop.signum == signum
                assert signal.getsignal(signal.SIGINT) is signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        assert (stopped.value.signum, stopped.value.saved, stopped.value.exit_code) == (signum, None, code)
        assert str(stop.interrupted(Path("out/train_state.pt"))) == (
            f"stopped by {signal.Signals(signum).name}: saved out/train_state.pt; rerun the same command to resume")
    assert {s: signal.getsignal(s) for s in previous} == previous


def test_a_signal_outside_a_step_loop_stops_at_once() -> None:
    """Between step loops (collection, evaluation) nothing waits to be saved: the signal stops the job where it is."""
    with stop_on_signals(), pytest.raises(Interrupted) as stopped:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert stopped.value.saved is None
    assert str(stopped.value) == "stopped by SIGTERM; rerun the same command to resume from the last checkpoint"


def test_off_the_main_thread_no_handler_is_installed() -> None:
    """Python installs signal handlers from the main thread alone; elsewhere the request is never set."""
    seen: list[StopRequest] = []

    def job() -> None:
        with stop_on_signals() as stop:
            seen.append(stop)

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=job)
    thread.start()
    thread.join()
    assert not seen[0].requested and signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_second_signal_ends_the_process_at_once_and_the_last_save_stays_whole(tmp_path: Path, signum: int) -> None:
    """A process whose save hangs is told to stop (it says it will, at the next boundary), then told again: the
    signal ends it at once, and the file it was replacing still holds the last checkpoint."""
    path = tmp_path / "checkpoint"
    process = subprocess.Popen([sys.executable, "-c", SECOND_SIGNAL, str(path)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline() == "writing\n"
        process.send_signal(signum)
        assert "saving at the next step boundary" in process.stderr.readline() + process.stderr.readline()
        start = time.monotonic()
        process.send_signal(signum)
        assert process.wait(30) == -signum and time.monotonic() - start < 5
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert path.read_bytes() == b"the last checkpoint"
