"""Damage to a robot: a broken motor (a joint stuck at one angle) or a changed body (a stick
rigidly attached to the end-effector link), and the physical robot after it.

A :class:`Damage` says what happened; :func:`damaged_robot` builds the physical robot after
it (:class:`DamagedRobot`). Observing that robot is :class:`selfmodel.collect.damage.DamagedSimulator`;
its exact SDF as a function of the commanded joints is :func:`selfmodel.query.commanded.damaged_oracle`.

- **stuck**: the joint stays at ``angle_deg`` (a revolute joint) or ``position_m`` (a prismatic
  one) whatever is commanded. The body is the intact robot at the actual joint values.
- **stick**: a cylinder of ``length_m`` and ``radius_m`` starts at the end-effector point and
  runs along ``direction`` (a vector in the end-effector link's frame). It is a new link
  (``damage_stick``, visual and collision geometry) on a fixed joint to the end-effector link,
  written into a derived URDF under the cache folder (``$SELFMODEL_CACHE_DIR`` or
  ``~/.cache/selfmodel``, ``damaged_urdf/``; mesh paths made absolute) and loaded with the
  same active joints.

The damaged robot keeps the intact robot's scene bounds, so a model's normalizer applies to
its observations unchanged. Commanded poses are drawn exactly as for the intact robot (the
same random stream per pose, valid for the intact robot); a pose whose actual body is not
valid (below the floor, outside the bounds, in self-collision) is redrawn from the same
stream (:meth:`DamagedRobot.sample_commanded`).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from .._quiet import import_pybullet
from ..errors import SelfModelError
from .robot import Robot, RobotSpec, _resolve_mesh

STICK_LINK = "damage_stick"
STICK_JOINT = "damage_stick_joint"


@dataclass(frozen=True)
class Damage:
    """What happened to the robot.

    Text form (``--damage``): ``intact``; ``stuck:JOINT:VALUE`` (JOINT a name or 0-based
    index; VALUE within the joint's limits: degrees for a revolute joint, e.g. ``stuck:elbow:90``,
    also ``90deg`` or ``1.57rad``; metres for a prismatic one, written with its unit, e.g.
    ``stuck:finger:0.02m`` or ``20mm``);
    ``stick:LENGTH_M:RADIUS_M[:DX,DY,DZ]``, e.g. ``stick:0.15:0.01`` or
    ``stick:0.15:0.01:0,0,1`` (direction in the end-effector link frame, default +x).
    """

    kind: Literal["intact", "stuck", "stick"] = "intact"
    """'intact', 'stuck' (a broken motor) or 'stick' (a topology change at the end effector)."""
    joint: str | int | None = None
    """stuck: the joint's name or index in the active joints."""
    angle_deg: float | None = None
    """stuck, a revolute joint: the angle the joint stays at, degrees."""
    position_m: float | None = None
    """stuck, a prismatic joint: the position the joint stays at, metres."""
    length_m: float = 0.15
    """stick: length, metres."""
    radius_m: float = 0.01
    """stick: radius, metres."""
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """stick: direction from the end-effector point, in the end-effector link frame."""

    # ----- construction and checks --------------------------------------------------------
    @classmethod
    def intact(cls) -> "Damage":
        return cls()

    @classmethod
    def stuck(cls, joint: str | int, angle_deg: float | None = None, *, position_m: float | None = None) -> "Damage":
        """A broken motor: a revolute joint stuck at ``angle_deg`` or a prismatic one at
        ``position_m`` (exactly one of them)."""
        return cls(kind="stuck", joint=joint, angle_deg=None if angle_deg is None else float(angle_deg),
                   position_m=None if position_m is None else float(position_m)).checked()

    @classmethod
    def stick(cls, length_m: float = 0.15, radius_m: float = 0.01, direction=(1.0, 0.0, 0.0)) -> "Damage":
        return cls(kind="stick", length_m=float(length_m), radius_m=float(radius_m),
                   direction=tuple(float(x) for x in direction)).checked()

    @classmethod
    def parse(cls, text: str) -> "Damage":
        """The damage named by ``text`` (see the class docstring)."""
        t = str(text).strip()
        parts = t.split(":")
        kind = parts[0].lower()
        usage = ("use intact, stuck:JOINT:VALUE (degrees, e.g. stuck:elbow:90; a prismatic joint in metres with "
                 "the unit, e.g. stuck:finger:0.02m) or stick:LENGTH_M:RADIUS_M[:DX,DY,DZ] (e.g. stick:0.15:0.01)")
        if kind == "intact" and len(parts) == 1:
            return cls()
        try:
            if kind == "stuck" and len(parts) == 3:
                j: str | int = parts[1].strip()
                if re.fullmatch(r"\d+", str(j)):
                    j = int(j)
                if not j and j != 0:
                    raise ValueError
                v = parts[2].strip().lower()
                m = re.fullmatch(r"([-+0-9.eE]+)\s*(deg|rad|mm|m)?", v)
                if m is None:
                    raise ValueError
                x, unit = float(m.group(1)), m.group(2) or "deg"
                if unit in ("m", "mm"):
                    return cls.stuck(j, position_m=x / 1000.0 if unit == "mm" else x)
                return cls.stuck(j, math.degrees(x) if unit == "rad" else x)
            if kind == "stick" and len(parts) in (3, 4):
                d = (1.0, 0.0, 0.0)
                if len(parts) == 4:
                    d = tuple(float(x) for x in parts[3].replace(" ", ",").split(",") if x != "")
                return cls.stick(float(parts[1]), float(parts[2]), d)
        except ValueError:
            pass
        except SelfModelError as e:
            raise SelfModelError(f"bad --damage {t!r}: {e}") from None
        raise SelfModelError(f"bad --damage {t!r}; {usage}")

    def checked(self) -> "Damage":
        """Self, after checks that need no robot."""
        if self.kind not in ("intact", "stuck", "stick"):
            raise SelfModelError(f"unknown damage kind {self.kind!r}; kinds: intact, stuck, stick")
        if self.kind == "stuck":
            if self.joint is None or (self.angle_deg is None) == (self.position_m is None):
                raise SelfModelError("a stuck joint needs a joint and either an angle (deg) or a position (m)")
            if not math.isfinite(float(self.angle_deg if self.position_m is None else self.position_m)):
                raise SelfModelError("the stuck value must be a finite number (degrees, or metres for a prismatic joint)")
        if self.kind == "stick":
            if not (math.isfinite(self.length_m) and self.length_m > 0):
                raise SelfModelError(f"the stick length must be positive (metres); got {self.length_m}")
            if not (math.isfinite(self.radius_m) and self.radius_m > 0):
                raise SelfModelError(f"the stick radius must be positive (metres); got {self.radius_m}")
            d = np.asarray(self.direction, float)
            if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
                raise SelfModelError(f"the stick direction must be three numbers, not all zero; got {self.direction}")
        return self

    def joint_index(self, joint_names) -> int:
        """Index of the stuck joint among ``joint_names``."""
        names = list(joint_names)
        if isinstance(self.joint, int) and not isinstance(self.joint, bool):
            if not 0 <= self.joint < len(names):
                raise SelfModelError(f"joint index {self.joint} is out of range: the robot has {len(names)} joints ({', '.join(names)})")
            return int(self.joint)
        if self.joint not in names:
            raise SelfModelError(f"joint {self.joint!r} is not an active joint; they are: {', '.join(names)}")
        return names.index(self.joint)

    def resolved(self, robot: Robot) -> "Damage":
        """Checked against ``robot``: a stuck joint named (not indexed) and within its limits."""
        self.checked()
        if self.kind != "stuck":
            return self
        j = self.joint_index(robot.joint_names)
        name, prismatic = robot.joint_names[j], robot.joint_types[j] == "prismatic"
        if prismatic and self.position_m is None:
            raise SelfModelError(f"joint {name} is prismatic: give the position it is stuck at in metres, "
                                 f"e.g. stuck:{name}:0.01m")
        if not prismatic and self.angle_deg is None:
            raise SelfModelError(f"joint {name} is revolute: give the angle it is stuck at in degrees, e.g. stuck:{name}:30")
        a = self.joint_value
        lo, hi = robot.q_lower_rad[j], robot.q_upper_rad[j]
        if not lo - 1e-9 <= a <= hi + 1e-9:
            if prismatic:
                raise SelfModelError(f"stuck position {self.position_m:g} m is outside the limits of joint {name} "
                                     f"[{lo:.4g}, {hi:.4g}] m")
            raise SelfModelError(
                f"stuck angle {self.angle_deg:g} deg is outside the limits of joint {name} "
                f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg"
            )
        return replace(self, joint=name)

    @property
    def angle_rad(self) -> float:
        """The stuck angle in radians (NaN for a prismatic joint's damage or none)."""
        return math.radians(float(self.angle_deg)) if self.angle_deg is not None else float("nan")

    @property
    def joint_value(self) -> float:
        """The stuck joint's value in the joint's own units: radians (revolute) or metres
        (prismatic); NaN when nothing is stuck."""
        return float(self.position_m) if self.position_m is not None else self.angle_rad

    @property
    def is_intact(self) -> bool:
        return self.kind == "intact"

    # ----- the joint map ----------------------------------------------------------------
    def actual_joints(self, q_commanded, joint_names) -> np.ndarray:
        """The joints the body actually takes for commanded joints (..., dof)."""
        q = np.array(q_commanded, dtype=np.float64, copy=True)
        if self.kind == "stuck":
            q[..., self.joint_index(joint_names)] = self.joint_value
        return q

    # ----- records ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        if self.kind == "intact":
            return {"kind": "intact"}
        if self.kind == "stuck":
            if self.position_m is not None:
                return {"kind": "stuck", "joint": self.joint, "position_m": float(self.position_m)}
            return {"kind": "stuck", "joint": self.joint, "angle_deg": float(self.angle_deg)}
        return {"kind": "stick", "length_m": float(self.length_m), "radius_m": float(self.radius_m),
                "direction": [float(x) for x in self.direction]}

    @classmethod
    def from_dict(cls, d: dict | None) -> "Damage":
        """From a record; None (a dataset made before damage existed) is intact."""
        if d is None:
            return cls()
        try:
            k = d["kind"]
            if k == "intact":
                return cls()
            if k == "stuck":
                if "position_m" in d:
                    return cls.stuck(d["joint"], position_m=float(d["position_m"]))
                return cls.stuck(d["joint"], float(d["angle_deg"]))
            if k == "stick":
                return cls.stick(float(d["length_m"]), float(d["radius_m"]), tuple(d.get("direction", (1, 0, 0))))
        except (KeyError, TypeError, ValueError) as e:
            raise SelfModelError(f"malformed damage record: {e}") from None
        raise SelfModelError(f"malformed damage record: unknown kind {d.get('kind')!r}")

    def describe(self) -> str:
        if self.kind == "intact":
            return "intact"
        if self.kind == "stuck":
            if self.position_m is not None:
                return f"joint {self.joint} stuck at {1000 * float(self.position_m):.1f} mm"
            return f"joint {self.joint} stuck at {float(self.angle_deg):.1f} deg"
        d = ",".join(f"{x:g}" for x in self.direction)
        return f"stick of {self.length_m * 100:.1f} cm (radius {self.radius_m * 1000:.0f} mm, direction {d}) on the end effector"


def damage_of_manifest(manifest: dict) -> Damage:
    """The damage recorded in a dataset manifest (none recorded: intact)."""
    return Damage.from_dict(manifest.get("damage"))


# ----------------------------------------------------------------------------------------
# the derived URDF of a stick
# ----------------------------------------------------------------------------------------
def _cache_root() -> Path:
    root = os.environ.get("SELFMODEL_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "selfmodel") / "damaged_urdf"


def _rpy_z_to(d: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a rotation taking +z to the unit vector ``d``."""
    d = d / np.linalg.norm(d)
    # R = Rz(yaw) Ry(pitch): Ry(pitch) z = (sin p, 0, cos p), then yaw about z
    pitch = math.acos(max(-1.0, min(1.0, float(d[2]))))
    yaw = math.atan2(float(d[1]), float(d[0])) if math.hypot(d[0], d[1]) > 1e-12 else 0.0
    return 0.0, pitch, yaw


def stick_urdf_text(spec: RobotSpec, damage: Damage) -> str:
    """The robot's URDF with the stick link added (mesh file names made absolute)."""
    _, pybullet_data = import_pybullet()
    src = Path(spec.urdf_path)
    root = ET.parse(src).getroot()
    search = [Path(pybullet_data.getDataPath())]
    for mesh in root.iter("mesh"):
        p = _resolve_mesh(mesh.get("filename", ""), src.parent, search)
        if p is not None:
            mesh.set("filename", str(Path(p).resolve()))
    names = {l.get("name") for l in root.findall("link")}
    if spec.ee_link not in names:
        raise SelfModelError(f"end-effector link {spec.ee_link!r} is not in {src}")
    if STICK_LINK in names:
        raise SelfModelError(f"{src} already has a link named {STICK_LINK!r}")
    d = np.asarray(damage.direction, float)
    d = d / np.linalg.norm(d)
    centre = np.asarray(spec.ee_offset_m, float) + d * damage.length_m / 2
    rpy = _rpy_z_to(d)
    xyz = " ".join(f"{v:.9g}" for v in centre)
    rpys = " ".join(f"{v:.12g}" for v in rpy)
    geom = f'<geometry><cylinder radius="{damage.radius_m:.9g}" length="{damage.length_m:.9g}"/></geometry>'
    link = ET.fromstring(
        f'<link name="{STICK_LINK}">'
        '<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.01"/>'
        '<inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>'
        f'<visual><origin xyz="{xyz}" rpy="{rpys}"/>{geom}</visual>'
        f'<collision><origin xyz="{xyz}" rpy="{rpys}"/>{geom}</collision></link>'
    )
    joint = ET.fromstring(
        f'<joint name="{STICK_JOINT}" type="fixed"><parent link="{spec.ee_link}"/>'
        f'<child link="{STICK_LINK}"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>'
    )
    root.append(link)
    root.append(joint)
    return ET.tostring(root, encoding="unicode")


def write_stick_urdf(spec: RobotSpec, damage: Damage, cache_dir: Path | None = None) -> Path:
    """Write (once) the derived URDF of ``spec`` with the stick; returns its path."""
    text = stick_urdf_text(spec, damage)
    key = hashlib.sha256(text.encode()).hexdigest()[:20]
    folder = Path(cache_dir) if cache_dir is not None else _cache_root()
    path = folder / f"{Path(spec.urdf_path).stem}-stick-{key}.urdf"
    if path.is_file() and path.read_text() == text:
        return path
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as e:
        raise SelfModelError(f"cannot write the damaged robot's URDF into {folder}: {e.strerror or e}") from None
    return path


# ----------------------------------------------------------------------------------------
class DamagedRobot:
    """The physical robot after a damage.

    ``intact`` is the robot as built (what a self-model was trained on); ``body`` is what the
    cameras see (the intact robot itself for a stuck joint, the derived robot with the stick
    otherwise). Joints passed to the methods here are *commanded* joints.
    """

    def __init__(self, intact: Robot, damage: Damage, cache_dir: Path | None = None):
        self.intact = intact
        self.damage = damage.resolved(intact)
        self.bounds_m = intact.scene_bounds()
        if self.damage.kind == "stick":
            spec = intact.spec
            urdf = write_stick_urdf(spec, self.damage, cache_dir)
            bspec = RobotSpec(
                name=spec.name,
                urdf_path=str(urdf),
                active_joints=spec.active_joints,
                ee_link=spec.ee_link,
                ee_offset_m=spec.ee_offset_m,
                fixed_joint_values=spec.fixed_joint_values,
                bounds_m=(tuple(map(float, self.bounds_m[0])), tuple(map(float, self.bounds_m[1]))),
                builtin=False,
                base_position_m=spec.base_position_m,
            )
            self.body = Robot(bspec)
            self._own_body = True
        else:
            self.body = intact
            self._own_body = False

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.intact.joint_names

    @property
    def dof(self) -> int:
        return self.intact.dof

    def actual_joints(self, q_commanded) -> np.ndarray:
        """Joints the body takes for commanded joints: (dof,) or (B, dof)."""
        return self.damage.actual_joints(self.intact.check_joints(q_commanded).reshape(np.shape(q_commanded)), self.joint_names)

    def posed_mesh(self, q_commanded):
        """The true geometry (trimesh, world metres) at commanded joints."""
        return self.body.posed_mesh(self.actual_joints(np.asarray(q_commanded, float).reshape(-1)))

    def link_transforms(self, q_commanded) -> np.ndarray:
        return self.body.link_transforms(self.actual_joints(q_commanded))

    def is_valid(self, q_commanded) -> bool:
        """Commanded joints valid for the intact robot and the actual body valid too."""
        return self.intact.is_valid(q_commanded, self.bounds_m) and self.body.is_valid(
            self.actual_joints(q_commanded), self.bounds_m
        )

    def sample_commanded(self, rng: np.random.Generator, max_tries: int = 1000) -> np.ndarray:
        """One commanded configuration (dof,): drawn as for the intact robot, redrawn from
        the same stream while the actual body is not valid."""
        for _ in range(max_tries):
            q = self.intact.sample_valid(1, rng, self.bounds_m)[0]
            if self.damage.kind == "intact" or self.body.is_valid(self.actual_joints(q), self.bounds_m):
                return q
        raise SelfModelError(
            f"found no commanded pose of {self.intact.name} valid with the damage ({self.damage.describe()}) in {max_tries} tries"
        )

    def close(self) -> None:
        if self._own_body:
            self.body.close()


def damaged_robot(intact: Robot, damage: Damage | str, cache_dir: Path | None = None) -> DamagedRobot:
    """The robot ``intact`` after ``damage`` (a :class:`Damage` or its text form)."""
    if isinstance(damage, str):
        damage = Damage.parse(damage)
    return DamagedRobot(intact, damage, cache_dir)


__all__ = [
    "STICK_JOINT",
    "STICK_LINK",
    "Damage",
    "DamagedRobot",
    "damage_of_manifest",
    "damaged_robot",
    "stick_urdf_text",
    "write_stick_urdf",
]
