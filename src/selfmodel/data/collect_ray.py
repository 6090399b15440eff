"""Collect on a Ray cluster: the same dataset, file for file, as the local worker processes.

``selfmodel collect --ray`` starts a local Ray instance with ``--workers`` CPUs; ``--ray auto``
joins the cluster this machine belongs to (or ``RAY_ADDRESS``), ``--ray HOST:PORT`` or
``--ray ray://HOST:10001`` a given one (there every CPU of the cluster works). A Python caller
that has already called ``ray.init`` gets that connection, and it stays open.

Each Ray task simulates the pose range of one shard (pose ``i`` depends only on the seed and
``i``) and returns its arrays; this process writes every shard with
:func:`~selfmodel.data.format.write_shard` (a temporary folder renamed into place), in the order
the tasks finish. So the nodes need no shared file system, only the same selfmodel and, for a
robot given by URDF path, the URDF at the same path (checked by its sha256). Resume works as
for the local workers: whole shards are kept, the missing ones are simulated. Ctrl-C or SIGTERM
cancels the tasks in flight and keeps the finished shards (``--resume`` continues).

Ray is an optional dependency: ``pip install "selfmodel[ray]"``.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
from pathlib import Path

from ..errors import SelfModelError
from .collect_job import ShardJob, collect_dataset, simulate_range
from .format import write_shard

#: The address that asks for a new Ray instance on this machine (``--ray`` alone).
LOCAL = "local"

_SIM = None  # (job, simulator) of this Ray worker process: one collection at a time
_POLL_S = 0.25


def _ray():
    try:
        import ray
    except ImportError:
        raise SelfModelError('--ray needs Ray, which is not installed: pip install "selfmodel[ray]"') from None
    return ray


def simulate_shard(job: ShardJob, start: int, end: int) -> dict:
    """The arrays of poses [start, end) of ``job`` (run in a Ray worker; the simulator is kept
    for the worker's next shard of the same job)."""
    global _SIM
    if _SIM is None or _SIM[0] != job:
        if _SIM is not None:
            _SIM[1].robot.close()
            _SIM = None
        _SIM = (job, job.simulator())
    return simulate_range(_SIM[1], start, end)


class RayBackend:
    """A :class:`~selfmodel.data.collect_job.ShardBackend` on Ray; use it as a context manager
    (``with RayBackend(address, workers) as b: collect_dataset(..., backend=b)``): entering
    connects (or starts the local instance), leaving disconnects (stops it) unless Ray was
    already initialized by the caller."""

    def __init__(self, address: str = LOCAL, workers: int = 1):
        address = str(address).strip()
        if not address:
            raise SelfModelError("--ray: empty address; give nothing for a local instance, 'auto' or HOST:PORT")
        if workers < 1:
            raise SelfModelError(f"--workers must be at least 1; got {workers}")
        self.address, self.workers = address, int(workers)
        self._owned = False

    def __enter__(self) -> "RayBackend":
        ray = _ray()
        if ray.is_initialized():
            return self
        on_main = threading.current_thread() is threading.main_thread()
        previous_term = signal.getsignal(signal.SIGTERM) if on_main else None
        quiet = {"logging_level": logging.WARNING}
        try:
            _probe(os.environ.get("RAY_ADDRESS", "") if self.address == "auto" else self.address)
            if self.address == LOCAL:
                ray.init(address=LOCAL, num_cpus=self.workers, include_dashboard=False, log_to_driver=False, **quiet)
            elif self.address.startswith("ray://"):
                ray.init(address=self.address, **quiet)
            else:
                ray.init(address=self.address, log_to_driver=False, **quiet)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError, OSError) as e:
            if self.address == LOCAL:
                raise SelfModelError(f"cannot start a local Ray instance: {_first_line(e)}") from None
            if self.address == "auto" and "Could not find any running Ray instance" in str(e):
                raise SelfModelError("--ray auto: no Ray cluster is running on this machine and RAY_ADDRESS is not set "
                                     "(start one with `ray start --head`, or give --ray HOST:PORT)") from None
            raise SelfModelError(f"cannot connect to the Ray cluster at {self.address}: {_first_line(e)}") from None
        finally:
            if on_main and previous_term is not None:  # ray.init makes SIGTERM exit at once; stop cleanly instead
                signal.signal(signal.SIGTERM, previous_term)
        self._owned = True
        return self

    def __exit__(self, *exc) -> None:
        if self._owned:
            self._owned = False
            _ray().shutdown()

    def run(self, job: ShardJob, todo: list[tuple[int, int]], out: Path, bar) -> None:
        ray = _ray()
        if not ray.is_initialized():
            raise SelfModelError("RayBackend.run needs a connection: use the backend as a context manager")
        task = ray.remote(num_cpus=1)(simulate_shard)
        job_ref = ray.put(job)
        # at most two shards a CPU in flight: the arrays of finished ones wait in the object store
        limit = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        queue = list(todo)
        pending: dict = {}
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    s, e = queue.pop(0)
                    pending[task.remote(job_ref, s, e)] = (s, e)
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=_POLL_S)
                for ref in ready:
                    s, e = pending.pop(ref)
                    write_shard(out, s, _result(ray, ref, s, e))
                    bar.update(e - s)
        finally:
            # interrupted or failed: stop the others (finished shards are written). Only the
            # tasks not finished yet, and without force: a forced cancel of a task whose reply is
            # on its way can abort the driver inside Ray (a failed check, "Tried to complete task
            # that was not pending", seen once in 2026-12 under load); a plain one interrupts the
            # task's Python code, and the owner's shutdown ends what is left
            try:
                _, running = ray.wait(list(pending), num_returns=len(pending), timeout=0) if pending else ([], [])
            except Exception:  # noqa: BLE001 - the cluster may already be gone; nothing is left to undo
                running = []
            for ref in running:
                try:
                    ray.cancel(ref, force=False)
                except Exception:  # noqa: BLE001 - as above
                    pass


def _result(ray, ref, start: int, end: int) -> dict:
    """The arrays of a finished task; a task's SelfModelError is raised as itself, a lost
    worker or node as one SelfModelError, a cancelled task as an interruption."""
    try:
        return ray.get(ref)
    except ray.exceptions.TaskCancelledError:
        raise KeyboardInterrupt from None
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, SelfModelError):
            raise SelfModelError(str(cause)) from None
        if isinstance(cause, KeyboardInterrupt):
            raise KeyboardInterrupt from None
        raise
    except ray.exceptions.RayError as e:  # a worker or node died, an object was lost
        raise SelfModelError(f"Ray lost the task of poses {start}-{end - 1}: {_first_line(e)}") from None


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail at once when a HOST:PORT (or ray://HOST:PORT) address does not answer: Ray itself
    retries an unreachable address for minutes."""
    hostport = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return  # 'local', 'auto' or a form Ray parses itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ConnectionError(f"nothing answers at {hostport} ({e.strerror or e})") from None


def _first_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def collect_dataset_ray(out, robot, poses: int, *, address: str = LOCAL, workers: int = 1, **kw):
    """:func:`~selfmodel.data.collect_job.collect_dataset` with the shards simulated on Ray
    (``address``: :data:`LOCAL` for a new local instance with ``workers`` CPUs, ``"auto"``,
    ``HOST:PORT`` or ``ray://HOST:PORT``); the other arguments are collect_dataset's. The
    connection is made before anything is written."""
    with RayBackend(address, workers) as backend:
        return collect_dataset(out, robot, poses, workers=workers, backend=backend, **kw)


__all__ = ["LOCAL", "RayBackend", "collect_dataset_ray", "simulate_shard"]
