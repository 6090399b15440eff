"""The automatic thread count leaves out the cores other processes keep busy."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import pytest

from selfmodel.train.loop import free_cores


def _spin(seconds: float) -> None:
    end = time.time() + seconds
    while time.time() < end:
        pass


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="needs /proc/stat (Linux)")
def test_a_core_kept_busy_is_not_counted():
    n = len(os.sched_getaffinity(0))
    idle = free_cores(0.3)
    assert 1 <= idle <= n
    hogs = [mp.get_context("spawn").Process(target=_spin, args=(4.0,)) for _ in range(n)]
    for h in hogs:
        h.start()
    try:
        time.sleep(1.0)
        busy = free_cores(0.5)
    finally:
        for h in hogs:
            h.join()
    # every core spun by another process: at least one thread is kept, and no more than that
    assert busy == 1
