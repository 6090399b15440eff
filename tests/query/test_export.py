"""The learned body as a URDF and as belief meshes (selfmodel.query.export).

The exported URDF, loaded in PyBullet and posed at held-out joints, must be the belief at those
joints. Distance measure: a symmetric point-to-surface Chamfer-L1 (mean distance of 1,500
samples of the belief to the nearest posed link mesh, and of samples of the link meshes, those
inside another link left out, to the belief mesh; halved sum). Point-to-point Chamfer between
two samplings is no good here: two draws of 40,000 samples of one box-arm belief mesh already
score 1.3 mm (measured). Both sides are meshed at resolution 64 over the 0.9 m bounds (14 mm cells): two
marching-cubes meshes of one SDF on different grids then agree to 0.2-0.4 mm (measured), so the
1 mm of the issue holds with room; a joint frame off by the 0.3 rad offset it should fold in
scores 9 mm, a pose off by 0.1 rad several mm (the negative control below).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
import trimesh
from trimesh.proximity import closest_point

from selfmodel._quiet import quiet_stdout
from selfmodel.errors import SelfModelError
from selfmodel.model.fast import FastConfig, FastSDFNet
from selfmodel.model.paper import PaperSDFNet
from selfmodel.normalizer import Normalizer
from selfmodel.query.export import (NOMINAL_EFFORT, NOMINAL_VELOCITY, export_urdf, joint_origin, link_origins_m,
                                    write_belief_mesh)
from selfmodel.query.learned import LearnedSelfModel

RES = 64
TOL_M = 1e-3


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------------------
# helpers: a hand-made tree, the URDF posed in PyBullet, the distance of two surfaces
# ----------------------------------------------------------------------------------------
TREE_JOINTS = ("yaw", "lift", "elbow", "side")


def tree_model(offsets=(0.0, 0.0, 0.0, 0.0), gains=(1.0, 1.0, 1.0, 1.0), observed=None) -> LearnedSelfModel:
    """A fast model set by hand (not trained): a branched tree with a prismatic joint.

    base -> yaw (revolute about z) -> lift (prismatic along z) -> elbow (revolute about y);
    yaw -> side (revolute about x, a branch). Each part is a ball with a lumpy residual (the
    random residual networks, scaled up), so that a wrong rotation of a part shows."""
    norm = Normalizer((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84), (-1.5, 0.0, -1.0, -0.8), (1.5, 0.1, 1.0, 0.8))
    net = FastSDFNet(norm, FastConfig(), seed=0)
    ch, sh = net.chain, net.shapes
    f32 = dict(dtype=torch.float32)
    with torch.no_grad():
        ch.set_tree([-1, 0, 1, 0], [False, True, False, False], observed)
        ch.axis_raw.copy_(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
        points = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.3], [0.12, 0.0, 0.3], [-0.1, 0.0, 0.2]])
        ch.point.copy_(torch.as_tensor(norm.points_to_net(points), **f32))
        ch.angle_offset.copy_(torch.tensor(offsets, **f32))
        ch.angle_gain.copy_(torch.tensor(gains, **f32))
        centres = np.array([[0.0, 0.0, 0.06], [0.0, 0.0, 0.16], [0.06, 0.0, 0.3], [0.2, 0.0, 0.3], [-0.16, 0.0, 0.22]])
        sh.bound_center.copy_(torch.as_tensor(norm.points_to_net(centres), **f32)[:, None])
        radii = norm.distance_to_net(np.array([0.06, 0.05, 0.05, 0.045, 0.05]))
        sh.bound_log_radius.copy_(torch.log(torch.as_tensor(radii, **f32))[:, None])
        sh.weights[-1].mul_(3.0)
    return LearnedSelfModel(net, norm, TREE_JOINTS, "fast")


class PyBulletUrdf:
    """The exported URDF loaded in PyBullet (DIRECT), as any other tool would."""

    def __init__(self, urdf_path):
        import pybullet as pb

        self.pb = pb
        with quiet_stdout():
            self.cid = pb.connect(pb.DIRECT)
            self.body = pb.loadURDF(str(urdf_path), useFixedBase=True, physicsClientId=self.cid)
        info = [pb.getJointInfo(self.body, i, physicsClientId=self.cid)
                for i in range(pb.getNumJoints(self.body, physicsClientId=self.cid))]
        self.joint_index = {i[1].decode(): i[0] for i in info}
        self.link_index = {i[12].decode(): i[0] for i in info}

    def link_frames(self, names, q) -> dict[str, np.ndarray]:
        """World frames (4 x 4) of every link at joints q (by name), from PyBullet's link states."""
        pb = self.pb
        for n, v in zip(names, q):
            pb.resetJointState(self.body, self.joint_index[n], float(v), physicsClientId=self.cid)
        frames = {}
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
        frames["part_0"] = _frame(pb, pos, orn)
        for link, i in self.link_index.items():
            st = pb.getLinkState(self.body, i, computeForwardKinematics=True, physicsClientId=self.cid)
            frames[link] = _frame(pb, st[4], st[5])  # the URDF link frame (not the inertial one)
        return frames

    def visual_files(self) -> dict[int, str]:
        """Link index (-1: the base) -> the mesh file PyBullet loaded for it."""
        return {d[1]: d[4].decode() for d in self.pb.getVisualShapeData(self.body, physicsClientId=self.cid)}

    def close(self):
        self.pb.disconnect(self.cid)


def _frame(pb, pos, orn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
    T[:3, 3] = pos
    return T


def posed_link_meshes(export, frames) -> list[trimesh.Trimesh]:
    out = []
    for k, path in enumerate(export.mesh_paths):
        if path is None:
            continue
        m = trimesh.load(path, force="mesh")
        m.apply_transform(frames[f"part_{k}"])
        out.append(m)
    return out


def union_to_belief_m(posed: list[trimesh.Trimesh], belief: trimesh.Trimesh, n: int = 1500) -> float:
    """Symmetric point-to-surface Chamfer-L1 (metres) between the union of the posed link
    meshes and the belief mesh (see the module docstring)."""
    a = trimesh.sample.sample_surface(belief, n, seed=3)[0]
    d_a = np.min([closest_point(m, a)[1] for m in posed], axis=0)
    d_b = closest_point(belief, _outer_samples(posed, n, 10))[1]
    return float((d_a.mean() + d_b.mean()) / 2)


def held_out_joints(run) -> np.ndarray:
    """Joints never trained on, within the run's limits: those of its test and validation poses,
    and two drawn uniformly within the limits."""
    from selfmodel.data import Dataset
    from selfmodel.run import RunFolder

    rec = RunFolder(run).read()
    q = Dataset(rec.dataset_folder()).joints_rad[list(rec.split["test"] + rec.split["val"])]
    assert len(q) >= 1
    lo, hi = rec.normalizer.q_lower_rad, rec.normalizer.q_upper_rad
    return np.concatenate([q, np.random.default_rng(5).uniform(lo, hi, (2, len(lo)))])


# ----------------------------------------------------------------------------------------
# a trained run: PyBullet and yourdfpy load the URDF, posed it is the belief
# ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def box_export(box_arm_run, tmp_path_factory):
    model = LearnedSelfModel.load(box_arm_run)
    return model, export_urdf(model, tmp_path_factory.mktemp("urdf") / "box", RES)


def test_the_urdf_posed_in_pybullet_is_the_belief(box_arm_run, box_export):
    model, ex = box_export
    assert ex.urdf_path.name == "box_arm_learned.urdf" and ex.warnings == ()
    assert [p.name for p in ex.mesh_paths] == ["part_0.stl", "part_1.stl"] and all(t > 0 for t in ex.triangles)
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        # the meshes were found and loaded as the links' visuals
        assert {i: f.rsplit("/", 1)[-1] for i, f in bullet.visual_files().items()} == {-1: "part_0.stl", 0: "part_1.stl"}
        for q in held_out_joints(box_arm_run):
            posed = posed_link_meshes(ex, bullet.link_frames(model.joint_names, q))
            d = union_to_belief_m(posed, model.mesh(q, resolution=RES))
            assert d <= TOL_M, f"q={q}: {d * 1e3:.2f} mm"
            # negative control: posed 0.1 rad off, it is not the belief at q
            wrong = posed_link_meshes(ex, bullet.link_frames(model.joint_names, q + (0.1 if q[0] < 1.3 else -0.1)))
            assert union_to_belief_m(wrong, model.mesh(q, resolution=RES)) > 2 * TOL_M
    finally:
        bullet.close()


def _outer_samples(meshes: list[trimesh.Trimesh], n: int, seed: int) -> np.ndarray:
    """Samples of the union's surface: of each mesh, those inside no other mesh of the list."""
    area = np.array([m.area for m in meshes])
    out = []
    for k, m in enumerate(meshes):
        s = trimesh.sample.sample_surface(m, max(50, int(n * area[k] / area.sum())), seed=seed + k)[0]
        inside = np.zeros(len(s), bool)
        for i, other in enumerate(meshes):
            if i != k and other.is_watertight:
                inside |= other.contains(s)
        out.append(s[~inside])
    return np.concatenate(out)


def union_chamfer_m(a: list[trimesh.Trimesh], b: list[trimesh.Trimesh], n: int = 1500) -> float:
    """Symmetric point-to-surface Chamfer-L1 (metres) between the surfaces of two unions of meshes."""
    d_a = np.min([closest_point(m, _outer_samples(a, n, 3))[1] for m in b], axis=0)
    d_b = np.min([closest_point(m, _outer_samples(b, n, 30))[1] for m in a], axis=0)
    return float((d_a.mean() + d_b.mean()) / 2)


def test_the_exported_urdf_is_as_near_the_true_robot_as_the_belief(box_arm_run, box_export):
    """Posed in PyBullet at held-out joints, the exported links are no farther from the true
    robot (its closed shapes, posed by the dataset's robot) than the belief itself is, within
    the export's tolerance: the export loses nothing of what was learned."""
    from selfmodel.data import Dataset
    from selfmodel.run import RunFolder

    model, ex = box_export
    robot = Dataset(RunFolder(box_arm_run).read().dataset_folder()).robot
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        for q in held_out_joints(box_arm_run)[:3]:
            true = [m for m in robot.posed_mesh(q).split(only_watertight=False) if m.is_watertight]
            exported = posed_link_meshes(ex, bullet.link_frames(model.joint_names, q))
            c_belief = union_chamfer_m(true, [model.mesh(q, resolution=RES)])
            c_export = union_chamfer_m(true, exported)
            assert c_export <= c_belief + TOL_M, f"q={q}: export {c_export * 1e3:.2f} mm, belief {c_belief * 1e3:.2f} mm"
            assert c_belief < 0.05  # a belief of the box arm, not of something else
            # negative control: the export posed 0.3 rad off is farther from the true robot at q
            wrong = posed_link_meshes(ex, bullet.link_frames(model.joint_names, q + (0.3 if q[0] < 1.0 else -0.3)))
            assert union_chamfer_m(true, wrong) > c_belief + TOL_M
    finally:
        bullet.close()


def test_yourdfpy_loads_it_and_its_joints_are_the_structure(box_arm_run, box_export):
    import yourdfpy

    model, ex = box_export
    s = model.structure()
    u = yourdfpy.URDF.load(str(ex.urdf_path))
    assert u.validate()
    assert [j.name for j in u.robot.joints] == [s.joints[j].name for j in s.order()]
    assert u.actuated_joint_names == list(model.joint_names)
    for j in u.robot.joints:
        js = next(x for x in s.joints if x.name == j.name)
        assert j.type == js.kind
        assert j.limit.lower == pytest.approx(js.lower) and j.limit.upper == pytest.approx(js.upper)
        assert (j.limit.effort, j.limit.velocity) == (NOMINAL_EFFORT, NOMINAL_VELOCITY)
        np.testing.assert_allclose(j.axis, js.axis, atol=1e-9)
        np.testing.assert_allclose(j.origin[:3, 3], js.point_m, atol=1e-9)  # the base frame is the home frame
        np.testing.assert_allclose(j.origin[:3, :3], np.eye(3), atol=1e-12)  # world-aligned
    assert set(u.scene.geometry) == {"part_0.stl", "part_1.stl"}
    # its forward kinematics is PyBullet's
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        for q in held_out_joints(box_arm_run):
            u.update_cfg(dict(zip(model.joint_names, q)))
            frames = bullet.link_frames(model.joint_names, q)
            for link, T in frames.items():
                np.testing.assert_allclose(u.get_transform(link), T, atol=1e-6)
    finally:
        bullet.close()


# ----------------------------------------------------------------------------------------
# a tree with a prismatic joint, a branch and learned offsets
# ----------------------------------------------------------------------------------------
def test_a_branched_tree_with_a_prismatic_joint_and_offsets(tmp_path):
    import yourdfpy

    offsets = (0.2, 0.01, -0.3, 0.15)
    model = tree_model(offsets)
    s = model.structure()
    ex = export_urdf(model, tmp_path / "tree", RES, robot_name="tree")
    assert ex.urdf_path == tmp_path / "tree" / "tree_learned.urdf" and len(ex.mesh_paths) == 5
    # link origins at the joints' points; origins relative to the parent link; offsets folded in
    np.testing.assert_allclose(link_origins_m(s)[3], s.joints[2].point_m)
    xyz, rpy = joint_origin(s, 2)  # elbow on lift's part
    np.testing.assert_allclose(xyz, np.subtract(s.joints[2].point_m, s.joints[1].point_m), atol=1e-12)
    np.testing.assert_allclose(rpy, [0.0, -0.3, 0.0], atol=1e-7)  # -0.3 rad about y
    xyz, rpy = joint_origin(s, 1)  # the prismatic lift: shifted 1 cm along z
    np.testing.assert_allclose(xyz, np.subtract(s.joints[1].point_m, s.joints[0].point_m) + [0, 0, 0.01], atol=1e-7)
    np.testing.assert_allclose(rpy, 0.0)
    u = yourdfpy.URDF.load(str(ex.urdf_path))
    assert {j.name: (j.parent, j.child, j.type) for j in u.robot.joints} == {
        "yaw": ("part_0", "part_1", "revolute"), "lift": ("part_1", "part_2", "prismatic"),
        "elbow": ("part_2", "part_3", "revolute"), "side": ("part_1", "part_4", "revolute")}
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        lo, hi = model.joint_limits_rad
        for q in np.random.default_rng(1).uniform(lo, hi, (3, 4)):
            frames = bullet.link_frames(model.joint_names, q)
            u.update_cfg(dict(zip(model.joint_names, q)))
            for link, T in frames.items():
                np.testing.assert_allclose(u.get_transform(link), T, atol=1e-6)
            d = union_to_belief_m(posed_link_meshes(ex, frames), model.mesh(q, resolution=RES))
            assert d <= TOL_M, f"q={q}: {d * 1e3:.2f} mm"
    finally:
        bullet.close()


def test_a_gain_is_one_warning_and_an_unseen_joint_a_comment(tmp_path):
    model = tree_model(gains=(1.0, 1.0, 0.5, 1.0), observed=[True, True, True, False])
    ex = export_urdf(model, tmp_path / "t", 16, robot_name="tree")
    assert len(ex.warnings) == 1 and "elbow moves by 0.5 * q" in ex.warnings[0]
    text = ex.urdf_path.read_text()
    assert "joint side was not observed" in text and "joint yaw was not observed" not in text
    root = ET.fromstring(text)
    assert [j.get("name") for j in root.iter("joint")] == ["yaw", "lift", "side", "elbow"]  # every joint written


def test_a_part_without_surface_is_a_link_without_geometry(tmp_path):
    import yourdfpy

    model = tree_model()
    with torch.no_grad():
        model.net.shapes.biases[-1][3].fill_(10.0)  # part 3 (elbow's): positive everywhere
    ex = export_urdf(model, tmp_path / "t", 32, robot_name="tree")
    assert ex.mesh_paths[3] is None and ex.triangles[3] == 0 and all(p is not None for i, p in enumerate(ex.mesh_paths) if i != 3)
    assert not (tmp_path / "t" / "meshes" / "part_3.stl").exists()
    link = next(l for l in ET.parse(ex.urdf_path).getroot().iter("link") if l.get("name") == "part_3")
    assert link.find("visual") is None and link.find("collision") is None
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        assert bullet.link_index["part_3"] not in bullet.visual_files()
        assert len(bullet.visual_files()) == 4
    finally:
        bullet.close()
    assert len(yourdfpy.URDF.load(str(ex.urdf_path)).robot.links) == 5


def test_existing_files_are_refused_and_kept(box_arm_run, tmp_path):
    model = LearnedSelfModel.load(box_arm_run)
    ex = export_urdf(model, tmp_path / "o", 16)
    before = {p: p.read_bytes() for p in (ex.urdf_path, *ex.mesh_paths)}
    with pytest.raises(SelfModelError, match="output file exists: .*box_arm_learned.urdf"):
        export_urdf(model, tmp_path / "o", 24)
    ex.urdf_path.unlink()
    with pytest.raises(SelfModelError, match="output file exists: .*part_0.stl"):
        export_urdf(model, tmp_path / "o", 24)
    assert all(p.read_bytes() == b for p, b in before.items() if p.exists()) and not ex.urdf_path.exists()
    again = export_urdf(model, tmp_path / "o", 24, overwrite=True)
    assert again.urdf_path.exists() and again.mesh_paths[1].read_bytes() != before[ex.mesh_paths[1]]
    (tmp_path / "file").write_text("x")
    with pytest.raises(SelfModelError, match="not a folder"):
        export_urdf(model, tmp_path / "file", 16)


def test_obj_meshes_load_too(tmp_path):
    ex = export_urdf(tree_model(), tmp_path / "t", 16, robot_name="tree", mesh_format="obj")
    assert all(p.suffix == ".obj" for p in ex.mesh_paths)
    bullet = PyBulletUrdf(ex.urdf_path)
    try:
        assert len(bullet.visual_files()) == 5
    finally:
        bullet.close()
    with pytest.raises(SelfModelError, match="mesh format must be one of stl, obj"):
        export_urdf(tree_model(), tmp_path / "u", 16, robot_name="tree", mesh_format="dae")


def test_a_paper_model_has_no_parts_to_export(tmp_path):
    norm = Normalizer((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84), (-1.0,), (1.0,))
    model = LearnedSelfModel(PaperSDFNet(1), norm, ("a",), "paper")
    with pytest.raises(SelfModelError, match="paper-preset model has no parts or joints"):
        export_urdf(model, tmp_path / "p", 16, robot_name="p")
    assert not (tmp_path / "p").exists()


# ----------------------------------------------------------------------------------------
# belief meshes
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".glb", ".ply", ".obj"])
def test_write_belief_mesh(box_arm_run, tmp_path, suffix):
    model = LearnedSelfModel.load(box_arm_run)
    q = np.array([0.4])
    path = tmp_path / f"belief{suffix}"
    mesh = write_belief_mesh(model, q, path, 24)
    back = trimesh.load(path, force="mesh", process=False)
    ref = model.mesh(q, resolution=24)
    assert len(back.faces) == len(ref.faces) == len(mesh.faces)
    np.testing.assert_allclose(np.sort(back.vertices, axis=0), np.sort(np.asarray(ref.vertices), axis=0), atol=1e-6)
    assert back.is_watertight and back.volume > 0  # outward winding
    with pytest.raises(SelfModelError, match="output file exists"):
        write_belief_mesh(model, q, path, 24)
    write_belief_mesh(model, [0.0], path, 24, overwrite=True)


def test_write_belief_mesh_refuses_bad_input(box_arm_run, tmp_path):
    model = LearnedSelfModel.load(box_arm_run)
    for q, path, says in (([0.0], tmp_path / "a.stl", "must end in .glb, .ply, .obj"),
                          ([0.0, 1.0], tmp_path / "a.ply", "needs 1 joint values"),
                          ([math.pi], tmp_path / "a.ply", "joint turn = 3.1416 rad is outside its limits"),
                          ([np.nan], tmp_path / "a.ply", "NaN or infinity")):
        with pytest.raises(SelfModelError, match=says):
            write_belief_mesh(model, q, path, 16)
    assert not any(tmp_path.iterdir())
