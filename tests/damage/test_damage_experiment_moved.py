"""RUN-damage/experiment.json names its folders relative to itself: the project moved as a
whole still reads, and its figures and the viewer's summary still come from it; a file of
before (absolute paths) reads as it is."""

import json
import shutil
from pathlib import Path

import pytest

from damage_fixtures import one_thread  # noqa: F401  (a fixture)
from selfmodel.damage.experiment import EXPERIMENT_PATH_FIELDS, ExperimentConfig, read_experiment, run_experiment
from selfmodel.damage.recover import ADAPT_PATH_FIELDS, read_adapt
from selfmodel.errors import SelfModelError
from selfmodel.run import RunFolder

pytestmark = pytest.mark.usefixtures("one_thread")


def _paths(rec: dict) -> list:
    return [rec[k] for k in EXPERIMENT_PATH_FIELDS] + [c["recovery"][k] for c in rec["cases"] for k in ADAPT_PATH_FIELDS]


def test_a_damage_experiment_moved_with_its_run_and_data_still_reads_and_draws(box_arm_run, box_arm_dataset, tmp_path):
    from selfmodel.viz import figures as F
    from selfmodel.viz.viewer_tasks import damage_summary

    project = tmp_path / "project"
    shutil.copytree(box_arm_run, project / "run", ignore=shutil.ignore_patterns("snapshots"))
    shutil.copytree(box_arm_dataset, project / "data")
    out = RunFolder(project / "run").damage
    cfg = ExperimentConfig(cases=("stuck:turn:30",), observations=3, train_observations=6, epochs=1, report_every=1,
                           eval_poses=1, resolution=24)
    res = run_experiment(project / "run", out, cfg, progress=False, log=lambda s: None, data=project / "data")
    stored = json.loads((out / "experiment.json").read_text())
    assert stored["run"] == "../run" and stored["intact_data"] == "../data"
    rc = stored["cases"][0]["recovery"]
    assert rc["adapted_run"] == "stuck_turn_30/run-adapted" and rc["eval_data"] == "stuck_turn_30/eval-data"
    assert not any(Path(p).is_absolute() for p in _paths(stored))
    assert _paths(read_experiment(out)) == _paths(res)  # what the call returned: absolute
    assert all(Path(p).is_absolute() for p in _paths(res))

    moved = tmp_path / "moved"
    project.rename(moved)
    run = moved / "run"
    rec = read_experiment(RunFolder(run).damage_experiment)
    adapted = RunFolder(run).damage / "stuck_turn_30" / "run-adapted"
    assert rec["run"] == str(run.resolve()) and rec["intact_data"] == str((moved / "data").resolve())
    assert rec["cases"][0]["recovery"]["adapted_run"] == str(adapted.resolve())
    assert all(Path(p).exists() for p in _paths(rec))
    assert read_adapt(adapted)["eval_data"] == rec["cases"][0]["recovery"]["eval_data"]

    def draws(figures: Path) -> None:
        case, = F.damage_cases(run)
        assert case.label == "joint turn stuck at 30.0 deg" and len(case.epochs) == 2 and len(case.errors_m) == 3
        made = F.damage_figure(run, figures)
        assert {p.name for p in made} == {"damage_gap.png", "damage_angles.png", "damage_recovery.png"}
        assert all(p.is_file() for p in made)
        assert "(damage experiment)" in damage_summary(run)

    draws(tmp_path / "figs")
    # a file written before relative paths: absolute ones, read as they are
    old = {**stored, "run": str(run.resolve()), "intact_data": str((moved / "data").resolve())}
    old["cases"] = [{**c, "recovery": {**c["recovery"], **{k: rec["cases"][0]["recovery"][k] for k in ADAPT_PATH_FIELDS}}}
                    for c in stored["cases"]]
    RunFolder(run).damage_experiment.write_text(json.dumps(old))
    assert _paths(read_experiment(RunFolder(run).damage)) == _paths(rec)
    draws(tmp_path / "figs-old")
    RunFolder(run).damage_experiment.write_text("[1]")
    with pytest.raises(SelfModelError, match="expected a JSON object"):
        read_experiment(RunFolder(run).damage)
