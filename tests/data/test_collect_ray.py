"""`selfmodel collect --ray`: the same dataset, file for file, as the local worker processes.

One local Ray instance (2 CPUs) serves the whole module; a subprocess driver joins it by address."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from conftest import BOX_ARM_URDF, small_rig
from selfmodel.cli import main
from selfmodel.data import Dataset
from selfmodel.data.collect_job import ShardJob, collect_dataset
from selfmodel.data.collect_ray import RayBackend, collect_dataset_ray
from selfmodel.data.format import list_shards
from selfmodel.errors import SelfModelError
from selfmodel.robots import RobotSpec, load_robot

POSES, SHARD, SEED = 20, 5, 7


@pytest.fixture(scope="module")
def ray_address():
    before = signal.getsignal(signal.SIGTERM)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    signal.signal(signal.SIGTERM, before)  # ray.init makes SIGTERM exit the test process
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def box_arm(tmp_path_factory):
    d = tmp_path_factory.mktemp("box_arm_ray")
    urdf = d / "box_arm.urdf"
    urdf.write_text(BOX_ARM_URDF)
    spec = RobotSpec(name="box_arm", urdf_path=str(urdf), active_joints=("turn",), ee_link="arm",
                     ee_offset_m=(0.3, 0.0, 0.05), bounds_m=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84)))
    robot = load_robot(spec)
    yield robot
    robot.close()


@pytest.fixture(scope="module")
def local_20(box_arm, tmp_path_factory):
    """20 poses collected by 2 local worker processes."""
    out = tmp_path_factory.mktemp("local") / "d"
    collect_dataset(out, box_arm, POSES, rig=small_rig(), seed=SEED, shard_size=SHARD, workers=2, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_same_files(a: Path, b: Path) -> None:
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb)
    assert any(k.endswith("points_q.npy") for k in fa) and "split.json" in fa and "dataset.json" in fa
    for k in fa:
        assert fa[k] == fb[k], f"{k} differs"


def test_ray_collects_the_same_files_as_local_workers(ray_address, box_arm, local_20, tmp_path):
    out = tmp_path / "ray"
    ds = collect_dataset_ray(out, box_arm, POSES, rig=small_rig(), seed=SEED, shard_size=SHARD, workers=2,
                             progress=False)
    assert len(ds) == POSES and len(list_shards(out)) == POSES // SHARD
    _assert_same_files(local_20, out)
    assert json.loads((out / "split.json").read_text()) == json.loads((local_20 / "split.json").read_text())
    assert ray.is_initialized()  # the caller's connection is left open
    # another seed gives other poses (the comparison above can fail)
    other = collect_dataset_ray(tmp_path / "other", box_arm, SHARD, rig=small_rig(), seed=SEED + 1, shard_size=SHARD,
                                progress=False)
    assert not np.array_equal(other.joints_rad, ds.joints_rad[:SHARD])


def test_ray_resume_equals_one_go(ray_address, box_arm, local_20, tmp_path):
    out = tmp_path / "d"
    kw = dict(rig=small_rig(), seed=SEED, shard_size=SHARD, progress=False)
    assert len(collect_dataset_ray(out, box_arm, 10, **kw)) == 10
    first = _files(out / "shards")
    ds = collect_dataset_ray(out, box_arm, POSES, resume=True, **kw)
    assert len(ds) == POSES
    assert all(_files(out / "shards")[k] == v for k, v in first.items())  # finished shards kept as they were
    _assert_same_files(local_20, out)


def test_a_killed_ray_collection_resumes(ray_address, box_arm, tmp_path):
    """A driver joins the cluster by address, is stopped by SIGTERM mid-way, and --resume finishes the job."""
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(small_rig().to_dict()))
    args = ["collect", "--robot", box_arm.spec.urdf_path, "--joints", "turn", "--ee-link", "arm", "--rig", str(rig),
            "--poses", "60", "--shard-size", "3", "--seed", "4", "--quiet", "--ray", ray_address]
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "selfmodel.cli", *args, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list_shards(out)) < 2 and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    n_before = len(list_shards(out))
    assert 2 <= n_before < 20, "the collection was not interrupted mid-way"
    assert err.strip().splitlines()[-1].startswith("selfmodel: error: interrupted: ") and "--resume" in err
    assert not [p.name for p in (out / "shards").iterdir() if p.name.startswith(".tmp")]
    saved = {p.name: _files(p) for _, _, p in list_shards(out)}
    assert main([*args, "--out", str(out), "--resume"]) == 0
    for name, files in saved.items():  # whole shards, kept as they were
        assert _files(out / "shards" / name) == files
    assert main([*args, "--out", str(tmp_path / "one_go")]) == 0
    _assert_same_files(tmp_path / "one_go", out)
    assert Dataset(out).verify_checksums()["mismatches"] == []


def test_a_task_error_comes_back_as_one_line(ray_address, box_arm, local_20, tmp_path):
    m = json.loads((local_20 / "dataset.json").read_text())
    job = ShardJob(robot=m["robot"], urdf_sha256="0" * 64, rig=m["rig"], bounds_m=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84)),
                   seed=SEED, damage={"kind": "intact"})
    out = tmp_path / "d"
    out.mkdir()
    (out / "dataset.json").write_text(json.dumps(m))

    class Bar:
        def update(self, n):
            raise AssertionError("no shard may be written")

    with RayBackend() as backend, pytest.raises(SelfModelError, match="differs from the one the dataset records"):
        backend.run(job, [(0, SHARD)], out, Bar())
    assert list_shards(out) == []


def test_without_ray_the_flag_gives_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "2", "--ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['selfmodel: error: --ray needs Ray, which is not installed: pip install "selfmodel[ray]"']
    assert not out.exists()  # refused before anything was written
