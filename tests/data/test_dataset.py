import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import small_rig
from selfmodel.data import Dataset, make_split, read_ply
from selfmodel.data.collect_job import collect_dataset
from selfmodel.data.format import list_shards
from selfmodel.errors import SelfModelError


def _collect(out, robot, n, **kw):
    return collect_dataset(out, robot, n, rig=small_rig(), shard_size=kw.pop("shard_size", 5), progress=False, **kw)


def test_dataset_api(tmp_path, wx200):
    ds = _collect(tmp_path / "d", wx200, 12, seed=3)
    assert len(ds) == 12 and ds.dof == 4
    p = ds[4]
    assert p.points_m.shape == (1024, 3) and p.normals.shape == (1024, 3)
    assert p.joints_rad.shape == (4,) and p.T_world_link.shape == (wx200.num_links, 4, 4)
    np.testing.assert_allclose(p.ee_m, wx200.ee_position(p.joints_rad), atol=1e-9)
    np.testing.assert_allclose(p.T_world_link, wx200.link_transforms(p.joints_rad), atol=1e-6)
    assert np.all(ds.normalizer.inside_bounds(p.points_m))
    # vectorized gathering equals indexing
    idx = [11, 0, 7]
    g = ds.gather("points_m", idx)
    for k, i in enumerate(idx):
        np.testing.assert_allclose(g[k], ds[i].points_m)
    assert ds.joints_rad.shape == (12, 4)
    assert ds.robot_spec.name == "wx200" and ds.bounds_m[1][2] == 0.84
    sp = ds.split
    assert sorted(np.concatenate([sp["train"], sp["val"], sp["test"]]).tolist()) == list(range(12))
    with pytest.raises(IndexError):
        ds[12]


def test_split_is_90_5_5_and_stable_under_append():
    a = make_split(200, seed=0)
    assert [len(a[k]) for k in ("train", "val", "test")] == [180, 10, 10]
    b = make_split(260, seed=0)
    for k in a:
        assert set(a[k]) <= set(b[k])
    assert make_split(200, seed=1)["test"] != a["test"]


def test_determinism_across_workers(tmp_path, wx200):
    a = _collect(tmp_path / "a", wx200, 10, seed=9, workers=1)
    b = _collect(tmp_path / "b", wx200, 10, seed=9, workers=2)
    np.testing.assert_array_equal(a.gather("points_m", range(10)), b.gather("points_m", range(10)))
    np.testing.assert_array_equal(a.joints_rad, b.joints_rad)
    c = _collect(tmp_path / "c", wx200, 10, seed=10)
    assert not np.array_equal(a.joints_rad, c.joints_rad)


def test_refuses_to_overwrite_and_overwrites_on_request(tmp_path, wx200):
    out = tmp_path / "d"
    _collect(out, wx200, 5)
    before = (out / "dataset.json").read_text()
    with pytest.raises(SelfModelError, match="already exists"):
        _collect(out, wx200, 5)
    assert (out / "dataset.json").read_text() == before and len(Dataset(out)) == 5
    ds = _collect(out, wx200, 6, overwrite=True, seed=1)
    assert len(ds) == 6 and ds.seed == 1


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path, wx200):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(SelfModelError, match="not empty"):
        _collect(out, wx200, 3)
    with pytest.raises(SelfModelError, match="not a selfmodel dataset"):
        _collect(out, wx200, 3, overwrite=True)
    assert (out / "thesis.tex").read_text() == "precious"


def test_resume_extends_and_rejects_other_settings(tmp_path, wx200):
    out = tmp_path / "d"
    _collect(out, wx200, 7, seed=2)
    ds = _collect(out, wx200, 13, seed=2, resume=True)
    full = _collect(tmp_path / "full", wx200, 13, seed=2)
    np.testing.assert_array_equal(ds.gather("points_m", range(13)), full.gather("points_m", range(13)))
    with pytest.raises(SelfModelError, match="different seed"):
        _collect(out, wx200, 20, seed=3, resume=True)


def test_resume_after_a_kill(tmp_path, small_rig_json):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "selfmodel.cli", "collect", "--out", str(out), "--poses", "60",
           "--rig", str(small_rig_json), "--shard-size", "4", "--seed", "5", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list_shards(out)) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(list_shards(out))
    assert 2 <= n_before < 15, "the collection was not interrupted mid-way"
    saved = {s: np.load(p / "points_q.npy") for s, _, p in list_shards(out)}
    from selfmodel.cli import main

    assert main(cmd[3:-1] + ["--resume", "--quiet"]) == 0
    ds = Dataset(out)
    assert len(ds) == 60
    assert not any(p.name.startswith(".tmp") for p in (out / "shards").iterdir())
    # finished shards were kept as they were, and the result equals an uninterrupted run
    for s, _, p in list_shards(out):
        if s in saved:
            np.testing.assert_array_equal(np.load(p / "points_q.npy"), saved[s])
    assert main(["collect", "--out", str(tmp_path / "ref"), "--poses", "60", "--rig", str(small_rig_json),
                 "--shard-size", "4", "--seed", "5", "--quiet"]) == 0
    np.testing.assert_array_equal(ds.gather("points_m", range(60)), Dataset(tmp_path / "ref").gather("points_m", range(60)))


def test_ply_export_round_trip(tmp_path, wx200):
    ds = _collect(tmp_path / "d", wx200, 3)
    path = ds.export_ply(2, tmp_path / "p.ply")
    P, N = read_ply(path)
    np.testing.assert_allclose(P, ds[2].points_m, atol=1e-6)
    np.testing.assert_allclose(N, ds[2].normals, atol=1e-3)


def test_truncated_or_missing_files_give_clear_errors(tmp_path, wx200):
    out = tmp_path / "d"
    _collect(out, wx200, 5, shard_size=5)
    f = list_shards(out)[0][2] / "points_q.npy"
    f.write_bytes(f.read_bytes()[:1000])
    with pytest.raises(SelfModelError, match="truncated"):
        Dataset(out)[0]
    (out / "dataset.json").write_text("{oops")
    with pytest.raises(SelfModelError, match="cannot read"):
        Dataset(out)
    (out / "dataset.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(SelfModelError, match="not a selfmodel dataset"):
        Dataset(out)
    with pytest.raises(SelfModelError, match="not found"):
        Dataset(tmp_path / "nothing")
