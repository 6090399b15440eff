"""The SelfModel interface and the exact oracle behind it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from selfmodel.errors import SelfModelError
from selfmodel.query import OracleSelfModel, SelfModel
from selfmodel.query import oracle as oracle_module
from selfmodel.query.oracle import build_mesh_sdf_grid, sdf_box, sdf_cylinder
from selfmodel.robots import load_robot

Q_WX200 = np.array([0.3, -0.4, 0.5, 0.2])


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The oracle's many small tensor operations run faster on one thread on shared cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def robot():
    r = load_robot("wx200")
    yield r
    r.close()


@pytest.fixture(scope="module")
def oracle(robot):
    return OracleSelfModel(robot)


def near_surface_points(mesh: trimesh.Trimesh, n: int, sigma_m: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return s + rng.normal(size=s.shape) * sigma_m


def per_shape_sdf(robot, q: np.ndarray, p_world: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(S, N) SDF of every primitive visual shape on its own, and the shapes' kinds."""
    T_world_link = robot.link_transforms(q)
    out, kinds = [], []
    for s in robot.visual_shapes:
        T = T_world_link[s.link] @ s.T_link_shape
        p_shape = torch.as_tensor((p_world - T[:3, 3]) @ T[:3, :3])
        if s.kind == "box":
            d = sdf_box(p_shape, torch.tensor(s.size, dtype=torch.float64) / 2)
        else:
            d = sdf_cylinder(p_shape, torch.tensor(s.size[0], dtype=torch.float64), torch.tensor(s.size[1] / 2, dtype=torch.float64))
        out.append(d.numpy())
        kinds.append(s.kind)
    return np.stack(out), kinds


def winding_number(mesh: trimesh.Trimesh, p: np.ndarray) -> np.ndarray:
    """Generalized winding number (Jacobson et al. 2013) of points (M, 3): > 0.5 inside."""
    tri = mesh.vertices[mesh.faces]
    out = np.empty(len(p))
    for i, x in enumerate(p):
        a, b, c = (tri[:, k] - x for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
               + np.einsum("ij,ij->i", c, a) * lb)
        out[i] = np.arctan2(det, den).sum() / (2 * np.pi)
    return out


# ----- exactness on primitives ---------------------------------------------------------------
def test_matches_pybullet_distances(robot, oracle):
    """A small sphere body in the robot's PyBullet client: closest distance + radius = SDF.

    Measured: where the closest feature is a box face, PyBullet and the oracle agree to
    ~1e-9 m. PyBullet's 1 mm collision margin rounds box edges and corners (PyBullet reads
    up to (sqrt(3) - 1) mm more there) and grows its cylinders (convex hulls) by ~1 mm.
    """
    import pybullet as pb

    cid, radius = robot.client_id, 1e-3
    shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=cid)
    sphere = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, basePosition=[2, 2, 2], physicsClientId=cid)
    try:
        p = near_surface_points(robot.posed_mesh(Q_WX200), 300, 0.02, seed=3)
        d_oracle = oracle.sdf(p, Q_WX200)
        robot.set_joints(Q_WX200)
        d_pb = np.empty(len(p))
        for i, x in enumerate(p):
            pb.resetBasePositionAndOrientation(sphere, x.tolist(), [0, 0, 0, 1], physicsClientId=cid)
            contacts = pb.getClosestPoints(sphere, robot.body_id, distance=1.0, physicsClientId=cid)
            d_pb[i] = min(c[8] for c in contacts) + radius
    finally:
        pb.removeBody(sphere, physicsClientId=cid)
    diff = d_pb - d_oracle
    assert diff.min() > -1.05e-3 and diff.max() < 0.75e-3

    # points whose unique closest shape is a box, seen through one of its faces (or inside it)
    # clear of PyBullet's 1 mm rounding of its edges
    d_shapes, kinds = per_shape_sdf(robot, Q_WX200, p)
    order = np.argsort(d_shapes, axis=0)
    nearest, second = order[0], order[1]
    cols = np.arange(len(p))
    clear = d_shapes[second, cols] - d_shapes[nearest, cols] > 2e-3
    T_world_link = robot.link_transforms(Q_WX200)
    face = np.zeros(len(p), bool)
    for i in np.flatnonzero(clear):
        s = robot.visual_shapes[nearest[i]]
        if s.kind != "box":
            continue
        T = T_world_link[s.link] @ s.T_link_shape
        p_shape = (p[i] - T[:3, 3]) @ T[:3, :3]
        face[i] = int((np.abs(p_shape) > np.asarray(s.size) / 2 - 1.5e-3).sum()) <= 1  # clear of the rounded edges
    assert face.sum() >= 100
    np.testing.assert_allclose(d_oracle[face], d_pb[face], atol=1e-4)
    assert np.abs(d_oracle - d_shapes.min(axis=0)).max() < 1e-12


ROUND_ARM_URDF = """<?xml version="1.0"?>
<robot name="round_arm">
  <link name="base"><visual><origin xyz="0 0 0.06"/><geometry><sphere radius="0.06"/></geometry></visual>
    <collision><origin xyz="0 0 0.06"/><geometry><sphere radius="0.06"/></geometry></collision></link>
  <joint name="turn" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.15"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <link name="arm">
    <visual><origin xyz="0.1 0 0" rpy="0 1.5708 0"/><geometry><capsule radius="0.03" length="0.2"/></geometry></visual>
    <collision><origin xyz="0.1 0 0" rpy="0 1.5708 0"/><geometry><capsule radius="0.03" length="0.2"/></geometry></collision>
  </link>
</robot>
"""


def test_sphere_and_capsule_match_pybullet(tmp_path):
    """Spheres and capsules are implicit shapes in Bullet too: agreement to ~1e-8 m."""
    import pybullet as pb

    from selfmodel.robots import RobotSpec

    urdf = tmp_path / "round_arm.urdf"
    urdf.write_text(ROUND_ARM_URDF)
    r = load_robot(RobotSpec(name="round_arm", urdf_path=str(urdf), active_joints=("turn",), ee_link="arm",
                             bounds_m=((-0.5, -0.5, 0.0), (0.5, 0.5, 0.6))))
    try:
        assert sorted(s.kind for s in r.visual_shapes) == ["capsule", "sphere"]
        q = np.array([0.4])
        p = near_surface_points(r.posed_mesh(q), 200, 0.02, seed=1)
        d = OracleSelfModel(r).sdf(p, q)
        cid, radius = r.client_id, 1e-3
        shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=cid)
        sphere = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, basePosition=[2, 2, 2],
                                    physicsClientId=cid)
        r.set_joints(q)
        d_pb = np.empty(len(p))
        for i, x in enumerate(p):
            pb.resetBasePositionAndOrientation(sphere, x.tolist(), [0, 0, 0, 1], physicsClientId=cid)
            d_pb[i] = min(c[8] for c in pb.getClosestPoints(sphere, r.body_id, 1.0, physicsClientId=cid)) + radius
        assert (d < 0).sum() > 50 and (d > 0).sum() > 50
        np.testing.assert_allclose(d, d_pb, atol=1e-6)
    finally:
        r.close()


def test_inside_links_is_negative(robot, oracle):
    T_world_link = robot.link_transforms(Q_WX200)
    centres, depths = [], []
    for s in robot.visual_shapes:
        T = T_world_link[s.link] @ s.T_link_shape
        centres.append(T[:3, 3])
        depths.append(min(s.size) / 2 if s.kind == "box" else min(s.size[0], s.size[1] / 2))
    d = oracle.sdf(np.array(centres), Q_WX200)
    assert np.all(d < 0)
    assert np.all(d <= -np.array(depths) + 1e-12)  # at least as deep as in its own shape


def test_matches_posed_mesh(robot, oracle):
    """Against trimesh on the posed mesh: outside, the distance to the (64-section) mesh;
    the sign, against inside-any-shape on the watertight shape meshes."""
    q = np.array([-1.0, 0.3, -0.6, 1.1])
    mesh = robot.posed_mesh(q)
    p = near_surface_points(mesh, 3000, 0.01, seed=4)
    d = oracle.sdf(p, q)
    _, unsigned, _ = trimesh.proximity.closest_point(mesh, p)
    out = d > 0
    assert out.sum() > 1000 and (~out).sum() > 500
    np.testing.assert_allclose(d[out], unsigned[out], atol=1e-3)
    assert np.median(np.abs(d[out] - unsigned[out])) < 1e-6

    T_world_link = robot.link_transforms(q)
    inside_any = np.zeros(len(p), bool)
    for s in robot.visual_shapes:
        m = (trimesh.creation.box(extents=s.size) if s.kind == "box"
             else trimesh.creation.cylinder(radius=s.size[0], height=s.size[1], sections=64))
        m.apply_transform(T_world_link[s.link] @ s.T_link_shape)
        inside_any |= m.contains(p)
    clear = unsigned > 1e-3
    assert np.array_equal((d < 0)[clear], inside_any[clear])


def test_batched_equals_stacked_singles(robot, oracle):
    rng = np.random.default_rng(5)
    qs = rng.uniform(robot.q_lower_rad, robot.q_upper_rad, size=(4, robot.dof))
    lo, hi = oracle.bounds_m
    p = rng.uniform(lo, hi, size=(500, 3))
    batched = oracle.sdf(p, qs)
    assert batched.shape == (4, 500)
    singles = np.stack([oracle.sdf(p, q) for q in qs])
    np.testing.assert_array_equal(batched, singles)

    p_per_pose = rng.uniform(lo, hi, size=(4, 200, 3))
    per_pose = oracle.sdf(p_per_pose, qs)
    np.testing.assert_array_equal(per_pose, np.stack([oracle.sdf(p_per_pose[i], qs[i]) for i in range(4)]))
    one_pose = oracle.sdf(p_per_pose, qs[0])
    assert one_pose.shape == (4, 200)
    np.testing.assert_array_equal(one_pose[2], oracle.sdf(p_per_pose[2], qs[0]))


def test_gradient_is_unit_off_the_surface(oracle):
    lo, hi = oracle.bounds_m
    rng = np.random.default_rng(6)
    p_near = near_surface_points(oracle.robot.posed_mesh(Q_WX200), 2000, 0.01, seed=6)
    p = torch.tensor(np.concatenate([rng.uniform(lo, hi, size=(2000, 3)), p_near]), requires_grad=True)
    d = oracle.sdf(p, torch.tensor(Q_WX200))
    (grad,) = torch.autograd.grad(d.sum(), p)
    norm = grad.norm(dim=1)
    off = d.detach().abs() > 1e-6
    assert torch.isfinite(grad).all()
    assert (norm[off] - 1.0).abs().lt(1e-6).float().mean() > 0.999  # PyBullet frames: orthonormal to ~1e-7


# ----- the interface -------------------------------------------------------------------------
def test_array_types_and_shapes(oracle):
    p = np.random.default_rng(7).uniform(-0.3, 0.3, size=(50, 3))
    d = oracle.sdf(p, Q_WX200)
    assert isinstance(d, np.ndarray) and d.dtype == np.float64 and d.shape == (50,)
    assert oracle.sdf(p.tolist(), Q_WX200.tolist()).shape == (50,)
    assert oracle.sdf(p.astype(np.float32), Q_WX200).dtype == np.float64

    d32 = oracle.sdf(torch.tensor(p, dtype=torch.float32), torch.tensor(Q_WX200, dtype=torch.float32))
    assert isinstance(d32, torch.Tensor) and d32.dtype == torch.float32
    np.testing.assert_allclose(d32.numpy(), d, atol=1e-6)
    d64 = oracle.sdf(torch.tensor(p), Q_WX200)
    assert d64.dtype == torch.float64
    np.testing.assert_array_equal(d64.numpy(), d)
    assert isinstance(oracle.sdf(p, torch.tensor(Q_WX200)), torch.Tensor)
    assert oracle.sdf(p, Q_WX200[None]).shape == (1, 50)
    assert oracle.sdf(np.zeros((0, 3)), Q_WX200).shape == (0,)

    occ = oracle.occupied(p, Q_WX200, margin=0.01)
    assert occ.dtype == bool and np.array_equal(occ, d <= 0.01)
    assert oracle.occupied(torch.tensor(p), Q_WX200).dtype == torch.bool

    assert oracle.dof == 4 and oracle.joint_names == ("waist", "shoulder", "elbow", "wrist_angle")
    assert oracle.device == torch.device("cpu") and oracle.to("cpu") is oracle
    assert isinstance(oracle, SelfModel)


def test_kinematic_features_are_link_frames(robot, oracle):
    f = oracle.kinematic_features(Q_WX200)
    T = robot.link_transforms(Q_WX200)
    assert f.shape == (12 * robot.num_links,)
    np.testing.assert_array_equal(f.reshape(robot.num_links, 3, 4), T[:, :3, :])
    fb = oracle.kinematic_features(torch.tensor(np.stack([Q_WX200, -Q_WX200]), dtype=torch.float32))
    assert fb.shape == (2, 12 * robot.num_links) and fb.dtype == torch.float32


@pytest.mark.parametrize(
    "points, joints, message",
    [
        (np.zeros((5, 3)), np.zeros(3), "has 4 joints"),
        (np.zeros((5, 3)), np.zeros((2, 5)), "has 4 joints"),
        (np.zeros((5, 2)), np.zeros(4), r"shape \(N, 3\)"),
        (np.zeros((2, 3, 5, 3)), np.zeros(4), r"shape \(N, 3\)"),
        (np.array([[0.0, np.nan, 0.0]]), np.zeros(4), "NaN"),
        (np.array([[0.0, np.inf, 0.0]]), np.zeros(4), "NaN"),
        (np.zeros((5, 3)), np.array([0.0, 0.0, np.nan, 0.0]), "NaN"),
        (np.zeros((3, 5, 3)), np.zeros((2, 4)), "3 poses but joints for 2"),
        ("points", np.zeros(4), "must be numbers"),
        (torch.zeros(5, 3), torch.zeros(5), "has 4 joints"),
    ],
)
def test_bad_inputs_raise(oracle, points, joints, message):
    with pytest.raises(SelfModelError, match=message):
        oracle.sdf(points, joints)


def test_bad_mesh_and_device_arguments(oracle):
    with pytest.raises(SelfModelError, match="one pose"):
        oracle.mesh(np.zeros((2, 4)))
    with pytest.raises(SelfModelError, match="resolution"):
        oracle.mesh(Q_WX200, resolution=2)
    with pytest.raises(SelfModelError, match="empty"):
        oracle.mesh(Q_WX200, bounds=((0, 0, 0), (0, 1, 1)))
    with pytest.raises(SelfModelError, match="no surface"):
        oracle.mesh(Q_WX200, resolution=8, bounds=((2, 2, 2), (3, 3, 3)))
    with pytest.raises(SelfModelError, match="margin"):
        oracle.occupied(np.zeros((1, 3)), Q_WX200, margin=float("nan"))
    with pytest.raises(SelfModelError, match="device"):
        oracle.to("no-such-device")
    if not torch.cuda.is_available():
        with pytest.raises(SelfModelError, match="cannot compute on device"):
            oracle.to("cuda")
        assert oracle.device == torch.device("cpu")


def test_mesh_lies_on_the_surface(oracle):
    m = oracle.mesh(Q_WX200, resolution=64)
    assert m.is_watertight and m.volume > 0
    d = np.abs(oracle.sdf(m.vertices, Q_WX200))
    assert np.median(d) < 1e-4 and np.quantile(d, 0.95) < 3e-3
    lo, hi = oracle.bounds_m
    assert np.all(m.vertices >= lo - 0.02) and np.all(m.vertices <= hi + 0.02)


# ----- mesh shapes -----------------------------------------------------------------------------
def test_mesh_grid_of_a_box_is_exact_at_the_nodes():
    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    g = build_mesh_sdf_grid(box.vertices, box.faces, spacing_m=0.004, pad_m=0.03)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in g.values_m.shape], indexing="ij"), -1).reshape(-1, 3)
    exact = sdf_box(torch.tensor(g.origin_m + ijk * g.spacing_m), torch.tensor([0.05, 0.03, 0.02])).numpy()
    np.testing.assert_allclose(g.values_m.ravel(), exact, atol=1e-6)


def test_mesh_grid_enclosed_voids_count_as_inside():
    outer = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    inner = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    inner.invert()  # a hollow cube: the void's walls face into the void
    shell = trimesh.util.concatenate([outer, inner])
    g = build_mesh_sdf_grid(shell.vertices, shell.faces, spacing_m=0.005, pad_m=0.02)
    centre = tuple(np.round(-g.origin_m / g.spacing_m).astype(int))
    assert g.values_m[centre] < 0
    assert g.values_m[0, 0, 0] > 0


@pytest.fixture(scope="module")
def kuka(tmp_path_factory):
    r = load_robot("kuka_iiwa")
    yield r, OracleSelfModel(r, mesh_grid_m=0.005, cache_dir=tmp_path_factory.mktemp("grids"))
    r.close()


def test_mesh_robot_matches_trimesh(kuka):
    """kuka_iiwa on a 5 mm grid (the tests' speed; the default 2.5 mm grid is ~3x tighter):
    outside distances within a few tenths of a millimetre (p99 <= 1 mm), signs equal to the
    winding number of the posed mesh (trimesh's ray-parity sign is wrong where link meshes
    overlap, so its sign is not the reference)."""
    robot, oracle = kuka
    rng = np.random.default_rng(8)
    q = rng.uniform(robot.q_lower_rad, robot.q_upper_rad)
    mesh = robot.posed_mesh(q)
    p = near_surface_points(mesh, 2000, 0.015, seed=8)
    d = oracle.sdf(p, q)
    trimesh_sd = trimesh.proximity.signed_distance(mesh, p)  # trimesh: positive inside
    out = d > 0
    err = np.abs(d[out] - np.abs(trimesh_sd[out]))
    assert np.median(err) < 1e-4 and np.quantile(err, 0.99) < 1e-3 and err.max() < 3e-3

    clear = np.flatnonzero(np.abs(trimesh_sd) > 3e-3)[:150]
    inside = winding_number(mesh, p[clear]) > 0.5
    assert np.array_equal(d[clear] < 0, inside)


def test_mesh_grids_are_cached_on_disk(kuka, tmp_path, monkeypatch):
    robot, oracle = kuka
    first = OracleSelfModel(robot, mesh_grid_m=0.02, mesh_pad_m=0.01, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == robot.num_links
    monkeypatch.setattr(oracle_module, "_GRID_CACHE", {})
    monkeypatch.setattr(oracle_module, "build_mesh_sdf_grid", None)  # must not be called
    again = OracleSelfModel(robot, mesh_grid_m=0.02, mesh_pad_m=0.01, cache_dir=tmp_path)
    p = np.random.default_rng(9).uniform(-0.5, 0.5, size=(100, 3))
    np.testing.assert_array_equal(first.sdf(p, np.zeros(7)), again.sdf(p, np.zeros(7)))
    far = oracle.sdf(np.array([[3.0, 0.0, 0.5]]), np.zeros(7))
    assert 2.8 < far[0] < 3.0  # beyond the grids: box distance plus the boundary value
