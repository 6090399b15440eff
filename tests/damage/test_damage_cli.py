"""The resilience commands: help, output, and bad input -> one line, non-zero, no traceback."""

import json
import shutil

import pytest

from damage_fixtures import dmg_data, one_thread, small_rig  # noqa: F401  (fixtures)
from selfmodel.cli import main
from conftest import fails_cleanly as _fails_cleanly

pytestmark = pytest.mark.usefixtures("one_thread")




@pytest.mark.parametrize("cmd", ["diagnose", "adapt", "damage-experiment"])
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_diagnose_text_and_json(dmg_data, capsys, tmp_path):
    argv = ["diagnose", "--oracle", "--intact", dmg_data["intact"], "--data", dmg_data["stuck_elbow"], "--poses", "3"]
    assert main([str(a) for a in argv]) == 0
    out = capsys.readouterr().out
    assert out.startswith("diagnosis: joint elbow is stuck at") and "cmd -> inferred" in out
    assert main([str(a) for a in argv + ["--json", "--out", tmp_path / "d.json"]]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["diagnosis"]["kind"] == "stuck" and rec["diagnosis"]["joint"] == "elbow"
    assert json.loads((tmp_path / "d.json").read_text()) == rec


def test_diagnose_bad_input(dmg_data, box_arm_dataset, box_arm_run, capsys, tmp_path):
    from selfmodel.data.collect_job import collect_dataset
    from selfmodel.robots import load_robot

    intact, stuck = dmg_data["intact"], dmg_data["stuck_elbow"]
    # an observation of another robot
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", intact, "--data", box_arm_dataset], "is of robot 'box_arm'")
    _fails_cleanly(capsys, ["diagnose", "--run", box_arm_run, "--data", stuck], "is of robot 'wx200'")
    # other scene bounds
    moved = tmp_path / "moved"
    shutil.copytree(stuck, moved)
    m = json.loads((moved / "dataset.json").read_text())
    m["normalizer"]["bounds_max_m"][2] = 1.0
    (moved / "dataset.json").write_text(json.dumps(m))
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", intact, "--data", moved], "other scene bounds")
    # too few points
    wx = load_robot("wx200")
    few = collect_dataset(tmp_path / "few", wx, 2, rig=small_rig(points=64), progress=False)
    refs = collect_dataset(tmp_path / "two", wx, 2, rig=small_rig(points=512), progress=False)
    wx.close()
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", intact, "--data", few.path], "too few points")
    # no intact reference
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--data", stuck], "needs --intact")
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", refs.path, "--data", stuck], "no intact reference")
    gone = tmp_path / "gone-run"
    shutil.copytree(box_arm_run, gone)
    r = json.loads((gone / "run.json").read_text())
    r["dataset"]["path"] = r["dataset"]["absolute_path"] = str(tmp_path / "nowhere")
    (gone / "run.json").write_text(json.dumps(r))
    _fails_cleanly(capsys, ["diagnose", "--run", gone, "--data", box_arm_dataset], "no intact reference")
    # a damaged dataset passed as intact
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", dmg_data["stick"], "--data", stuck], "records a damage")
    _fails_cleanly(capsys, ["diagnose", "--oracle", "--intact", tmp_path / "none", "--data", stuck], "not found")


def test_adapt_bad_input(box_arm_run, box_arm_dataset, dmg_data, capsys):
    _fails_cleanly(capsys, ["adapt", "--run", box_arm_run, "--data", box_arm_dataset, "--out", box_arm_run], "original run")
    _fails_cleanly(capsys, ["adapt", "--run", box_arm_run, "--data", dmg_data["stick"], "--out", box_arm_run.parent / "x"],
                   "is of robot 'wx200'")
    _fails_cleanly(capsys, ["adapt", "--run", box_arm_run, "--data", box_arm_dataset, "--out", box_arm_run.parent / "y",
                            "--epochs", "0"], "at least 1")


def test_damage_experiment_on_the_box_arm(box_arm_run, tmp_path, capsys):
    out = tmp_path / "exp"
    argv = ["damage-experiment", "--run", box_arm_run, "--out", out, "--cases", "stuck:turn:30", "stick:0.1:0.015",
            "--observations", "3", "--train-observations", "6", "--epochs", "2", "--report-every", "1",
            "--eval-poses", "2", "--resolution", "40", "--quiet"]
    assert main([str(a) for a in argv]) == 0
    md = capsys.readouterr().out
    assert "## stuck:turn:30" in md and "## stick:0.1:0.015" in md and "| epoch |" in md
    rec = json.loads((out / "experiment.json").read_text())
    assert [c["case"] for c in rec["cases"]] == ["stuck:turn:30", "stick:0.1:0.015"]
    for c in rec["cases"]:
        assert len(c["diagnosis"]["inferred_rad"]) == 3
        assert [r["epoch"] for r in c["recovery"]["curve"]] == [0, 1, 2]
        assert c["recovery"]["observations"] == 6
    # a second run reuses the collections
    assert main([str(a) for a in argv + ["--no-adapt"]]) == 0
    _fails_cleanly(capsys, ["damage-experiment", "--run", box_arm_run, "--out", out, "--cases", "stuck:nojoint:3"],
                   "not an active joint")
