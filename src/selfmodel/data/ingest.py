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
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

import numpy as np

from .._io import atomic_write_json
from ..collect.fusion import DepthView, fuse_clouds, fuse_depth_views
from ..collect.rig import PIXEL_CENTER_OFFSET, CameraConfig, FusionConfig, RigConfig
from ..collect.simulator import pose_rng
from ..errors import SelfModelError
from ..robots import Robot
from .collect_job import base_manifest, prepare_output
from .format import Dataset, make_split, read_manifest, write_shard
from .ply import read_ply

IngestFormat = Literal["depth", "cloud", "official"]
FORMATS: tuple[str, ...] = get_args(IngestFormat)

#: Largest relative difference between fx and fy accepted (the pinhole model has square pixels).
FOCAL_TOLERANCE = 0.005
#: Surface samples per voxel-sized patch of area when a mesh is turned into a cloud.
SURFACE_SAMPLES_PER_VOXEL = 4
#: Most surface samples drawn from one mesh.
MAX_SURFACE_SAMPLES = 2_000_000
#: Tolerance of the rigid-transform check of ``T_world_camera``.
RIGID_TOLERANCE = 1e-3
#: How far the rays of :func:`orient_outward` look for the far side of a part, metres.
RAY_LENGTH_M = 0.2
#: Distinct points whose normals :func:`orient_outward` orients by rays (the rest follow).
MAX_ORIENTED_POINTS = 2048


@dataclass
class SourcePose:
    """One pose of a source, as listed by its manifest (its files are read when fused)."""

    label: str
    """How messages name the pose, e.g. ``manifest.json pose 3``."""
    joints_rad: np.ndarray
    """(dof,) joint angles, validated."""
    files: dict[str, Path]
    """Files to read: camera name -> depth image (depth), or ``{"cloud": path}``."""
    ee_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    """(3,) end-effector point in world metres, NaN when unknown."""
    viewpoint_m: np.ndarray | None = None
    """(3,) where the cloud was seen from (orients estimated normals), or None."""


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


class Recording(Protocol):
    """A parsed source folder of one format."""

    source: str
    poses: list[SourcePose]

    def rig_record(self, fusion: FusionConfig) -> dict:
        """The dataset manifest's ``rig`` entry."""
        ...

    def provenance(self) -> dict:
        """Format-specific facts stored under the manifest's ``ingest`` entry."""
        ...

    def observe(
        self, pose: SourcePose, bounds_m: tuple[np.ndarray, np.ndarray], fusion: FusionConfig, rng: np.random.Generator
    ) -> tuple:
        """Fused points (N, 3), unit outward normals (N, 3) and the distinct voxel count; a
        recording of depth images adds the index (N,) uint8 of the rig camera (in the order of
        :meth:`rig_record`'s cameras) that saw each point, which training uses to calibrate the
        cameras."""
        ...


# ----------------------------------------------------------------------------------------
# parsing helpers
# ----------------------------------------------------------------------------------------
def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise SelfModelError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise SelfModelError(f"cannot read {path}: {e}") from None
    except json.JSONDecodeError as e:
        raise SelfModelError(f"malformed JSON in {path}: {e}") from None


def _numbers(value: Any, what: str, length: int | None = None) -> np.ndarray:
    """A finite 1-D float vector from JSON or CSV values (of ``length`` when given)."""
    if isinstance(value, (str, bytes, dict)) or not isinstance(value, Sequence):
        raise SelfModelError(f"{what} must be a list of numbers")
    if any(isinstance(v, bool) for v in value):
        raise SelfModelError(f"{what} must be a list of numbers")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SelfModelError(f"{what} must be a list of numbers") from None
    if a.ndim != 1:
        raise SelfModelError(f"{what} must be a flat list of numbers")
    if length is not None and len(a) != length:
        raise SelfModelError(f"{what} must hold {length} numbers; got {len(a)}")
    if not np.all(np.isfinite(a)):
        raise SelfModelError(f"{what} contains NaN or infinity")
    return a


def _joints(robot: Robot, value: Any, label: str) -> np.ndarray:
    """Validated (dof,) joint angles of one pose."""
    if isinstance(value, (str, bytes, dict)) or not isinstance(value, Sequence):
        raise SelfModelError(f"{label}: joints_rad must be a list of numbers")
    try:
        return robot.check_joints(value)[0]
    except SelfModelError as e:
        raise SelfModelError(f"{label}: {e}") from None


def _positive(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise SelfModelError(f"{what} must be a positive number; got {value!r}")
    return float(value)


def _source_file(src: Path, name: Any, what: str) -> Path:
    """A file named by a manifest, relative to the source folder, which must exist and lie
    inside it (after resolving ``..`` and symbolic links): ingest reads nothing outside ``src``."""
    if not isinstance(name, str) or not name:
        raise SelfModelError(f"{what} must be a file name")
    if Path(name).is_absolute():
        raise SelfModelError(f"{what} {name!r} is an absolute path: name files relative to the source folder {src}")
    path = src / name
    try:
        inside = path.resolve().is_relative_to(src.resolve())
    except (OSError, RuntimeError) as e:  # e.g. a symbolic link loop
        raise SelfModelError(f"{what} {name!r} cannot be resolved: {e}") from None
    if not inside:
        raise SelfModelError(f"{what} {name!r} lies outside the source folder {src}; ingest reads only files inside it")
    if not path.is_file():
        raise SelfModelError(f"{what} not found: {path}")
    return path


def _rigid_transform(value: Any, what: str) -> np.ndarray:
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


def _poses_list(manifest: Any, path: Path) -> list:
    if not isinstance(manifest, dict):
        raise SelfModelError(f"{path} must hold a JSON object")
    poses = manifest.get("poses")
    if not isinstance(poses, list) or not poses:
        raise SelfModelError(f"{path} needs a non-empty list \"poses\"")
    for i, p in enumerate(poses):
        if not isinstance(p, dict):
            raise SelfModelError(f"{path.name} pose {i} must be a JSON object")
    return poses


def _optional_vector(entry: dict, key: str, label: str) -> np.ndarray | None:
    return None if entry.get(key) is None else _numbers(entry[key], f"{label}: {key}", 3)


# ----------------------------------------------------------------------------------------
# reading files
# ----------------------------------------------------------------------------------------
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


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) and normals (N, 3) or None from a ``.ply`` or ``.npz`` (``points``,
    optional ``normals``) file; refuses an empty file."""
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return read_ply(path)
    if suffix != ".npz":
        raise SelfModelError(f"clouds must be .ply or .npz files: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "points" not in z.files:
                held = ", ".join(z.files) or "nothing"
                raise SelfModelError(f"cloud file {path} lacks the array 'points' (it holds: {held})")
            points = np.asarray(z["points"])
            normals = np.asarray(z["normals"]) if "normals" in z.files else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise SelfModelError(f"unreadable or truncated cloud file {path}: {e}") from None
    for name, a in (("points", points), ("normals", normals)):
        if a is not None and (a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number)):
            raise SelfModelError(f"{name} in {path} must be an (N, 3) array of numbers; got shape {a.shape}")
    if len(points) == 0:
        raise SelfModelError(f"cloud file {path} holds no points")
    return points.astype(np.float64), None if normals is None else normals.astype(np.float64)


def read_official_geometry(
    path: Path, fusion: FusionConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) and normals (N, 3) or None of one ``mesh_{i}.ply``: a mesh is sampled
    evenly on its faces (seeded; normals are the face normals, so faces must wind
    counter-clockwise seen from outside); a cloud gives its vertices (and normals if stored)."""
    import trimesh

    if not path.is_file():
        raise SelfModelError(f"mesh file not found: {path}")
    try:
        geom = trimesh.load(path, file_type="ply", process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise SelfModelError(f"unreadable or truncated PLY file {path}: {e}") from None
    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0 or geom.area <= 0:
        return read_ply(path)
    if fusion.voxel_m > 0:
        count = math.ceil(SURFACE_SAMPLES_PER_VOXEL * geom.area / fusion.voxel_m**2)
    else:
        count = SURFACE_SAMPLES_PER_VOXEL * fusion.points_per_pose
    count = int(min(max(count, fusion.points_per_pose), MAX_SURFACE_SAMPLES))
    points, face_index = trimesh.sample.sample_surface(geom, count, seed=rng)
    return np.asarray(points, np.float64), np.asarray(geom.face_normals[face_index], np.float64)


def orient_outward(
    points_m: np.ndarray,
    normals: np.ndarray,
    ray_m: float = RAY_LENGTH_M,
    k: int = 16,
    max_points: int = MAX_ORIENTED_POINTS,
) -> np.ndarray:
    """The unit normals (N, 3) of a cloud (N, 3), each flipped to point out of the body.

    From each point a ray is marched along +n and along -n, in steps of a ball radius of
    1.5 times the median point spacing, for up to ``ray_m`` metres; the normal takes the side
    whose ray meets the cloud later (or never): from inside, a ray meets the far side of the
    part. Points whose two rays tie (both meet nothing, as under an unobserved face) take the
    orientation of their decided neighbours among the ``k`` nearest, spreading until nothing
    changes; the rest keep their given sign. Beyond ``max_points`` distinct points, a seeded
    subset is oriented so and every other point agrees with its nearest oriented neighbours.
    Needs no viewpoint, unlike flipping away from the centroid, which is wrong wherever the
    body is not convex (an arm: about a third of the normals)."""
    from scipy.spatial import cKDTree

    unique, first, inverse = np.unique(
        np.asarray(points_m, dtype=np.float64), axis=0, return_index=True, return_inverse=True
    )
    inverse = inverse.reshape(-1)
    n_out = np.asarray(normals, dtype=np.float64)[first].copy()
    if len(unique) <= max_points:
        return _orient_by_rays(unique, n_out, ray_m, k)[inverse]
    sub = np.random.default_rng(0).choice(len(unique), max_points, replace=False)
    n_out[sub] = _orient_by_rays(unique[sub], n_out[sub], ray_m, k)
    rest = np.setdiff1d(np.arange(len(unique)), sub)
    _, nb = cKDTree(unique[sub]).query(unique[rest], k=min(4, max_points))
    agree = np.einsum("nd,nkd->n", n_out[rest], n_out[sub][nb.reshape(len(rest), -1)])
    n_out[rest[agree < 0]] *= -1
    return n_out[inverse]


def _orient_by_rays(p_m: np.ndarray, normals: np.ndarray, ray_m: float, k: int) -> np.ndarray:
    """:func:`orient_outward` on distinct points (M, 3) with normals (M, 3)."""
    from scipy.spatial import cKDTree

    n_out = normals.copy()
    if len(p_m) < 3:
        return n_out
    tree = cKDTree(p_m)
    dist, nb = tree.query(p_m, k=min(k, len(p_m)))
    radius = 1.5 * float(np.median(dist[:, 1]))
    hit_m = np.full((2, len(p_m)), np.inf)
    for side, sign in enumerate((1.0, -1.0)):
        for t in np.arange(2 * radius, ray_m, radius)[::-1]:
            hit = tree.query_ball_point(p_m + sign * t * n_out, radius, return_length=True) > 0
            hit_m[side, hit] = t
    n_out[hit_m[0] < hit_m[1]] *= -1
    decided = hit_m[0] != hit_m[1]
    nb = nb[:, 1:]
    while not decided.all():
        todo = np.flatnonzero(~decided)
        votes = decided[nb[todo]]
        reached = votes.any(axis=1)
        if not reached.any():
            break
        agree = np.einsum("nd,nkd->nk", n_out[todo], n_out[nb[todo]]) * votes
        todo, agree = todo[reached], agree[reached].sum(axis=1)
        n_out[todo[agree < 0]] *= -1
        decided[todo] = True
    return n_out


def _fuse_cloud(
    points: np.ndarray,
    normals: np.ndarray | None,
    pose: SourcePose,
    bounds_m: tuple[np.ndarray, np.ndarray],
    fusion: FusionConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Fuse one given cloud; estimated normals without a viewpoint are oriented by rays."""
    try:
        P, N, n_voxels = fuse_clouds(points, normals, *bounds_m, fusion, rng, viewpoint_m=pose.viewpoint_m)
    except SelfModelError as e:
        raise SelfModelError(f"{pose.files['cloud']}: {e}") from None
    if normals is None and pose.viewpoint_m is None:
        N = orient_outward(P, N)
    return P, N, n_voxels


# ----------------------------------------------------------------------------------------
# the three formats
# ----------------------------------------------------------------------------------------
class DepthRecording:
    """``--format depth``: depth images of calibrated cameras, fused like the simulator's."""

    source = "ingest:depth"

    def __init__(self, src: Path, robot: Robot):
        path = src / "manifest.json"
        m = _read_json(path, "depth manifest manifest.json")
        poses = _poses_list(m, path)
        self.depth_scale_m = _positive(m.get("depth_scale", 0.001), f"{path.name}: depth_scale")
        cams = m.get("cameras")
        if not isinstance(cams, list) or not cams:
            raise SelfModelError(f"{path} needs a non-empty list \"cameras\"")
        self.cameras: dict[str, IngestCamera] = {}
        for i, c in enumerate(cams):
            cam = self._camera(c, f"{path.name} camera {i}")
            if cam.name in self.cameras:
                raise SelfModelError(f"{path.name} names camera {cam.name!r} twice")
            self.cameras[cam.name] = cam
        self.poses = [self._pose(src, robot, p, f"{path.name} pose {i}") for i, p in enumerate(poses)]

    @staticmethod
    def _camera(c: Any, label: str) -> IngestCamera:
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
        fx, fy = _positive(c["fx"], f"{label}: fx"), _positive(c["fy"], f"{label}: fy")
        cx, cy = (float(v) for v in _numbers([c["cx"], c["cy"]], f"{label}: cx, cy", 2))
        if abs(fx - fy) > FOCAL_TOLERANCE * max(fx, fy):
            raise SelfModelError(
                f"{label} has fx = {fx:g} and fy = {fy:g}: selfmodel's pinhole model needs square pixels "
                f"(fx and fy within {FOCAL_TOLERANCE:.1%}); resample its depth images to square pixels first"
            )
        T = _rigid_transform(c["T_world_camera"], f"{label}: T_world_camera")
        f = 0.5 * (fx + fy)
        position = T[:3, 3]
        clip = {k: _positive(c[k], f"{label}: {k}") for k in ("near_m", "far_m") if k in c}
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

    def _pose(self, src: Path, robot: Robot, p: dict, label: str) -> SourcePose:
        q = _joints(robot, p.get("joints_rad"), label)
        depth = p.get("depth")
        if not isinstance(depth, dict) or not depth:
            raise SelfModelError(f"{label}: depth must map camera names to depth image files")
        for name in depth:
            if name not in self.cameras:
                raise SelfModelError(f"{label}: unknown camera {name!r} (cameras: {', '.join(self.cameras)})")
        files = {name: _source_file(src, f, f"{label}: depth image of {name}") for name, f in depth.items()}
        ee = _optional_vector(p, "ee_m", label)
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


class CloudRecording:
    """``--format cloud``: one fused cloud per pose, listed by manifest.json or manifest.csv."""

    source = "ingest:cloud"

    def __init__(self, src: Path, robot: Robot):
        js, cs = src / "manifest.json", src / "manifest.csv"
        if js.exists() and cs.exists():
            raise SelfModelError(f"{src} holds both manifest.json and manifest.csv; keep one")
        if cs.exists():
            entries = self._csv_entries(cs, robot)
            self.manifest_name = cs.name
        elif js.exists():
            entries = _poses_list(_read_json(js, "cloud manifest"), js)
            self.manifest_name = js.name
        else:
            raise SelfModelError(f"cloud manifest not found: {src} needs manifest.json or manifest.csv")
        self.poses = []
        for i, e in enumerate(entries):
            label = f"{self.manifest_name} pose {i}"
            q = _joints(robot, e.get("joints_rad"), label)
            cloud = _source_file(src, e.get("cloud"), f"{label}: cloud file")
            ee = _optional_vector(e, "ee_m", label)
            view = _optional_vector(e, "viewpoint_m", label)
            self.poses.append(SourcePose(label, q, {"cloud": cloud}, np.full(3, np.nan) if ee is None else ee, view))

    @staticmethod
    def _csv_entries(path: Path, robot: Robot) -> list[dict]:
        """Rows of ``cloud,<joints...>[,ee_x,ee_y,ee_z][,viewpoint_x,viewpoint_y,viewpoint_z]``
        as JSON-like entries. Joint columns named exactly as the robot's joints are reordered."""
        try:
            with open(path, newline="") as f:
                reader = csv.reader(f)
                rows = [(reader.line_num, r) for r in reader if any(cell.strip() for cell in r)]
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise SelfModelError(f"cannot read {path}: {e}") from None
        if not rows:
            raise SelfModelError(f"{path} is empty")
        header = [h.strip() for h in rows[0][1]]
        if not header or header[0] != "cloud":
            raise SelfModelError(f"{path}: the header must start with the column 'cloud'")
        groups = {"ee_m": ("ee_x", "ee_y", "ee_z"), "viewpoint_m": ("viewpoint_x", "viewpoint_y", "viewpoint_z")}
        extra = {k: [header.index(c) for c in cols] for k, cols in groups.items() if all(c in header for c in cols)}
        taken = {0, *(i for cols in extra.values() for i in cols)}
        joint_cols = [i for i in range(len(header)) if i not in taken]
        names = [header[i] for i in joint_cols]
        if sorted(names) == sorted(robot.joint_names):
            joint_cols = [joint_cols[names.index(j)] for j in robot.joint_names]
        if len(rows) == 1:
            raise SelfModelError(f"{path} lists no poses")
        out = []
        for line, r in rows[1:]:
            if len(r) != len(header):
                raise SelfModelError(f"{path} line {line} has {len(r)} fields; the header has {len(header)}")
            try:
                entry: dict[str, Any] = {"cloud": r[0].strip(), "joints_rad": [float(r[i]) for i in joint_cols]}
                for k, cols in extra.items():
                    entry[k] = [float(r[i]) for i in cols]
            except ValueError:
                raise SelfModelError(f"{path} line {line}: the joint and point columns must be numbers") from None
            out.append(entry)
        return out

    def rig_record(self, fusion: FusionConfig) -> dict:
        return {"fusion": asdict(fusion)}

    def provenance(self) -> dict:
        return {"manifest": self.manifest_name}

    def observe(
        self, pose: SourcePose, bounds_m: tuple[np.ndarray, np.ndarray], fusion: FusionConfig, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int]:
        points, normals = read_cloud(pose.files["cloud"])
        return _fuse_cloud(points, normals, pose, bounds_m, fusion, rng)


class OfficialRecording:
    """``--format official``: the paper's release, ``robot_state.json`` and ``mesh_{i}.ply``."""

    source = "ingest:official"

    def __init__(self, src: Path, robot: Robot):
        path = src / "robot_state.json"
        state = _read_json(path, "robot_state.json")
        if not isinstance(state, dict) or not state:
            raise SelfModelError(f"{path} must map pose indices (\"0\", \"1\", ...) to joint states")
        indexed = []
        for k in state:
            try:
                indexed.append((int(k), k))
            except ValueError:
                raise SelfModelError(f"{path}: key {k!r} is not a pose index") from None
        self.poses = [self._pose(src, robot, k, state[k], f"{path.name} pose {k}") for _, k in sorted(indexed)]

    @staticmethod
    def _pose(src: Path, robot: Robot, key: str, entry: Any, label: str) -> SourcePose:
        if not isinstance(entry, list) or len(entry) < 2:
            raise SelfModelError(f"{label} must be a list of joint states followed by the end-effector [x, y, z]")
        *states, ee = entry
        if len(states) < robot.dof:
            raise SelfModelError(
                f"{label} has {len(states)} joint states; {robot.name} has {robot.dof} active joints "
                f"({', '.join(robot.joint_names)})"
            )
        positions = []
        for j, s in enumerate(states[: robot.dof]):
            first = s[0] if isinstance(s, list) and s else s
            if isinstance(first, bool) or not isinstance(first, (int, float)):
                raise SelfModelError(f"{label}: joint state {j} must be [position, velocity] (numbers)")
            positions.append(first)
        q = _joints(robot, positions, label)
        ee_m = _numbers(ee, f"{label}: end-effector position", 3)
        mesh = _source_file(src, f"mesh_{key}.ply", f"{label}: mesh file")
        return SourcePose(label, q, {"cloud": mesh}, ee_m)

    def rig_record(self, fusion: FusionConfig) -> dict:
        return {"fusion": asdict(fusion)}

    def provenance(self) -> dict:
        return {"state": "robot_state.json"}

    def observe(
        self, pose: SourcePose, bounds_m: tuple[np.ndarray, np.ndarray], fusion: FusionConfig, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int]:
        points, normals = read_official_geometry(pose.files["cloud"], fusion, rng)
        return _fuse_cloud(points, normals, pose, bounds_m, fusion, rng)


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


# ----------------------------------------------------------------------------------------
# the job
# ----------------------------------------------------------------------------------------
def _bounds(robot: Robot, bounds_m: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray]:
    if bounds_m is None:
        lo, hi = robot.scene_bounds()
        return np.asarray(lo, float), np.asarray(hi, float)
    b = _numbers(list(bounds_m), "--bounds (xmin ymin zmin xmax ymax zmax)", 6)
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
    if out.is_dir() and (out / "dataset.json").exists():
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
    for name in ("shards", "split.json", "dataset.json"):
        os.replace(staging / name, out / name)
    staging.rmdir()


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
    rosbag=None,
) -> Dataset:
    """Ingest the recording in ``src`` (format ``fmt``: depth, cloud, official or rosbag) as a
    dataset at ``out`` and return it. ``bounds_m`` is (xmin, ymin, zmin, xmax, ymax, zmax),
    default the robot's scene bounds; pose ``i`` is fused with the random stream (seed, i).
    ``rosbag`` (a :class:`~selfmodel.data.rosbag.RosbagConfig`) sets up ``fmt="rosbag"``."""
    if fmt == "rosbag":
        from .rosbag import RosbagConfig, ingest_rosbag

        return ingest_rosbag(src, out, robot, rosbag or RosbagConfig(), points_per_pose=points_per_pose,
                             bounds_m=bounds_m, seed=seed, overwrite=overwrite, shard_size=shard_size, progress=progress)
    if rosbag is not None:
        raise SelfModelError(f"rosbag settings apply to --format rosbag only, not {fmt}")
    if shard_size < 1:
        raise SelfModelError(f"shard size must be at least 1; got {shard_size}")
    recording = open_recording(fmt, src, robot)
    return ingest_recording(recording, fmt, str(Path(src).resolve()), out, robot, points_per_pose=points_per_pose,
                            bounds=_bounds(robot, bounds_m), seed=seed, overwrite=overwrite, shard_size=shard_size,
                            progress=progress)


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
        atomic_write_json(staging / "dataset.json", manifest)  # its bounds quantize the shards
        with _progress(len(recording.poses), fmt, progress) as bar:
            for start in range(0, len(recording.poses), shard_size):
                chunk = recording.poses[start : start + shard_size]
                write_shard(staging, start, _fuse_chunk(recording, chunk, start, bounds, fusion, seed, bar))
        atomic_write_json(staging / "split.json", make_split(len(recording.poses), seed))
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


__all__ = [
    "FORMATS",
    "CloudRecording",
    "DepthRecording",
    "OfficialRecording",
    "SourcePose",
    "ingest_dataset",
    "ingest_recording",
    "open_recording",
    "orient_outward",
    "read_cloud",
    "read_depth_image",
    "read_official_geometry",
]
