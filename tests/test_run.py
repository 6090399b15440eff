"""The run folder: the names the train loop writes, the typed record it reads back, and one
clear line for every malformed run.json."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from selfmodel.data import Dataset
from selfmodel.errors import SelfModelError
from selfmodel.run import RUN_FORMAT, RunFolder, RunRecord


def test_the_train_loop_writes_the_files_the_run_folder_names(box_arm_run, box_arm_dataset):
    run = RunFolder(box_arm_run)
    assert run.exists() and run.weights.is_file() and run.metrics.is_file() and run.checkpoint.is_file()
    assert run.damage == box_arm_run.parent / f"{box_arm_run.name}-damage"
    assert run.snapshot(12.4) == box_arm_run / "snapshots" / "weights-00012s.safetensors"
    files, folders = run.owned()
    assert run.record in files and run.weights in files and run.ee_head in files and run.report in files
    assert run.tasks in folders and run.figures in folders
    rec = run.read()
    ds = Dataset(box_arm_dataset)
    assert isinstance(rec, RunRecord) and rec.folder == box_arm_run and rec.run == run
    assert rec.preset == "fast" and rec.joint_names == ("turn",) and rec.robot.name == "box_arm"
    assert rec.normalizer == ds.normalizer
    assert rec.dataset_path == ds.path.resolve()
    assert {k: list(v) for k, v in rec.split.items()} == {k: v.tolist() for k, v in ds.split.items()}
    assert rec.status.done and rec.status.step == 250 and rec.status.seconds > 0
    assert rec.get("train_config")["preset"] == "fast" and rec.get("nothing", 7) == 7


@pytest.mark.parametrize("field, value, says", [
    ("split", {"train": [0, 1], "val": "all"}, "split"),
    ("split", {"train": [0, -1], "val": [], "test": []}, "split 'train'"),
    ("status", {"seconds": 1.0}, "status"),
    ("normalizer", {"bounds_min_m": [0, 0, 0]}, "normalizer"),
    ("joint_names", ["turn", "extra"], "joint_names"),
    ("preset", 3, "preset"),
    ("robot", [], "robot"),
    ("dataset", {"path": 5}, "dataset"),
    ("init_from", ["../run"], "init_from"),
])
def test_a_malformed_record_is_one_line(box_arm_run, tmp_path, field, value, says):
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("snapshots", "*.safetensors"))
    rec = json.loads((run / "run.json").read_text())
    rec[field] = value
    (run / "run.json").write_text(json.dumps(rec))
    with pytest.raises(SelfModelError) as e:
        RunFolder(run).read()
    msg = str(e.value)
    assert "is malformed" in msg and says in msg and "\n" not in msg and str(run / "run.json") in msg


def test_missing_and_foreign_records(tmp_path):
    with pytest.raises(SelfModelError, match="not found"):
        RunFolder(tmp_path / "nope").read()
    with pytest.raises(SelfModelError, match="no run.json"):
        RunFolder(tmp_path).read()
    (tmp_path / "run.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(SelfModelError, match="not a selfmodel run record"):
        RunFolder(tmp_path).read()
    (tmp_path / "run.json").write_text(json.dumps({"format": RUN_FORMAT, "preset": "fast"}))
    with pytest.raises(SelfModelError, match="lacks the field"):
        RunFolder(tmp_path).read()


def test_a_relative_dataset_path_is_read_from_the_run_folder(box_arm_run, tmp_path):
    run = tmp_path / "runs" / "box"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("snapshots", "*.safetensors"))
    rec = json.loads((run / "run.json").read_text())
    rec["dataset"]["path"] = "../../data"
    del rec["dataset"]["absolute_path"]  # else that one, which holds the dataset, is taken
    RunFolder(run).write(rec)
    assert RunFolder(run).read().dataset_path == (tmp_path / "data").resolve()
    assert np.isclose(RunFolder(run).read().status.seconds, rec["status"]["seconds"])


def test_paths_are_stored_relative_to_the_run_folder_and_absolute_ones_still_read(box_arm_run, tmp_path):
    """init_from (the run an adapted run started from) is read from the run folder when
    relative; records of older runs, which stored it absolute, read as they are."""
    run = tmp_path / "runs" / "adapted"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("snapshots", "*.safetensors"))
    folder = RunFolder(run)
    original = tmp_path / "runs" / "original"
    assert folder.relative_path(original) == "../original"
    assert folder.resolve_path("../original") == original.resolve()
    assert folder.relative_path(run) == "." and folder.resolve_path(".") == run.resolve()
    rec = json.loads(folder.record.read_text())
    assert "init_from" not in rec and folder.read().init_from is None
    for stored in (folder.relative_path(original), str(original.resolve())):
        folder.write({**rec, "init_from": stored})
        assert folder.read().init_from == original.resolve(), stored
    moved = tmp_path / "elsewhere" / "runs" / "adapted"
    shutil.copytree(run, moved)
    folder.write({**rec, "init_from": "../original"})
    shutil.copy(folder.record, moved / "run.json")
    assert RunFolder(moved).read().init_from == (tmp_path / "elsewhere" / "runs" / "original").resolve()


def test_the_train_loop_stores_init_from_relative_to_the_run(box_arm_run, box_arm_dataset, tmp_path):
    from selfmodel.train import preset_config, train

    out = tmp_path / "runs" / "adapted"
    cfg = preset_config("fast", steps=1, poses_per_step=4, points_per_pose=256, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    train(box_arm_dataset, out, cfg, progress=False, init_from=box_arm_run)
    stored = json.loads(RunFolder(out).record.read_text())["init_from"]
    assert stored == RunFolder(out).relative_path(box_arm_run) and not stored.startswith("/")
    assert RunFolder(out).read().init_from == box_arm_run.resolve()
