"""A robot: its URDF in PyBullet, forward kinematics, the true posed mesh, valid poses.

The :class:`Robot` owns one private PyBullet client (DIRECT mode, no window). Link frames
are the URDF link frames (PyBullet's ``worldLinkFramePosition``), not the inertial frames.
Link 0 of every array is the base link; link ``k >= 1`` is PyBullet link ``k - 1``.

The true geometry (visual shapes, posed meshes, link transforms) is ground truth: the
simulator and the evaluation use it, the learned self-model never does.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .._quiet import import_pybullet, quiet_stdout
from ..errors import SelfModelError

GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_MESH, GEOM_CAPSULE = 2, 3, 4, 5, 7


@dataclass(frozen=True)
class RobotSpec:
    """What selfmodel needs to know about a robot besides its URDF."""

    name: str
    """Short name (a built-in name, or the URDF file's stem)."""
    urdf_path: str
    """Path of the URDF file."""
    active_joints: tuple[str, ...]
    """Names of the joints that move, in the order of every joint vector ``q_rad``."""
    ee_link: str
    """Link that carries the end-effector point."""
    ee_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """End-effector point in the ``ee_link`` frame, metres."""
    fixed_joint_values: tuple[tuple[str, float], ...] = ()
    """Non-active joints held at a value other than 0 (name, value in rad or m)."""
    bounds_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Scene bounds (min corner, max corner) in world metres; None derives them from reach."""
    builtin: bool = False
    """True for robots shipped with selfmodel or pybullet_data (stored by name, not path)."""
    base_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World position of the base link's URDF frame, metres; the base is fixed there (e.g. a
    legged robot held in the air so that no foot reaches the floor)."""

    def to_dict(self) -> dict:
        """JSON-ready; ``base_position_m`` is written only off the origin, so the records of
        robots at the origin stay as they were before the field existed (and still compare equal)."""
        d = {
            "name": self.name,
            "urdf_path": self.urdf_path,
            "active_joints": list(self.active_joints),
            "ee_link": self.ee_link,
            "ee_offset_m": list(self.ee_offset_m),
            "fixed_joint_values": [list(x) for x in self.fixed_joint_values],
            "bounds_m": None if self.bounds_m is None else [list(b) for b in self.bounds_m],
            "builtin": self.builtin,
        }
        if any(float(x) != 0.0 for x in self.base_position_m):
            d["base_position_m"] = [float(x) for x in self.base_position_m]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RobotSpec":
        try:
            b = d.get("bounds_m")
            return cls(
                name=str(d["name"]),
                urdf_path=str(d["urdf_path"]),
                active_joints=tuple(str(j) for j in d["active_joints"]),
                ee_link=str(d["ee_link"]),
                ee_offset_m=tuple(float(x) for x in d.get("ee_offset_m", (0, 0, 0))),
                fixed_joint_values=tuple((str(n), float(v)) for n, v in d.get("fixed_joint_values", ())),
                bounds_m=None if b is None else (tuple(map(float, b[0])), tuple(map(float, b[1]))),
                builtin=bool(d.get("builtin", False)),
                base_position_m=tuple(float(x) for x in d.get("base_position_m", (0, 0, 0))),
            )
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise SelfModelError(f"malformed robot record: {e}") from None


@dataclass(frozen=True)
class VisualShape:
    """One visual element of a link, in that link's URDF frame."""

    link: int
    """Link index (0 = base)."""
    kind: str
    """'box', 'cylinder', 'sphere', 'capsule' or 'mesh'."""
    size: tuple[float, ...]
    """box: full extents (x, y, z); cylinder/capsule: (radius, length); sphere: (radius,);
    mesh: scale (sx, sy, sz)."""
    T_link_shape: np.ndarray = field(repr=False)
    """(4, 4) pose of the shape in the link frame."""
    mesh_path: str | None = None
    """Mesh file for kind 'mesh'."""


# ----------------------------------------------------------------------------------------
# URDF validation (before PyBullet sees the file: PyBullet prints and carries on)
# ----------------------------------------------------------------------------------------
def _resolve_mesh(filename: str, urdf_dir: Path, search: Sequence[Path]) -> Path | None:
    name = filename
    if name.startswith("file://"):
        name = name[len("file://") :]
    if name.startswith("package://"):
        rel = name[len("package://") :]
        parts = Path(rel).parts
        candidates = []
        for root in [urdf_dir, *urdf_dir.parents, *search]:
            candidates.append(root / rel)
            candidates.append(root / Path(*parts[1:]) if len(parts) > 1 else root / rel)
        for c in candidates:
            if c.is_file():
                return c
        return None
    p = Path(name)
    if not p.is_absolute():
        for root in [urdf_dir, *search]:
            if (root / p).is_file():
                return root / p
        return None
    return p if p.is_file() else None


def validate_urdf(path: str | os.PathLike, search: Sequence[Path] = ()) -> ET.Element:
    """Parse a URDF and check what PyBullet would silently skip. Returns the XML root."""
    path = Path(path)
    if not path.exists():
        raise SelfModelError(f"URDF not found: {path}")
    if not path.is_file():
        raise SelfModelError(f"URDF path is not a file: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SelfModelError(f"malformed URDF {path}: {e}") from None
    except OSError as e:
        raise SelfModelError(f"cannot read URDF {path}: {e.strerror}") from None
    if root.tag != "robot":
        raise SelfModelError(f"malformed URDF {path}: the root element is <{root.tag}>, not <robot>")
    if not root.findall("link"):
        raise SelfModelError(f"malformed URDF {path}: it has no <link>")
    for joint in root.iter("joint"):
        jtype = joint.get("type")
        if jtype in ("revolute", "prismatic") and joint.find("limit") is None:
            unit = "rad" if jtype == "revolute" else "m"
            raise SelfModelError(
                f"joint {joint.get('name')!r} of {path} is {jtype} but has no <limit> (PyBullet cannot load it): "
                f"give its lower and upper limits ({unit})" + (" or make it continuous" if jtype == "revolute" else "")
            )
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename")
        if not fn:
            raise SelfModelError(f"malformed URDF {path}: a <mesh> has no filename")
        if _resolve_mesh(fn, path.parent, search) is None:
            raise SelfModelError(f"URDF {path} references a mesh that does not exist: {fn}")
    return root


def urdf_sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------
# small transform helpers
# ----------------------------------------------------------------------------------------
def _quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _pose_to_T(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_to_matrix(quat)
    T[:3, 3] = pos
    return T


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply (..., 4, 4) transforms to (..., N, 3) points."""
    return p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


# ----------------------------------------------------------------------------------------
class Robot:
    """A robot loaded in a private PyBullet DIRECT client."""

    def __init__(self, spec: RobotSpec):
        pb, pybullet_data = import_pybullet()

        self.spec = spec
        self._pb = pb
        search = [Path(pybullet_data.getDataPath())]
        root = validate_urdf(spec.urdf_path, search)
        self._urdf_joint_types = {j.get("name"): j.get("type") for j in root.iter("joint") if j.get("name")}
        base = np.asarray(spec.base_position_m, dtype=np.float64)
        if base.shape != (3,) or not np.all(np.isfinite(base)):
            raise SelfModelError(
                f"the base position of {spec.name} must be 3 finite numbers (metres); got {spec.base_position_m}"
            )
        with quiet_stdout():
            self._cid = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._cid)
        try:
            with quiet_stdout():
                self._body = pb.loadURDF(
                    str(spec.urdf_path),
                    basePosition=tuple(float(x) for x in base),
                    useFixedBase=True,
                    flags=pb.URDF_USE_SELF_COLLISION,
                    physicsClientId=self._cid,
                )
        except pb.error as e:
            pb.disconnect(self._cid)
            raise SelfModelError(f"PyBullet cannot load URDF {spec.urdf_path}: {e}") from None
        self._init_joints()
        self._init_visuals()
        self._init_static_links()
        self._allowed_pairs: set[tuple[int, int]] | None = None
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None

    # ----- set-up -------------------------------------------------------------------------
    def _init_joints(self) -> None:
        pb, b, c = self._pb, self._body, self._cid
        n = pb.getNumJoints(b, physicsClientId=c)
        self.link_names: list[str] = [pb.getBodyInfo(b, physicsClientId=c)[0].decode()]
        self._parent: list[int] = [-1]  # in our link indexing (base = 0)
        name_to_joint = {}
        joint_type = {}
        limits = {}
        for j in range(n):
            info = pb.getJointInfo(b, j, physicsClientId=c)
            jname = info[1].decode()
            name_to_joint[jname] = j
            joint_type[jname] = info[2]
            limits[jname] = (info[8], info[9])
            self.link_names.append(info[12].decode())
            self._parent.append(info[16] + 1)
        unknown = [j for j in self.spec.active_joints if j not in name_to_joint]
        if unknown:
            raise SelfModelError(
                f"joint {unknown[0]!r} is not in {self.spec.urdf_path}; its joints are: " + ", ".join(name_to_joint)
            )
        if len(set(self.spec.active_joints)) != len(self.spec.active_joints):
            raise SelfModelError("the list of active joints names a joint twice")
        if not self.spec.active_joints:
            raise SelfModelError("a robot needs at least one active joint")
        lo, hi = [], []
        for jn in self.spec.active_joints:
            self._check_learnable(jn, joint_type[jn])
            l, u = limits[jn]
            if not (np.isfinite(l) and np.isfinite(u)) or u <= l:
                if joint_type[jn] == pb.JOINT_PRISMATIC:
                    raise SelfModelError(
                        f"prismatic joint {jn!r} of {self.spec.urdf_path} has no usable limits (need lower < upper, "
                        "metres): the poses are drawn within them"
                    )
                l, u = -np.pi, np.pi  # continuous joint (or a revolute one without limits): one turn
            lo.append(l)
            hi.append(u)
        self.joint_types: tuple[str, ...] = tuple(
            "prismatic" if joint_type[jn] == pb.JOINT_PRISMATIC else "revolute" for jn in self.spec.active_joints
        )
        self.q_lower_rad = np.array(lo, dtype=np.float64)
        self.q_upper_rad = np.array(hi, dtype=np.float64)
        self._active_idx = [name_to_joint[j] for j in self.spec.active_joints]
        fixed = dict(self.spec.fixed_joint_values)
        for fj in fixed:
            if fj not in name_to_joint:
                raise SelfModelError(f"held joint {fj!r} is not in {self.spec.urdf_path}")
        self._held = [
            (name_to_joint[jn], float(fixed.get(jn, 0.0)))
            for jn in name_to_joint
            if jn not in self.spec.active_joints and joint_type[jn] != pb.JOINT_FIXED
        ]
        if self.spec.ee_link not in self.link_names:
            raise SelfModelError(
                f"end-effector link {self.spec.ee_link!r} is not in {self.spec.urdf_path}; its links are: "
                + ", ".join(self.link_names)
            )
        self.ee_link_index = self.link_names.index(self.spec.ee_link)
        self.ee_offset_m = np.asarray(self.spec.ee_offset_m, dtype=np.float64)
        # T_baselink_com of the base: PyBullet reports the base pose at its inertial frame.
        dyn = pb.getDynamicsInfo(b, -1, physicsClientId=c)
        self._T_com_baselink = np.linalg.inv(_pose_to_T(dyn[3], dyn[4]))
        for j, v in self._held:
            pb.resetJointState(b, j, v, physicsClientId=c)

    def _check_learnable(self, name: str, pb_type: int) -> None:
        """An active joint must be revolute, continuous (taken as one turn, -pi..pi) or prismatic:
        one number per joint that a self-model learns. Others fail here, named, with the reason."""
        pb = self._pb
        if pb_type in (pb.JOINT_REVOLUTE, pb.JOINT_PRISMATIC):
            return
        declared = self._urdf_joint_types.get(name)
        why = {
            "planar": "a planar joint slides in a plane, 2 directions at once, not one joint value",
            "floating": (
                "a floating joint moves in all 6 degrees of freedom, not one joint value (PyBullet loads it as fixed)"
            ),
            "spherical": "a spherical (ball) joint turns about 3 axes at once, not one joint value",
            "fixed": "a fixed joint does not move",
        }
        if declared not in why:
            names = {pb.JOINT_PLANAR: "planar", pb.JOINT_SPHERICAL: "spherical", pb.JOINT_FIXED: "fixed"}
            declared = names.get(pb_type)
        reason = why.get(declared, f"PyBullet joint type {pb_type} is not one joint value")
        raise SelfModelError(
            f"joint {name!r} of {self.spec.urdf_path} cannot be active: {reason}; selfmodel learns revolute, "
            "continuous (taken as one turn, -pi..pi) and prismatic joints"
        )

    def _init_visuals(self) -> None:
        pb = self._pb
        shapes: list[VisualShape] = []
        for v in pb.getVisualShapeData(self._body, physicsClientId=self._cid):
            link = v[1] + 1
            gtype, dims = v[2], v[3]
            T = _pose_to_T(v[5], v[6])
            if gtype == GEOM_BOX:
                shapes.append(VisualShape(link, "box", tuple(dims[:3]), T))
            elif gtype == GEOM_CYLINDER:
                shapes.append(VisualShape(link, "cylinder", (dims[1], dims[0]), T))
            elif gtype == GEOM_CAPSULE:
                shapes.append(VisualShape(link, "capsule", (dims[1], dims[0]), T))
            elif gtype == GEOM_SPHERE:
                shapes.append(VisualShape(link, "sphere", (dims[0],), T))
            elif gtype == GEOM_MESH:
                shapes.append(VisualShape(link, "mesh", tuple(dims[:3]), T, v[4].decode()))
        if not shapes:
            raise SelfModelError(f"URDF {self.spec.urdf_path} has no visual geometry to observe")
        self.visual_shapes: tuple[VisualShape, ...] = tuple(shapes)
        self._link_meshes = self._build_link_meshes()

    def _build_link_meshes(self):
        import trimesh

        per_link: dict[int, list] = {}
        for s in self.visual_shapes:
            if s.kind == "box":
                m = trimesh.creation.box(extents=s.size)
            elif s.kind == "cylinder":
                m = trimesh.creation.cylinder(radius=s.size[0], height=s.size[1], sections=64)
            elif s.kind == "capsule":
                m = trimesh.creation.capsule(radius=s.size[0], height=s.size[1], count=[32, 32])
            elif s.kind == "sphere":
                m = trimesh.creation.icosphere(subdivisions=4, radius=s.size[0])
            else:
                try:
                    m = trimesh.load(s.mesh_path, force="mesh", process=False)
                except Exception as e:  # trimesh raises many kinds on bad files
                    raise SelfModelError(f"cannot read mesh {s.mesh_path}: {e}") from None
                m = m.copy()
                m.apply_scale(np.asarray(s.size))
            m.apply_transform(s.T_link_shape)
            per_link.setdefault(s.link, []).append(m)
        out = {}
        for link, ms in per_link.items():
            m = trimesh.util.concatenate(ms) if len(ms) > 1 else ms[0]
            out[link] = (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64),
                         np.asarray(m.convex_hull.vertices, dtype=np.float64))
        return out

    def _init_static_links(self) -> None:
        """Links whose pose does not depend on any active joint (the base and what is fixed to it)."""
        moving = set()
        active_links = {j + 1 for j in self._active_idx}
        for k in range(len(self.link_names)):
            a = k
            while a > 0:
                if a in active_links:
                    moving.add(k)
                    break
                a = self._parent[a]
        self.static_links = tuple(k for k in range(len(self.link_names)) if k not in moving)

    # ----- properties ---------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def dof(self) -> int:
        return len(self.spec.active_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.spec.active_joints

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    @property
    def body_id(self) -> int:
        return self._body

    @property
    def client_id(self) -> int:
        return self._cid

    # ----- input checks -------------------------------------------------------------------
    def check_joints(self, q_rad, *, within_limits: bool = False) -> np.ndarray:
        """Validate joint values: shape (dof,) or (B, dof), finite. Returns float64 (B, dof)."""
        try:
            q = np.asarray(q_rad, dtype=np.float64)
        except (TypeError, ValueError):
            raise SelfModelError("joint values must be numbers") from None
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dof:
            got = q.shape[-1] if q.ndim >= 1 else 0
            raise SelfModelError(
                f"{self.name} has {self.dof} active joints ({', '.join(self.joint_names)}); got {got} joint values"
            )
        if not np.all(np.isfinite(q)):
            raise SelfModelError("joint values contain NaN or infinity")
        if within_limits:
            bad = (q < self.q_lower_rad - 1e-9) | (q > self.q_upper_rad + 1e-9)
            if bad.any():
                j = int(np.argwhere(bad)[0, 1])
                unit = "m" if self.joint_types[j] == "prismatic" else "rad"
                raise SelfModelError(
                    f"joint {self.joint_names[j]} = {q[np.argwhere(bad)[0, 0], j]:.4f} {unit} is outside its limits "
                    f"[{self.q_lower_rad[j]:.4f}, {self.q_upper_rad[j]:.4f}]"
                )
        return q

    # ----- kinematics ---------------------------------------------------------------------
    def set_joints(self, q_rad: np.ndarray) -> None:
        """Put the PyBullet body at one configuration (dof,)."""
        pb = self._pb
        for j, v in zip(self._active_idx, q_rad):
            pb.resetJointState(self._body, j, float(v), physicsClientId=self._cid)

    def _link_transforms_current(self) -> np.ndarray:
        pb, b, c = self._pb, self._body, self._cid
        T = np.empty((self.num_links, 4, 4))
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        T[0] = _pose_to_T(pos, orn) @ self._T_com_baselink
        n = self.num_links - 1
        if n:
            states = pb.getLinkStates(b, list(range(n)), computeForwardKinematics=True, physicsClientId=c)
            for k, s in enumerate(states):
                T[k + 1] = _pose_to_T(s[4], s[5])
        return T

    def link_transforms(self, q_rad) -> np.ndarray:
        """World transforms of every link frame: (dof,) -> (L, 4, 4); (B, dof) -> (B, L, 4, 4)."""
        q = self.check_joints(q_rad)
        out = np.empty((len(q), self.num_links, 4, 4))
        for i, qi in enumerate(q):
            self.set_joints(qi)
            out[i] = self._link_transforms_current()
        return out[0] if np.ndim(q_rad) == 1 else out

    def ee_position(self, q_rad) -> np.ndarray:
        """End-effector point in world metres: (dof,) -> (3,); (B, dof) -> (B, 3)."""
        T = self.link_transforms(q_rad)
        Te = T[..., self.ee_link_index, :, :]
        return Te[..., :3, :3] @ self.ee_offset_m + Te[..., :3, 3]

    # ----- true geometry ------------------------------------------------------------------
    def posed_mesh(self, q_rad, links: Sequence[int] | None = None):
        """The true visual geometry at one configuration, in world metres, as a trimesh."""
        import trimesh

        T = self.link_transforms(np.asarray(q_rad, dtype=np.float64).reshape(-1))
        verts, faces, off = [], [], 0
        for link, (v, f, _) in sorted(self._link_meshes.items()):
            if links is not None and link not in links:
                continue
            verts.append(transform_points(T[link], v))
            faces.append(f + off)
            off += len(v)
        return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)

    def _hull_points(self, T: np.ndarray, links: Sequence[int]) -> np.ndarray:
        pts = [transform_points(T[l], self._link_meshes[l][2]) for l in links if l in self._link_meshes]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    # ----- validity -----------------------------------------------------------------------
    def _pairs_to_check(self) -> set[tuple[int, int]]:
        """Link pairs checked for self-collision: not parent/child, not both static, and not
        already touching at the home pose (those touch by design, like an allowed-collision matrix)."""
        if self._allowed_pairs is None:
            geo = sorted(self._link_meshes)
            pairs = set()
            for i in geo:
                for j in geo:
                    if j <= i or self._parent[j] == i or self._parent[i] == j:
                        continue
                    if i in self.static_links and j in self.static_links:
                        continue
                    pairs.add((i, j))
            home = np.clip(np.zeros(self.dof), self.q_lower_rad, self.q_upper_rad)
            self.set_joints(home)
            self._allowed_pairs = {pq for pq in pairs if not self._pair_in_contact(*pq)}
        return self._allowed_pairs

    def _pair_in_contact(self, i: int, j: int, margin: float = 0.0) -> bool:
        pts = self._pb.getClosestPoints(
            self._body, self._body, margin, linkIndexA=i - 1, linkIndexB=j - 1, physicsClientId=self._cid
        )
        return any(p[8] < margin - 1e-4 for p in pts)

    def in_self_collision(self, q_rad) -> bool:
        q = self.check_joints(q_rad)[0]
        pairs = self._pairs_to_check()
        self.set_joints(q)
        return any(self._pair_in_contact(i, j) for i, j in pairs)

    def is_valid(self, q_rad, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """Within limits, no self-collision, nothing below the floor (z = 0), and, when
        ``bounds`` are given, the whole body inside them."""
        q = self.check_joints(q_rad)[0]
        if np.any(q < self.q_lower_rad) or np.any(q > self.q_upper_rad):
            return False
        T = self.link_transforms(q)
        moving = [l for l in range(self.num_links) if l not in self.static_links]
        hull = self._hull_points(T, moving)
        if len(hull) and hull[:, 2].min() < -1e-4:
            return False
        if bounds is not None:
            allp = self._hull_points(T, range(self.num_links))
            tol = 1e-3  # mesh bases may dip a few micrometres below z = 0
            if np.any(allp < np.asarray(bounds[0]) - tol) or np.any(allp > np.asarray(bounds[1]) + tol):
                return False
        return not self.in_self_collision(q)

    def sample_valid(
        self,
        n: int,
        rng: np.random.Generator,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        max_tries_per_pose: int = 1000,
    ) -> np.ndarray:
        """``n`` valid configurations (n, dof), drawn uniformly within the limits and rejected
        when invalid (see :meth:`is_valid`)."""
        out = np.empty((n, self.dof))
        for i in range(n):
            for _ in range(max_tries_per_pose):
                q = rng.uniform(self.q_lower_rad, self.q_upper_rad)
                if self.is_valid(q, bounds):
                    out[i] = q
                    break
            else:
                raise SelfModelError(
                    f"found no valid configuration of {self.name} in {max_tries_per_pose} tries "
                    "(check the joint limits, the held joints and the scene bounds)"
                )
        return out

    # ----- scene bounds -------------------------------------------------------------------
    def scene_bounds(self, n_samples: int = 300, margin_m: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The spec's bounds, or bounds derived from reach: the box around the body over
        ``n_samples`` seeded valid poses, grown by ``margin_m`` (floor kept at z = 0)."""
        if self.spec.bounds_m is not None:
            return np.asarray(self.spec.bounds_m[0], float), np.asarray(self.spec.bounds_m[1], float)
        if self._bounds is None:
            rng = np.random.default_rng(seed)
            qs = self.sample_valid(n_samples, rng)
            lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
            for q in [np.clip(np.zeros(self.dof), self.q_lower_rad, self.q_upper_rad), *qs]:
                p = self._hull_points(self.link_transforms(q), range(self.num_links))
                lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
            lo, hi = lo - margin_m, hi + margin_m
            lo[2] = max(0.0, lo[2])
            self._bounds = (np.round(lo, 3), np.round(hi, 3))
        return self._bounds

    # ----- lifetime -----------------------------------------------------------------------
    def close(self) -> None:
        if getattr(self, "_cid", None) is not None:
            try:
                self._pb.disconnect(self._cid)
            except Exception:
                pass
            self._cid = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        self.close()

    def describe(self) -> dict:
        return {
            "name": self.name,
            "urdf": str(self.spec.urdf_path),
            "dof": self.dof,
            "joints": [
                {"name": n, "type": t, "lower_rad": float(l), "upper_rad": float(u)}
                for n, t, l, u in zip(self.joint_names, self.joint_types, self.q_lower_rad, self.q_upper_rad)
            ],
            "base_position_m": list(self.spec.base_position_m),
            "ee_link": self.spec.ee_link,
            "ee_offset_m": list(self.spec.ee_offset_m),
        }
