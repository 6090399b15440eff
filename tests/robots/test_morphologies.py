"""The built-in robots beyond serial revolute arms (panda_hand: prismatic fingers; a1: four legs
branching from a trunk held in the air), and URDF joints a self-model cannot learn."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from selfmodel.cli import main
from selfmodel.errors import SelfModelError
from selfmodel.robots import RobotSpec, load_robot, spec_from_record
from selfmodel.robots.kinematics import TorchKinematics
from selfmodel.robots.registry import A1_BASE_POSITION_M, A1_LEGS

FINGERS = ("panda_finger_joint1", "panda_finger_joint2")


@pytest.fixture(scope="module")
def panda_hand():
    r = load_robot("panda_hand")
    yield r
    r.close()


@pytest.fixture(scope="module")
def a1():
    r = load_robot("a1")
    yield r
    r.close()


def _home(r):
    return np.clip(np.zeros(r.dof), r.q_lower_rad, r.q_upper_rad)


# ----- joints ------------------------------------------------------------------------------
def test_panda_hand_has_7_revolute_and_2_prismatic_fingers(panda_hand):
    r = panda_hand
    assert r.dof == 9
    assert r.joint_names == (*(f"panda_joint{i}" for i in range(1, 8)), *FINGERS)
    assert r.joint_types == ("revolute",) * 7 + ("prismatic",) * 2
    assert r.spec.ee_link == "panda_grasptarget" and r.spec.fixed_joint_values == ()
    # finger limits in metres, as in the URDF
    np.testing.assert_allclose(r.q_lower_rad[7:], [0.0, 0.0])
    np.testing.assert_allclose(r.q_upper_rad[7:], [0.04, 0.04])
    # a finger value is a slide in metres along the finger's axis (hand y, opposite ways)
    hand, left, right = (r.link_names.index(n) for n in ("panda_hand", "panda_leftfinger", "panda_rightfinger"))
    q0, q1 = _home(r), _home(r)
    q1[7:] = [0.03, 0.01]
    T0, T1 = r.link_transforms(q0), r.link_transforms(q1)
    y_hand = T0[hand, :3, 1]
    np.testing.assert_allclose(T1[left, :3, 3] - T0[left, :3, 3], 0.03 * y_hand, atol=1e-6)
    np.testing.assert_allclose(T1[right, :3, 3] - T0[right, :3, 3], -0.01 * y_hand, atol=1e-6)
    np.testing.assert_allclose(T1[hand], T0[hand], atol=1e-9)


def test_a1_has_12_revolute_leg_joints_in_the_urdf_order(a1):
    root = ET.parse(a1.spec.urdf_path).getroot()
    urdf_revolute = [j.get("name") for j in root.iter("joint") if j.get("type") == "revolute"]
    assert len(urdf_revolute) == 12
    assert a1.joint_names == tuple(urdf_revolute)
    assert a1.joint_types == ("revolute",) * 12
    assert [n.split("_")[0] for n in a1.joint_names] == [leg for leg in A1_LEGS for _ in range(3)]
    # the trunk is fixed where the spec says, and all four legs branch from it
    np.testing.assert_allclose(a1.link_transforms(_home(a1))[0, :3, 3], A1_BASE_POSITION_M, atol=1e-9)
    for leg in A1_LEGS:
        assert a1._parent[a1.link_names.index(f"{leg}_hip")] == 0
    assert a1.static_links == (0, 1)  # the trunk and its IMU link


def test_a1_no_foot_reaches_the_floor_in_any_configuration(a1):
    """A bound over every configuration within the limits: each point of a leg lies within the
    sum of the offsets between the joint frames plus the link's radius of its hip joint
    (triangle inequality down the chain), and the hips are level with the trunk."""
    r = a1
    T = r.link_transforms(_home(r))
    name = r.link_names
    radius = {k: np.linalg.norm(v[2], axis=1).max() for k, v in r._link_meshes.items()}
    for leg in A1_LEGS:
        hip = name.index(f"{leg}_hip")
        assert T[hip, 2, 3] == pytest.approx(A1_BASE_POSITION_M[2], abs=1e-6)
        reach = 0.0
        for k in range(len(name)):
            if k not in radius:
                continue
            chain, a = [], k  # from link k up to the hip
            while a not in (hip, 0):
                chain.append(a)
                a = r._parent[a]
            if a != hip:
                continue
            path = [hip, *chain[::-1]]
            offsets = sum(np.linalg.norm(T[c, :3, 3] - T[p, :3, 3]) for p, c in zip(path, path[1:]))
            reach = max(reach, offsets + radius[k])
        assert A1_BASE_POSITION_M[2] - reach > 0.03, (leg, reach)
    # and the static trunk is above the floor
    for k in r.static_links:
        if k in r._link_meshes:
            assert (T[k, :3, :3] @ r._link_meshes[k][2].T)[2].min() + T[k, 2, 3] > 0.3
    # the scene bounds derived from reach hold the body and stay above the floor
    lo, hi = r.scene_bounds()
    assert lo[2] > 0.05 and hi[2] > A1_BASE_POSITION_M[2] + 0.3 and hi[0] - lo[0] > 1.0


# ----- kinematics ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["panda_hand", "a1"])
def test_torch_kinematics_matches_pybullet(name, request):
    r = request.getfixturevalue(name)
    q = np.random.default_rng(11).uniform(r.q_lower_rad, r.q_upper_rad, (16, r.dof))
    K = TorchKinematics(r)
    T = K.link_transforms(torch.as_tensor(q)).numpy()
    assert np.abs(T - r.link_transforms(q)).max() < 1e-5
    assert np.abs(K.ee_position(torch.as_tensor(q)).numpy() - r.ee_position(q)).max() < 1e-6


# ----- oracle -------------------------------------------------------------------------------
def test_a1_oracle_inside_a_foot_and_away_from_the_body(a1, tmp_path):
    from selfmodel.query.oracle import OracleSelfModel

    o = OracleSelfModel(a1, mesh_grid_m=0.01, cache_dir=tmp_path)
    q = a1.sample_valid(2, np.random.default_rng(4))
    for qi in q:
        T = a1.link_transforms(qi)
        toes = np.stack([T[a1.link_names.index(f"{leg}_toe"), :3, 3] for leg in A1_LEGS])
        assert np.all(o.sdf(toes, qi) <= -0.009)  # the toe spheres' centres (radius 1 cm)
        lo, hi = a1.scene_bounds()
        far = np.array([[lo[0] - 0.2, 0.0, 0.55], [0.0, hi[1] + 0.2, 0.55], [0.0, 0.0, hi[2] + 0.2]])
        assert np.all(o.sdf(far, qi) > 0.15)


def _winding_number(v: np.ndarray, f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Generalized winding number of points p (M, 3) w.r.t. a triangle mesh: ~1 inside, ~0 outside."""
    tri = v[f]
    a, b, c = (tri[None, :, k] - p[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("mij,mij->mi", a, np.cross(b, c))
    dot = lambda x, y: np.einsum("mij,mij->mi", x, y)  # noqa: E731
    den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
    return np.arctan2(det, den).sum(1) / (2 * np.pi)


def test_panda_hand_oracle_follows_the_fingers(panda_hand, tmp_path):
    from selfmodel.query.oracle import OracleSelfModel

    r = panda_hand
    o = OracleSelfModel(r, mesh_grid_m=0.005, cache_dir=tmp_path)
    left = r.link_names.index("panda_leftfinger")
    v, f, _ = r._link_meshes[left]
    # points well inside the left finger's mesh (its outer half, clear of the hand), finger frame
    g = np.stack(np.meshgrid(*(np.linspace(lo, hi, 9) for lo, hi in zip(v.min(0), v.max(0))), indexing="ij"), -1)
    g = g.reshape(-1, 3)
    g = g[g[:, 2] > 0.025]
    depth = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), g)[1]
    inside = g[(_winding_number(v, f, g) > 0.9) & (depth > 0.003)]
    assert len(inside) >= 5
    closed = _home(r)
    opened = closed.copy()
    opened[7:] = 0.04
    T = r.link_transforms(closed)
    p = inside @ T[left, :3, :3].T + T[left, :3, 3]  # world points, fixed while the fingers move
    assert np.all(o.sdf(p, closed) < 0)  # inside the closed finger
    assert np.all(o.sdf(p, opened) > 0.003)  # in the gap once both fingers slid 4 cm apart
    assert o.sdf(np.array([[2.0, 2.0, 2.0]]), closed)[0] > 1.0


# ----- collection ---------------------------------------------------------------------------
def test_a1_collect_sees_every_leg(a1, tmp_path, capsys):
    """Two poses through the collect job with the rig it picks for the A1 (fitted to the derived
    bounds; smaller images for speed): every leg is seen, every point lies on the body."""
    from selfmodel.data import Dataset
    from selfmodel.data.collect_job import collect_dataset, rig_for

    rig = rig_for(a1, points_per_pose=4096)
    rig = replace(rig, cameras=tuple(replace(c, width=320, height=240) for c in rig.cameras))
    ds = collect_dataset(tmp_path / "a1", a1, 2, rig=rig, progress=False)
    ds = Dataset(ds.path)
    assert ds.robot_spec.base_position_m == A1_BASE_POSITION_M
    rng = np.random.default_rng(0)
    for i in range(2):
        pose = ds[i]
        groups = {leg: [k for k, n in enumerate(a1.link_names) if n.startswith(leg)] for leg in A1_LEGS}
        groups["trunk"] = list(a1.static_links)
        d = []
        for links in groups.values():
            m = a1.posed_mesh(pose.joints_rad, links=links)
            s, _ = trimesh.sample.sample_surface(m, 100_000, seed=int(rng.integers(1 << 31)))
            d.append(cKDTree(s).query(pose.points_m)[0])
        d = np.stack(d, 1)
        assert np.quantile(d.min(1), 0.99) < 0.003  # the points lie on the body
        counts = np.bincount(d.argmin(1), minlength=len(groups))
        for leg, c in zip(groups, counts):
            assert c > 0.05 * len(pose.points_m), (i, leg, counts)
    assert main(["info", "--data", str(ds.path)]) == 0
    assert "a1 (12 DoF" in capsys.readouterr().out


# ----- records and the CLI ------------------------------------------------------------------
def test_base_position_is_recorded_and_old_records_load(a1):
    d = a1.spec.to_dict()
    assert d["base_position_m"] == list(A1_BASE_POSITION_M)
    assert spec_from_record(d) == a1.spec
    old = dict(d)
    del old["base_position_m"]  # a record written before the field existed
    assert RobotSpec.from_dict(old).base_position_m == (0.0, 0.0, 0.0)
    # a robot at the origin writes the record it wrote before the field existed (resume compares them)
    assert "base_position_m" not in RobotSpec(name="x", urdf_path="x.urdf", active_joints=("j",), ee_link="l").to_dict()
    with pytest.raises(SelfModelError, match="base position"):
        load_robot(replace(a1.spec, base_position_m=(0.0, float("nan"), 0.5)))


def test_robots_lists_the_new_robots_with_units(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "panda_hand 9 DoF" in out and "a1         12 DoF" in out
    assert "panda_finger_joint2 [+0.0000, +0.0400] m" in out
    assert "RL_lower_joint" in out
    assert main(["robots", "show", "a1"]) == 0
    out = capsys.readouterr().out
    assert "fixed at [0.0, 0.0, 0.55]" in out and "FR_toe" in out


# ----- bad input: joints a self-model cannot learn ------------------------------------------
def _one_joint_urdf(tmp_path, jtype: str, limit: str = "") -> str:
    p = tmp_path / f"{jtype}_{len(limit)}.urdf"
    p.write_text(
        f"""<robot name="{jtype}_arm">
  <link name="base"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <joint name="j" type="{jtype}"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>{limit}</joint>
  <link name="arm"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial><visual><origin xyz="0.1 0 0"/><geometry><box size="0.2 0.05 0.05"/></geometry></visual></link>
</robot>"""
    )
    return str(p)


@pytest.mark.parametrize(
    "jtype, why",
    [
        ("planar", "a planar joint slides in a plane"),
        ("floating", "6 degrees of freedom, not one joint value (PyBullet loads it as fixed)"),
        ("spherical", "a spherical (ball) joint"),
        ("fixed", "a fixed joint does not move"),
    ],
)
def test_an_active_joint_that_cannot_be_learned_is_refused(tmp_path, capsys, jtype, why):
    path = _one_joint_urdf(tmp_path, jtype)
    with pytest.raises(SelfModelError) as e:
        load_robot(path, joints=["j"], ee_link="arm")
    msg = str(e.value)
    assert msg.startswith("joint 'j' of ") and "cannot be active" in msg and why in msg, msg
    assert "revolute, continuous (taken as one turn, -pi..pi) and prismatic" in msg
    # the CLI: one line, no traceback
    rc = main(["robots", "show", path, "--joints", "j", "--ee-link", "arm"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1 and err.startswith("selfmodel: error: joint 'j'"), err


def test_continuous_is_one_turn_and_prismatic_needs_limits(tmp_path):
    r = load_robot(_one_joint_urdf(tmp_path, "continuous"), joints=["j"], ee_link="arm")
    assert r.joint_types == ("revolute",)
    np.testing.assert_allclose([r.q_lower_rad[0], r.q_upper_rad[0]], [-np.pi, np.pi])
    r.close()
    limited = _one_joint_urdf(tmp_path, "prismatic", '<limit lower="-0.05" upper="0.1" effort="1" velocity="1"/>')
    ok = load_robot(limited, joints=["j"], ee_link="arm")
    assert ok.joint_types == ("prismatic",) and ok.q_upper_rad[0] == pytest.approx(0.1)
    ok.close()
    # a <limit> without lower and upper: PyBullet loads it with no range
    no_range = _one_joint_urdf(tmp_path, "prismatic", '<limit effort="1" velocity="1"/>')
    with pytest.raises(SelfModelError, match="prismatic joint 'j' .* has no usable limits"):
        load_robot(no_range, joints=["j"], ee_link="arm")
    # no <limit> at all: PyBullet refuses the file; the message says why
    for jtype in ("prismatic", "revolute"):
        with pytest.raises(SelfModelError, match=f"joint 'j' .* is {jtype} but has no <limit>"):
            load_robot(_one_joint_urdf(tmp_path, jtype), joints=["j"], ee_link="arm")
