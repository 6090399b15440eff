"""The learned body handed to other tools: a URDF of the learned tree, and belief meshes.

:func:`export_urdf` writes ``OUT/<robot>_learned.urdf`` with one link per learned rigid part
(its mesh extracted from that part's SDF alone, :meth:`SelfModel.part_sdf`, and expressed in
the link frame) and one joint per entry of the joint vector (type, axis, origin and limits
from :meth:`SelfModel.structure`). :func:`write_belief_mesh` writes the belief at given joints
as a ``.glb``, ``.ply`` or ``.obj`` file.

Frames of the URDF. The model's parts are defined in one home frame, the world frame at q = 0
(every joint at its zero; see :mod:`selfmodel.model.structure`). Link ``part_0`` (the static
base) is that frame. The frame of link ``part_<j+1>`` (moved by joint ``j``) is the home frame
moved to the joint's point (a revolute joint's ``point_m``, on its axis; a prismatic joint's:
its part's centre), so that the URDF axis line passes through the link origin; the joint's
``origin`` is that point minus the parent link's, and every frame is world-aligned at q = 0
(``rpy`` 0). A joint with a learned offset (it moves by ``gain * q + offset``; see damage)
gets the offset folded into its origin: a rotation by the offset about the axis (revolute)
or a shift by it along the axis (prismatic). A gain other than 1 cannot be said in a URDF:
the exported joint moves by ``q + offset`` and :attr:`UrdfExport.warnings` says so.

Each part's mesh is the coarse-to-fine marching-cubes mesh
(:func:`selfmodel.query.meshing.mesh_from_sdf`) of that part's SDF over the model's scene
bounds in the home frame, so it is cut (and closed) by the bounds as the belief is; a part
with no surface there becomes a link without visual and collision. The cameras see no mass:
links carry no ``<inertial>``, and each joint's effort and velocity limits are the nominal
:data:`NOMINAL_EFFORT` and :data:`NOMINAL_VELOCITY` (URDF requires them; nothing measured them).
"""

from __future__ import annotations

import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..model.structure import KinematicStructure
from .base import SelfModel
from .meshing import _joint_set, mesh_from_sdf

NOMINAL_EFFORT = 100.0
"""Effort limit written for every joint (N m, or N for a prismatic one): nominal, not measured."""
NOMINAL_VELOCITY = 2.0
"""Velocity limit written for every joint (rad/s, or m/s): nominal, not measured."""
MESH_SUFFIXES = (".glb", ".ply", ".obj")
"""File types :func:`write_belief_mesh` writes (by the path's extension)."""
URDF_MESH_FORMATS = ("stl", "obj")
"""Mesh formats :func:`export_urdf` can write beside the URDF (PyBullet and yourdfpy load both)."""
GAIN_TOLERANCE = 1e-6
"""A learned gain farther than this from 1 cannot be written (one warning)."""
OFFSET_TOLERANCE = 1e-9
"""A learned offset smaller than this (radians or metres) is not folded in (the frame stays world-aligned)."""


@dataclass(frozen=True)
class UrdfExport:
    """What :func:`export_urdf` wrote."""

    urdf_path: Path
    """The URDF file."""
    mesh_paths: tuple[Path | None, ...]
    """Each part's mesh file (part k at index k); None: the part has no surface (a link without geometry)."""
    triangles: tuple[int, ...]
    """Triangles of each part's mesh (0: no surface)."""
    warnings: tuple[str, ...]
    """What the URDF cannot say (one line each): gains other than 1."""


def link_origins_m(structure: KinematicStructure) -> np.ndarray:
    """(parts, 3) home-frame origin of each link's frame, metres: the base's at 0, part j + 1's
    at joint j's ``point_m``."""
    out = np.zeros((structure.dof + 1, 3))
    for j, s in enumerate(structure.joints):
        out[j + 1] = s.point_m
    return out


def part_meshes(model: SelfModel, resolution: int = 256, coarse_factor: int = 4, *, progress: bool = False) -> list:
    """Each rigid part's mesh alone (trimesh, home frame, metres, outward faces), from its
    :meth:`SelfModel.part_sdf` over the model's scene bounds; None for a part with no surface
    there. ``resolution``: samples along the longest side of the bounds (>= 8)."""
    parts = model.parts
    if parts < 1:
        raise SelfModelError(f"{type(model).__name__} has no rigid parts to mesh")
    lo, hi = model.bounds_m
    out = []
    for k in tqdm(range(parts), desc="part meshes", unit="part", disable=not progress, file=sys.stderr):
        def sdf(p: torch.Tensor, k: int = k) -> torch.Tensor:
            return model.part_sdf(p, k)

        try:
            mesh = mesh_from_sdf(sdf, lo, hi, resolution, coarse_factor, device=model.device, dtype=model.compute_dtype)
        except SelfModelError as e:
            if "no surface" not in str(e):
                raise
            mesh = None
        out.append(mesh if mesh is not None and len(mesh.faces) else None)
    return out


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about unit ``axis`` by ``angle`` radians (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def _rpy(R: np.ndarray) -> np.ndarray:
    """URDF roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_euler("xyz")


def _num(v) -> str:
    return " ".join("0" if abs(float(x)) < 1e-12 else f"{float(x):.10g}" for x in np.atleast_1d(v))


def _comment(text: str) -> ET.Comment:
    return ET.Comment(" " + re.sub(r"-{2,}", "-", text) + " ")


def joint_origin(structure: KinematicStructure, j: int) -> tuple[np.ndarray, np.ndarray]:
    """(xyz metres, rpy radians) of joint ``j``'s URDF origin in its parent link's frame (see
    the module docstring: the point difference, with a learned offset folded in)."""
    s = structure.joints[j]
    c = link_origins_m(structure)
    xyz = c[j + 1] - c[structure.parent_part(j)]
    axis = np.asarray(s.axis, float)
    rpy = np.zeros(3)
    if abs(s.offset) > OFFSET_TOLERANCE:
        if s.kind == "revolute":
            rpy = _rpy(_rotation(axis, s.offset))
        else:
            xyz = xyz + axis * s.offset
    return xyz, rpy


def urdf_text(structure: KinematicStructure, robot_name: str, mesh_files: list[str | None], source: str = "") -> str:
    """The URDF (text) of a learned tree whose part k has the mesh file ``mesh_files[k]``
    (relative to the URDF; None: no geometry)."""
    if len(mesh_files) != structure.dof + 1:
        raise SelfModelError(f"a tree of {structure.dof} joints has {structure.dof + 1} parts; got {len(mesh_files)} meshes")
    robot = ET.Element("robot", name=robot_name)
    robot.append(_comment(f"written by selfmodel export-urdf{' from ' + source if source else ''}: the learned body, "
                          "one link per rigid part (part_0: the static base; part_<j+1>: moved by joint j), "
                          "every frame world-aligned at q = 0 unless a learned offset is folded in"))
    robot.append(_comment(f"effort {NOMINAL_EFFORT:g} and velocity {NOMINAL_VELOCITY:g} are nominal: the cameras "
                          "measure neither, nor any mass (the links carry no inertial)"))
    for k, f in enumerate(mesh_files):
        what = "the static base" if k == 0 else f"the part joint {structure.joints[k - 1].name} moves"
        link = ET.SubElement(robot, "link", name=f"part_{k}")
        if f is None:
            link.append(_comment(f"{what}: no surface was learned, so no geometry"))
            continue
        link.append(_comment(what))
        for tag in ("visual", "collision"):
            el = ET.SubElement(link, tag)
            ET.SubElement(el, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(ET.SubElement(el, "geometry"), "mesh", filename=f)
    for j in structure.order():
        s = structure.joints[j]
        xyz, rpy = joint_origin(structure, j)
        if not s.observed:
            robot.append(_comment(f"joint {s.name} was not observed: no camera saw it move anything, so its place "
                                  "and axis are not known (written as the model holds them)"))
        if abs(s.gain - 1.0) > GAIN_TOLERANCE:
            robot.append(_comment(f"joint {s.name} moves by {s.gain:.6g} * q + {s.offset:.6g} in the model; "
                                  "a URDF joint moves by q (the offset is folded into the origin)"))
        joint = ET.SubElement(robot, "joint", name=s.name, type=s.kind)
        ET.SubElement(joint, "parent", link=f"part_{structure.parent_part(j)}")
        ET.SubElement(joint, "child", link=f"part_{structure.part_of(j)}")
        ET.SubElement(joint, "origin", xyz=_num(xyz), rpy=_num(rpy))
        ET.SubElement(joint, "axis", xyz=_num(np.asarray(s.axis, float) / np.linalg.norm(s.axis)))
        ET.SubElement(joint, "limit", lower=_num(s.lower), upper=_num(s.upper), effort=_num(NOMINAL_EFFORT),
                      velocity=_num(NOMINAL_VELOCITY))
    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def _file_stem(name: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "robot"
    return stem


def export_urdf(model: SelfModel, out_dir: str | Path, resolution: int = 256, *, mesh_format: str = "stl",
                overwrite: bool = False, robot_name: str | None = None, source: str = "", coarse_factor: int = 4,
                progress: bool = False) -> UrdfExport:
    """Write the learned body as ``OUT_DIR/<robot>_learned.urdf`` and ``OUT_DIR/meshes/part_<k>.<fmt>``.

    Args:
        model: a self-model with a kinematic structure and rigid parts (a ``fast`` run; a
            ``paper`` run is refused with one line).
        out_dir: output folder (created if missing).
        resolution: marching-cubes samples along the longest side of the scene bounds, per part.
        mesh_format: 'stl' or 'obj'.
        overwrite: replace existing files (else any of them existing is an error, before any work).
        robot_name: the URDF's robot name stem (default: the model's robot's name).
        source: where the model came from (e.g. the run folder), for the URDF's first comment.
        coarse_factor: of the coarse-to-fine mesher.
        progress: a bar on stderr.

    Every mesh is computed before anything is written; the meshes are written first and the
    URDF last (each atomically), so a URDF on disk is always complete.
    """
    structure = model.structure()  # a model without joints (paper preset) raises its line here
    if model.parts != structure.dof + 1:
        raise SelfModelError(f"the model has {model.parts} rigid parts for {structure.dof} joints: a URDF needs one part "
                             "per joint plus the base")
    if mesh_format not in URDF_MESH_FORMATS:
        raise SelfModelError(f"mesh format must be one of {', '.join(URDF_MESH_FORMATS)}; got {mesh_format!r}")
    name = _file_stem(robot_name if robot_name is not None else model.robot_spec.name)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SelfModelError(f"output path is not a folder: {out}")
    urdf_path = out / f"{name}_learned.urdf"
    mesh_dir = out / "meshes"
    planned = [urdf_path] + [mesh_dir / f"part_{k}.{mesh_format}" for k in range(model.parts)]
    if not overwrite:
        for p in planned:
            if p.exists():
                raise SelfModelError(f"output file exists: {p} (use --overwrite to replace it)")
    meshes = part_meshes(model, resolution, coarse_factor, progress=progress)
    origins = link_origins_m(structure)
    files, blobs = [], []
    for k, mesh in enumerate(meshes):
        if mesh is None:
            files.append(None)
            continue
        local = mesh.copy()
        local.apply_translation(-origins[k])
        data = local.export(file_type=mesh_format)
        blobs.append((mesh_dir / f"part_{k}.{mesh_format}", data.encode() if isinstance(data, str) else data))
        files.append(f"meshes/part_{k}.{mesh_format}")
    text = urdf_text(structure, f"{name}_learned", files, source)
    warnings = []
    odd = [s for s in structure.joints if abs(s.gain - 1.0) > GAIN_TOLERANCE]
    if odd:
        warnings.append("a URDF joint moves by q, but the model's " + ", ".join(f"{s.name} moves by {s.gain:.4g} * q"
                        for s in odd) + ": the exported joints move by q (plus the learned offset)")
    try:
        mesh_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SelfModelError(f"cannot create {mesh_dir}: {e.strerror or e}") from None
    for path, data in blobs:
        atomic_write_bytes(path, data)
    atomic_write_bytes(urdf_path, text.encode())
    paths = tuple(mesh_dir / f"part_{k}.{mesh_format}" if f is not None else None for k, f in enumerate(files))
    return UrdfExport(urdf_path, paths, tuple(0 if m is None else int(len(m.faces)) for m in meshes), tuple(warnings))


def write_belief_mesh(model: SelfModel, joints_rad: Any, path: str | Path, resolution: int = 256, *,
                      overwrite: bool = False, coarse_factor: int = 4):
    """Write the model's body at joints ``joints_rad`` ((dof,), within the model's joint
    limits) as a mesh file, ``.glb``, ``.ply`` or ``.obj`` by its extension (world metres,
    faces wound counter-clockwise seen from outside), atomically; an existing file is refused
    unless ``overwrite``. Returns the mesh (trimesh)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise SelfModelError(f"the mesh file must end in {', '.join(MESH_SUFFIXES)}; got {path.name!r}")
    if path.exists() and not overwrite:
        raise SelfModelError(f"output file exists: {path} (use --overwrite to replace it)")
    if path.exists() and path.is_dir():
        raise SelfModelError(f"output path is a folder: {path}")
    q = _joint_set(model, joints_rad, "the joints")
    mesh = model.mesh(q, resolution=resolution, coarse_factor=coarse_factor)
    data = mesh.export(file_type=suffix[1:])
    atomic_write_bytes(path, data.encode() if isinstance(data, str) else data)
    return mesh


__all__ = ["MESH_SUFFIXES", "NOMINAL_EFFORT", "NOMINAL_VELOCITY", "URDF_MESH_FORMATS", "UrdfExport", "export_urdf",
           "joint_origin", "link_origins_m", "part_meshes", "urdf_text", "write_belief_mesh"]
