"""The pipeline every ingest source shares (:func:`ingest_recording`): fuse each pose of a
parsed recording, write the shards into a staging folder inside the output folder, and
publish the dataset only when every pose is done (the manifest last), so a bad file at pose
900 leaves an existing dataset (``--overwrite``) untouched. Files, bags
(:mod:`selfmodel.data.rosbag`) and clouds held in memory (:mod:`selfmodel.data.arrays`) all
end here.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._io import atomic_write_json
from ..collect.rig import FusionConfig, RigConfig
from ..collect.simulator import pose_rng
from ..errors import SelfModelError
from ..robots import Robot
from .collect_job import base_manifest, prepare_output
from .format import MANIFEST, SHARDS, SPLIT, Dataset, make_split, read_manifest, write_shard
from .ingest_depth import DepthRecording
from .ingest_source import Recording, SourcePose, finite_numbers


def scene_bounds(robot: Robot, bounds_m: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) corners of the scene, metres: ``bounds_m`` (xmin, ymin, zmin, xmax, ymax,
    zmax), checked, or the robot's scene bounds when None."""
    if bounds_m is None:
        lo, hi = robot.scene_bounds()
        return np.asarray(lo, float), np.asarray(hi, float)
    b = finite_numbers(list(bounds_m), "--bounds (xmin ymin zmin xmax ymax zmax)", 6)
    lo, hi = b[:3], b[3:]
    if np.any(lo >= hi):
        raise SelfModelError(f"--bounds need min < max on every axis; got min {lo.tolist()} max {hi.tolist()}")
    return lo, hi


def _fusion(recording: Recording, points_per_pose: int | None) -> FusionConfig:
    n = FusionConfig().points_per_pose if points_per_pose is None else points_per_pose
    if n < 1:
        raise SelfModelError(f"--points must be at least 1; got {n}")
    # real depth images are noisy: PCA normals over the fused cloud (what the simulator
    # chooses with sensor noise on); given clouds keep their normals or get PCA ones
    return FusionConfig(points_per_pose=int(n), normals="cloud" if isinstance(recording, DepthRecording) else "auto")


def _check_output(out: Path, overwrite: bool) -> tuple[bool, bool]:
    """Refuse a forbidden output before any work. Returns (replacing an existing dataset,
    folder created here). Deletes nothing: a replaced dataset goes only at the end."""
    if out.is_dir() and (out / MANIFEST).exists():
        read_manifest(out)  # refuse to touch something that only looks like a dataset
        if not overwrite:
            raise SelfModelError(f"a dataset already exists at {out}; use --overwrite to replace it")
        return True, False
    created = not out.exists()
    prepare_output(out, resume=False, overwrite=overwrite)
    return False, created


def _publish(staging: Path, out: Path, replacing: bool, overwrite: bool) -> None:
    """Move a finished dataset from ``staging`` into ``out`` (the manifest last)."""
    if replacing:
        prepare_output(out, resume=False, overwrite=overwrite)
    for name in (SHARDS, SPLIT, MANIFEST):
        os.replace(staging / name, out / name)
    staging.rmdir()


def ingest_recording(
    recording: Recording,
    fmt: str,
    src_record: str,
    out: str | os.PathLike,
    robot: Robot,
    *,
    points_per_pose: int | None,
    bounds: tuple[np.ndarray, np.ndarray],
    seed: int,
    overwrite: bool,
    shard_size: int = 100,
    progress: bool = True,
) -> Dataset:
    """The pipeline every source shares: fuse each pose of a parsed ``recording`` (with the
    random stream (seed, i)), write the shards into a staging folder inside ``out`` and
    publish them only when every pose is done. ``src_record`` is what the manifest stores
    as the source."""
    out = Path(out)
    if shard_size < 1:
        raise SelfModelError(f"shard size must be at least 1; got {shard_size}")
    fusion = _fusion(recording, points_per_pose)
    manifest = base_manifest(robot, RigConfig(fusion=fusion), bounds, seed, recording.source)
    manifest["rig"] = recording.rig_record(fusion)
    manifest["target_poses"] = len(recording.poses)
    manifest["ingest"] = {"format": fmt, "src": src_record, **recording.provenance()}

    replacing, created = _check_output(out, overwrite)
    staging = Path(tempfile.mkdtemp(prefix=".ingest-partial-", dir=out))
    try:
        atomic_write_json(staging / MANIFEST, manifest)  # its bounds quantize the shards
        with _progress(len(recording.poses), fmt, progress) as bar:
            for start in range(0, len(recording.poses), shard_size):
                chunk = recording.poses[start : start + shard_size]
                write_shard(staging, start, _fuse_chunk(recording, chunk, start, bounds, fusion, seed, bar))
        atomic_write_json(staging / SPLIT, make_split(len(recording.poses), seed))
        _publish(staging, out, replacing, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created:
            try:
                out.rmdir()
            except OSError:
                pass
        raise
    return Dataset(out)


def _fuse_chunk(
    recording: Recording,
    poses: list[SourcePose],
    start: int,
    bounds_m: tuple[np.ndarray, np.ndarray],
    fusion: FusionConfig,
    seed: int,
    bar,
) -> dict[str, np.ndarray]:
    points, normals, n_voxels, cameras = [], [], [], []
    for i, pose in enumerate(poses, start=start):
        try:
            # (points, normals, voxels) and, for depth recordings, the rig camera of each point
            P, N, nv, *C = recording.observe(pose, bounds_m, fusion, pose_rng(seed, i))
        except SelfModelError as e:
            raise SelfModelError(f"{pose.label}: {e}") from None
        points.append(P)
        normals.append(N)
        n_voxels.append(nv)
        cameras.append(C[0] if C else None)
        bar.update(1)
    return {
        "joints_rad": np.stack([p.joints_rad for p in poses]),
        "points_m": np.stack(points),
        "normals": np.stack(normals),
        "n_voxels": np.asarray(n_voxels),
        "ee_m": np.stack([p.ee_m for p in poses]),
        "camera": np.stack(cameras) if all(c is not None for c in cameras) else None,
    }


def _progress(total: int, fmt: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        unit="pose",
        desc=f"ingest {fmt}",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
        mininterval=0.5,
    )


__all__ = ["ingest_recording", "scene_bounds"]
