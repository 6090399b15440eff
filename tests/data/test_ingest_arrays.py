"""`selfmodel.data.ingest_arrays`: clouds from the user's own capture code become the same dataset
as from files; NaN, infinity and wrong shapes are refused before anything is written."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from selfmodel.collect.fusion import angle_deg
from selfmodel.data import Dataset, ingest_arrays
from selfmodel.errors import SelfModelError
from selfmodel.robots import load_robot


@pytest.fixture(scope="module")
def source(box_arm_dataset):
    """Three simulated poses of the box arm (what a user's capture code would hand over)."""
    ds = Dataset(box_arm_dataset)
    robot = load_robot(ds.robot_spec)
    yield robot, [ds[i] for i in range(3)]
    robot.close()


def test_round_trip_keeps_points_normals_and_joints(source, tmp_path):
    robot, poses = source
    out = tmp_path / "out"
    ds = ingest_arrays([p.points_m for p in poses], np.stack([p.joints_rad for p in poses]), robot, out=out,
                       normals_list=[p.normals for p in poses], ee_m=np.stack([p.ee_m for p in poses]),
                       points_per_pose=1024, progress=False)
    assert ds.path == out and len(ds) == 3 and ds.points_per_pose == 1024
    assert ds.manifest["source"] == "ingest:arrays" and ds.manifest["ingest"]["normals_given"]
    for i, p in enumerate(poses):
        got = ds[i]
        np.testing.assert_array_equal(got.joints_rad, p.joints_rad)
        np.testing.assert_allclose(got.ee_m, p.ee_m)
        d, k = cKDTree(p.points_m).query(got.points_m)
        assert d.max() < 2e-5  # every stored point is a given point (quantized on disk)
        assert np.max(angle_deg(got.normals / np.linalg.norm(got.normals, axis=1, keepdims=True), p.normals[k])) < 1.0


def test_torch_clouds_without_normals_get_outward_ones(source, tmp_path):
    robot, poses = source
    pts = torch.stack([torch.as_tensor(p.points_m) for p in poses])  # one (P, N, 3) tensor
    q = torch.as_tensor(np.stack([p.joints_rad for p in poses]))
    ds = ingest_arrays(pts, q, robot, out=tmp_path / "out", points_per_pose=1024, progress=False)
    for i, p in enumerate(poses):
        got = ds[i]
        np.testing.assert_array_equal(got.joints_rad, p.joints_rad)
        assert np.all(np.isnan(got.ee_m))
        _, k = cKDTree(p.points_m).query(got.points_m)
        angle = angle_deg(got.normals / np.linalg.norm(got.normals, axis=1, keepdims=True), p.normals[k])
        assert np.median(angle) < 20 and np.mean(angle > 90) < 0.05


def test_bad_arrays_are_refused_before_anything_is_written(source, tmp_path):
    robot, poses = source
    pts = [p.points_m.copy() for p in poses]
    q = np.stack([p.joints_rad for p in poses])
    out = tmp_path / "out"
    nan = [a.copy() for a in pts]
    nan[1][5, 2] = np.nan
    inf_q = q.copy()
    inf_q[2, 0] = np.inf
    cases = [
        (dict(points_list=nan, joints=q), "points_list[1] holds 1 point(s) with NaN or infinity"),
        (dict(points_list=pts, joints=inf_q), "NaN or infinity"),
        (dict(points_list=[a[:, :2] for a in pts], joints=q), "points_list[0] must be an (N, 3) array"),
        (dict(points_list=pts, joints=q[:2]), "one row per cloud (3)"),
        (dict(points_list=pts, joints=np.zeros((3, 2))), "box_arm has 1 active joints"),
        (dict(points_list=pts, joints=q, normals_list=[a[:10] for a in pts]), "normals_list[0] has shape"),
        (dict(points_list=pts, joints=q, normals_list=[np.zeros_like(a) for a in pts]), "zero vectors"),
        (dict(points_list=[], joints=np.zeros((0, 1))), "no poses"),
        (dict(points_list=pts, joints=q, ee_m=np.zeros((3, 2))), "ee_m must be"),
        (dict(points_list=["cloud"] * 3, joints=q), "points_list[0] must be an array of numbers"),
    ]
    for kw, needle in cases:
        with pytest.raises(SelfModelError) as e:
            ingest_arrays(robot=robot, out=out, progress=False, **kw)
        assert needle in str(e.value), (needle, str(e.value))
        assert not out.exists()


def test_an_existing_dataset_is_replaced_only_when_asked(source, tmp_path):
    robot, poses = source
    pts, q = [p.points_m for p in poses], np.stack([p.joints_rad for p in poses])
    out = tmp_path / "out"
    ingest_arrays(pts, q, robot, out=out, points_per_pose=256, progress=False)
    before = (out / "dataset.json").read_bytes()
    with pytest.raises(SelfModelError, match="already exists"):
        ingest_arrays(pts[:2], q[:2], robot, out=out, points_per_pose=256, progress=False)
    assert (out / "dataset.json").read_bytes() == before and len(Dataset(out)) == 3
    assert len(ingest_arrays(pts[:2], q[:2], robot, out=out, points_per_pose=256, overwrite=True, progress=False)) == 2
