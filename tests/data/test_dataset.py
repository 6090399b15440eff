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
from selfmodel.data.format import MANIFEST, list_shards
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


def test_resume_accepts_the_same_urdf_elsewhere_and_rejects_another(tmp_path, wx200):
    """A dataset collected by another install of the package (its built-in URDF at another
    path, the same file) resumes; a URDF with other content does not."""
    out = tmp_path / "d"
    _collect(out, wx200, 5, seed=2)
    man = json.loads((out / MANIFEST).read_text())
    man["robot"]["urdf_path"] = "/elsewhere/site-packages/selfmodel/robots/assets/wx200.urdf"
    (out / MANIFEST).write_text(json.dumps(man))
    assert len(_collect(out, wx200, 8, seed=2, resume=True)) == 8
    # the stored path stays, and a resume that adds nothing leaves dataset.json as it was
    before = (out / MANIFEST).read_bytes()
    assert json.loads(before)["robot"]["urdf_path"].startswith("/elsewhere/")
    _collect(out, wx200, 8, seed=2, resume=True)
    assert (out / MANIFEST).read_bytes() == before
    man = json.loads(before)
    man["urdf_sha256"] = "0" * 64
    (out / MANIFEST).write_text(json.dumps(man))
    with pytest.raises(SelfModelError, match="different urdf_sha256"):
        _collect(out, wx200, 10, seed=2, resume=True)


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


# ----------------------------------------------------------------------------------------
# bad data on disk: refused on open, and never written
# ----------------------------------------------------------------------------------------
def _npy(out: Path, shard: int, stem: str) -> Path:
    return list_shards(out)[shard][2] / f"{stem}.npy"


@pytest.mark.parametrize("damage", ["truncated", "empty", "deleted", "longer", "other shape", "other dtype"])
def test_every_shard_file_is_checked_on_open(tmp_path, wx200, damage):
    out = tmp_path / "d"
    _collect(out, wx200, 6, shard_size=3)
    f = _npy(out, 1, "points_q")  # the second shard, which a summary never reads
    if damage == "truncated":
        os.truncate(f, 200)
    elif damage == "empty":
        f.write_bytes(b"")
    elif damage == "deleted":
        f.unlink()
    elif damage == "longer":
        f.write_bytes(f.read_bytes() + b"\0" * 16)
    elif damage == "other shape":
        np.save(f, np.load(f)[:, :100])
    else:
        np.save(f, np.load(f).astype(np.int32))
    says = {"truncated": "truncated", "empty": "truncated", "deleted": "lacks points_q.npy", "longer": "bytes",
            "other shape": "the manifest implies", "other dtype": "the manifest implies"}[damage]
    with pytest.raises(SelfModelError, match=says):
        Dataset(out)


def test_non_finite_joints_are_refused_on_open(tmp_path, wx200):
    out = tmp_path / "d"
    _collect(out, wx200, 6, shard_size=3)
    f = _npy(out, 1, "joints_rad")
    q = np.load(f)
    q[1, 2] = np.inf
    np.save(f, q)
    with pytest.raises(SelfModelError, match="pose 4 contain NaN or infinity"):
        Dataset(out)


def test_write_shard_refuses_non_finite_values_before_writing(tmp_path, wx200):
    from selfmodel.data.format import write_shard

    out = tmp_path / "d"
    ds = _collect(out, wx200, 3, shard_size=3)
    good = {"joints_rad": ds.joints_rad, "points_m": ds.gather("points_m", range(3)),
            "normals": ds.gather("normals", range(3)), "n_voxels": np.ones(3, np.int32), "ee_m": np.zeros((3, 3))}
    for field in ("joints_rad", "points_m", "normals"):
        bad = dict(good)
        bad[field] = good[field].copy()
        bad[field][1].flat[0] = np.nan
        with pytest.raises(SelfModelError, match=f"pose 4: its {field} contain NaN"):
            write_shard(out, 3, bad)
    assert [p.name for p in (out / "shards").iterdir()] == [list_shards(out)[0][2].name]


def test_full_disk_during_collect(tmp_path, small_rig_json, monkeypatch, capsys):
    import errno

    from selfmodel.cli import main
    from selfmodel.data import format as fmt

    real, calls = fmt._save_npy, []

    def fills_the_disk(path, data):
        calls.append(path)
        if len(calls) == 9:  # the second shard's second file: half of it, then ENOSPC
            path.write_bytes(b"\x93NUMPY" + b"\0" * 50)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, data)

    monkeypatch.setattr(fmt, "_save_npy", fills_the_disk)
    out = tmp_path / "d"
    argv = ["collect", "--out", str(out), "--poses", "6", "--shard-size", "2", "--rig", str(small_rig_json), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("selfmodel: error: cannot write shard poses_0000002_0000004")
    assert "No space left on device" in err and "2 of 6 poses are saved" in err
    assert [p.name for p in (out / "shards").iterdir()] == ["poses_0000000_0000002"]  # no partial shard, no temp folder
    ds = Dataset(out)
    assert len(ds) == 2 and not ds.verify_checksums()["mismatches"]
    monkeypatch.setattr(fmt, "_save_npy", real)
    assert main(argv[:-1] + ["--resume", "--quiet"]) == 0
    assert len(Dataset(out)) == 6


def test_checksums_are_written_with_each_shard_and_verified(tmp_path, small_rig_json, capsys):
    from selfmodel.cli import main

    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "4", "--shard-size", "2", "--rig", str(small_rig_json),
                 "--quiet"]) == 0
    shard = list_shards(out)[1][2]
    sums = json.loads((shard / "sha256.json").read_text())["sha256"]
    import hashlib

    assert sums["points_q.npy"] == hashlib.sha256((shard / "points_q.npy").read_bytes()).hexdigest()
    assert set(sums) == {p.name for p in shard.iterdir()} - {"sha256.json"}
    capsys.readouterr()
    assert main(["info", "--data", str(out), "--verify"]) == 0
    assert "sha256 of 14 files in 2 shards match" in capsys.readouterr().out
    # one flipped byte: same size and header, so opening passes; --verify does not
    f = shard / "normals_q.npy"
    b = bytearray(f.read_bytes())
    b[-1] ^= 1
    f.write_bytes(bytes(b))
    assert main(["info", "--data", str(out)]) == 0
    capsys.readouterr()
    assert main(["info", "--data", str(out), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("selfmodel: error: 1 file(s)")
    assert f"{shard.name}/normals_q.npy" in err
    # a dataset made before checksums: --verify says so in one line
    for _, _, d in list_shards(out):
        (d / "sha256.json").unlink()
    assert main(["info", "--data", str(out), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "carry no checksums" in err
