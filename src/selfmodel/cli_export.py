"""Subcommands that hand the learned body to other tools: ``structure``, ``export-urdf``,
``export-mesh`` (library: :mod:`selfmodel.query.export`).

Registered in :data:`selfmodel.cli.COMMANDS`; each is a frozen dataclass whose fields are the
options (``--help`` shows their docstrings) and whose :meth:`execute` runs it."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from .cli_common import parse_joints
from .errors import SelfModelError


@dataclass(frozen=True)
class Structure:
    """Print the kinematic tree a fast run learned: each joint's parent, type (revolute or
    prismatic), axis, a point on it and its range; joints no camera saw move are marked."""

    run: Path
    """Run folder (a fast-preset run: the paper preset learns no joints)."""
    json: bool = False
    """Print JSON (selfmodel.model.structure.KinematicStructure.to_dict) instead of text."""

    def execute(self) -> None:
        from .query.learned import LearnedSelfModel

        s = LearnedSelfModel.load(self.run).structure()
        print(json.dumps(s.to_dict(), indent=2) if self.json else s.text())


@dataclass(frozen=True)
class ExportUrdf:
    """Write a URDF of the learned body: one link per learned rigid part with its mesh (from
    that part's SDF alone, in the link frame) and the learned joints (type, axis, origin,
    limits of the data). It loads in PyBullet and yourdfpy as written."""

    run: Path
    """Run folder (a fast-preset run: the paper preset has no parts)."""
    out: Path
    """Output folder: OUT/<robot>_learned.urdf and OUT/meshes/part_<k>.<format> (existing files are refused, unless
    --overwrite)."""
    resolution: int = 256
    """Marching-cubes samples along the longest side of the scene bounds, per part (>= 8)."""
    mesh_format: Literal["stl", "obj"] = "stl"
    """File type of the part meshes."""
    overwrite: bool = False
    """Replace existing files."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        from .query.export import export_urdf
        from .query.learned import LearnedSelfModel

        if self.resolution < 8:
            raise SelfModelError(f"--resolution must be at least 8; got {self.resolution}")
        model = LearnedSelfModel.load(self.run)
        model.structure()  # a paper-preset run: its one line before any other work
        model.to(self.device)
        res = export_urdf(model, self.out, self.resolution, mesh_format=self.mesh_format, overwrite=self.overwrite,
                          source=str(self.run), progress=not self.quiet)
        for w in res.warnings:
            print(f"selfmodel: warning: {w}", file=sys.stderr, flush=True)
        empty = [k for k, p in enumerate(res.mesh_paths) if p is None]
        print(f"wrote {res.urdf_path} ({len(res.mesh_paths)} links, {sum(res.triangles)} triangles in "
              f"{len(res.mesh_paths) - len(empty)} meshes"
              + (f"; part(s) {', '.join(map(str, empty))} have no surface, so no geometry" if empty else "") + ")")


@dataclass(frozen=True)
class ExportMesh:
    """Write the belief (or with --oracle the true body) at given joints as one mesh file:
    .glb, .ply or .obj (world metres, outward normals)."""

    run: Path
    """Run folder."""
    q: tuple[float, ...]
    """Joint values, one per joint in the run's order (radians; metres for a prismatic joint), e.g. --q 0.1 -0.3 0.5."""
    out: Path
    """Output file; its extension (.glb, .ply or .obj) picks the format (an existing file is refused, unless
    --overwrite)."""
    oracle: bool = False
    """Mesh the exact SDF of the run's robot instead of the learned model."""
    resolution: int = 256
    """Marching-cubes samples along the longest side of the scene bounds (>= 8)."""
    overwrite: bool = False
    """Replace an existing file."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes."""

    def execute(self) -> None:
        import time

        from .query.export import MESH_SUFFIXES, write_belief_mesh
        from .query.learned import LearnedSelfModel
        from .query.open import open_run

        if self.out.suffix.lower() not in MESH_SUFFIXES:
            raise SelfModelError(f"--out must end in {', '.join(MESH_SUFFIXES)}; got {self.out.name!r}")
        if self.out.exists() and not self.overwrite:
            raise SelfModelError(f"output file exists: {self.out} (use --overwrite to replace it)")
        if self.resolution < 8:
            raise SelfModelError(f"--resolution must be at least 8; got {self.resolution}")
        if self.oracle:
            model, robot, _ = open_run(self.run, oracle=True)
        else:
            model, robot = LearnedSelfModel.load(self.run), None
        try:
            q = parse_joints(",".join(repr(float(x)) for x in self.q), model.dof, "--q",
                             (model.joint_names, *model.joint_limits_rad))
            model.to(self.device)
            t0 = time.perf_counter()
            mesh = write_belief_mesh(model, q, self.out, self.resolution, overwrite=self.overwrite)
        finally:
            if robot is not None:
                robot.close()
        print(f"wrote {self.out} ({'oracle' if self.oracle else 'belief'}, {len(mesh.faces)} triangles, "
              f"{time.perf_counter() - t0:.1f} s)")


__all__ = ["ExportMesh", "ExportUrdf", "Structure"]
