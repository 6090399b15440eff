"""Ingest real recordings into a selfmodel dataset (the same format as simulated collection).

Source formats (``selfmodel ingest --format ...``; docs/ingest.md shows examples):

``depth``
    ``manifest.json`` lists the cameras (pinhole intrinsics, a ``T_world_camera`` in OpenCV
    axes) and, per pose, the joint angles and one depth image per camera (``.npy`` in metres,
    or a 16-bit ``.png`` scaled by ``depth_scale``). The images are fused by the simulator's
    own code path (:func:`~selfmodel.collect.fusion.fuse_depth_views`, pixel-centre sampling,
    normals by PCA over the fused cloud, facing the camera that saw each point).
``cloud``
    ``manifest.json`` (``{"poses": [{"cloud": ..., "joints_rad": [...]}]}``) or
    ``manifest.csv`` (header ``cloud,<one column per joint>``) names one already-fused cloud
    per pose, a ``.ply`` or an ``.npz`` with ``points`` and optional ``normals``. Missing
    normals are estimated by PCA and oriented by :func:`orient_outward` (or towards a given
    ``viewpoint_m``).
``official``
    The paper's official release: ``robot_state.json`` maps pose index ``"i"`` to
    ``[[position, velocity] per joint ..., [x, y, z] of the end-effector]`` and ``mesh_{i}.ply``
    holds that pose's geometry (a mesh, sampled evenly on its faces with the face normals, or
    a cloud, as in ``cloud``). The first ``dof`` positions are the joint angles; further joint
    states (the gripper) are ignored.
``rosbag``
    A ROS 1 or ROS 2 bag: :mod:`selfmodel.data.rosbag` parses it, and it goes through the same
    pipeline (:func:`ingest_recording`), as do clouds held in memory
    (:func:`selfmodel.data.ingest_arrays`).

Every source is validated before anything is written; the dataset is built in a staging
folder inside ``--out`` and moved into place only when every pose has been fused, so a bad
file at pose 900 leaves an existing dataset (``--overwrite``) untouched. Ingested datasets
carry no link transforms, and ``ee_m`` is NaN where the source does not give it.

Non-finite input: a NaN or infinite joint angle refuses the recording; NaN or infinite
points (or normals) of a source cloud or depth image are missing returns, as sensors mark
them, and are dropped by the fusion (a cloud with nothing else is refused); nothing
non-finite is ever written to a shard (:func:`~selfmodel.data.format.write_shard` refuses it).
Files named by a manifest must lie inside ``--src``: absolute paths, ``..`` and symbolic
links that lead out of it are refused.

The modules, one job each: :mod:`~selfmodel.data.ingest_depth` (depth frames),
:mod:`~selfmodel.data.ingest_cloud` (clouds and the official release),
:mod:`~selfmodel.data.ingest_source` (the manifest and path checks they share),
:mod:`~selfmodel.data.normals` (orienting estimated normals), :mod:`~selfmodel.data.ingest_job`
(fusing, staging and publishing) and :mod:`~selfmodel.data.rosbag`. This module is the entry
(:func:`ingest_dataset`, which hands ``--format rosbag`` to the bag reader) and keeps their
public names.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, get_args

from ..errors import SelfModelError
from ..robots import Robot
from .format import Dataset
from .ingest_cloud import CloudRecording, OfficialRecording, read_cloud, read_official_geometry
from .ingest_depth import DepthRecording, IngestCamera, read_depth_image
from .ingest_job import ingest_recording, scene_bounds
from .ingest_source import Recording, SourcePose
from .normals import orient_outward
from .rosbag import RosbagConfig, ingest_rosbag

IngestFormat = Literal["depth", "cloud", "official"]
FORMATS: tuple[str, ...] = get_args(IngestFormat)


def open_recording(fmt: IngestFormat, src: str | os.PathLike, robot: Robot) -> Recording:
    """Parse and validate a source folder (reads its manifest; checks that every file exists)."""
    src = Path(src)
    if fmt not in FORMATS:
        raise SelfModelError(f"unknown ingest format {fmt!r}; formats: {', '.join(FORMATS)}")
    if not src.exists():
        raise SelfModelError(f"source folder not found: {src}")
    if not src.is_dir():
        raise SelfModelError(f"source path is not a folder: {src}")
    cls = {"depth": DepthRecording, "cloud": CloudRecording, "official": OfficialRecording}[fmt]
    return cls(src, robot)


def ingest_dataset(
    fmt: IngestFormat | Literal["rosbag"],
    src: str | os.PathLike,
    out: str | os.PathLike,
    robot: Robot,
    *,
    points_per_pose: int | None = None,
    bounds_m: Sequence[float] | None = None,
    seed: int = 0,
    overwrite: bool = False,
    shard_size: int = 100,
    progress: bool = True,
    rosbag: RosbagConfig | None = None,
) -> Dataset:
    """Ingest the recording in ``src`` (format ``fmt``: depth, cloud, official or rosbag) as a
    dataset at ``out`` and return it. ``bounds_m`` is (xmin, ymin, zmin, xmax, ymax, zmax),
    default the robot's scene bounds; pose ``i`` is fused with the random stream (seed, i).
    ``rosbag`` (a :class:`~selfmodel.data.rosbag.RosbagConfig`) sets up ``fmt="rosbag"``."""
    if fmt == "rosbag":
        return ingest_rosbag(src, out, robot, rosbag or RosbagConfig(), points_per_pose=points_per_pose,
                             bounds_m=bounds_m, seed=seed, overwrite=overwrite, shard_size=shard_size, progress=progress)
    if rosbag is not None:
        raise SelfModelError(f"rosbag settings apply to --format rosbag only, not {fmt}")
    if shard_size < 1:
        raise SelfModelError(f"shard size must be at least 1; got {shard_size}")
    recording = open_recording(fmt, src, robot)
    return ingest_recording(recording, fmt, str(Path(src).resolve()), out, robot, points_per_pose=points_per_pose,
                            bounds=scene_bounds(robot, bounds_m), seed=seed, overwrite=overwrite, shard_size=shard_size,
                            progress=progress)


__all__ = [
    "FORMATS",
    "CloudRecording",
    "DepthRecording",
    "IngestCamera",
    "IngestFormat",
    "OfficialRecording",
    "Recording",
    "SourcePose",
    "ingest_dataset",
    "ingest_recording",
    "open_recording",
    "orient_outward",
    "read_cloud",
    "read_depth_image",
    "read_official_geometry",
]
