"""Collect a dataset in simulation: random valid poses, seen by the rig, written as shards.

Pose ``i`` depends only on (seed, i), so the same seed gives the same data whatever the
number of workers, and a resumed or extended collection equals an uninterrupted one.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import signal
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from .._io import atomic_write_json
from ..collect.damage import damaged_link_names, make_simulator
from ..collect.rig import RigConfig
from ..collect.simulator import Simulator
from ..errors import SelfModelError
from ..normalizer import Normalizer
from ..robots import Robot, RobotSpec, spec_from_record
from ..robots.damage import Damage
from ..robots.robot import urdf_sha256
from .format import (
    FORMAT,
    MANIFEST,
    SHARDS,
    SPLIT,
    VERSION,
    Dataset,
    clean_temporary,
    covered_prefix,
    list_shards,
    make_split,
    missing_ranges,
    read_manifest,
    write_shard,
)


class Interrupted(SelfModelError):
    exit_code = 130


# ----------------------------------------------------------------------------------------
# output folder rules
# ----------------------------------------------------------------------------------------
def prepare_output(out: Path, *, resume: bool, overwrite: bool) -> bool:
    """Check or create the output folder. Returns True when an existing dataset is resumed.
    Never deletes anything that is not a selfmodel dataset."""
    out = Path(out)
    if resume and overwrite:
        raise SelfModelError("--resume and --overwrite exclude each other")
    if out.exists() and not out.is_dir():
        raise SelfModelError(f"output path exists and is not a folder: {out}")
    if out.is_dir():
        has_manifest = (out / MANIFEST).exists()
        entries = [p for p in out.iterdir()]
        if has_manifest:
            read_manifest(out)  # refuse to touch something that only looks like a dataset
            if resume:
                return True
            if overwrite:
                shutil.rmtree(out / SHARDS, ignore_errors=True)
                for f in (MANIFEST, SPLIT):
                    (out / f).unlink(missing_ok=True)
                return False
            raise SelfModelError(
                f"a dataset already exists at {out}; use --resume to continue or extend it, or --overwrite to replace it"
            )
        if resume:
            raise SelfModelError(f"nothing to resume: {out} holds no selfmodel dataset")
        if entries:
            if overwrite:
                raise SelfModelError(f"refusing to overwrite {out}: it is not a selfmodel dataset")
            raise SelfModelError(f"output folder exists and is not empty: {out}")
    else:
        if resume:
            raise SelfModelError(f"nothing to resume: {out} does not exist")
        try:
            out.mkdir(parents=True)
        except (PermissionError, OSError) as e:
            raise SelfModelError(f"cannot create output folder {out}: {e.strerror or e}") from None
    probe = out / ".write-probe"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise SelfModelError(f"cannot write to output folder {out}: {e.strerror or e}") from None
    return False


def base_manifest(robot: Robot, rig: RigConfig, bounds, seed: int, source: str) -> dict:
    norm = Normalizer(
        bounds_min_m=tuple(map(float, bounds[0])),
        bounds_max_m=tuple(map(float, bounds[1])),
        q_lower_rad=tuple(map(float, robot.q_lower_rad)),
        q_upper_rad=tuple(map(float, robot.q_upper_rad)),
    )
    return {
        "format": FORMAT,
        "version": VERSION,
        "source": source,
        "robot": robot.spec.to_dict(),
        "urdf_sha256": urdf_sha256(robot.spec.urdf_path),
        "joint_names": list(robot.joint_names),
        "link_names": list(robot.link_names),
        "normalizer": norm.to_dict(),
        "rig": rig.to_dict(),
        "points_per_pose": int(rig.fusion.points_per_pose),
        "seed": int(seed),
    }


_COMPARED = ("format", "version", "source", "robot", "urdf_sha256", "rig", "points_per_pose", "seed", "normalizer", "damage")
_DEFAULTS = {"damage": {"kind": "intact"}}  # datasets made before a field existed


def _where_free(k: str, v):
    """The robot's entry without the URDF's path: the same file moved (another install of the
    package, a copied project) is the same robot, and its content is compared by its hash."""
    return {a: b for a, b in v.items() if a != "urdf_path"} if k == "robot" and isinstance(v, dict) else v


def check_compatible(old: dict, new: dict, out: Path) -> None:
    new = json.loads(json.dumps(new))  # tuples -> lists, as stored
    for k in _COMPARED:
        if _where_free(k, old.get(k, _DEFAULTS.get(k))) != _where_free(k, new.get(k, _DEFAULTS.get(k))):
            raise SelfModelError(
                f"cannot resume {out}: it was made with a different {k} "
                f"(stored {_short(old.get(k))}, asked {_short(new.get(k))})"
            )


def _short(v) -> str:
    s = str(v)
    return s if len(s) < 60 else s[:57] + "..."


# ----------------------------------------------------------------------------------------
# workers
# ----------------------------------------------------------------------------------------
_SIM: Simulator | None = None
_OUT: Path | None = None
_COUNTER = None


def simulate_range(sim: Simulator, start: int, end: int, counter=None) -> dict[str, np.ndarray]:
    """Simulate poses [start, end) with ``sim``: the arrays of one shard, as :func:`write_shard` takes them
    (``counter.value`` grows by one a pose when given)."""
    obs = []
    for i in range(start, end):
        obs.append(sim.sample_and_observe(i))
        if counter is not None:
            with counter.get_lock():
                counter.value += 1
    return {
        "joints_rad": np.stack([o.q_rad for o in obs]),
        "points_m": np.stack([o.points_m for o in obs]),
        "normals": np.stack([o.normals for o in obs]),
        "n_voxels": np.array([o.n_voxels for o in obs]),
        "ee_m": np.stack([o.ee_m for o in obs]),
        "T_world_link": np.stack([o.T_world_link for o in obs]),
        "camera": np.stack([o.camera for o in obs]) if all(o.camera is not None for o in obs) else None,
    }


def _worker_init(spec_dict: dict, rig_dict: dict, bounds, seed: int, out: str, counter, damage=None) -> None:
    global _SIM, _OUT, _COUNTER
    robot = Robot(RobotSpec.from_dict(spec_dict))
    _SIM = make_simulator(robot, RigConfig.from_dict(rig_dict), bounds, seed, Damage.from_dict(damage))
    _OUT, _COUNTER = Path(out), counter


def _worker_task(rng_range: tuple[int, int]) -> tuple[int, int]:
    assert _SIM is not None and _OUT is not None
    s, e = rng_range
    write_shard(_OUT, s, simulate_range(_SIM, s, e, _COUNTER))
    return s, e


@dataclass(frozen=True)
class ShardJob:
    """Everything a worker on any machine needs to simulate any pose range of one collection (plain records:
    picklable, small). A :class:`ShardBackend` receives it."""

    robot: dict
    """The robot's spec record (``RobotSpec.to_dict``); built-in robots are re-resolved by name where it runs."""
    urdf_sha256: str
    """sha256 of the robot's URDF file on the machine that writes the dataset (as in the manifest)."""
    rig: dict
    """The rig record (``RigConfig.to_dict``)."""
    bounds_m: tuple[tuple[float, float, float], tuple[float, float, float]]
    """Scene bounds, world metres: (min xyz, max xyz)."""
    seed: int
    """Seed of the poses and the sensor noise (pose i depends only on it and i)."""
    damage: dict
    """The damage record (``Damage.to_dict``; ``{"kind": "intact"}`` for the robot as built)."""

    def simulator(self) -> Simulator:
        """The simulator of this job in this process; refuses a URDF that differs from the writer's."""
        spec = spec_from_record(self.robot)
        try:
            sha = urdf_sha256(spec.urdf_path)
        except OSError as e:
            raise SelfModelError(f"cannot read the robot's URDF {spec.urdf_path} on this machine: {e.strerror or e} "
                                 "(a robot given by URDF path must be at the same path on every machine)") from None
        if sha != self.urdf_sha256:
            raise SelfModelError(f"the robot's URDF {spec.urdf_path} on this machine differs from the one the dataset "
                                 "records (sha256); install the same selfmodel and URDF on every machine")
        return make_simulator(Robot(spec), RigConfig.from_dict(self.rig), self.bounds_m, self.seed,
                              Damage.from_dict(self.damage))


class ShardBackend(Protocol):
    """Where the missing shards of :func:`collect_dataset` are simulated (other than this machine's processes):
    ``run`` simulates every pose range of ``todo`` (e.g. with :meth:`ShardJob.simulator` and
    :func:`simulate_range`), writes each with :func:`write_shard` into ``out`` and advances ``bar`` (tqdm) by its
    poses. It may raise KeyboardInterrupt (finished shards stay) or :class:`SelfModelError`. See
    :class:`selfmodel.data.collect_ray.RayBackend`."""

    def run(self, job: ShardJob, todo: list[tuple[int, int]], out: Path, bar) -> None: ...


class _Counter:
    """The in-process stand-in for a shared counter."""

    def __init__(self):
        self.value = 0

    def get_lock(self):
        import contextlib

        return contextlib.nullcontext()


# ----------------------------------------------------------------------------------------
def collect_dataset(
    out: str | Path,
    robot: Robot,
    poses: int,
    *,
    rig: RigConfig | None = None,
    seed: int = 0,
    workers: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    shard_size: int = 100,
    progress: bool = True,
    damage=None,
    backend: ShardBackend | None = None,
) -> Dataset:
    """Collect ``poses`` observations of ``robot`` into ``out`` and return the dataset.

    ``damage`` (a :class:`selfmodel.robots.damage.Damage`, None: intact) observes the robot
    after that damage; it is recorded in the manifest (see :mod:`selfmodel.robots.damage`).
    ``backend`` (None: ``workers`` processes on this machine) simulates the shards elsewhere, e.g. on a
    Ray cluster (:func:`selfmodel.data.collect_ray.collect_dataset_ray`); the dataset is the same file for file."""
    out = Path(out)
    if poses < 1:
        raise SelfModelError(f"--poses must be at least 1; got {poses}")
    if workers < 1:
        raise SelfModelError(f"--workers must be at least 1; got {workers}")
    if shard_size < 1:
        raise SelfModelError(f"shard size must be at least 1; got {shard_size}")
    bounds = robot.scene_bounds()
    if rig is None:
        rig = RigConfig()
        if robot.spec.bounds_m is None:
            rig = rig.fitted_to(*bounds)
    rig.validate()
    manifest = base_manifest(robot, rig, bounds, seed, "sim")
    damage = (damage or Damage()).resolved(robot)
    manifest["damage"] = damage.to_dict()
    if damage.kind == "stick":  # the ground-truth link frames include the stick's link
        manifest["link_names"] = damaged_link_names(robot, damage)
    resumed = prepare_output(out, resume=resume, overwrite=overwrite)
    if resumed:
        old = read_manifest(out)
        check_compatible(old, manifest, out)
        # the stored robot entry as it was (its URDF's path may be another install's): a resume
        # that adds nothing leaves dataset.json as it was, and the runs trained on it keep it
        manifest["robot"] = old["robot"]
        clean_temporary(out)
    manifest["target_poses"] = max(int(poses), covered(out)) if resumed else int(poses)
    _write_json(out / MANIFEST, manifest)

    todo = missing_ranges(list_shards(out), poses, shard_size)
    done_before = poses - sum(e - s for s, e in todo)
    bar = _progress(poses, done_before, progress)
    previous_term = _raise_on_sigterm()
    try:
        if backend is not None:
            job = ShardJob(robot=robot.spec.to_dict(), urdf_sha256=manifest["urdf_sha256"], rig=rig.to_dict(),
                           bounds_m=tuple(tuple(map(float, b)) for b in bounds), seed=int(seed), damage=damage.to_dict())
            backend.run(job, todo, out, bar)
        elif workers == 1 or len(todo) <= 1:
            sim = make_simulator(robot, rig, bounds, seed, damage)
            counter = _Counter()
            last = 0
            for s, e in todo:
                write_shard(out, s, simulate_range(sim, s, e, counter))
                bar.update(counter.value - last)
                last = counter.value
        else:
            ctx = mp.get_context("spawn")
            counter = ctx.Value("q", 0)
            with ctx.Pool(
                workers,
                initializer=_worker_init,
                initargs=(robot.spec.to_dict(), rig.to_dict(), [list(map(float, b)) for b in bounds], seed, str(out), counter,
                          damage.to_dict()),
            ) as pool:
                pending = pool.map_async(_worker_task, todo, chunksize=1)
                last = 0
                while not pending.ready():
                    pending.wait(0.25)
                    v = counter.value
                    bar.update(v - last)
                    last = v
                pending.get()  # re-raise a worker's error here
                bar.update(counter.value - last)
    except KeyboardInterrupt:
        bar.close()
        clean_temporary(out)
        have = covered(out)
        raise Interrupted(f"interrupted: {have} of {poses} poses are saved in {out}; continue with --resume") from None
    except SelfModelError as e:  # e.g. a full disk: the shard being written is removed, whole ones stay
        bar.close()
        clean_temporary(out)
        have = covered(out)
        raise SelfModelError(f"{e} ({have} of {poses} poses are saved in {out}; continue with --resume)") from None
    finally:
        bar.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    n = covered(out)
    _write_json(out / SPLIT, make_split(n, seed))
    return Dataset(out)


def _write_json(path: Path, obj) -> None:
    try:
        atomic_write_json(path, obj)
    except OSError as e:
        raise SelfModelError(f"cannot write {path}: {e.strerror or e}") from None


def _raise_on_sigterm():
    """Turn SIGTERM into KeyboardInterrupt (so worker processes are stopped and temporary
    files removed, as on Ctrl-C). Returns the previous handler, or None off the main thread."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def covered(out: Path) -> int:
    return covered_prefix(list_shards(out))


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit="pose",
        desc="collect",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
        mininterval=0.5,
    )


def rig_for(robot: Robot, rig_path: str | Path | None = None, noise: bool = False, points_per_pose: int | None = None,
            joint_lag_s: float | None = None) -> RigConfig:
    """The rig a collect job uses: a user's JSON, or the paper's (fitted to other robots' bounds)."""
    rig = RigConfig.from_json(rig_path) if rig_path else RigConfig()
    if rig_path is None and robot.spec.bounds_m is None:
        rig = rig.fitted_to(*robot.scene_bounds())
    if noise:
        rig = replace(rig, noise=replace(rig.noise, enabled=True))
    if points_per_pose is not None:
        if points_per_pose < 1:
            raise SelfModelError(f"--points must be at least 1; got {points_per_pose}")
        rig = replace(rig, fusion=replace(rig.fusion, points_per_pose=int(points_per_pose)))
    if joint_lag_s:
        if not (0 < joint_lag_s < 1):
            raise SelfModelError(f"--joint-lag-s must be between 0 and 1 s; got {joint_lag_s}")
        rig = replace(rig, noise=replace(rig.noise, joint_lag_s=float(joint_lag_s)))
    rig.validate()
    return rig

