"""Seeded task generation for the three planning tasks (the shapes and points they use are in
:mod:`selfmodel.tasks.geometry`).

A task is a 4 cm sphere (radius 2 cm). It is drawn from the robot's reachable space by
construction: a valid configuration ``q_src`` is drawn uniformly within the joint limits
(rejected when invalid, :meth:`Robot.sample_valid`), and the sphere is placed so that the body
at ``q_src`` touches it (touch-any: on the outward normal of a random point of the moving
links' surface; touch-EE and avoid: through the end-effector point, on a random direction that
keeps the sphere off the body). So every task has a known solution (``q_src`` is kept as the
certificate; the solvers never see it). A draw is rejected, and re-drawn, when the sphere
leaves the scene bounds or dips below the floor, when it touches the robot at the home pose
(all joints 0, clipped to the limits; the paper discards those), and for the avoid task when
it comes within 2 cm of the obstacle or ``q_src`` comes within ``clearance`` of the obstacle.

The generator uses the true geometry: it is the environment, not the planner.

The obstacle of the avoid task is the paper's: a 20 cm cube whose bottom face is 40 cm above
the floor (z = 0), centred over the base; for other robots both lengths are scaled by the
height of the robot's scene bounds over the WidowX 200's (0.84 m). Where that cube would hold
part of the robot at the home pose (an arm that stands upright at q = 0, such as the kuka or
the panda; the A1's trunk, held at 55 cm), it is slid horizontally towards the end effector
(along the floor projection of the end-effector point at the home pose, seen from the base;
+x when that point is over the base), in 1 cm steps, the least distance that leaves
:data:`OBSTACLE_CLEARANCE_M` (scaled) between it and the true body at the home pose: beside the
upright arm on its hand's side, in front of the A1's trunk by its right front foot (its end
effector). The wx200's cube stays where the paper put it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import SelfModelError
from ..robots.robot import Robot
from .geometry import Box, box_surface_points, check_center, check_radius, home_pose, sphere_surface_points
from .scoring import GroundTruth

#: Radius of the target spheres, metres (the paper's 4 cm diameter).
SPHERE_RADIUS_M = 0.02

#: Height of the WidowX 200's scene bounds (the reference for scaling the obstacle), metres.
WX200_HEIGHT_M = 0.84

#: Least distance between the obstacle and the true body at the home pose, metres (scaled
#: like the obstacle; the wx200's cube, as the paper placed it, clears it by 6.7 cm).
OBSTACLE_CLEARANCE_M = 0.04


@dataclass(frozen=True)
class SphereTask:
    """One target sphere."""

    index: int
    center_m: tuple[float, float, float]
    radius_m: float
    q_src_rad: tuple[float, ...] = field(default=(), repr=False)
    """A configuration that solves the task (ground truth; the solvers never see it)."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["center_m"] = list(self.center_m)
        d["q_src_rad"] = list(self.q_src_rad)
        return d


def paper_obstacle(robot: Robot) -> Box:
    """The paper's obstacle (see the module docstring), scaled for robots other than wx200 and
    slid off the body where it would overlap the robot at the home pose (measured in the
    robot's PyBullet client, which the trial boxes leave as it was)."""
    lo, hi = robot.scene_bounds()
    s = 1.0 if robot.name == "wx200" else float(hi[2] - lo[2]) / WX200_HEIGHT_M
    edge, bottom = 0.20 * s, 0.40 * s
    size = (edge, edge, edge)
    z = bottom + edge / 2
    q_home = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    clear = OBSTACLE_CLEARANCE_M * s
    toward = (robot.ee_position(q_home) - np.asarray(robot.spec.base_position_m, float))[:2]
    toward = toward / np.linalg.norm(toward) if np.linalg.norm(toward) > 0.01 else np.array([1.0, 0.0])
    gt = GroundTruth(robot)  # its box distances only (no oracle is built)
    for d in np.arange(0.0, float(np.max(hi[:2] - lo[:2])), 0.01):
        c = np.array([toward[0] * d, toward[1] * d, z])
        box = Box(center_m=tuple(round(float(x), 3) + 0.0 for x in c), size_m=size)  # mm; no -0.0
        if np.any(box.lower[:2] < lo[:2] - 1e-9) or np.any(box.upper[:2] > hi[:2] + 1e-9):
            break
        if gt.box_distance(q_home, box)[0] >= clear:
            return box
    raise SelfModelError(f"the paper's obstacle ({edge * 100:.0f} cm cube, {bottom * 100:.0f} cm above the floor) "
                         f"finds no place within the scene bounds of {robot.name} clear of its home pose: give an obstacle")


def _sphere_inside(center: np.ndarray, r: float, lo: np.ndarray, hi: np.ndarray) -> bool:
    lo = np.maximum(lo, [-np.inf, -np.inf, 0.0])
    return bool(np.all(center - r >= lo) and np.all(center + r <= hi))


def _box_sphere_distance(box: Box, center: np.ndarray, r: float) -> float:
    d = np.maximum(np.maximum(box.lower - center, center - box.upper), 0.0)
    return float(np.linalg.norm(d)) - r


def make_tasks(
    robot: Robot,
    n: int,
    seed: int = 0,
    kind: str = "any",
    radius_m: float = SPHERE_RADIUS_M,
    obstacle: Box | None = None,
    clearance_m: float = 0.04,
    max_draws: int | None = None,
    ground_truth: GroundTruth | None = None,
) -> list[SphereTask]:
    """``n`` seeded sphere tasks for ``kind`` 'any' (touch with any part), 'ee' (touch with the
    end effector) or 'avoid' (touch with the end effector, ``obstacle`` in the way: default the
    paper's). The same (robot, n, seed, kind) always gives the same tasks. ``ground_truth``:
    the robot's :class:`~selfmodel.tasks.scoring.GroundTruth`, when already built."""
    if kind not in ("any", "ee", "avoid"):
        raise SelfModelError(f"unknown task kind {kind!r}; kinds: any, ee, avoid")
    if n < 1:
        raise SelfModelError(f"the number of tasks must be >= 1; got {n}")
    r = check_radius(radius_m)
    gt = ground_truth if ground_truth is not None else GroundTruth(robot)
    if kind == "avoid" and obstacle is None:
        obstacle = paper_obstacle(robot)
    lo, hi = robot.scene_bounds()
    q_home = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    moving = [l for l in range(robot.num_links) if l not in robot.static_links]
    rng = np.random.default_rng([seed, {"any": 0, "ee": 1, "avoid": 2}[kind]])
    tasks: list[SphereTask] = []
    draws = 0
    limit = max_draws if max_draws is not None else 200 * n
    while len(tasks) < n:
        draws += 1
        if draws > limit:
            raise SelfModelError(f"could not draw {n} {kind} tasks for {robot.name} in {limit} draws")
        q = robot.sample_valid(1, rng, bounds=(lo, hi))[0]
        if kind == "any":
            mesh = robot.posed_mesh(q, links=moving)
            areas = mesh.area_faces
            f = rng.choice(len(areas), p=areas / areas.sum())
            u, v = rng.uniform(size=2)
            if u + v > 1:
                u, v = 1 - u, 1 - v
            tri = mesh.triangles[f]
            p = tri[0] + u * (tri[1] - tri[0]) + v * (tri[2] - tri[0])
            c = p + r * mesh.face_normals[f]
        else:
            e = robot.ee_position(q)
            c = e + r * gt.outward_normal(q, e)
        if not _sphere_inside(c, r, lo, hi):
            continue
        d_src = gt.sphere_distance(q, c, r)[0]
        if kind == "any" and abs(d_src) > 1e-3:
            continue  # the normal of a concave spot: the sphere hits another part
        if gt.sphere_distance(q_home, c, r)[0] <= 0.0:
            continue  # touches the robot at the home pose
        if obstacle is not None:
            if _box_sphere_distance(obstacle, c, r) < 0.02:
                continue
            if gt.box_distance(q, obstacle)[0] < clearance_m:
                continue
        tasks.append(SphereTask(index=len(tasks), center_m=tuple(map(float, c)), radius_m=r,
                                q_src_rad=tuple(map(float, q))))
    return tasks


__all__ = ["OBSTACLE_CLEARANCE_M", "SPHERE_RADIUS_M", "WX200_HEIGHT_M", "Box", "SphereTask", "box_surface_points", "check_center", "check_radius",
           "home_pose", "make_tasks", "paper_obstacle", "sphere_surface_points"]
