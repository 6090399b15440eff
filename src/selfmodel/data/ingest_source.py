"""What every ingest source shares: a parsed pose (:class:`SourcePose`), the interface of a
parsed recording (:class:`Recording`), and the checks of manifest values and of the files a
manifest names (:func:`source_file`: nothing outside the source folder is read).

Each check raises one :class:`~selfmodel.errors.SelfModelError` line naming the manifest
entry at fault.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..collect.rig import FusionConfig
from ..errors import SelfModelError
from ..robots import Robot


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


def read_json(path: Path, what: str) -> Any:
    """The JSON in ``path`` (``what`` names it in the messages)."""
    if not path.is_file():
        raise SelfModelError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise SelfModelError(f"cannot read {path}: {e}") from None
    except json.JSONDecodeError as e:
        raise SelfModelError(f"malformed JSON in {path}: {e}") from None


def finite_numbers(value: Any, what: str, length: int | None = None) -> np.ndarray:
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


def pose_joints(robot: Robot, value: Any, label: str) -> np.ndarray:
    """Validated (dof,) joint angles of one pose."""
    if isinstance(value, (str, bytes, dict)) or not isinstance(value, Sequence):
        raise SelfModelError(f"{label}: joints_rad must be a list of numbers")
    try:
        return robot.check_joints(value)[0]
    except SelfModelError as e:
        raise SelfModelError(f"{label}: {e}") from None


def positive_number(value: Any, what: str) -> float:
    """A finite number above 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise SelfModelError(f"{what} must be a positive number; got {value!r}")
    return float(value)


def source_file(src: Path, name: Any, what: str) -> Path:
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


def poses_list(manifest: Any, path: Path) -> list:
    """The non-empty list ``poses`` of JSON objects of a manifest read from ``path``."""
    if not isinstance(manifest, dict):
        raise SelfModelError(f"{path} must hold a JSON object")
    poses = manifest.get("poses")
    if not isinstance(poses, list) or not poses:
        raise SelfModelError(f"{path} needs a non-empty list \"poses\"")
    for i, p in enumerate(poses):
        if not isinstance(p, dict):
            raise SelfModelError(f"{path.name} pose {i} must be a JSON object")
    return poses


def optional_vector(entry: dict, key: str, label: str) -> np.ndarray | None:
    """A finite (3,) vector under ``key`` of a pose entry, or None when it is absent."""
    return None if entry.get(key) is None else finite_numbers(entry[key], f"{label}: {key}", 3)


__all__ = ["Recording", "SourcePose", "finite_numbers", "optional_vector", "pose_joints", "poses_list",
           "positive_number", "read_json", "source_file"]
