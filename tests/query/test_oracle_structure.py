"""The TRUE kinematic tree of a robot's active joints, from its URDF (OracleSelfModel.structure)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pytest

from selfmodel.query import OracleSelfModel
from selfmodel.query.oracle import urdf_structure
from selfmodel.robots import builtin_spec, load_robot


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _urdf_parent_names(robot) -> dict[str, str | None]:
    """Nearest active ancestor of every active joint, read from the URDF file with ElementTree
    (not through PyBullet)."""
    root = ET.parse(robot.spec.urdf_path).getroot()
    joint_of_child = {j.find("child").get("link"): (j.get("name"), j.find("parent").get("link")) for j in root.findall("joint")}
    out = {}
    for name in robot.joint_names:
        link = next(parent for jn, parent in joint_of_child.values() if jn == name)
        found = None
        while link in joint_of_child:
            jn, up = joint_of_child[link]
            if jn in robot.joint_names:
                found = jn
                break
            link = up
        out[name] = found
    return out


def _check_against_pybullet(robot, st, delta: float = 0.3) -> None:
    """Every joint moved alone by ``delta`` moves its child link as a turn about (axis, point)
    or a slide along axis, by PyBullet's own forward kinematics; parents match the URDF file."""
    assert st.dof == robot.dof and [s.name for s in st.joints] == list(robot.joint_names)
    T0 = robot.link_transforms(np.zeros(robot.dof))
    names = list(robot.joint_names)
    parents = _urdf_parent_names(robot)
    import pybullet as pb

    child = {pb.getJointInfo(robot.body_id, j, physicsClientId=robot.client_id)[1].decode(): j + 1
             for j in range(pb.getNumJoints(robot.body_id, physicsClientId=robot.client_id))}
    for j, s in enumerate(st.joints):
        assert s.kind == robot.joint_types[j]
        assert (None if s.parent == -1 else names[s.parent]) == parents[s.name]
        assert s.observed and (s.lower, s.upper) == (robot.q_lower_rad[j], robot.q_upper_rad[j])
        a, p = np.asarray(s.axis), np.asarray(s.point_m)
        assert np.linalg.norm(a) == pytest.approx(1.0)
        q = np.zeros(robot.dof)
        d = 0.01 if s.kind == "prismatic" else delta
        q[j] = d
        k = child[s.name]
        T = robot.link_transforms(q)[k]
        M = np.eye(4)
        if s.kind == "revolute":
            M[:3, :3] = _rotation(a, d)
            M[:3, 3] = p - M[:3, :3] @ p
        else:
            M[:3, 3] = a * d
        np.testing.assert_allclose(T, M @ T0[k], atol=1e-6)


def test_wx200_chain_through_the_oracle(wx200):
    st = OracleSelfModel(wx200).structure()
    assert [s.parent for s in st.joints] == [-1, 0, 1, 2]
    assert {s.kind for s in st.joints} == {"revolute"}
    np.testing.assert_allclose(st.joints[0].axis, (0, 0, 1), atol=1e-9)
    _check_against_pybullet(wx200, st)


def test_joint_vector_in_another_order():
    spec = replace(builtin_spec("wx200"), name="wx200_reversed", builtin=False,
                   active_joints=("wrist_angle", "elbow", "shoulder", "waist"))
    robot = load_robot(spec)
    try:
        st = urdf_structure(robot)
        assert [s.parent for s in st.joints] == [1, 2, 3, -1]
        _check_against_pybullet(robot, st)
    finally:
        robot.close()


def test_panda_hand_fingers_ride_on_joint7():
    robot = load_robot("panda_hand")
    try:
        st = urdf_structure(robot)
        by = {s.name: s for s in st.joints}
        for f in ("panda_finger_joint1", "panda_finger_joint2"):
            assert by[f].kind == "prismatic"
            assert st.joints[by[f].parent].name == "panda_joint7"
            assert (by[f].lower, by[f].upper) == pytest.approx((0.0, 0.04))
        assert np.dot(by["panda_finger_joint1"].axis, by["panda_finger_joint2"].axis) == pytest.approx(-1.0)
        assert [s.parent for s in st.joints[:7]] == [-1, 0, 1, 2, 3, 4, 5]
        _check_against_pybullet(robot, st)
    finally:
        robot.close()


def test_a1_four_legs_from_the_base():
    robot = load_robot("a1")
    try:
        st = urdf_structure(robot)
        names = [s.name for s in st.joints]
        roots = [s.name for s in st.joints if s.parent == -1]
        assert sorted(roots) == sorted(n for n in names if n.endswith("_hip_joint")) and len(roots) == 4
        for s in st.joints:
            leg = s.name.split("_")[0]
            if s.name.endswith("_upper_joint"):
                assert names[s.parent] == f"{leg}_hip_joint"
            elif s.name.endswith("_lower_joint"):
                assert names[s.parent] == f"{leg}_upper_joint"
        assert sorted(st.children(-1)) == sorted(names.index(n) for n in roots)
        _check_against_pybullet(robot, st)
    finally:
        robot.close()
