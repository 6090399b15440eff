"""The batched collision checker and the OMPL adapter on a 2-DoF toy with an analytic obstacle,
and the avoid pipeline on the wx200 oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.query.base import SelfModel
from selfmodel.tasks.planning import CollisionChecker, avoid, plan
from selfmodel.tasks.problems import Box, box_surface_points, make_tasks, paper_obstacle
from selfmodel.tasks.scoring import densify

R_BALL = 0.05
LIMITS = (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))


class BallRobot(SelfModel):
    """A 2-DoF toy: a ball of radius 5 cm at (q0, q1, 0.5); exact SDF."""

    compute_dtype = torch.float64

    def __init__(self):
        super().__init__()
        self.calls = 0

    dof = 2
    joint_names = ("x", "y")
    bounds_m = (np.array([-1.5, -1.5, 0.0]), np.array([1.5, 1.5, 1.0]))
    joint_limits_rad = LIMITS

    def _sdf(self, p, q):
        self.calls += 1
        c = torch.cat([q, torch.full_like(q[:, :1], 0.5)], 1)
        return (p - c[:, None]).norm(dim=-1) - R_BALL

    def _kinematic_features(self, q):
        return q


WALL = Box(center_m=(0.0, -0.25, 0.5), size_m=(0.2, 1.5, 0.3))  # y from -1 to 0.5: go around its end


def box_distance(box: Box, centres: np.ndarray) -> np.ndarray:
    d = np.maximum(np.maximum(box.lower - centres, centres - box.upper), 0.0)
    return np.linalg.norm(d, axis=-1) - R_BALL


@pytest.fixture()
def checker():
    return CollisionChecker(BallRobot(), box_surface_points(WALL, 0.02, 0.05), rule="min", margin_m=0.02, limits=LIMITS,
                            resolution_rad=0.005)


@pytest.mark.parametrize("planner", ["rrtconnect", "rrtstar"])
def test_plans_around_the_wall(checker, planner):
    res = plan(checker, [-0.6, 0.0], [0.6, 0.0], planner=planner, time_limit_s=5.0, seed=1)
    assert res.status == "exact", res
    path = res.path_rad
    assert np.allclose(path[0], [-0.6, 0.0]) and np.allclose(path[-1], [0.6, 0.0])
    dense = densify(path, 0.001)
    centres = np.c_[dense, np.full(len(dense), 0.5)]
    assert box_distance(WALL, centres).min() > 0.0  # the analytic truth: never touches the wall
    assert dense[:, 1].max() > 0.5  # it went around the end of the wall
    assert res.model_calls > 0 and res.states_checked >= res.model_calls


def test_batched_checks_equal_one_by_one(checker):
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (300, 2))
    batch = checker.in_collision(q)
    single = np.array([checker.in_collision(x)[0] for x in q])
    assert batch.any() and not batch.all()
    assert np.array_equal(batch, single)
    # the centre prefilter never changes a verdict
    exact = CollisionChecker(BallRobot(), box_surface_points(WALL, 0.02, 0.05), margin_m=0.02, limits=LIMITS, prefilter=False)
    assert np.array_equal(exact.in_collision(q), batch)
    # and the verdicts match the analytic distance up to the sampling of the faces (<= s / sqrt(2))
    truth = box_distance(WALL, np.c_[q, np.full(len(q), 0.5)])
    assert np.all(batch[truth <= 0.02]) and not np.any(batch[truth > 0.02 + 0.0142])
    edges = [(rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)) for _ in range(20)]
    model = checker.model
    before = model.calls
    many = checker.motions_valid(edges)
    states = sum(len(checker.edge_states(a, b)) for a, b in edges)
    # all edges in one batch: a centre pass and a full pass, each in chunks of 256 states
    assert model.calls - before <= 2 * int(np.ceil(states / checker.max_states_per_call))
    assert np.array_equal(many, [checker.motion_valid(a, b) for a, b in edges])


def test_sum_rule_and_attach_to_own_ompl_setup():
    from ompl import base as ob
    from ompl import geometric as og

    pts = box_surface_points(WALL, 0.05, 0.05)
    ch = CollisionChecker(BallRobot(), pts, rule="sum", limits=LIMITS, calibration_samples=400)
    assert ch.tau is not None and ch.tau > 0
    inside = np.array([[0.0, -0.25]])
    assert ch.in_collision(inside)[0] and not ch.in_collision([[-0.9, 0.9]])[0]
    # plug-and-play: the user's own OMPL space, our checker
    space = ob.RealVectorStateSpace(2)
    b = ob.RealVectorBounds(2)
    b.setLow(-1.0)
    b.setHigh(1.0)
    space.setBounds(b)
    si = ob.SpaceInformation(space)
    CollisionChecker(BallRobot(), pts, margin_m=0.05, limits=LIMITS).attach(si)
    si.setup()
    s = si.allocState()
    s[0], s[1] = 0.0, -0.25
    assert not si.isValid(s)
    s[0], s[1] = -0.6, 0.0
    assert si.isValid(s)
    ss = og.SimpleSetup(si)
    g = si.allocState()
    g[0], g[1] = 0.6, 0.0
    ss.setStartAndGoalStates(s, g)
    ss.setPlanner(og.RRTConnect(si))
    assert ss.solve(5.0) and ss.haveExactSolutionPath()


def test_timeout_and_bad_start(checker):
    full = Box(center_m=(0.0, 0.0, 0.5), size_m=(0.2, 3.0, 0.3))  # cuts the whole joint box in two
    ch = CollisionChecker(BallRobot(), box_surface_points(full, 0.02, 0.05), margin_m=0.02, limits=LIMITS)
    res = plan(ch, [-0.6, 0.0], [0.6, 0.0], time_limit_s=0.3)
    assert res.status == "timeout" and res.path_rad is None
    with pytest.raises(SelfModelError, match="start"):
        plan(checker, [0.0, -0.25], [0.6, 0.0])
    assert plan(checker, [-0.6, 0.0], [0.0, -0.25]).status == "invalid_goal"
    with pytest.raises(SelfModelError):
        CollisionChecker(BallRobot(), [[np.nan, 0, 0]], limits=LIMITS)
    with pytest.raises(SelfModelError):
        CollisionChecker(BallRobot(), box_surface_points(WALL, 0.02, 0.05), rule="max", limits=LIMITS)


def test_avoid_on_wx200_oracle(wx200):
    from selfmodel.query.oracle import DifferentiableOracle
    from selfmodel.tasks.scoring import GroundTruth

    torch.set_num_threads(1)
    o = DifferentiableOracle(wx200)
    gt = GroundTruth(wx200)
    box = paper_obstacle(wx200)
    ch = CollisionChecker(o, box_surface_points(box, 0.02), margin_m=0.02)
    for t in make_tasks(wx200, 2, seed=3, kind="avoid"):
        res = avoid(o, t.center_m, t.radius_m, ch, ee=o.ee_position, time_limit_s=5.0)
        assert res.status == "proposed"
        assert gt.execute(res.path_rad, box)["collision_free"]
        assert gt.ee_sphere_distance(res.path_rad[-1], t.center_m, t.radius_m)[0] < 0.003
    # an obstacle on the base: one clear error
    on_base = CollisionChecker(o, box_surface_points(Box((0.0, 0.0, 0.05), (0.2, 0.2, 0.2)), 0.02))
    with pytest.raises(SelfModelError, match="obstacle overlaps"):
        avoid(o, (0.3, 0.0, 0.3), 0.02, on_base, ee=o.ee_position)


def test_a_start_within_the_margin_is_left_under_a_reduced_margin(checker):
    from selfmodel.tasks.planning import escape_start

    # the ball 1 cm from the wall's face (x = -0.1): inside the 2 cm margin, not touching
    q0 = np.array([-0.1 - R_BALL - 0.01, 0.0])
    assert not checker.valid(q0)[0]
    q1, margin = escape_start(checker, q0, seed=0)
    assert checker.valid(q1)[0]  # the escape state has the full margin
    assert 0 < margin < 0.02
    dense = densify(np.stack([q0, q1]), 0.001)
    clearance = box_distance(WALL, np.c_[dense, np.full(len(dense), 0.5)])
    assert clearance.min() > 0.5 * 0.01 - 0.015  # never nearer than half the start's clearance (less the face sampling)
    # touching the wall at the start cannot be escaped
    with pytest.raises(SelfModelError, match="overlaps the robot at the start pose"):
        escape_start(checker, np.array([-0.1 - R_BALL + 0.01, 0.0]))


def test_the_sum_rule_start_escape_uses_the_start_clearance():
    from selfmodel.tasks.planning import escape_start

    pts = box_surface_points(WALL, 0.02, 0.05)
    q0 = np.array([-0.1 - R_BALL - 0.01, 0.0])
    probe = CollisionChecker(BallRobot(), pts, rule="sum", tau=0.0, limits=LIMITS)
    tau = float(probe._sdf_stats(q0[None])[1][0]) + 0.5  # the start's sum is just under tau: in collision
    chk = CollisionChecker(BallRobot(), pts, rule="sum", tau=tau, limits=LIMITS, resolution_rad=0.005)
    assert not chk.valid(q0)[0]
    q1, margin = escape_start(chk, q0, seed=0)
    assert chk.valid(q1)[0] and 0 < margin < 0.01
