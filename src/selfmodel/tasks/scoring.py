"""Scoring in ground truth: the robot's true geometry, never the self-model being scored.

* Sphere tasks: the exact signed distance between the body's surface and the sphere's surface,
  ``sdf_true(centre, q) - radius`` (for a ball that is the exact distance between the two
  surfaces while they are apart; negative = penetration depth), with the exact oracle
  (:class:`~selfmodel.query.OracleSelfModel`: analytic for primitive shapes, float64). The
  PyBullet closest-point distance (:meth:`GroundTruth.sphere_distance_pybullet`) gives the same
  figure for primitive robots and is kept as a cross-check.
* End-effector tasks: the distance from the true end-effector point to the sphere's surface,
  ``| ||ee(q) - centre|| - radius |``.
* Obstacles: the body is the union of the URDF's visual geometry (what the cameras see and the
  self-model learns) and its collision shapes (what PyBullet collides). The distance to a box is
  PyBullet's ``getClosestPoints`` between the robot's collision shapes and a box body in the
  robot's own PyBullet client, and, for the links whose URDF visual elements differ from their
  collision elements (the A1's visual meshes reach well beyond its collision boxes and
  cylinders; the panda's visual meshes are finer than its collision ones; the built-in wx200
  has none), the smaller of that and the box's signed distance at points spread over those
  links' visual surfaces (about one every :data:`SURFACE_SPACING_M`: an upper bound of the
  visual distance by about that spacing, negative when one of them is inside the box). A trajectory is executed by
  interpolating it densely in joint space (every joint moves at most ``step_rad`` between
  checked states, 2 mrad by default, or 2 mm for a prismatic joint: under 1.5 mm of travel of
  any point of the wx200) and is collision-free when every state's distance is > 0.
"""

from __future__ import annotations

import contextlib

import numpy as np

from .._quiet import import_pybullet
from ..errors import SelfModelError
from ..query.oracle import OracleSelfModel
from ..robots.robot import Robot
from .geometry import Box, check_center, check_radius

#: Spacing of the points spread over the visual surface for the box distances, metres.
SURFACE_SPACING_M = 0.003


class GroundTruth:
    """Exact distances of a robot's true body to spheres, points and boxes.

    Args:
        robot: the robot; its PyBullet client holds the sphere and box bodies of a PyBullet
            query while it runs (removed after it: a simulator rendering that client later
            sees the robot alone).
        oracle: the exact oracle of ``robot`` that measures the sphere distances (default: the
            robot's :class:`~selfmodel.query.OracleSelfModel` at its default mesh grid, built
            on first use: the box distances need none).
    """

    def __init__(self, robot: Robot, oracle: OracleSelfModel | None = None) -> None:
        if oracle is not None and oracle.robot is not robot:
            raise SelfModelError(f"the ground truth's oracle is of another robot ({oracle.robot.name}) than {robot.name}")
        self.robot = robot
        self._oracle = oracle
        self._pb, _ = import_pybullet()
        self._surface: list[_SurfacePoints] | None = None
        self._shapes: dict[tuple, int] = {}  # probe shapes by geometry and size, made once

    @property
    def oracle(self) -> OracleSelfModel:
        """The exact oracle of the robot's true geometry (built on first use)."""
        if self._oracle is None:
            self._oracle = OracleSelfModel(self.robot)
        return self._oracle

    # ----- spheres ------------------------------------------------------------------------
    def sphere_distance(self, q_rad, center_m, radius_m: float) -> np.ndarray:
        """Signed distance (B,) between the body's surface and the sphere's surface, metres."""
        q = self.robot.check_joints(q_rad)
        c = check_center(center_m)
        r = check_radius(radius_m)
        return self.oracle.sdf(np.broadcast_to(c, (len(q), 1, 3)).copy(), q)[:, 0] - r

    def sphere_distance_pybullet(self, q_rad, center_m, radius_m: float) -> np.ndarray:
        """The same by PyBullet closest points (robot collision shapes vs a sphere body)."""
        q = self.robot.check_joints(q_rad)
        c = check_center(center_m)
        r = check_radius(radius_m)
        with self._placed(self._pb.GEOM_SPHERE, c, radius=r) as body:
            return np.array([self._closest(qi, body) for qi in q])

    def outward_normal(self, q_rad, point_m) -> np.ndarray:
        """Unit gradient (3,) of the true SDF at a point (1 mm outside along it) at one pose."""
        import torch

        q = self.robot.check_joints(q_rad)[:1]
        p = torch.tensor(check_center(point_m, "point")[None], requires_grad=True)
        for _ in range(2):
            (g,) = torch.autograd.grad(self.oracle.sdf(p, q).sum(), p)
            n = g[0].numpy() / max(float(g.norm()), 1e-12)
            p = torch.tensor(check_center(point_m, "point")[None] + 1e-3 * n, requires_grad=True)
        return n

    def ee_sphere_distance(self, q_rad, center_m, radius_m: float) -> np.ndarray:
        """Distance (B,) from the true end-effector point to the sphere's surface, metres (>= 0)."""
        q = self.robot.check_joints(q_rad)
        c = check_center(center_m)
        r = check_radius(radius_m)
        return np.abs(np.linalg.norm(self.robot.ee_position(q) - c, axis=-1) - r)

    # ----- boxes --------------------------------------------------------------------------
    @contextlib.contextmanager
    def _placed(self, geometry: int, center_m, **size):
        """A static body of one PyBullet collision shape at ``center_m`` in the robot's client,
        for the duration of the block (then removed). The shape itself is kept for the next probe
        of that size: PyBullet refuses to remove a shape a removed body used, with a warning."""
        pb, cid = self._pb, self.robot.client_id
        key = (geometry, *sorted((k, tuple(np.atleast_1d(v).tolist())) for k, v in size.items()))
        if key not in self._shapes:
            self._shapes[key] = pb.createCollisionShape(geometry, physicsClientId=cid, **size)
        body = pb.createMultiBody(0, self._shapes[key], -1, [float(x) for x in center_m], physicsClientId=cid)
        try:
            yield body
        finally:
            pb.removeBody(body, physicsClientId=cid)

    def _box(self, box: Box):
        return self._placed(self._pb.GEOM_BOX, box.center_m, halfExtents=[s / 2 for s in box.size_m])

    def _closest(self, q: np.ndarray, body: int, max_m: float = 10.0) -> float:
        pb, cid = self._pb, self.robot.client_id
        self.robot.set_joints(q)
        pts = pb.getClosestPoints(self.robot.body_id, body, max_m, physicsClientId=cid)
        return min((p[8] for p in pts), default=max_m)

    def _surface_points(self) -> list["_SurfacePoints"]:
        """Points on the visual surface of every link whose visual geometry is not its collision
        geometry (link frame); built once."""
        if self._surface is None:
            import trimesh

            r = self.robot
            q0 = np.zeros(r.dof)
            T0 = r.link_transforms(q0)
            differ = _links_seen_not_collided(r)
            out = []
            for k in sorted({s.link for s in r.visual_shapes} & differ):
                m = r.posed_mesh(q0, links=[k])
                inv = np.linalg.inv(T0[k])
                v = np.asarray(m.vertices) @ inv[:3, :3].T + inv[:3, 3]
                mesh = trimesh.Trimesh(v, np.asarray(m.faces), process=False)
                n = max(1, int(np.ceil(mesh.area / SURFACE_SPACING_M**2)))
                out.append(_SurfacePoints.of(k, np.asarray(trimesh.sample.sample_surface(mesh, n, seed=k)[0])))
            self._surface = out
        return self._surface

    def _visual_box_distance(self, q: np.ndarray, box: Box) -> float:
        """The box's least signed distance over the visual surface points at one pose (inf when
        no link needs them); groups of points whose bounding ball is farther than the best so
        far are skipped."""
        surf = self._surface_points()
        if not surf:
            return float("inf")
        T = self.robot.link_transforms(q)
        c, h = np.asarray(box.center_m, float), np.asarray(box.size_m, float) / 2

        def sdf_box(p: np.ndarray) -> np.ndarray:
            d = np.abs(p - c) - h
            return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(axis=-1), 0.0)

        balls = np.stack([T[sp.link, :3, :3] @ sp.centre + T[sp.link, :3, 3] for sp in surf])
        link_lower = sdf_box(balls) - np.array([sp.radius for sp in surf])
        best = float("inf")
        for i in np.argsort(link_lower):
            if link_lower[i] >= best:
                break
            sp = surf[i]
            R, t = T[sp.link, :3, :3], T[sp.link, :3, 3]
            lower = sdf_box(sp.centres @ R.T + t) - sp.radii
            for g in np.argsort(lower):
                if lower[g] >= best:
                    break
                best = min(best, float(sdf_box(sp.points[sp.start[g] : sp.start[g + 1]] @ R.T + t).min()))
        return best

    def collision_box_distance(self, q_rad, box: Box) -> np.ndarray:
        """Signed distance (B,) between the robot's collision shapes alone and the box (PyBullet), metres."""
        q = self.robot.check_joints(q_rad)
        with self._box(box) as body:
            return np.array([self._closest(qi, body) for qi in q])

    def box_distance(self, q_rad, box: Box) -> np.ndarray:
        """Signed distance (B,) between the body (collision shapes and visual geometry) and the
        box, metres (negative: penetration)."""
        q = self.robot.check_joints(q_rad)
        with self._box(box) as body:
            return np.array([min(self._closest(qi, body), self._visual_box_distance(qi, box)) for qi in q])

    def execute(self, path_rad, box: Box, step_rad: float = 0.002) -> dict:
        """Execute a joint-space path (K, dof) densely against the box.

        Returns ``{"collision_free", "min_distance_m", "states_checked", "first_collision_index"}``
        (the index into the densely interpolated states, or None).
        """
        path = self.robot.check_joints(path_rad)
        if not step_rad > 0:
            raise SelfModelError(f"step_rad must be positive; got {step_rad!r}")
        dense = densify(path, step_rad)
        dmin, first = np.inf, None
        for i, d in enumerate(self.box_distance(dense, box)):
            dmin = min(dmin, d)
            if d <= 0.0 and first is None:
                first = i
        return {"collision_free": first is None, "min_distance_m": float(dmin), "states_checked": len(dense),
                "first_collision_index": first}

    def close(self) -> None:
        """Nothing is left in the robot's client between queries; kept for the callers that close."""


class _SurfacePoints:
    """Points on one link's visual surface (link frame), in groups with bounding balls."""

    def __init__(self, link: int, points: np.ndarray, centres: np.ndarray, radii: np.ndarray, start: np.ndarray):
        self.link, self.points, self.centres, self.radii, self.start = link, points, centres, radii, start
        self.centre = (points.min(0) + points.max(0)) / 2
        """Centre and radius of the ball around all the points."""
        self.radius = float(np.linalg.norm(points - self.centre, axis=1).max())

    @classmethod
    def of(cls, link: int, points: np.ndarray, per_group: int = 64) -> "_SurfacePoints":
        """Groups of about ``per_group`` points around seeded centres (nearest centre)."""
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(link)
        m = max(1, len(points) // per_group)
        centres = points[rng.choice(len(points), m, replace=False)]
        _, g = cKDTree(centres).query(points)
        order = np.argsort(g, kind="stable")
        pts, g = points[order], g[order]
        start = np.searchsorted(g, np.arange(m + 1))
        radii = np.array([np.linalg.norm(pts[a:b] - centres[i], axis=1).max() if b > a else 0.0
                          for i, (a, b) in enumerate(zip(start[:-1], start[1:]))])
        return cls(link, pts, centres, radii, start)


def _links_seen_not_collided(robot: Robot) -> set[int]:
    """Links (robot indices) whose URDF ``<visual>`` elements differ from their ``<collision>``
    elements (geometry and origin, as written)."""
    import xml.etree.ElementTree as ET

    def canon(elements) -> list[str]:
        out = []
        for e in elements:
            o, g = e.find("origin"), e.find("geometry")
            shape = [] if g is None else sorted((c.tag, tuple(sorted(c.attrib.items()))) for c in g)
            out.append(repr((tuple(sorted(o.attrib.items())) if o is not None else (), shape)))
        return sorted(out)

    root = ET.parse(robot.spec.urdf_path).getroot()
    index = {n: k for k, n in enumerate(robot.link_names)}
    return {index[link.get("name")] for link in root.iter("link")
            if link.get("name") in index and canon(link.findall("visual")) != canon(link.findall("collision"))}


def densify(path: np.ndarray, step_rad: float) -> np.ndarray:
    """States along a piecewise-linear joint path so that no joint moves more than ``step_rad``
    between consecutive states (both ends and every waypoint included)."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) == 1:
        return path.copy()
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        k = max(1, int(np.ceil(np.max(np.abs(b - a)) / step_rad)))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + t * (b - a))
    return np.concatenate(out)
