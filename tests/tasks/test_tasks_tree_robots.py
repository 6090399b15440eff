"""The planning tasks on the tree robots (panda_hand: 7 revolute + 2 prismatic finger joints,
limits of the fingers in metres; a1: 12 revolute joints in four legs, its end effector the right
front toe): tasks drawn in the true geometry, touch-any and touch-EE through the exact oracle,
the obstacle of the avoid task clear of the home pose, plans around a box that blocks the
straight path (collision-free in the true geometry, visual meshes included), the experiment
layer, and the EE head on a run whose model has the URDF's true tree."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.tasks import (CollisionChecker, EEPredictor, TouchOptions, box_surface_points, make_tasks,
                             paper_obstacle, plan, touch_any, touch_ee)
from selfmodel.tasks.geometry import Box, home_pose
from selfmodel.tasks.problems import OBSTACLE_CLEARANCE_M, WX200_HEIGHT_M
from selfmodel.tasks.scoring import GroundTruth
from tree_fixtures import grid_cache, one_thread, tree_robot, tree_root  # noqa: F401 (fixtures)

ROBOTS = ("panda_hand", "a1")


@pytest.fixture(params=ROBOTS)
def tree(request, grid_cache):  # noqa: F811
    robot, oracle = tree_robot(request.param, grid_cache)
    return robot, oracle, GroundTruth(robot, oracle)


def _within_limits(robot, q) -> bool:
    return bool(np.all(q >= robot.q_lower_rad - 1e-9) and np.all(q <= robot.q_upper_rad + 1e-9))


def test_touch_any_and_touch_ee_reach_the_sphere(tree):
    robot, oracle, gt = tree
    opt = TouchOptions(starts=16, iterations=80)
    t = make_tasks(robot, 1, seed=0, kind="any", ground_truth=gt)[0]
    res = touch_any(oracle, t.center_m, t.radius_m, options=opt)
    assert res.status == "touched" and res.q_rad.shape == (robot.dof,) and _within_limits(robot, res.q_rad)
    assert abs(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]) < 0.003
    t = make_tasks(robot, 1, seed=0, kind="ee", ground_truth=gt)[0]
    res = touch_ee(oracle, t.center_m, t.radius_m, ee=EEPredictor.exact(oracle), options=opt)
    assert res.status == "touched" and _within_limits(robot, res.q_rad)
    assert gt.ee_sphere_distance(res.q_rad, t.center_m, t.radius_m)[0] < 0.002


def test_the_end_effector_is_the_robots_ee_link(grid_cache):  # noqa: F811
    """The EE point is the spec's: the panda's grasp target (on joint 7's axis, between the
    fingers: the fingers do not move it), the A1's right front toe (only the right front leg
    moves it; the other legs' joints have no say in touch-EE but their parts still count for
    the body term)."""
    for name, movers in (("panda_hand", [f"panda_joint{i}" for i in range(1, 7)]),
                         ("a1", ["FR_hip_joint", "FR_upper_joint", "FR_lower_joint"])):
        robot, oracle = tree_robot(name, grid_cache)
        q = torch.tensor(robot.sample_valid(4, np.random.default_rng(0)), requires_grad=True)
        ee = EEPredictor.exact(oracle)(q)
        np.testing.assert_allclose(ee.detach().numpy(), robot.ee_position(q.detach().numpy()), atol=1e-6)
        (g,) = torch.autograd.grad(ee.sum(), q)
        moving = [robot.joint_names[j] for j in range(robot.dof) if float(g[:, j].abs().max()) > 1e-9]
        assert moving == movers, (name, moving)


def test_the_obstacle_is_clear_of_the_home_pose_and_the_wx200s_is_the_papers(grid_cache, wx200):  # noqa: F811
    assert paper_obstacle(wx200) == Box(center_m=(0.0, 0.0, 0.5), size_m=(0.2, 0.2, 0.2))
    for name in ROBOTS:
        robot, _ = tree_robot(name, grid_cache)
        box = paper_obstacle(robot)
        lo, hi = robot.scene_bounds()
        s = (hi[2] - lo[2]) / WX200_HEIGHT_M
        q0 = home_pose(robot.q_lower_rad, robot.q_upper_rad)
        assert GroundTruth(robot).box_distance(q0, box)[0] >= OBSTACLE_CLEARANCE_M * s - 1e-9
        assert np.all(box.lower >= lo - 1e-9) and np.all(box.upper <= hi + 1e-9)
        if name == "a1":  # in front of the trunk, on the side of the right front toe
            assert box.center_m[0] > 0.2 and box.center_m[1] < 0


def test_box_distance_counts_the_visual_meshes_of_the_a1(grid_cache):  # noqa: F811
    """The A1's visual trunk reaches beyond its collision box (its head, 15 cm ahead of it): a
    small cube on the visual surface there but clear of every collision shape is in collision."""
    robot, oracle = tree_robot("a1", grid_cache)
    q0 = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    v = np.asarray(robot.posed_mesh(q0, links=[0]).vertices)
    p = v[np.argmax(v[:, 0])]  # the trunk's foremost point
    box = Box(center_m=tuple(float(x) for x in p), size_m=(0.02, 0.02, 0.02))
    gt = GroundTruth(robot, oracle)
    pb_only = gt.collision_box_distance(q0, box)[0]
    assert pb_only > 0.02, "the collision shapes reach the visual mesh's foremost point"
    import pybullet as pb

    bodies = pb.getNumBodies(physicsClientId=robot.client_id)
    assert gt.box_distance(q0, box)[0] < 0
    assert not gt.execute(np.stack([q0, q0]), box)["collision_free"]
    assert pb.getNumBodies(physicsClientId=robot.client_id) == bodies, "the box stays out of the robot's client"


def _blocked_problem(robot, gt):
    """A start (home) and a goal whose straight joint path sweeps the end effector through a box
    that leaves both ends clear (the panda also opens its fingers on the way)."""
    q0 = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    q1 = q0.copy()
    if robot.name == "a1":
        q1[robot.joint_names.index("FR_upper_joint")] += 1.4  # the right front leg swings forward
    else:
        q1[0] += 1.2
        q1[1] += 0.5
        q1[7:] = 0.04
    mid = robot.ee_position((q0 + q1) / 2)
    box = Box(center_m=tuple(float(x) for x in mid), size_m=(0.05, 0.05, 0.05))
    assert min(gt.box_distance(np.stack([q0, q1]), box)) > 0.03
    assert not gt.execute(np.stack([q0, q1]), box)["collision_free"]
    return q0, q1, box


def test_a_plan_goes_around_a_box_in_the_way(tree):
    robot, oracle, gt = tree
    q0, q1, box = _blocked_problem(robot, gt)
    checker = CollisionChecker(oracle, box_surface_points(box, 0.01, 0.02), margin_m=0.015)
    assert not checker.motion_valid(q0, q1)
    res = plan(checker, q0, q1, time_limit_s=8.0, seed=0)
    assert res.status == "exact" and len(res.path_rad) > 2
    assert np.allclose(res.path_rad[0], q0) and np.allclose(res.path_rad[-1], q1)
    assert all(_within_limits(robot, q) for q in res.path_rad)  # the fingers' limits are metres
    ex = gt.execute(res.path_rad, box)
    assert ex["collision_free"], ex


def test_the_avoid_experiment_proposes_collision_free_paths(tree):
    from selfmodel.tasks.experiment import Subject, run_avoid

    robot, oracle, gt = tree
    subject = Subject(oracle, f"oracle ({robot.name})", EEPredictor.exact(oracle), robot=robot, ground_truth=gt)
    res = run_avoid(subject, n=1, seed=0, options=TouchOptions(starts=16, iterations=60), rules=("min",),
                    time_limit_s=3.0)
    r = res["rules"]["min"]
    assert res["obstacle"] == paper_obstacle(robot).to_dict()
    assert r["proposed"] == 1 and r["collision_free"] == 1, r["statuses"]
    assert r["ee_error"]["mean"] < 0.003


def test_the_ee_head_learns_the_ee_link_of_a_tree_run(tree, grid_cache, tree_root):  # noqa: F811
    """The EE head of a run whose model is the true tree: its features are every part's pose
    (12 numbers a part), its targets the robot's EE link (the dataset's ee_m), and the
    predictor it saves drives touch-EE through the learned model within the joint limits."""
    from selfmodel.data import Dataset
    from selfmodel.tasks.ee_head import EEHeadConfig, train_ee_head
    from selfmodel.tasks.experiment import load_subject
    from tree_fixtures import tree_run

    robot, _, _ = tree
    data, run = tree_run(robot.name, grid_cache, tree_root)
    ds = Dataset(data)
    np.testing.assert_allclose(ds.gather("ee_m", range(len(ds))), robot.ee_position(ds.joints_rad), atol=1e-6)
    rep = train_ee_head(run, cfg=EEHeadConfig(steps=400))
    assert rep["features"] == 12 * (robot.dof + 1)
    assert rep["errors"]["train"]["mean_m"] < 0.005
    subject = load_subject(run)
    assert subject.ee is not None and subject.model.joint_kinds == tuple(robot.joint_types)
    q = torch.tensor(ds.joints_rad[list(ds.split["train"])])
    pred = subject.ee(q).detach().numpy()
    assert np.linalg.norm(pred - robot.ee_position(q.numpy()), axis=1).mean() < 0.005
    # the scratch baseline: the same network from random joints, on the run's tree
    from selfmodel.query.oracle import urdf_structure
    from selfmodel.run import RunFolder
    from selfmodel.train.checkpoint import load_tensors

    train_ee_head(run, scratch=True, cfg=EEHeadConfig(steps=20))
    saved = load_tensors(RunFolder(run).ee_scratch)
    truth = urdf_structure(robot).joints
    assert saved["net.chain.parent"].tolist() == [j.parent for j in truth]
    assert saved["net.chain.prismatic"].tolist() == [j.kind == "prismatic" for j in truth]
    assert EEPredictor.from_run(run, scratch=True)(q[:2]).shape == (2, 3)
    c = robot.ee_position(ds.joints_rad[int(ds.split["train"][0])]) + [0.0, 0.0, 0.03]
    res = touch_ee(subject.model, c, 0.02, ee=subject.ee, options=TouchOptions(starts=8, iterations=40))
    assert res.q_rad.shape == (robot.dof,) and _within_limits(robot, res.q_rad) and np.isfinite(res.objective)
