"""Recover: fine-tuning a run on observations of the changed robot into a new run folder."""

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from selfmodel.robots.damage import Damage
from selfmodel.damage.recover import (ADAPT_PATH_FIELDS, AdaptConfig, adapt, poses_for_train_count, read_adapt,
                                      steps_per_epoch, text)
from selfmodel.data import Dataset
from selfmodel.data.collect_job import collect_dataset
from selfmodel.data.format import make_split
from selfmodel.errors import SelfModelError
from selfmodel.run import RunFolder


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def box_stick_data(box_arm_dataset, tmp_path_factory):
    """The box arm with a 10 cm stick on its tip: 24 poses to adapt on, 3 to evaluate."""
    from selfmodel.collect.rig import RigConfig

    intact = Dataset(box_arm_dataset)
    rig = RigConfig.from_dict(intact.manifest["rig"])
    root = tmp_path_factory.mktemp("box_stick")
    dmg = Damage.stick(0.1, 0.015, (0.0, 0.0, 1.0))
    new = collect_dataset(root / "new", intact.robot, 24, rig=rig, seed=5, progress=False, damage=dmg)
    ev = collect_dataset(root / "eval", intact.robot, 3, rig=rig, seed=6, progress=False, damage=dmg)
    return new.path, ev.path


def test_adapt_writes_a_new_run_and_keeps_the_original(box_arm_run, box_stick_data, tmp_path):
    import torch

    torch.set_num_threads(1)
    new, ev = box_stick_data
    before = _digest(box_arm_run)
    out = tmp_path / "adapted"
    cfg = AdaptConfig(epochs=30, report_every=15, eval_poses=3, resolution=48, chamfer_samples=4000)
    res = adapt(box_arm_run, new, out, cfg, eval_data=ev, progress=False)
    assert _digest(box_arm_run) == before  # the original is untouched
    assert (out / "weights.safetensors").exists() and (out / "adapt.json").exists()
    rec = json.loads((out / "run.json").read_text())
    assert RunFolder(out).read().init_from == box_arm_run.resolve() and rec["status"]["done"]
    # adapt.json names its folders relative to the adapted run; read_adapt gives them back
    stored = json.loads((out / "adapt.json").read_text())
    assert stored["adapted_run"] == "." and not any(Path(stored[k]).is_absolute() for k in ADAPT_PATH_FIELDS)
    assert (out / stored["data"]).resolve() == Path(new).resolve()
    back = read_adapt(out)
    assert {k: back[k] for k in ADAPT_PATH_FIELDS} == {k: res[k] for k in ADAPT_PATH_FIELDS}
    assert res["run"] == str(box_arm_run.resolve()) and res["eval_data"] == str(Path(ev).resolve())
    # an adapt.json written before relative paths holds absolute ones: they still read
    (out / "adapt.json").write_text(json.dumps({**stored, **{k: res[k] for k in ADAPT_PATH_FIELDS}}))
    assert read_adapt(out) == back
    n_train = len(Dataset(new).split["train"])
    spe = steps_per_epoch(n_train, rec["train_config"]["poses_per_step"])
    assert res["observations"] == n_train and res["steps_per_epoch"] == spe
    assert [c["epoch"] for c in res["curve"]] == [0, 15, 30]
    assert [c["step"] for c in res["curve"]] == [0, 15 * spe, 30 * spe]
    assert rec["status"]["step"] == 30 * spe
    assert all(math.isfinite(c["chamfer_mean_m"]) for c in res["curve"])
    assert res["after_m"] < res["before_m"], text(res)  # the belief moved towards the changed body
    assert res["intact_m"] is not None and res["target"].startswith("true mesh")
    assert "epoch" in text(res)
    # --out must be new; the original is never the target
    with pytest.raises(SelfModelError, match="original run"):
        adapt(box_arm_run, new, box_arm_run, cfg, progress=False)
    with pytest.raises(SelfModelError, match="already exists"):
        adapt(box_arm_run, new, out, cfg, progress=False)


def test_an_adapted_run_moved_with_its_run_and_data_still_reads_and_renders(box_arm_run, box_stick_data, tmp_path):
    """RUN-damage/adapted/adapt.json keeps its folders relative to the adapted run: after the
    whole project moves, read_adapt and the report's damage render find the data there."""
    import shutil

    import torch

    from selfmodel.viz.report import _damage_renders

    torch.set_num_threads(1)
    project = tmp_path / "project"
    shutil.copytree(box_arm_run, project / "run", ignore=shutil.ignore_patterns("snapshots"))
    for name, src in zip(("new", "eval"), box_stick_data):
        shutil.copytree(src, project / name)
    out = RunFolder(project / "run").damage / "adapted"
    cfg = AdaptConfig(epochs=2, report_every=2, eval_poses=1, resolution=24, chamfer_samples=500)
    adapt(project / "run", project / "new", out, cfg, eval_data=project / "eval", progress=False)
    moved = tmp_path / "moved"
    project.rename(moved)
    adapted = RunFolder(moved / "run").damage / "adapted"
    rec = read_adapt(adapted)
    assert rec["run"] == str((moved / "run").resolve()) and rec["adapted_run"] == str(adapted.resolve())
    assert rec["data"] == str((moved / "new").resolve()) and rec["eval_data"] == str((moved / "eval").resolve())
    made, missing = _damage_renders(moved / "run", tmp_path / "figures", size=(64, 48), resolution=24)
    assert not missing and len(made) == 1 and made[0][1].is_file()


def test_adapt_refuses_data_of_another_robot(box_arm_run, tmp_path):
    from damage_fixtures import small_rig
    from selfmodel.robots import load_robot

    wx = load_robot("wx200")
    other = collect_dataset(tmp_path / "wx", wx, 2, rig=small_rig(points=512), progress=False)
    wx.close()
    with pytest.raises(SelfModelError, match="is of robot 'wx200'"):
        adapt(box_arm_run, other.path, tmp_path / "out", AdaptConfig(epochs=1), progress=False)
    assert not (tmp_path / "out").exists()


def test_poses_for_exact_train_count():
    for n in (5, 50):
        p = poses_for_train_count(n, seed=3)
        assert len(make_split(p, 3)["train"]) == n and len(make_split(p - 1, 3)["train"]) < n


def test_report_draws_original_updated_and_true_body(box_arm_run, box_stick_data, tmp_path):
    """A run adapted into RUN-damage/<name>/ (the demo's layout) gets Fig. 8B and its recovery
    curve in report.html."""
    import re
    import shutil

    import torch

    from selfmodel.viz.report import write_report

    torch.set_num_threads(1)
    new, ev = box_stick_data
    root = tmp_path / "demo"
    run = root / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("eval.*", "figures", "report.html"))
    cfg = AdaptConfig(epochs=4, report_every=4, eval_poses=1, resolution=32, chamfer_samples=2000)
    adapt(run, new, root / "run-damage" / "adapted", cfg, eval_data=ev, progress=False)
    html = write_report(root, renders=True, resolution=32).read_text()
    links = set(re.findall(r"(?:src|href)='([^']+)'", html))
    assert "figures/run/damage_belief_0.png" in links and "Fig. 8B" in html
    assert "figures/run/damage_recovery.png" in links
    for link in links:
        assert (root / link).exists()
    assert not (root / "figures" / "adapted").exists()  # the adapted run is not reported as an intact one
