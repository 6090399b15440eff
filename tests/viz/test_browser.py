"""The viewer in a real browser: headless Chromium (WebGL on SwiftShader) loads the page and its
screenshot shows the robot's belief. Skipped only when Chromium is not installed."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess

import numpy as np
import pytest

pytest.importorskip("viser")

from selfmodel.query.oracle import OracleSelfModel  # noqa: E402
from selfmodel.viz.viewer import BELIEF_RGB, SelfModelViewer  # noqa: E402

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
W, H = 800, 600


def _screenshot(url: str, out, profile, budget_ms: int = 6000, timeout_s: float = 150.0) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--no-first-run", "--no-default-browser-check", "--disable-dev-shm-usage", "--hide-scrollbars",
           f"--user-data-dir={profile}", f"--screenshot={out}", f"--window-size={W},{H}",
           f"--virtual-time-budget={budget_ms}", url]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        so, se = p.communicate(timeout=timeout_s)
        return subprocess.CompletedProcess(cmd, p.returncode, so, se)
    finally:  # chromium's helper processes share its session: stop them all
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt-get install -y chromium)")
def test_chromium_screenshot_shows_the_robot(wx200, tmp_path):
    from PIL import Image

    model = OracleSelfModel(wx200)
    q = np.array([0.0, -0.6, 0.6, 0.0])
    v = SelfModelViewer(model, wx200, port=0, resolution=48, preview_resolution=48, initial_joints=q).start()
    try:
        assert v.wait_idle(60)
        out = tmp_path / "shot.png"
        r = _screenshot(v.url, out, tmp_path / "profile")
        assert out.exists(), f"no screenshot (rc {r.returncode}): {r.stderr[-800:]}"
    finally:
        v.stop()
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape == (H, W, 3)
    # the belief's orange, shaded: hue near BELIEF_RGB, clearly saturated
    ref = np.array(BELIEF_RGB, float) / np.linalg.norm(BELIEF_RGB)
    norm = np.linalg.norm(img, axis=-1) + 1e-9
    cos = (img @ ref) / norm
    sat = img.max(-1) - img.min(-1)
    orange = (cos > 0.985) & (sat > 60) & (img[..., 0] > img[..., 2] + 60)
    scene = orange[:, : W // 2 + 60]  # the control panel is docked on the right
    assert scene.sum() > 400, f"only {scene.sum()} belief-coloured pixels in the 3D view"
    rows, cols = np.nonzero(scene)
    assert rows.max() - rows.min() > 40, "the robot spans a fair part of the view"
