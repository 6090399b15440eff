"""Silence the C-level chatter of PyBullet (build time, URDF importer warnings)."""

from __future__ import annotations

import contextlib
import os
import sys


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers so that text buffered while silenced goes to /dev/null."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def quiet_stdout():
    """Redirect file descriptors 1 and 2 to /dev/null for the duration (C code writes there)."""
    fds = []
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
            fds.append(stream.fileno())
        except (AttributeError, OSError, ValueError):
            pass
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "w") as null:
            for fd in fds:
                os.dup2(null.fileno(), fd)
        yield
    finally:
        _flush_c_stdio()
        for fd, s in zip(fds, saved):
            os.dup2(s, fd)
            os.close(s)


def import_pybullet():
    with quiet_stdout():
        import pybullet
        import pybullet_data
    return pybullet, pybullet_data
