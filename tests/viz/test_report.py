"""report.html from the stages' real outputs: it links every figure it names and they exist,
its tables are the stages' numbers in mm beside the paper's, and it lists every stage that was
refused or did not run, with the reason."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.run import STAGES, RunFolder
from selfmodel.viz.report import write_report
from viz_fixtures import bare_copy, staged_run  # noqa: F401 (a fixture)


def _links(html: str) -> list[str]:
    return re.findall(r"(?:src|href)='([^']+)'", html)


def _not_in_report(html: str) -> str:
    return html.split("<h2>Not in this report</h2>")[1]


def test_report_of_every_stage(staged_run, tmp_path):
    import json
    import shutil

    root = tmp_path / "demo"
    run = root / "run-fast"
    shutil.copytree(staged_run, run)
    shutil.copytree(RunFolder(staged_run).damage, RunFolder(run).damage)
    path = write_report(root, renders=False)
    assert path == root / "report.html"
    html = path.read_text()
    links = _links(html)
    pngs = sorted((root / "figures").rglob("*.png"))
    assert len(pngs) == 9  # chamfer, learning curves, 3 tasks, EE generalization, 3 damage
    assert {(root / link).resolve() for link in links} == {p.resolve() for p in pngs}, "every figure linked, nothing else"
    for link in links:
        assert not Path(link).is_absolute() and (root / link).exists()
    # the stages' numbers in mm, beside the paper's
    ev = json.loads(RunFolder(run).eval_json.read_text())["summary"]["chamfer_true"]
    assert f"{1e3 * ev['mean']:.2f} &plusmn; {1e3 * ev['std']:.2f}" in html
    ee = json.loads(RunFolder(run).ee_report.read_text())["head"]["errors"]["test"]
    assert f"{1e3 * ee['mean_m']:.2f} &plusmn; {1e3 * ee['std_m']:.2f}" in html
    assert "104.50 &plusmn; 8.20" in html, "the paper's touch-any initial distance, in mm"
    assert "no mean/std to tabulate" not in html and "Damage files found" not in html
    # every stage ran: nothing is missing
    assert "Nothing: every stage ran" in _not_in_report(html)


def test_report_lists_every_stage_that_was_refused_or_did_not_run(box_arm_run, tmp_path):
    root = tmp_path / "demo"
    run = bare_copy(box_arm_run, root / "run-fast")
    reason = "the obstacle overlaps the robot at the start pose (per the self-model)"
    RunFolder(run).note_skipped("avoid", reason)
    RunFolder(run).note_skipped("recovery", "skipped by the demo's --quick")
    html = write_report(root, renders=False).read_text()
    missing = _not_in_report(html)
    assert "Nothing" not in missing
    assert f"avoid (run-fast): refused: {reason}" in missing
    assert "recovery (run-fast): refused: skipped by the demo&#x27;s --quick" in missing
    for stage in ("eval", "ee-head", "ee-scratch", "touch-any", "touch-ee", "diagnosis"):
        assert f"{stage} (run-fast): not run (`selfmodel " in missing, stage
    assert missing.count("<li") == len(STAGES), "one line per stage, no figure repeating why it is missing"
    # a stage that runs again clears its note
    RunFolder(run).note_skipped("avoid", None)
    assert "avoid" not in RunFolder(run).read_skipped()
    with pytest.raises(SelfModelError, match="unknown stage"):
        RunFolder(run).note_skipped("nope", "x")


def test_report_renders_a_trained_run_and_marks_its_unobserved_surface(box_arm_run, tmp_path):
    from PIL import Image

    from selfmodel.viz.render import UNOBSERVED_RGBA

    run = bare_copy(box_arm_run, tmp_path / "run")
    path = write_report(run, renders=True, resolution=32)
    html = path.read_text()
    links = _links(html)
    assert "figures/belief_vs_true.png" in links and "figures/interpolation.png" in links
    for link in links:
        assert (path.parent / link).exists()
    assert "eval (run): not run (`selfmodel eval --run" in html, "the missing evaluation is listed"
    assert "violet: belief surface whose error bound exceeds 10 mm" in html
    img = np.asarray(Image.open(path.parent / "figures" / "belief_vs_true.png").convert("RGB")).astype(int)
    violet = np.asarray(UNOBSERVED_RGBA[:3]) * 255
    hue = img / (np.linalg.norm(img, axis=-1, keepdims=True) + 1e-9)
    assert ((hue @ (violet / np.linalg.norm(violet))) > 0.995).sum() > 20, "the unobserved surface is drawn in violet"


def test_report_bad_input(tmp_path):
    with pytest.raises(SelfModelError, match="not found"):
        write_report(tmp_path / "nope")
    with pytest.raises(SelfModelError, match="no run folder"):
        write_report(tmp_path)
    r = subprocess.run([sys.executable, "-m", "selfmodel.cli", "report", "--run", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
