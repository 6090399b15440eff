"""The web viewer's meshing thread: coarse to fine, latest request first.

:class:`MeshScheduler` meshes the latest requested joints at the preview resolution, then,
unless another request comes within ``settle_s``, at the full resolution; requests that
arrive while it meshes replace each other, so a dragged slider never queues up work.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class MeshTiming:
    """How long one belief mesh took."""

    resolution: int
    """Marching-cubes resolution it was meshed at."""
    seconds: float
    """Wall time of the meshing."""
    triangles: int
    """Faces of the mesh."""


class MeshScheduler:
    """Runs ``draw(q, resolution)`` on a thread of its own for the latest requested joints.

    Args:
        draw: meshes and draws the belief at ``q`` (dof,) and the given resolution.
        on_error: told of an exception ``draw`` raised (the thread keeps serving).
        preview_resolution, resolution: the first and the refined resolution.
        settle_s: how long the joints must rest before the refined mesh is made.
    """

    def __init__(self, draw: Callable[[np.ndarray, int], None], on_error: Callable[[Exception], None],
                 preview_resolution: int, resolution: int, settle_s: float = 0.3) -> None:
        self._draw = draw
        self._on_error = on_error
        self.preview_resolution = int(preview_resolution)
        self.resolution = int(resolution)
        self.settle_s = float(settle_s)
        self._cond = threading.Condition()
        self._pending: np.ndarray | None = None
        self._refine: np.ndarray | None = None
        self._stop = False
        self._busy = False
        self._worker: threading.Thread | None = None

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stop

    def start(self, refine: np.ndarray | None = None) -> None:
        """Start the thread; ``refine``: joints already drawn at the preview resolution, to
        be refined first."""
        with self._cond:
            self._refine = None if refine is None else np.array(refine, dtype=np.float64)
        self._worker = threading.Thread(target=self._work, name="selfmodel-viewer-mesher", daemon=True)
        self._worker.start()

    def request(self, q) -> None:
        """Mesh ``q`` next (replacing any request not yet taken)."""
        with self._cond:
            self._pending = np.array(q, dtype=np.float64)
            self._cond.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every requested mesh is drawn (True) or ``timeout`` passes (False)."""
        t_end = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._busy or self._refine is not None:
                left = t_end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the thread (it finishes the mesh in hand) and wait for it."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        t = self._worker
        if t is not None and t is not threading.current_thread():
            t.join(timeout=timeout)

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and self._refine is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                if self._pending is None:
                    self._cond.wait_for(lambda: self._pending is not None or self._stop, timeout=self.settle_s)
                    if self._stop:
                        return
                if self._pending is not None:
                    q, res = self._pending, self.preview_resolution
                    self._pending = None
                else:
                    q, res = self._refine, self.resolution
                self._refine = None
                self._busy = True
            refine = None
            try:
                self._draw(q, res)
                if res < self.resolution:
                    refine = q
            except Exception as e:  # keep serving; say what went wrong
                self._on_error(e)
            finally:
                with self._cond:
                    self._busy = False
                    if self._pending is None:
                        self._refine = refine
                    self._cond.notify_all()


__all__ = ["MeshScheduler", "MeshTiming"]
