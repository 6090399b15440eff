"""Belief meshes: one coarse-to-fine mesher behind ``SelfModel.mesh`` and ``model_mesh``, whose
faces wind outward (positive volume, normals pointing out of the body) for every preset's
belief and for the oracle, and which the PLY export and the renders use."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from selfmodel.errors import SelfModelError
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.query.meshing import mesh_from_sdf, model_mesh
from selfmodel.train import PRESETS

Q_BOX = np.array([0.4])


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def outward_fraction(model, mesh: trimesh.Trimesh, q, eps_m: float) -> float:
    """Share of the mesh's area whose face normal points from lower to higher SDF (out of the
    body). Area-weighted: marching cubes makes zero-area faces where the SDF is exactly 0 at
    grid nodes, and those have no normal."""
    c, n, area = mesh.triangles_center, mesh.face_normals, mesh.area_faces
    outside = model.sdf(c + eps_m * n, q)
    inside = model.sdf(c - eps_m * n, q)
    return float(area[outside > inside].sum() / area.sum())


def test_sphere_faces_out():
    centre, radius = torch.tensor([0.05, -0.02, 0.3]), 0.12

    def sphere(p):
        return (p - centre.to(p.dtype)).norm(dim=-1) - radius

    for f in (1, 4):
        m = mesh_from_sdf(sphere, (-0.45, -0.45, 0.0), (0.45, 0.45, 0.84), resolution=96, coarse_factor=f)
        assert m.is_watertight
        assert abs(m.volume - 4 / 3 * np.pi * radius**3) / (4 / 3 * np.pi * radius**3) < 0.01
        radial = m.triangles_center - centre.numpy()
        assert np.all(np.einsum("nd,nd->n", radial, m.face_normals) > 0)


@pytest.fixture(scope="module")
def box_models(box_arm_run, box_arm_dataset):
    """Every preset's belief of the box arm (fast: trained; the others untrained, which is
    enough to have a surface) and the oracle."""
    from selfmodel.data import Dataset
    from selfmodel.model.registry import build_model
    from selfmodel.query.oracle import OracleSelfModel
    from selfmodel.robots import load_robot

    trained = LearnedSelfModel.load(box_arm_run)
    ds = Dataset(box_arm_dataset)
    models = {}
    for preset in PRESETS:
        if preset == trained.preset:
            models[preset] = trained
        else:
            net = build_model(preset, ds.normalizer, None, seed=0)
            models[preset] = LearnedSelfModel(net, ds.normalizer, ds.joint_names, preset)
    robot = load_robot(ds.robot_spec)
    models["oracle"] = OracleSelfModel(robot, disk_cache=False)
    yield models
    robot.close()


@pytest.mark.parametrize("which", [*PRESETS, "oracle"])
def test_every_belief_and_the_oracle_face_outward(box_models, which):
    model = box_models[which]
    resolution = 48
    mesh = model.mesh(Q_BOX, resolution=resolution)
    assert len(mesh.faces) > 100
    assert mesh.is_watertight
    assert mesh.volume > 0
    h = float(np.max(model.bounds_m[1] - model.bounds_m[0])) / (resolution - 1)
    # probed one grid step off the faces: a briefly trained belief wiggles by millimetres
    assert outward_fraction(model, mesh, Q_BOX, h) > 0.95
    inside_out = mesh.copy()
    inside_out.invert()
    assert inside_out.volume < 0 and outward_fraction(model, inside_out, Q_BOX, h) < 0.05


def test_model_mesh_is_the_self_model_mesh(box_models):
    model = box_models["fast"]
    a = model_mesh(model, Q_BOX, resolution=40)
    b = model.mesh(Q_BOX, resolution=40)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    dense = model.mesh(Q_BOX, resolution=40, coarse_factor=1)
    assert abs(dense.volume - b.volume) / dense.volume < 0.01


def test_exported_plys_and_renders_face_outward(box_arm_run, box_models, tmp_path, capsys):
    from selfmodel.cli import main
    from selfmodel.viz.render import belief_mesh

    out = tmp_path / "interp"
    assert main(["interpolate", "--run", str(box_arm_run), "--from=-0.5", "--to=0.5", "--poses", "2",
                 "--resolution", "40", "--out", str(out)]) == 0
    plys = sorted(out.glob("step_*.ply"))
    assert [p.name for p in plys] == ["step_00.ply", "step_01.ply"]
    for ply in plys:
        m = trimesh.load(ply, process=False)
        assert m.is_watertight and m.volume > 0
    assert belief_mesh(box_models["fast"], Q_BOX, 40).volume > 0


def test_write_interpolation_refuses_before_any_work(box_models, tmp_path):
    """An existing step file, too few poses or joints outside the limits: one error, nothing written."""
    from selfmodel.errors import SelfModelError
    from selfmodel.query.meshing import write_interpolation

    model = box_models["fast"]
    out = tmp_path / "interp"
    out.mkdir()
    (out / "step_02.ply").write_bytes(b"mine")
    with pytest.raises(SelfModelError, match="output file exists: .*step_02.ply"):
        write_interpolation(model, [-0.5], [0.5], out, poses=3, resolution=24)
    with pytest.raises(SelfModelError, match="at least 2 poses"):
        write_interpolation(model, [-0.5], [0.5], tmp_path / "b", poses=1, resolution=24)
    with pytest.raises(SelfModelError, match="outside its limits"):
        write_interpolation(model, [-0.5], [9.0], tmp_path / "c", poses=2, resolution=24)
    assert sorted(p.name for p in out.iterdir()) == ["step_02.ply"] and (out / "step_02.ply").read_bytes() == b"mine"
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    written = write_interpolation(model, [-0.5], [0.5], tmp_path / "d", poses=3, resolution=24)
    assert [(p.name, n > 0) for p, n in written] == [("step_00.ply", True), ("step_01.ply", True), ("step_02.ply", True)]


@pytest.mark.parametrize("factor", [2, 3, 4, 8])
def test_coarse_to_fine_mesh_is_the_dense_mesh(factor):
    """Refined level by level, the mesh is the one marching cubes makes on the dense fine grid,
    vertex for vertex: thin parts, small parts, and a body the bounds cut (closed by the
    padding) included."""
    rods = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.1, 0.2]])

    def body(p):
        # a capsule and a wide base cut by the bounds at z = 0, a small ball, a thin plate
        a, b = rods
        t = ((p - a) @ (b - a) / ((b - a) @ (b - a))).clamp(0, 1)
        capsule = (p - (a + t[:, None] * (b - a))).norm(dim=-1) - 0.04
        ball = (p - torch.tensor([-0.2, 0.15, 0.25])).norm(dim=-1) - 0.012
        q = (p - torch.tensor([-0.1, -0.2, 0.15])).abs() - torch.tensor([0.12, 0.1, 0.004])
        plate = q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)
        q = (p - torch.tensor([0.1, 0.1, 0.0])).abs() - torch.tensor([0.12, 0.12, 0.05])
        base = q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)  # wide, on the floor
        return torch.minimum(torch.minimum(torch.minimum(capsule, ball), plate), base)

    lo, hi = (-0.3, -0.3, 0.0), (0.3, 0.3, 0.35)
    dense = mesh_from_sdf(body, lo, hi, 97, coarse_factor=1)
    mesh = mesh_from_sdf(body, lo, hi, 97, coarse_factor=factor)
    from scipy.spatial import cKDTree

    assert len(mesh.faces) == len(dense.faces) > 1000
    # the same vertices (up to the float32 rounding of grid points reached by other steps)
    assert cKDTree(dense.vertices).query(mesh.vertices)[0].max() < 1e-6
    assert cKDTree(mesh.vertices).query(dense.vertices)[0].max() < 1e-6
    assert dense.vertices[:, 2].min() < lo[2]  # the floor's cut is closed by the padding


@pytest.mark.parametrize("factor", [1, 2, 4])
@pytest.mark.parametrize("lift_m", [0.0005, 0.2])
def test_an_sdf_that_never_crosses_zero_gives_one_clear_error(factor, lift_m):
    """A body that only nears the zero level (a sphere lifted by ``lift_m``: its least value is
    positive), or lies far outside the cells refined, is refused with the reason, not meshed and
    not a traceback from marching cubes."""
    c = torch.tensor([0.02, -0.01, 0.05])

    def lifted(p):
        return (p - c).norm(dim=-1) + lift_m

    with pytest.raises(SelfModelError, match="does not cross zero"):
        mesh_from_sdf(lifted, (-0.1, -0.1, -0.1), (0.1, 0.1, 0.1), 33, coarse_factor=factor)


def test_only_a_thin_band_around_the_surface_is_evaluated():
    """Coarse to fine, the SDF is asked at a small share of the dense grid's vertices (the coarse
    grid and a band a few fine steps thick), and the mesh is still the dense one."""
    c = torch.tensor([0.01, -0.02, 0.03])
    asked = [0]

    def ball(p):
        asked[0] += len(p)
        return (p - c).norm(dim=-1) - 0.06

    lo, hi = (-0.1, -0.1, -0.1), (0.1, 0.1, 0.1)
    dense = mesh_from_sdf(ball, lo, hi, 129, coarse_factor=1)
    n_dense, asked[0] = asked[0], 0
    mesh = mesh_from_sdf(ball, lo, hi, 129, coarse_factor=4)
    assert n_dense == 129**3
    # the coarse grid (33^3 = 3% of the dense one) and a band around a ball whose surface is
    # large for this box: 10.7% in all (a band twice as thick: 15.8%; a dense fine level: 100%)
    assert asked[0] < 0.12 * n_dense
    assert len(mesh.faces) == len(dense.faces)
