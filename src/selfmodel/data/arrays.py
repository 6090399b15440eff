"""Ingest clouds held in memory (:func:`ingest_arrays`), for users with their own capture code.

Each pose is a cloud of world points (the robot's base frame, metres) and the joint angles
(radians, in the robot's joint order) at which it was seen; normals are optional. The poses
go through the same pipeline as ``selfmodel ingest`` (clip to the bounds, one point per
voxel, a fixed count, staged and published whole), so the dataset is the same as one
ingested from files.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..collect.fusion import fuse_clouds
from ..collect.rig import FusionConfig
from ..errors import SelfModelError
from ..robots import Robot
from .format import Dataset
from .ingest_job import ingest_recording, scene_bounds
from .normals import orient_outward


def _as_numpy(a: Any, what: str) -> np.ndarray:
    """An array of numbers from numpy, torch or nested lists (no copy where possible)."""
    if hasattr(a, "detach") and hasattr(a, "cpu"):  # a torch tensor
        a = a.detach().cpu().numpy()
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError):
        raise SelfModelError(f"{what} must be an array of numbers") from None
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise SelfModelError(f"{what} must be an array of numbers; got dtype {arr.dtype}")
    return arr


def _per_pose(values: Any, what: str) -> list[np.ndarray]:
    """A list of per-pose arrays from a sequence of arrays or one (P, N, 3) array."""
    if isinstance(values, (str, bytes, dict)):
        raise SelfModelError(f"{what} must be a list of (N, 3) arrays or one (P, N, 3) array")
    if isinstance(values, Sequence):
        return [_as_numpy(v, f"{what}[{i}]") for i, v in enumerate(values)]
    arr = _as_numpy(values, what)
    if arr.ndim != 3:
        raise SelfModelError(f"{what} must be a list of (N, 3) arrays or one (P, N, 3) array; got shape {arr.shape}")
    return list(arr)


def _check_cloud(a: np.ndarray, what: str) -> None:
    if a.ndim != 2 or a.shape[1] != 3:
        raise SelfModelError(f"{what} must be an (N, 3) array; got shape {a.shape}")
    if len(a) == 0:
        raise SelfModelError(f"{what} holds no points")
    bad = int((~np.isfinite(a)).any(axis=1).sum())
    if bad:
        raise SelfModelError(f"{what} holds {bad} point(s) with NaN or infinity; drop missing returns before ingesting")


@dataclass
class ArrayPose:
    """One pose given in memory."""

    label: str
    joints_rad: np.ndarray
    points: np.ndarray
    normals: np.ndarray | None
    ee_m: np.ndarray
    viewpoint_m: np.ndarray | None


class ArrayRecording:
    """Poses given as arrays (see :func:`ingest_arrays`)."""

    source = "ingest:arrays"

    def __init__(self, poses: list[ArrayPose]):
        self.poses = poses

    def rig_record(self, fusion: FusionConfig) -> dict:
        return {"fusion": asdict(fusion)}

    def provenance(self) -> dict:
        return {"poses": len(self.poses), "normals_given": self.poses[0].normals is not None,
                "viewpoints_given": self.poses[0].viewpoint_m is not None}

    def observe(self, pose: ArrayPose, bounds_m, fusion: FusionConfig, rng: np.random.Generator):
        P = np.asarray(pose.points, dtype=np.float64)
        N = None if pose.normals is None else np.asarray(pose.normals, dtype=np.float64)
        P_out, N_out, nv = fuse_clouds(P, N, *bounds_m, fusion, rng, viewpoint_m=pose.viewpoint_m)
        if N is None and pose.viewpoint_m is None:
            N_out = orient_outward(P_out, N_out)
        return P_out, N_out, nv


def ingest_arrays(
    points_list,
    joints,
    robot: Robot | str,
    *,
    out: str | os.PathLike,
    normals_list=None,
    ee_m=None,
    viewpoints_m=None,
    points_per_pose: int | None = None,
    bounds_m: Sequence[float] | None = None,
    seed: int = 0,
    overwrite: bool = False,
    shard_size: int = 100,
    progress: bool = True,
) -> Dataset:
    """Write clouds captured by your own code as a dataset at ``out`` and return it.

    ``points_list``: P clouds, a list of (N_i, 3) arrays or one (P, N, 3) array, world metres
    (the robot's base frame); numpy or torch. ``joints``: (P, dof) radians in
    ``robot.joint_names`` order. ``robot``: a :class:`~selfmodel.robots.Robot` or a built-in
    name. Optional: ``normals_list`` (unit outward normals, shaped like the points; else they
    are estimated by PCA and oriented towards ``viewpoints_m``, (3,) or (P, 3) metres, or by
    rays from inside), ``ee_m`` (P, 3) end-effector points. ``bounds_m`` is (xmin, ymin,
    zmin, xmax, ymax, zmax), default the robot's scene bounds; points outside are dropped.
    NaN or infinite values and wrong shapes are refused (:class:`SelfModelError`) before
    anything is written; an existing dataset at ``out`` is replaced only with ``overwrite``,
    and only once the new one is complete."""
    own = isinstance(robot, str)
    if own:
        from ..robots import load_robot

        robot = load_robot(robot)
    try:
        poses = _poses(points_list, joints, robot, normals_list, ee_m, viewpoints_m)
        bounds = scene_bounds(robot, bounds_m)
        return ingest_recording(ArrayRecording(poses), "arrays", "ingest_arrays", out, robot,
                                points_per_pose=points_per_pose, bounds=bounds, seed=seed, overwrite=overwrite,
                                shard_size=shard_size, progress=progress)
    finally:
        if own:
            robot.close()


def _poses(points_list, joints, robot: Robot, normals_list, ee_m, viewpoints_m) -> list[ArrayPose]:
    clouds = _per_pose(points_list, "points_list")
    if not clouds:
        raise SelfModelError("points_list holds no poses")
    P = len(clouds)
    q = _as_numpy(joints, "joints")
    if q.ndim != 2 or q.shape[0] != P:
        raise SelfModelError(f"joints must be a (P, dof) array with one row per cloud ({P}); got shape {q.shape}")
    q = robot.check_joints(q)
    for i, c in enumerate(clouds):
        _check_cloud(c, f"points_list[{i}]")
    normals: list[np.ndarray | None] = [None] * P
    if normals_list is not None:
        given = _per_pose(normals_list, "normals_list")
        if len(given) != P:
            raise SelfModelError(f"normals_list has {len(given)} entries for {P} clouds")
        for i, (n, c) in enumerate(zip(given, clouds)):
            if n.shape != c.shape:
                raise SelfModelError(f"normals_list[{i}] has shape {n.shape} but points_list[{i}] has {c.shape}")
            _check_cloud(n, f"normals_list[{i}]")
            if np.any(np.linalg.norm(np.asarray(n, np.float64), axis=1) < 1e-9):
                raise SelfModelError(f"normals_list[{i}] holds zero vectors")
        normals = given
    ee = np.full((P, 3), np.nan)
    if ee_m is not None:
        ee = _as_numpy(ee_m, "ee_m").astype(np.float64)
        if ee.shape != (P, 3) or not np.all(np.isfinite(ee)):
            raise SelfModelError(f"ee_m must be a finite ({P}, 3) array of metres; got shape {ee.shape}")
    views: list[np.ndarray | None] = [None] * P
    if viewpoints_m is not None:
        v = _as_numpy(viewpoints_m, "viewpoints_m").astype(np.float64)
        if v.shape == (3,):
            v = np.broadcast_to(v, (P, 3))
        if v.shape != (P, 3) or not np.all(np.isfinite(v)):
            raise SelfModelError(f"viewpoints_m must be a finite (3,) or ({P}, 3) array of metres; got shape {v.shape}")
        views = list(v)
    return [ArrayPose(f"pose {i}", q[i], clouds[i], normals[i], ee[i], views[i]) for i in range(P)]


__all__ = ["ArrayRecording", "ingest_arrays"]
