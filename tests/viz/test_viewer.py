"""The web viewer, server side (no browser): handles follow the sliders, the port is freed on
stop, bad hosts and busy ports are refused."""

from __future__ import annotations

import socket
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("viser")

from selfmodel.errors import SelfModelError  # noqa: E402
from selfmodel.query.oracle import OracleSelfModel  # noqa: E402
from selfmodel.viz.viewer import SelfModelViewer, check_port_free  # noqa: E402


class StubDataset:
    """Two poses with tiny clouds (what the viewer reads of a Dataset)."""

    def __init__(self):
        self.joints_rad = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])

    def __getitem__(self, k):
        return SimpleNamespace(points_m=np.full((50, 3), 0.1 * (k + 1)))


@pytest.fixture(scope="module")
def oracle(wx200):
    return OracleSelfModel(wx200)


def _bound(port: int) -> bool:
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
        return False
    except OSError:
        return True
    finally:
        s.close()


def test_handles_follow_the_sliders_and_the_port_is_freed(wx200, oracle):
    v = SelfModelViewer(oracle, wx200, StubDataset(), port=0, resolution=32, preview_resolution=24).start()
    try:
        port = v.port
        assert _bound(port) and v.url == f"http://127.0.0.1:{port}/"
        assert v.wait_idle(60)
        first = v.handles["belief"].vertices.copy()
        n0 = v.mesh_version
        assert [t.resolution for t in v.timings][-2:] == [24, 32], "preview, then refined"
        v.gui["sliders"][0].value = 1.2  # as a browser's slider would
        assert v.wait_idle(60)
        assert v.mesh_version >= n0 + 2
        moved = v.handles["belief"].vertices
        assert not np.array_equal(first.shape, moved.shape) or not np.allclose(first, moved)
        assert np.allclose(v.q, [1.2, 0, 0, 0])
        # the belief follows: its EE region turned with the waist (arm now along +y, mostly)
        c = moved.mean(0)
        assert c[1] > abs(first.mean(0)[1]) + 0.02
        # the true robot and the observed cloud toggles
        assert v.handles["true"] is None
        v.gui["show_true"].value = True
        true = wx200.posed_mesh(v.q)
        assert np.allclose(v.handles["true"].vertices, true.vertices, atol=1e-6)
        v.gui["show_cloud"].value = True
        assert np.allclose(v.handles["cloud"].points, 0.2, atol=1e-3), "the cloud of the nearest pose (1)"
        assert "pose 1" in v.gui["cloud_note"].content
        v.gui["show_cloud"].value = False
        assert v.handles["cloud"].visible is False
        v.set_joints([0.0, 0.0, 0.0, 0.0], wait=True)
        assert np.allclose([h.value for h in v.gui["sliders"]], 0.0)
        assert "triangles" in v.gui["status"].content
    finally:
        v.stop()
    assert not _bound(port), "the port is free after stop"


def test_busy_port_and_remote_host_are_refused(wx200, oracle):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    busy = s.getsockname()[1]
    try:
        with pytest.raises(SelfModelError, match="in use"):
            check_port_free("127.0.0.1", busy)
        with pytest.raises(SelfModelError, match="in use"):
            SelfModelViewer(oracle, wx200, port=busy).start()
    finally:
        s.close()
    with pytest.raises(SelfModelError, match="127.0.0.1 only"):
        SelfModelViewer(oracle, wx200, host="0.0.0.0", port=0)


def test_tasks_buttons(wx200):
    """touch-any through selfmodel.tasks when it is there; disabled with a note when not."""
    v = None
    try:
        try:
            from selfmodel.query.oracle import DifferentiableOracle
            model = DifferentiableOracle(wx200)
        except Exception:
            model = OracleSelfModel(wx200)
        v = SelfModelViewer(model, wx200, port=0, resolution=24, preview_resolution=24).start()
        if "touch_any" not in v.task_functions:
            assert v.gui["touch_any"].disabled and "selfmodel.tasks" in v.gui["task_note"].content
            return
        assert not v.gui["touch_any"].disabled
        v.gui["target"].value = (0.25, 0.05, 0.2)
        out = v._run_task("touch_any")
        assert "error" not in out, out
        assert out["steps"] > 0 and v.trajectory is not None
        v.play(seconds_per_step=0.0, wait=True)
        assert np.allclose(v.q, v.trajectory[-1], atol=0.006)  # the sliders' 0.01 steps
        if "avoid" in v.task_functions and not v.gui["avoid"].disabled:
            out = v._run_task("avoid")
            assert "error" not in out, out
            assert v.gui["show_obstacle"].value and v.handles["obstacle"].visible
            assert v.trajectory is not None and len(v.trajectory) >= 30
    finally:
        if v is not None:
            v.stop()


def test_cli_view_bad_input(tmp_path):
    cmd = [sys.executable, "-m", "selfmodel.cli", "view", "--run"]
    r = subprocess.run(cmd + [str(tmp_path / "nope")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cmd + [str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "run.json" in r.stderr and r.stderr.count("\n") == 1
