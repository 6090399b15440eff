"""Ingest of depth frames (``selfmodel ingest --format depth``).

``manifest.json`` lists the cameras (pinhole intrinsics, a ``T_world_camera`` in OpenCV axes)
and, per pose, the joint angles and one depth image per camera (``.npy`` in metres, or a
16-bit ``.png`` scaled by ``depth_scale``). The images are fused by the simulator's own code
path (:func:`~selfmodel.collect.fusion.fuse_depth_views`, pixel-centre sampling, normals by
PCA over the fused cloud, facing the camera that saw each point). :func:`parse_camera` also
checks the cameras of a bag's depth topics (:mod:`selfmodel.data.rosbag`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..collect.fusion import DepthView, fuse_depth_views
from ..collect.rig import PIXEL_CENTER_OFFSET, CameraConfig, FusionConfig, RigConfig
from ..errors import SelfModelError
from ..robots import Robot
from .ingest_source import (SourcePose, finite_numbers, optional_vector, pose_joints, poses_list, positive_number,
                            read_json, source_file)

#: The manifest of a depth recording, in its source folder.
DEPTH_MANIFEST = "manifest.json"
#: Largest relative difference between fx and fy accepted (the pinhole model has square pixels).
FOCAL_TOLERANCE = 0.005
#: Tolerance of the rigid-transform check of ``T_world_camera``.
RIGID_TOLERANCE = 1e-3


@dataclass(frozen=True)
class IngestCamera:
    """A real camera of a depth recording."""

    name: str
    """Name that the poses' ``depth`` entries use."""
    camera: CameraConfig
    """Intrinsics (square pixels) and the nominal pose."""
    T_world_camera: np.ndarray
    """(4, 4) camera-to-world, OpenCV axes."""
    record: dict
    """The manifest's entry, as stored in the dataset's provenance."""


def rigid_transform(value: Any, what: str) -> np.ndarray:
    """A finite (4, 4) rotation-and-translation matrix (its last row made exactly 0 0 0 1)."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SelfModelError(f"{what} must be a 4 x 4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SelfModelError(f"{what} must be a finite 4 x 4 matrix (rows of 4 numbers)")
    R = T[:3, :3]
    if (
        not np.allclose(T[3], [0, 0, 0, 1], atol=RIGID_TOLERANCE)
        or not np.allclose(R.T @ R, np.eye(3), atol=RIGID_TOLERANCE)
        or np.linalg.det(R) < 0
    ):
        raise SelfModelError(f"{what} is not a rigid transform (rotation and translation, last row 0 0 0 1)")
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def parse_camera(c: Any, label: str) -> IngestCamera:
    """A camera entry (``name``, ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``,
    ``T_world_camera``, optional ``near_m`` and ``far_m``), validated; ``label`` names it in
    the messages."""
    if not isinstance(c, dict):
        raise SelfModelError(f"{label} must be a JSON object")
    missing = [k for k in ("name", "width", "height", "fx", "fy", "cx", "cy", "T_world_camera") if k not in c]
    if missing:
        raise SelfModelError(f"{label} lacks {', '.join(missing)}")
    name = c["name"]
    if not isinstance(name, str) or not name:
        raise SelfModelError(f"{label}: name must be a non-empty string")
    label = f"{label} ({name})"
    for k in ("width", "height"):
        if isinstance(c[k], bool) or not isinstance(c[k], int) or c[k] < 2:
            raise SelfModelError(f"{label}: {k} must be a whole number of pixels, at least 2")
    fx, fy = positive_number(c["fx"], f"{label}: fx"), positive_number(c["fy"], f"{label}: fy")
    cx, cy = (float(v) for v in finite_numbers([c["cx"], c["cy"]], f"{label}: cx, cy", 2))
    if abs(fx - fy) > FOCAL_TOLERANCE * max(fx, fy):
        raise SelfModelError(
            f"{label} has fx = {fx:g} and fy = {fy:g}: selfmodel's pinhole model needs square pixels "
            f"(fx and fy within {FOCAL_TOLERANCE:.1%}); resample its depth images to square pixels first"
        )
    T = rigid_transform(c["T_world_camera"], f"{label}: T_world_camera")
    f = 0.5 * (fx + fy)
    position = T[:3, 3]
    clip = {k: positive_number(c[k], f"{label}: {k}") for k in ("near_m", "far_m") if k in c}
    camera = CameraConfig(
        position_m=tuple(map(float, position)),
        target_m=tuple(map(float, position + T[:3, 2])),
        up=tuple(map(float, -T[:3, 1])),
        width=c["width"],
        height=c["height"],
        hfov_deg=math.degrees(2.0 * math.atan(c["width"] / (2.0 * f))),
        cx=cx,
        cy=cy,
        **clip,
    )
    try:
        camera.validate()
    except SelfModelError as e:
        raise SelfModelError(f"{label}: {e}") from None
    record = {k: c[k] for k in ("name", "width", "height", "fx", "fy", "cx", "cy")}
    record["T_world_camera"] = T.tolist()
    return IngestCamera(name, camera, T, record)


def read_depth_image(path: Path, depth_scale_m: float) -> np.ndarray:
    """A depth image as (height, width) metres: ``.npy`` of floats (metres) or integers
    (times ``depth_scale_m``), or a 16-bit single-channel ``.png`` (times ``depth_scale_m``)."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise SelfModelError(f"unreadable or truncated depth image {path}: {e}") from None
        if not isinstance(a, np.ndarray) or a.ndim != 2:
            raise SelfModelError(f"depth image {path} must be a 2-D array; got shape {getattr(a, 'shape', None)}")
        if np.issubdtype(a.dtype, np.integer):
            return a.astype(np.float64) * depth_scale_m
        if not np.issubdtype(a.dtype, np.floating):
            raise SelfModelError(f"depth image {path} must hold numbers; its dtype is {a.dtype}")
        return a.astype(np.float64)
    if suffix == ".png":
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
                mode = im.mode
                a = np.asarray(im)
        except (OSError, ValueError, SyntaxError) as e:
            raise SelfModelError(f"unreadable or truncated depth image {path}: {e}") from None
        if mode not in ("I;16", "I;16B", "I;16L", "I") or a.ndim != 2:
            raise SelfModelError(f"depth image {path} must be a 16-bit single-channel PNG; its mode is {mode}")
        return a.astype(np.float64) * depth_scale_m
    raise SelfModelError(f"depth images must be .npy or .png files: {path}")


class DepthRecording:
    """``--format depth``: depth images of calibrated cameras, fused like the simulator's."""

    source = "ingest:depth"

    def __init__(self, src: Path, robot: Robot):
        path = src / DEPTH_MANIFEST
        m = read_json(path, f"depth manifest {DEPTH_MANIFEST}")
        poses = poses_list(m, path)
        self.depth_scale_m = positive_number(m.get("depth_scale", 0.001), f"{path.name}: depth_scale")
        cams = m.get("cameras")
        if not isinstance(cams, list) or not cams:
            raise SelfModelError(f"{path} needs a non-empty list \"cameras\"")
        self.cameras: dict[str, IngestCamera] = {}
        for i, c in enumerate(cams):
            cam = parse_camera(c, f"{path.name} camera {i}")
            if cam.name in self.cameras:
                raise SelfModelError(f"{path.name} names camera {cam.name!r} twice")
            self.cameras[cam.name] = cam
        self.poses = [self._pose(src, robot, p, f"{path.name} pose {i}") for i, p in enumerate(poses)]

    def _pose(self, src: Path, robot: Robot, p: dict, label: str) -> SourcePose:
        q = pose_joints(robot, p.get("joints_rad"), label)
        depth = p.get("depth")
        if not isinstance(depth, dict) or not depth:
            raise SelfModelError(f"{label}: depth must map camera names to depth image files")
        for name in depth:
            if name not in self.cameras:
                raise SelfModelError(f"{label}: unknown camera {name!r} (cameras: {', '.join(self.cameras)})")
        files = {name: source_file(src, f, f"{label}: depth image of {name}") for name, f in depth.items()}
        ee = optional_vector(p, "ee_m", label)
        return SourcePose(label, q, files, np.full(3, np.nan) if ee is None else ee)

    def rig_record(self, fusion: FusionConfig) -> dict:
        return RigConfig(cameras=tuple(c.camera for c in self.cameras.values()), fusion=fusion).to_dict()

    def provenance(self) -> dict:
        return {"depth_scale": self.depth_scale_m, "cameras": [c.record for c in self.cameras.values()]}

    def observe(
        self, pose: SourcePose, bounds_m: tuple[np.ndarray, np.ndarray], fusion: FusionConfig, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int]:
        views = []
        for name, path in pose.files.items():
            cam = self.cameras[name]
            depth_m = read_depth_image(path, self.depth_scale_m)
            if depth_m.shape != (cam.camera.height, cam.camera.width):
                raise SelfModelError(
                    f"depth image {path} is {depth_m.shape[1]} x {depth_m.shape[0]} pixels "
                    f"but camera {name} is {cam.camera.width} x {cam.camera.height}"
                )
            views.append(DepthView(depth_m, cam.camera, cam.T_world_camera, pixel_offset=PIXEL_CENTER_OFFSET))
        P, N, nv, C = fuse_depth_views(views, *bounds_m, fusion, rng, return_camera=True)
        rig_index = np.array([list(self.cameras).index(name) for name in pose.files], dtype=np.uint8)
        return P, N, nv, rig_index[C]  # which rig camera saw each point (self-calibration)


__all__ = ["DEPTH_MANIFEST", "FOCAL_TOLERANCE", "RIGID_TOLERANCE", "DepthRecording", "IngestCamera", "parse_camera",
           "read_depth_image", "rigid_transform"]
