"""Runs that survive moving their dataset (issue 11, item 6): run.json keeps the dataset's path
relative to the run folder (and the absolute one it had), and every command that reads a run's
dataset takes ``--data DIR`` to re-point it, refusing a dataset other than the one trained on."""

from __future__ import annotations

import json
import shutil

import pytest

from selfmodel.cli import main
from selfmodel.errors import SelfModelError
from selfmodel.run import RunFolder

#: Every command that reads a run's dataset (diagnose names its intact reference --intact).
READS_THE_DATASET = ("eval", "ee-head", "task", "view", "render", "report", "damage-experiment")


def _one_line_error(capsys, argv, says):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "Traceback" not in err
    assert len(err.splitlines()) == 1 and err.startswith("selfmodel: error:"), err
    assert says in err, err
    return err


@pytest.fixture(scope="module")
def project(box_arm_dataset, tmp_path_factory):
    """PROJECT/data (a copy of the box-arm dataset) and PROJECT/runs/box, trained on it."""
    from selfmodel.train import preset_config, train

    root = tmp_path_factory.mktemp("moved")
    shutil.copytree(box_arm_dataset, root / "project" / "data")
    cfg = preset_config("fast", steps=20, poses_per_step=4, points_per_pose=256, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    train(root / "project" / "data", root / "project" / "runs" / "box", cfg, progress=False)
    return root


@pytest.fixture(scope="module")
def other_dataset(box_arm_dataset, tmp_path_factory):
    """Another dataset of the same robot (other seed, other size): not the run's."""
    from conftest import small_rig
    from selfmodel.data import Dataset
    from selfmodel.data.collect_job import collect_dataset

    ds = Dataset(box_arm_dataset)
    return collect_dataset(tmp_path_factory.mktemp("other") / "data", ds.robot, 6, rig=small_rig(points=512), seed=3,
                           progress=False).path


def test_the_record_keeps_the_path_relative_to_the_run(project):
    run = project / "project" / "runs" / "box"
    entry = json.loads((run / "run.json").read_text())["dataset"]
    assert entry["path"] == "../../data"
    assert entry["absolute_path"] == str((project / "project" / "data").resolve())
    assert len(entry["manifest_sha256"]) == 64
    assert RunFolder(run).read().dataset_path == (project / "project" / "data").resolve()


def test_a_moved_run_and_dataset_still_evaluate_and_data_repoints(project, other_dataset, capsys, tmp_path):
    # the run and its dataset move together: the relative path finds it (the absolute one is gone)
    moved = tmp_path / "elsewhere" / "project"
    shutil.copytree(project / "project", moved)
    shutil.rmtree(project / "project")
    run = moved / "runs" / "box"
    try:
        assert RunFolder(run).read().dataset_path == (moved / "data").resolve()
        assert main(["eval", "--run", str(run), "--poses", "1", "--resolution", "24", "--quiet"]) == 0
        assert json.loads((run / "eval.json").read_text())["summary"]["chamfer_true"]["mean"] > 0
        capsys.readouterr()

        # now the dataset alone moves: one line saying so, and --data re-points the run
        data = tmp_path / "archive" / "box-data"
        data.parent.mkdir()
        (moved / "data").rename(data)
        _one_line_error(capsys, ["eval", "--run", str(run), "--poses", "1", "--quiet"], "pass --data DIR")
        assert main(["eval", "--run", str(run), "--data", str(data), "--poses", "1", "--resolution", "24",
                     "--quiet"]) == 0
        assert main(["ee-head", "--run", str(run), "--data", str(data), "--steps", "20"]) == 0
        assert (run / "ee_head.safetensors").is_file()
        assert main(["render", "--run", str(run), "--data", str(data), "--pose", "0", "--size", "32", "32",
                     "--resolution", "16", "--views", "front"]) == 0
        assert (run / "renders" / "belief_vs_true.png").is_file()
        capsys.readouterr()

        # a different dataset is refused, by every command, in one line, before anything is written
        (run / "eval.json").unlink()
        for argv in (["eval", "--run", str(run), "--poses", "1", "--quiet"],
                     ["ee-head", "--run", str(run), "--steps", "5"],
                     ["render", "--run", str(run), "--pose", "0", "--overwrite"],
                     ["report", "--run", str(run), "--no-renders"],
                     ["view", "--run", str(run), "--port", "0", "--seconds", "0"],
                     ["task", "touch-any", "--run", str(run), "--n", "1", "--quiet"],
                     ["damage-experiment", "--run", str(run), "--quiet"]):
            _one_line_error(capsys, argv + ["--data", str(other_dataset)], "is not the dataset the run")
        assert not (run / "eval.json").exists() and not (run / "report.html").exists()
        assert not RunFolder(run).damage.exists()
        _one_line_error(capsys, ["eval", "--run", str(run), "--data", str(tmp_path / "nothing")], "no dataset at")
    finally:
        shutil.copytree(moved, project / "project")  # the module's other tests keep their layout
        if not (project / "project" / "data").exists():
            shutil.copytree(tmp_path / "archive" / "box-data", project / "project" / "data")


def test_the_library_refuses_another_dataset(project, other_dataset):
    from selfmodel.query.open import open_run
    from selfmodel.tasks.experiment import load_subject

    run = project / "project" / "runs" / "box"
    with pytest.raises(SelfModelError, match="is not the dataset the run"):
        open_run(run, data=other_dataset)
    with pytest.raises(SelfModelError, match="is not the dataset the run"):
        load_subject(run, data=other_dataset)
    model, robot, ds = open_run(run, data=project / "project" / "data")
    assert ds.path == project / "project" / "data"
    robot.close()


def test_only_the_run_moved_falls_back_to_the_absolute_path(project, tmp_path):
    run = tmp_path / "far" / "away" / "box"
    shutil.copytree(project / "project" / "runs" / "box", run)
    assert RunFolder(run).read().dataset_path == (project / "project" / "data").resolve()
    assert main(["eval", "--run", str(run), "--poses", "1", "--resolution", "24", "--quiet"]) == 0


def test_a_record_with_only_an_absolute_path_still_reads(project, tmp_path):
    run = tmp_path / "old"
    shutil.copytree(project / "project" / "runs" / "box", run)
    rec = json.loads((run / "run.json").read_text())
    rec["dataset"] = {k: v for k, v in rec["dataset"].items() if k != "absolute_path"}
    rec["dataset"]["path"] = str((project / "project" / "data").resolve())  # as runs before relative paths
    RunFolder(run).write(rec)
    assert RunFolder(run).read().dataset_folder() == (project / "project" / "data").resolve()


@pytest.mark.parametrize("cmd", READS_THE_DATASET)
def test_every_command_that_reads_the_dataset_takes_data(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"] if cmd != "task" else [cmd, "touch-any", "--help"])
    assert e.value.code == 0
    assert "--data" in capsys.readouterr().out
