"""report.html: it links every figure it names, and they exist."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from selfmodel.errors import SelfModelError
from selfmodel.viz.report import write_report
from test_figures import write_fake_run


def _links(html: str) -> list[str]:
    return re.findall(r"(?:src|href)='([^']+)'", html)


def test_report_of_a_demo_folder_links_every_figure(tmp_path):
    root = tmp_path / "demo"
    write_fake_run(root / "run-fast")
    path = write_report(root, renders=False)
    assert path == root / "report.html"
    html = path.read_text()
    links = _links(html)
    pngs = sorted((root / "figures").rglob("*.png"))
    assert len(pngs) == 8  # chamfer, learning curves, 2 tasks, EE, 3 damage
    assert {(root / l).resolve() for l in links} == {p.resolve() for p in pngs}, "every figure linked, nothing else"
    for l in links:
        assert not Path(l).is_absolute() and (root / l).exists()
    # tables beside the paper's numbers
    assert "0.1045" in html and "Chamfer-L1 to the true mesh" in html and "4.00 &plusmn; 1.00" in html
    assert "Not in this report" in html


def test_report_renders_a_trained_run(box_arm_run, tmp_path):
    # a private copy: other tests may evaluate the shared run (and write its eval.json)
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("eval.*", "figures", "report.html"))
    path = write_report(run, renders=True, resolution=32)
    html = path.read_text()
    links = _links(html)
    assert "figures/belief_vs_true.png" in links and "figures/interpolation.png" in links
    for l in links:
        assert (path.parent / l).exists()
    assert "eval.json" in html, "the missing evaluation is listed"


def test_report_bad_input(tmp_path):
    with pytest.raises(SelfModelError, match="not found"):
        write_report(tmp_path / "nope")
    with pytest.raises(SelfModelError, match="no run folder"):
        write_report(tmp_path)
    r = subprocess.run([sys.executable, "-m", "selfmodel.cli", "report", "--run", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
