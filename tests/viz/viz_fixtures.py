"""Real outputs of the stages for the figure, report and viewer tests: a private copy of the
top-level ``box_arm_run`` through every stage the report draws (import the fixtures into a test
module; a conftest.py here would shadow the top-level one)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from selfmodel.run import RunFolder

#: What the stages leave in a run folder (left out of the bare copies).
STAGE_OUTPUTS = ("eval.*", "ee_*", "tasks", "figures", "report.html", "renders", "skipped.json")


def bare_copy(run: Path, dest: Path) -> Path:
    """A copy of a trained run without the outputs of later stages."""
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns(*STAGE_OUTPUTS))
    return dest


@pytest.fixture(scope="session")
def staged_run(box_arm_run, tmp_path_factory) -> Path:
    """``box_arm_run`` (copied) after: ``eval`` (2 test poses), the EE head and the scratch
    network, the three tasks on 2 seeded problems each (written by the tasks stage into
    RUN/tasks/; avoid with the min rule), and a damage experiment (the turn joint stuck at 45 deg: detect, identify,
    recover for 2 epochs) in RUN-damage/."""
    import torch

    from selfmodel.damage.experiment import ExperimentConfig, run_experiment
    from selfmodel.query.evaluate import EvalConfig, evaluate
    from selfmodel.tasks.ee_head import EEHeadConfig, train_ee_head
    from selfmodel.tasks.experiment import TASK_KINDS, AvoidOptions, load_subject, run_task
    from selfmodel.tasks.touch import TouchOptions

    torch.set_num_threads(1)
    run = bare_copy(box_arm_run, tmp_path_factory.mktemp("staged") / "box")
    evaluate(run, None, EvalConfig(poses=2, resolution=32, chamfer_samples=2000, sdf_samples=2000, iou_samples=4000),
             progress=False)
    for scratch in (False, True):
        train_ee_head(run, scratch, EEHeadConfig(steps=60))
    subject = load_subject(run)
    for kind in TASK_KINDS:
        run_task(subject, kind, RunFolder(run).tasks, n=2, seed=0, options=TouchOptions(starts=8, iterations=40),
                 avoid_options=AvoidOptions(rule="min", time_limit_s=1.0))  # no random pose of the box arm reaches
        # the paper's obstacle, so the sum rule cannot calibrate its tau
    run_experiment(run, RunFolder(run).damage,
                   ExperimentConfig(cases=("stuck:turn:45",), observations=3, train_observations=6, epochs=2,
                                    report_every=1, eval_poses=2, resolution=32), progress=False, log=lambda s: None)
    return run
