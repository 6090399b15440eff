import math

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.robots import BUILTIN_NAMES, load_robot, validate_urdf
from selfmodel.robots.registry import ASSETS


def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _T(xyz=(0, 0, 0), R=np.eye(3)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, xyz
    return T


def wx200_fk_by_hand(q):
    """Forward kinematics of the WidowX 200 from the published joint table (figures.md),
    written independently of PyBullet."""
    waist, shoulder, elbow, wrist = q
    T1 = _T((0, 0, 0.0716)) @ _T(R=_rot((0, 0, 1), waist))
    T2 = T1 @ _T((0, 0, 0.03865)) @ _T(R=_rot((0, 1, 0), shoulder))
    T3 = T2 @ _T((0.05, 0, 0.2), _rot((1, 0, 0), math.pi)) @ _T(R=_rot((0, 1, 0), elbow))
    T4 = T3 @ _T((0.2, 0, 0)) @ _T(R=_rot((0, 1, 0), wrist))
    T5 = T4 @ _T((0.065, 0, 0), _rot((1, 0, 0), -math.pi))
    ee = T5 @ _T((0.043, 0, 0))
    return [np.eye(4), T1, T2, T3, T4, T5, ee]


def test_builtins_have_their_dof():
    dofs = {"wx200": 4, "kuka_iiwa": 7, "panda": 7, "xarm6": 6, "panda_hand": 9, "a1": 12}
    for name in BUILTIN_NAMES:
        r = load_robot(name)
        assert r.dof == dofs[name]
        assert np.all(r.q_lower_rad < r.q_upper_rad)
        r.close()


def test_wx200_fk_matches_hand_written_kinematics(wx200):
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(wx200.q_lower_rad, wx200.q_upper_rad)
        T = wx200.link_transforms(q)
        for got, want in zip(T, wx200_fk_by_hand(q)):
            np.testing.assert_allclose(got, want, atol=1e-6)
        np.testing.assert_allclose(wx200.ee_position(q), wx200_fk_by_hand(q)[-1][:3, 3], atol=1e-6)


def test_home_ee_position(wx200):
    # 0.05 + 0.2 + 0.065 + 0.043 forward; 0.0716 + 0.03865 + 0.2 up
    np.testing.assert_allclose(wx200.ee_position(np.zeros(4)), [0.358, 0.0, 0.31025], atol=1e-6)


def test_batched_fk_equals_singles(wx200):
    q = np.random.default_rng(0).uniform(wx200.q_lower_rad, wx200.q_upper_rad, (4, 4))
    Tb = wx200.link_transforms(q)
    assert Tb.shape == (4, wx200.num_links, 4, 4)
    for i in range(4):
        np.testing.assert_allclose(Tb[i], wx200.link_transforms(q[i]))


def test_posed_mesh_follows_links(wx200):
    q = np.array([0.5, 0.3, -0.2, 0.4])
    m = wx200.posed_mesh(q)
    ee = wx200.ee_position(q)
    # the EE point lies on the palm's front face
    assert np.min(np.linalg.norm(m.vertices - ee, axis=1)) < 0.05
    assert m.bounds[0][2] >= -1e-9


def test_sampled_poses_are_valid(wx200):
    import pybullet as pb

    rng = np.random.default_rng(1)
    lo, hi = wx200.scene_bounds()
    qs = wx200.sample_valid(30, rng, (lo, hi))
    assert np.all(qs >= wx200.q_lower_rad) and np.all(qs <= wx200.q_upper_rad)
    pairs = wx200._pairs_to_check()
    for q in qs:
        m = wx200.posed_mesh(q)
        assert m.vertices[:, 2].min() >= -1e-6
        assert np.all(m.vertices >= lo - 1e-6) and np.all(m.vertices <= hi + 1e-6)
        wx200.set_joints(q)
        pb.performCollisionDetection(physicsClientId=wx200.client_id)
        for c in pb.getContactPoints(wx200.body_id, wx200.body_id, physicsClientId=wx200.client_id):
            pair = tuple(sorted((c[3] + 1, c[4] + 1)))
            if pair in pairs:
                assert c[8] > -1e-3


def test_a_self_colliding_pose_is_rejected(wx200):
    # shoulder folded fully forward and elbow folded back: the gripper reaches the base
    found = False
    rng = np.random.default_rng(5)
    for _ in range(400):
        q = rng.uniform(wx200.q_lower_rad, wx200.q_upper_rad)
        if wx200.in_self_collision(q):
            found = True
            assert not wx200.is_valid(q)
            break
    assert found


def test_scene_bounds_derived_from_reach():
    r = load_robot("kuka_iiwa")
    lo, hi = r.scene_bounds()
    assert lo[2] == 0.0 and hi[2] > 1.2  # the iiwa stands 1.3 m tall at home
    assert np.all(hi - lo > 1.0)
    r.close()


def test_custom_urdf_by_path(tmp_path):
    r = load_robot(str(ASSETS / "wx200.urdf"), joints=["waist", "elbow"], ee_link="gripper_link")
    assert r.dof == 2 and r.name == "wx200"
    r.close()


# ----- bad input ---------------------------------------------------------------------------
def test_missing_urdf(tmp_path):
    with pytest.raises(SelfModelError, match="not found"):
        load_robot(str(tmp_path / "nope.urdf"), joints=["a"], ee_link="b")


def test_malformed_urdf(tmp_path):
    p = tmp_path / "bad.urdf"
    p.write_text("<robot><link name='a'>")
    with pytest.raises(SelfModelError, match="malformed"):
        validate_urdf(p)


def test_urdf_with_missing_mesh(tmp_path):
    p = tmp_path / "m.urdf"
    p.write_text(
        "<robot name='m'><link name='a'><visual><geometry><mesh filename='meshes/gone.stl'/></geometry></visual></link></robot>"
    )
    with pytest.raises(SelfModelError, match="mesh that does not exist"):
        validate_urdf(p)


def test_unknown_robot_name():
    with pytest.raises(SelfModelError, match="unknown robot"):
        load_robot("r2d2")


def test_joint_not_in_urdf():
    with pytest.raises(SelfModelError, match="not in"):
        load_robot("wx200", joints=["waist", "knee"])


def test_wrong_number_of_joints_and_nan(wx200):
    with pytest.raises(SelfModelError, match="4 active joints"):
        wx200.link_transforms([0.0, 0.1])
    with pytest.raises(SelfModelError, match="NaN"):
        wx200.link_transforms([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(SelfModelError, match="NaN"):
        wx200.ee_position([0.0, np.inf, 0.0, 0.0])
