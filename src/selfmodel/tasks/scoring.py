"""Scoring in ground truth: the robot's true geometry, never the self-model being scored.

* Sphere tasks: the exact signed distance between the body's surface and the sphere's surface,
  ``sdf_true(centre, q) - radius`` (for a ball that is the exact distance between the two
  surfaces while they are apart; negative = penetration depth), with the exact oracle
  (:class:`~selfmodel.query.OracleSelfModel`: analytic for primitive shapes, float64). The
  PyBullet closest-point distance (:meth:`GroundTruth.sphere_distance_pybullet`) gives the same
  figure for primitive robots and is kept as a cross-check.
* End-effector tasks: the distance from the true end-effector point to the sphere's surface,
  ``| ||ee(q) - centre|| - radius |``.
* Obstacles: PyBullet ``getClosestPoints`` between the robot's body and a box body in the
  robot's own PyBullet client (the URDF collision shapes: for the built-in wx200 they are its
  visual shapes). A trajectory is executed by interpolating it densely in joint space (every
  joint moves at most ``step_rad`` between checked states, 2 mrad by default: under 1.5 mm of
  travel of any point of the wx200) and is collision-free when every state's distance is > 0.
"""

from __future__ import annotations

import numpy as np

from .._quiet import import_pybullet
from ..errors import SelfModelError
from ..query.oracle import OracleSelfModel
from ..robots.robot import Robot
from .geometry import Box, check_center, check_radius


class GroundTruth:
    """Exact distances of a robot's true body to spheres, points and boxes.

    Args:
        robot: the robot; its PyBullet client holds the obstacle bodies this creates.
    """

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.oracle = OracleSelfModel(robot)
        self._pb, _ = import_pybullet()
        self._boxes: dict[tuple, int] = {}
        self._spheres: dict[float, int] = {}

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
        pb, cid = self._pb, self.robot.client_id
        if r not in self._spheres:
            shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, physicsClientId=cid)
            self._spheres[r] = pb.createMultiBody(0, shape, -1, [0, 0, -10], physicsClientId=cid)
        body = self._spheres[r]
        pb.resetBasePositionAndOrientation(body, c.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        out = np.array([self._closest(qi, body) for qi in q])
        pb.resetBasePositionAndOrientation(body, [0, 0, -10], [0, 0, 0, 1], physicsClientId=cid)
        return out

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
    def _box_body(self, box: Box) -> int:
        key = (tuple(box.center_m), tuple(box.size_m))
        if key not in self._boxes:
            pb, cid = self._pb, self.robot.client_id
            shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[s / 2 for s in box.size_m], physicsClientId=cid)
            self._boxes[key] = pb.createMultiBody(0, shape, -1, list(box.center_m), physicsClientId=cid)
        return self._boxes[key]

    def _closest(self, q: np.ndarray, body: int, max_m: float = 10.0) -> float:
        pb, cid = self._pb, self.robot.client_id
        self.robot.set_joints(q)
        pts = pb.getClosestPoints(self.robot.body_id, body, max_m, physicsClientId=cid)
        return min((p[8] for p in pts), default=max_m)

    def box_distance(self, q_rad, box: Box) -> np.ndarray:
        """Signed distance (B,) between the body and the box, metres (negative: penetration)."""
        q = self.robot.check_joints(q_rad)
        body = self._box_body(box)
        return np.array([self._closest(qi, body) for qi in q])

    def execute(self, path_rad, box: Box, step_rad: float = 0.002) -> dict:
        """Execute a joint-space path (K, dof) densely against the box.

        Returns ``{"collision_free", "min_distance_m", "states_checked", "first_collision_index"}``
        (the index into the densely interpolated states, or None).
        """
        path = self.robot.check_joints(path_rad)
        if not step_rad > 0:
            raise SelfModelError(f"step_rad must be positive; got {step_rad!r}")
        dense = densify(path, step_rad)
        body = self._box_body(box)
        dmin, first = np.inf, None
        for i, qi in enumerate(dense):
            d = self._closest(qi, body)
            dmin = min(dmin, d)
            if d <= 0.0 and first is None:
                first = i
        return {"collision_free": first is None, "min_distance_m": float(dmin), "states_checked": len(dense),
                "first_collision_index": first}

    def close(self) -> None:
        pb, cid = self._pb, self.robot.client_id
        if cid is None:
            return
        for b in list(self._boxes.values()) + list(self._spheres.values()):
            try:
                pb.removeBody(b, physicsClientId=cid)
            except Exception:
                pass
        self._boxes.clear()
        self._spheres.clear()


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
