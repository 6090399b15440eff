"""The tour on the built-in arm, end to end (``selfmodel demo``): :func:`run_demo`.

Seven steps, each a call of the stage that does it: collect a dataset
(:func:`~selfmodel.data.collect_job.collect_dataset`), train the fast self-model
(:func:`~selfmodel.train.train`), evaluate it (:func:`~selfmodel.query.evaluate.evaluate`),
train its end-effector head and the scratch baseline
(:func:`~selfmodel.tasks.ee_head.train_ee_head`), run the three planning tasks
(:func:`~selfmodel.tasks.experiment.run_task`), diagnose a damage
(:func:`~selfmodel.damage.diagnose.diagnose`) and recover from it
(:func:`~selfmodel.damage.recover.adapt`); then :func:`~selfmodel.viz.report.write_report`.

The demo folder is reused: a finished step is not repeated (the dataset is resumed, a finished
run, EE head or recovered model is kept). A task the model refuses does not stop the tour; the
report lists what is missing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from ._io import atomic_write_json
from .cli_common import print_summary
from .damage.diagnose import diagnose
from .damage.experiment import case_slug, collect_case
from .damage.recover import AdaptConfig, adapt, poses_for_train_count
from .data.collect_job import collect_dataset, rig_for
from .data.format import MANIFEST
from .errors import SelfModelError
from .query.evaluate import EvalConfig, evaluate, markdown_table
from .query.learned import LearnedSelfModel
from .robots import load_robot
from .robots.damage import Damage
from .run import RunFolder
from .tasks.ee_head import EEHeadConfig, report_text, train_ee_head
from .tasks.experiment import TASK_KINDS, AvoidOptions, load_subject, markdown, run_task
from .tasks.touch import TouchOptions
from .train import preset_config, train
from .train.checkpoint import read_run
from .viz.report import write_report


@dataclass(frozen=True)
class DemoConfig:
    """What the tour does, and how much of it."""

    out: Path = Path("runs/demo")
    """Demo folder (reused: finished steps are not repeated)."""
    poses: int = 1000
    """Poses to collect."""
    workers: int = 2
    """Parallel worker processes for the collection."""
    minutes: float = 5.0
    """Training budget of the fast model, minutes."""
    eval_poses: int = 5
    """Test poses to evaluate."""
    tasks: int = 10
    """Planning tasks of each kind (the benchmark runs 100)."""
    damage: str = "stuck:elbow:90"
    """The damage case to diagnose ('stuck:JOINT:VALUE', degrees or e.g. 0.02m for a prismatic joint, or 'stick:LENGTH_M:RADIUS_M')."""
    recover: bool = True
    """Recover from the damage: continue training on 50 new observations (about 1.5 min; off in --quick)."""
    quick: bool = False
    """A first look in under 3 minutes: 300 poses, 1 minute of training, 3 tasks of each kind, no
    recovery step, lower accuracy (labelled so in the report)."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model trains and computes."""

    def __post_init__(self) -> None:
        for name in ("poses", "workers", "eval_poses", "tasks"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SelfModelError(f"--{name.replace('_', '-')} must be at least 1; got {v!r}")
        if not (isinstance(self.minutes, (int, float)) and math.isfinite(self.minutes) and self.minutes > 0):
            raise SelfModelError(f"--minutes must be positive; got {self.minutes!r}")


#: The observations the recovery step trains on (the paper's 50).
RECOVERY_OBSERVATIONS = 50


def _print(text: str) -> None:
    print(text, flush=True)


def run_demo(cfg: DemoConfig = DemoConfig(), *, progress: bool = True, log: Callable[[str], None] = _print) -> Path:
    """Run the tour into ``cfg.out`` and return the path of its report.html. ``log`` receives
    the narration (and the tables); ``progress``: the stages' bars on stderr."""
    t_start = time.perf_counter()

    def say(text: str) -> None:
        el = int(time.perf_counter() - t_start)
        log(f"{text}  [{el // 60}:{el % 60:02d} elapsed]")

    poses, minutes, n_tasks, n_eval = cfg.poses, cfg.minutes, cfg.tasks, cfg.eval_poses
    if cfg.quick:
        poses, minutes, n_tasks, n_eval = min(poses, 300), 1.0, 3, 2
    robot = load_robot("wx200")
    dmg = Damage.parse(cfg.damage)
    dmg.resolved(robot)  # a damage of a joint the arm lacks is refused now, not after the training
    out = Path(cfg.out)
    data = out / "data"

    say(f"[demo 1/7] collecting {poses} poses of wx200 with the paper's five-camera rig into {data}")
    resume = (data / MANIFEST).exists()
    ds = collect_dataset(data, robot, poses, rig=rig_for(robot), workers=cfg.workers, resume=resume, progress=progress)
    print_summary(ds.summary())
    ds.export_ply(0, out / "pose0.ply")

    run = RunFolder(out / "run-fast")
    if run.exists() and read_run(run.path)["status"].get("done"):
        say(f"[demo 2/7] reusing the trained model in {run.path}")
    else:
        say(f"[demo 2/7] training the fast self-model for {minutes:g} min (joint angles + clouds only)")
        train(data, run.path, preset_config("fast", minutes=minutes, device=cfg.device), resume=run.exists(),
              progress=progress)

    say(f"[demo 3/7] evaluating on {n_eval} test poses (belief meshes vs the true robot and the baselines)")
    log(markdown_table(evaluate(run.path, data, EvalConfig(poses=n_eval), progress=progress, device=cfg.device)))

    say("[demo 4/7] training the end-effector head on the frozen kinematic branch, and the from-scratch baseline")
    for scratch in (False, True):
        if not run.ee_file(scratch).exists():
            rep = train_ee_head(run.path, scratch, EEHeadConfig(), device=cfg.device, progress=progress)
            log(report_text(rep))

    say(f"[demo 5/7] the three planning tasks through the self-model, {n_tasks} each, scored in the true geometry")
    torch.set_num_threads(1)  # the tasks' small batches are fastest on one thread
    subject = load_subject(run.path, device=cfg.device)
    for kind in TASK_KINDS:
        try:
            res, files = run_task(subject, kind, run.tasks, n_tasks, 0, TouchOptions(), AvoidOptions(), overwrite=True,
                                  progress=progress)
        except SelfModelError as e:  # the tour goes on; the report lists what is missing
            log(f"[demo] {kind} not run: {e}")
            run.note_skipped(kind, str(e))
            continue
        run.note_skipped(kind, None)
        log(markdown(res))
        log(f"wrote {files[0]} and {files[1]}")

    say(f"[demo 6/7] damage: the robot is changed ({cfg.damage}); the self-model notices and says what changed")
    obs = collect_case(ds, dmg, out / f"observed-{case_slug(cfg.damage)}", 5, seed=1)
    model = LearnedSelfModel.load(run.path).to(cfg.device)
    diag, record = diagnose(model, obs, ds, poses=5, progress=progress)
    log(diag.text())
    run.damage.mkdir(exist_ok=True)
    atomic_write_json(run.damage_diagnosis, {**record, "quick": cfg.quick})

    if cfg.recover and not cfg.quick:
        run.note_skipped("recovery", None)
        adapted = run.damage / "adapted"
        if RunFolder(adapted).adapt.exists():
            say(f"[demo 7/7] reusing the recovered model in {adapted}")
        else:
            say(f"[demo 7/7] recovery: continued training on {RECOVERY_OBSERVATIONS} new observations of the changed robot")
            new = collect_case(ds, dmg, out / f"observed-{case_slug(cfg.damage)}-{RECOVERY_OBSERVATIONS}",
                               poses_for_train_count(RECOVERY_OBSERVATIONS, 1000), seed=1000, workers=cfg.workers)
            res_a = adapt(run.path, new.path, adapted,
                          AdaptConfig(epochs=100, report_every=25, eval_poses=3, resolution=96, device=cfg.device),
                          eval_data=obs.path, overwrite=adapted.exists(), progress=progress)
            log(f"belief error on the changed robot: {res_a['before_m'] * 1e3:.1f} mm before, "
                f"{res_a['after_m'] * 1e3:.1f} mm after ({res_a['train_seconds']:.0f} s of training)")
    else:
        say("[demo 7/7] recovery skipped" + (" (--quick)" if cfg.quick else ""))
        run.note_skipped("recovery", "skipped by the demo's --quick" if cfg.quick else "not asked for (recover off)")

    report = write_report(out, device=cfg.device, progress=progress)
    label = " (quick: lower accuracy than the full demo)" if cfg.quick else ""
    say(f"[demo] done{label}: report {report.resolve()}")
    log(f"[demo] dataset {data}, run {run.path} (eval.json, eval.md, tasks/), pose 0 cloud {out / 'pose0.ply'}")
    return report


__all__ = ["DemoConfig", "RECOVERY_OBSERVATIONS", "run_demo"]
