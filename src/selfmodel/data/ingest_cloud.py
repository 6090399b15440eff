"""Ingest of point clouds (``selfmodel ingest --format cloud`` and ``--format official``): the
formats are described in :mod:`selfmodel.data.ingest`, the public entry."""

from __future__ import annotations

import csv
import math
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ..collect.fusion import fuse_clouds
from ..collect.rig import FusionConfig
from ..errors import SelfModelError
from ..robots import Robot
from .ingest_source import SourcePose, finite_numbers, optional_vector, pose_joints, poses_list, read_json, source_file
from .normals import orient_outward
from .ply import load_ply, read_ply

#: The manifests a cloud recording may hold (one of them), in its source folder.
CLOUD_MANIFEST_JSON, CLOUD_MANIFEST_CSV = "manifest.json", "manifest.csv"
#: The joint states of the official release, and the geometry file of its pose ``i``.
OFFICIAL_STATE, OFFICIAL_MESH = "robot_state.json", "mesh_{key}.ply"
#: Surface samples per voxel-sized patch of area when a mesh is turned into a cloud.
SURFACE_SAMPLES_PER_VOXEL = 4
#: Most surface samples drawn from one mesh.
MAX_SURFACE_SAMPLES = 2_000_000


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

    geom = load_ply(path, "mesh")
    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0 or geom.area <= 0:
        return read_ply(path)
    if fusion.voxel_m > 0:
        count = math.ceil(SURFACE_SAMPLES_PER_VOXEL * geom.area / fusion.voxel_m**2)
    else:
        count = SURFACE_SAMPLES_PER_VOXEL * fusion.points_per_pose
    count = int(min(max(count, fusion.points_per_pose), MAX_SURFACE_SAMPLES))
    points, face_index = trimesh.sample.sample_surface(geom, count, seed=rng)
    return np.asarray(points, np.float64), np.asarray(geom.face_normals[face_index], np.float64)


def fuse_cloud(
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


class CloudRecording:
    """``--format cloud``: one fused cloud per pose, listed by manifest.json or manifest.csv."""

    source = "ingest:cloud"

    def __init__(self, src: Path, robot: Robot):
        js, cs = src / CLOUD_MANIFEST_JSON, src / CLOUD_MANIFEST_CSV
        if js.exists() and cs.exists():
            raise SelfModelError(f"{src} holds both {CLOUD_MANIFEST_JSON} and {CLOUD_MANIFEST_CSV}; keep one")
        if cs.exists():
            entries = self._csv_entries(cs, robot)
            self.manifest_name = cs.name
        elif js.exists():
            entries = poses_list(read_json(js, "cloud manifest"), js)
            self.manifest_name = js.name
        else:
            raise SelfModelError(f"cloud manifest not found: {src} needs {CLOUD_MANIFEST_JSON} or {CLOUD_MANIFEST_CSV}")
        self.poses = []
        for i, e in enumerate(entries):
            label = f"{self.manifest_name} pose {i}"
            q = pose_joints(robot, e.get("joints_rad"), label)
            cloud = source_file(src, e.get("cloud"), f"{label}: cloud file")
            ee = optional_vector(e, "ee_m", label)
            view = optional_vector(e, "viewpoint_m", label)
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
        return fuse_cloud(points, normals, pose, bounds_m, fusion, rng)


class OfficialRecording:
    """``--format official``: the paper's release, ``robot_state.json`` and ``mesh_{i}.ply``."""

    source = "ingest:official"

    def __init__(self, src: Path, robot: Robot):
        path = src / OFFICIAL_STATE
        state = read_json(path, OFFICIAL_STATE)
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
        q = pose_joints(robot, positions, label)
        ee_m = finite_numbers(ee, f"{label}: end-effector position", 3)
        mesh = source_file(src, OFFICIAL_MESH.format(key=key), f"{label}: mesh file")
        return SourcePose(label, q, {"cloud": mesh}, ee_m)

    def rig_record(self, fusion: FusionConfig) -> dict:
        return {"fusion": asdict(fusion)}

    def provenance(self) -> dict:
        return {"state": OFFICIAL_STATE}

    def observe(
        self, pose: SourcePose, bounds_m: tuple[np.ndarray, np.ndarray], fusion: FusionConfig, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int]:
        points, normals = read_official_geometry(pose.files["cloud"], fusion, rng)
        return fuse_cloud(points, normals, pose, bounds_m, fusion, rng)


__all__ = ["CLOUD_MANIFEST_CSV", "CLOUD_MANIFEST_JSON", "MAX_SURFACE_SAMPLES", "OFFICIAL_MESH", "OFFICIAL_STATE",
           "SURFACE_SAMPLES_PER_VOXEL", "CloudRecording", "OfficialRecording", "fuse_cloud", "read_cloud",
           "read_official_geometry"]
