"""Side-by-side processes of a benchmark stage that never outlive the stage.

A stage trains two models at once, one process and one core each. Killed (a ``kill``, a
closed terminal, a job limit), the stage used to leave its trainers running: they went on
taking the cores that the next measurement assumed were free, and its figures were wrong.
Here every child asks the kernel to end it when its parent ends (Linux ``PR_SET_PDEATHSIG``;
SIGKILL of the parent included), and the parent, on any way out of :func:`run_side_by_side`
(an error, Ctrl-C, SIGTERM), terminates the children still running.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Callable, Sequence

_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """In a child: be sent SIGTERM when the parent ends (Linux); gone already, end now."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent ended before the request took effect
        os._exit(1)


def _child(parent_pid: int, target: Callable, args: tuple) -> None:
    _die_with_parent(parent_pid)
    target(*args)


def run_side_by_side(targets: Sequence[tuple[Callable, tuple]]) -> list[int]:
    """Run ``target(*args)`` for each pair in its own spawned process, all at once; wait for all
    of them and return their exit codes (in order). The targets must be importable module-level
    functions (spawn pickles them by name)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_child, args=(os.getpid(), t, tuple(a))) for t, a in targets]
    previous = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    in_main = _in_main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, on_term)
    try:
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        return [p.exitcode for p in procs]
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            if p.pid is not None:
                p.join(5)
            if p.is_alive():
                p.kill()
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
