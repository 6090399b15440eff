"""Data-parallel training under torchrun: two CPU processes on the gloo backend."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def test_torchrun_two_cpu_processes(box_arm_dataset, tmp_path):
    from selfmodel.query.learned import LearnedSelfModel

    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun is not installed beside this Python")
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "selfmodel.cli", "train",
                        "--data", str(box_arm_dataset), "--out", str(out), "--steps", "30", "--quiet"],
                       capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads((out / "run.json").read_text())
    assert rec["status"]["done"] and rec["status"]["step"] == 30 and rec["status"]["processes"] == 2
    m = LearnedSelfModel.load(out)  # rank 0 wrote whole, loadable weights
    d = m.sdf(np.array([[0.0, 0.0, 0.05], [0.4, 0.4, 0.8]]), np.zeros(1))
    assert np.all(np.isfinite(d)) and d[1] > d[0]
