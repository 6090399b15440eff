"""The learned kinematic tree, as a plain record: what `selfmodel structure` prints and what
`selfmodel export-urdf` writes.

Frames: every vector is in the world frame at the home configuration q = 0 (the frame in
which the fast model's parts are defined). Part 0 is the static base; part ``j + 1`` is the
part that joint ``j`` moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JOINT_KINDS = ("revolute", "prismatic")


@dataclass(frozen=True)
class JointStructure:
    """One learned joint."""

    name: str
    """The joint's name (from the joint vector)."""
    parent: int
    """Index of the joint whose part carries this joint; -1: the base."""
    kind: str
    """'revolute' (turns about ``axis`` through ``point_m``) or 'prismatic' (slides along ``axis``)."""
    axis: tuple[float, float, float]
    """Unit axis, world frame at q = 0."""
    point_m: tuple[float, float, float]
    """A point on a revolute joint's axis (a prismatic joint: its part's centre), metres."""
    lower: float
    """Lowest value seen in the data (radians, or metres for a prismatic joint)."""
    upper: float
    """Highest value seen in the data (radians, or metres)."""
    observed: bool
    """False: no camera saw this joint move anything (its place and axis are not known)."""
    gain: float = 1.0
    """The joint moves by ``gain * q + offset`` (1 and 0 for a healthy robot; see damage)."""
    offset: float = 0.0
    """... offset in radians (or metres)."""

    def to_dict(self) -> dict:
        return {"name": self.name, "parent": int(self.parent), "kind": self.kind,
                "axis": [round(float(x), 6) for x in self.axis], "point_m": [round(float(x), 6) for x in self.point_m],
                "lower": float(self.lower), "upper": float(self.upper), "observed": bool(self.observed),
                "gain": round(float(self.gain), 6), "offset": round(float(self.offset), 6)}


@dataclass(frozen=True)
class KinematicStructure:
    """The learned tree: one :class:`JointStructure` per entry of the joint vector, in its order."""

    joints: tuple[JointStructure, ...]

    @property
    def dof(self) -> int:
        return len(self.joints)

    def part_of(self, j: int) -> int:
        """The part joint ``j`` moves (part 0 is the base)."""
        return j + 1

    def parent_part(self, j: int) -> int:
        """The part that carries joint ``j``."""
        return self.joints[j].parent + 1

    def children(self, j: int) -> list[int]:
        """The joints that joint ``j``'s part carries (-1: those on the base)."""
        return [k for k, s in enumerate(self.joints) if s.parent == j]

    def order(self) -> list[int]:
        """The joints, each after its parent."""
        out, level = [], [-1]
        while level:
            level = [k for p in level for k in self.children(p)]
            out += level
        return out

    def to_dict(self) -> dict:
        return {"joints": [s.to_dict() for s in self.joints]}

    @classmethod
    def from_dict(cls, d: dict) -> "KinematicStructure":
        """The inverse of :meth:`to_dict`."""
        return cls(tuple(JointStructure(
            name=str(j["name"]), parent=int(j["parent"]), kind=str(j["kind"]), axis=tuple(float(x) for x in j["axis"]),
            point_m=tuple(float(x) for x in j["point_m"]), lower=float(j["lower"]), upper=float(j["upper"]),
            observed=bool(j["observed"]), gain=float(j.get("gain", 1.0)), offset=float(j.get("offset", 0.0)))
            for j in d["joints"]))

    def text(self) -> str:
        """The tree as a person reads it: one line a joint, children indented under parents."""
        lines = ["base"]

        def walk(p: int, depth: int) -> None:
            for k in self.children(p):
                s = self.joints[k]
                unit = "m" if s.kind == "prismatic" else "rad"
                where = "" if s.kind == "prismatic" else f" through ({', '.join(f'{x * 1e3:.1f}' for x in s.point_m)}) mm"
                seen = "" if s.observed else "  [NOT OBSERVED: no camera saw it move anything; place and axis unknown]"
                lines.append(f"{'  ' * depth}└─ {s.name}: {s.kind}, axis ({', '.join(f'{x:+.3f}' for x in s.axis)})"
                             f"{where}, range [{s.lower:.3f}, {s.upper:.3f}] {unit}{seen}")
                walk(k, depth + 1)

        walk(-1, 1)
        return "\n".join(lines)


def structure_from_arrays(names, parents, prismatic, axes, points_m, lower, upper, observed, gains=None, offsets=None) -> KinematicStructure:
    """A :class:`KinematicStructure` from per-joint arrays (joint-vector order)."""
    n = len(names)
    axes = np.asarray(axes, float)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True).clip(1e-12)
    gains = np.ones(n) if gains is None else np.asarray(gains, float)
    offsets = np.zeros(n) if offsets is None else np.asarray(offsets, float)
    return KinematicStructure(tuple(
        JointStructure(str(names[j]), int(parents[j]), "prismatic" if bool(prismatic[j]) else "revolute",
                       tuple(float(x) for x in axes[j]), tuple(float(x) for x in np.asarray(points_m[j], float)),
                       float(lower[j]), float(upper[j]), bool(observed[j]), float(gains[j]), float(offsets[j]))
        for j in range(n)))
