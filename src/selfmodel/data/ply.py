"""PLY point clouds with normals: written here (binary little-endian, float32 x y z nx ny nz),
read with trimesh (ASCII or binary, any property order)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes
from ..errors import SelfModelError


def write_ply(path: str | os.PathLike, points_m: np.ndarray, normals: np.ndarray | None = None) -> Path:
    path = Path(path)
    P = np.asarray(points_m, dtype=np.float32)
    props = ["x", "y", "z"]
    cols = [P]
    if normals is not None:
        props += ["nx", "ny", "nz"]
        cols.append(np.asarray(normals, dtype=np.float32))
    data = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")
    header = "ply\nformat binary_little_endian 1.0\ncomment written by selfmodel\n"
    header += f"element vertex {len(P)}\n" + "".join(f"property float {p}\n" for p in props) + "end_header\n"
    atomic_write_bytes(path, header.encode("ascii") + data.tobytes())
    return path


def load_ply(path: Path, what: str):
    """The trimesh geometry of a PLY file; a missing (``what`` names it) or unreadable file is one
    :class:`SelfModelError`."""
    import trimesh

    if not path.is_file():
        raise SelfModelError(f"{what} file not found: {path}")
    try:
        return trimesh.load(path, file_type="ply", process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise SelfModelError(f"unreadable or truncated PLY file {path}: {e}") from None


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) and normals (N, 3) or None from a PLY file (vertices of a mesh count as points)."""
    import trimesh

    path = Path(path)
    geom = load_ply(path, "cloud")
    verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    raw = getattr(geom, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
    normals = None
    names = raw.keys() if isinstance(raw, dict) else (raw.dtype.names or ()) if raw is not None else ()
    if all(k in names for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(raw[k], dtype=np.float64).reshape(-1) for k in ("nx", "ny", "nz")], axis=1)
    if len(verts) == 0:
        raise SelfModelError(f"PLY file {path} holds no points")
    return verts, normals
