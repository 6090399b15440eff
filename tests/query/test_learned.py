import shutil

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.query.meshing import mesh_from_sdf, model_mesh


def test_gradients_flow_to_points_and_joints(box_arm_run, box_arm_dataset):
    from selfmodel.data import Dataset

    m = LearnedSelfModel.load(box_arm_run)
    pose = Dataset(box_arm_dataset)[0]
    # on the arm (the base box ends at z = 0.1) and away from the joint axis, where the
    # surface does not change with the joint angle
    pts = pose.points_m
    on_arm = pts[(pts[:, 2] > 0.14) & (np.linalg.norm(pts[:, :2], axis=1) > 0.1)][:50]
    assert len(on_arm) == 50
    p = torch.tensor(on_arm, dtype=torch.float32, requires_grad=True)
    q = torch.tensor(pose.joints_rad, dtype=torch.float32, requires_grad=True)
    d = m.sdf(p, q)
    gp, gq = torch.autograd.grad(d.sum(), [p, q])
    assert torch.all(gp.abs().sum(-1) > 0) and gq.abs().sum() > 0


def test_batched_equals_singles_and_numpy(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.4, 0.4, (3, 50, 3))
    q = rng.uniform(-1, 1, (3, 1))
    batched = m.sdf(p, q)
    assert isinstance(batched, np.ndarray) and batched.shape == (3, 50)
    for i in range(3):
        np.testing.assert_allclose(batched[i], m.sdf(p[i], q[i]), atol=1e-6)


def test_points_outside_the_bounds(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    inside = np.array([[0.45, 0.0, 0.3]])
    outside = np.array([[0.65, 0.0, 0.3]])
    np.testing.assert_allclose(m.sdf(outside, [0.0]), m.sdf(inside, [0.0]) + 0.2, atol=1e-6)


def test_bad_input(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    with pytest.raises(SelfModelError):
        m.sdf(np.zeros((4, 3)), [0.1, 0.2])
    with pytest.raises(SelfModelError):
        m.sdf(np.full((4, 3), np.nan), [0.1])
    with pytest.raises(SelfModelError):
        m.sdf(np.zeros((4, 3)), [np.inf])


def test_missing_corrupted_and_pickled_weights(box_arm_run, tmp_path):
    bad = tmp_path / "run"
    shutil.copytree(box_arm_run, bad)
    (bad / "weights.safetensors").unlink()
    with pytest.raises(SelfModelError, match="missing weights"):
        LearnedSelfModel.load(bad)
    (bad / "weights.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(SelfModelError, match="corrupted or unreadable"):
        LearnedSelfModel.load(bad)
    # a pickle is never loaded (no code from files)
    torch.save({"evil": torch.zeros(1)}, bad / "weights.safetensors")
    with pytest.raises(SelfModelError, match="corrupted or unreadable"):
        LearnedSelfModel.load(bad)
    with pytest.raises(SelfModelError, match="not a selfmodel run"):
        LearnedSelfModel.load(tmp_path)


def test_model_with_a_dataset_of_another_robot(box_arm_run, tmp_path, wx200):
    from conftest import small_rig
    from selfmodel.cli import main
    from selfmodel.data.collect_job import collect_dataset

    other = collect_dataset(tmp_path / "wx", wx200, 2, rig=small_rig(), progress=False)
    assert main(["eval", "--run", str(box_arm_run), "--data", str(other.path), "--quiet"]) == 2


def test_coarse_to_fine_mesh_equals_dense_on_a_sphere():
    def sphere(p):
        return (p - torch.tensor([0.05, -0.02, 0.3])).norm(dim=-1) - 0.12

    lo, hi = (-0.45, -0.45, 0.0), (0.45, 0.45, 0.84)
    fine = mesh_from_sdf(sphere, lo, hi, resolution=96, coarse_factor=4)
    dense = mesh_from_sdf(sphere, lo, hi, resolution=96, coarse_factor=1)
    assert abs(fine.area - dense.area) / dense.area < 1e-3
    assert abs(fine.area - 4 * np.pi * 0.12**2) / (4 * np.pi * 0.12**2) < 0.01
    d = sphere(torch.as_tensor(fine.vertices, dtype=torch.float32)).abs().max()
    assert d < 1e-3
    assert fine.is_watertight


def test_belief_mesh_and_eval(box_arm_run, tmp_path):
    from selfmodel.cli import main

    m = LearnedSelfModel.load(box_arm_run)
    mesh = model_mesh(m, [0.2], resolution=64)
    assert len(mesh.faces) > 100
    assert main(["eval", "--run", str(box_arm_run), "--poses", "1", "--resolution", "64", "--quiet"]) == 0
    import json

    res = json.loads((box_arm_run / "eval.json").read_text())
    s = res["summary"]
    for k in ("chamfer_true", "chamfer_obs", "nn_chamfer_true", "random_chamfer_true", "sdf_mae_near", "iou", "mesh_seconds"):
        assert k in s and np.isfinite(s[k]["mean"])
    assert (box_arm_run / "eval.md").read_text().startswith("Evaluation")
