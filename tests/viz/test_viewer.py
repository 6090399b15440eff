"""The web viewer, server side (no browser): the belief follows the sliders, the true robot's
link meshes are added once and their frames move, the error bound colours the belief, the
tasks run through selfmodel.tasks, the port is freed on stop, bad hosts and busy ports are
refused."""

from __future__ import annotations

import io
import shutil
import socket
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("viser")

from selfmodel.errors import SelfModelError  # noqa: E402
from selfmodel.query.open import open_run  # noqa: E402
from selfmodel.query.oracle import DifferentiableOracle, OracleSelfModel  # noqa: E402
from selfmodel.run import RunFolder  # noqa: E402
from selfmodel.tasks import make_tasks, paper_obstacle  # noqa: E402
from selfmodel.tasks.scoring import GroundTruth  # noqa: E402
from selfmodel.viz.viewer import BELIEF_RGB, SelfModelViewer, check_port_free  # noqa: E402
from selfmodel.viz.viewer_tasks import damage_summary  # noqa: E402
from viz_fixtures import staged_run  # noqa: E402, F401 (a fixture)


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


def _count_additions(scene) -> list[str]:
    """Wrap every ``add_*`` of a viser scene so the names of the nodes it adds are recorded
    (once per node: add_mesh_trimesh calls add_glb)."""
    added: list[str] = []
    depth = [0]
    for attr in dir(scene):
        fn = getattr(scene, attr)
        if attr.startswith("add_") and callable(fn):
            def wrapped(*a, _fn=fn, **kw):
                if depth[0] == 0:
                    added.append(kw.get("name", a[0] if a else "?"))
                depth[0] += 1
                try:
                    return _fn(*a, **kw)
                finally:
                    depth[0] -= 1
            setattr(scene, attr, wrapped)
    return added


def test_the_belief_and_the_true_body_follow_the_sliders_and_the_port_is_freed(wx200, oracle):
    v = SelfModelViewer(oracle, wx200, StubDataset(), port=0, resolution=32, preview_resolution=24).start()
    try:
        port = v.port
        assert _bound(port) and v.url == f"http://127.0.0.1:{port}/"
        assert v.wait_idle(60)
        first = np.asarray(v.belief_mesh.vertices).copy()
        n0 = v.mesh_version
        assert [t.resolution for t in v.timings][-2:] == [24, 32], "preview, then refined"
        v.gui["sliders"][0].value = 1.2  # as a browser's slider would
        assert v.wait_idle(60)
        assert v.mesh_version >= n0 + 2
        moved = np.asarray(v.belief_mesh.vertices)
        assert np.allclose(v.q, [1.2, 0, 0, 0])
        # the belief follows: its EE region turned with the waist (arm now along +y, mostly)
        assert moved.mean(0)[1] > abs(first.mean(0)[1]) + 0.02
        # the exact oracle's bound is 0 everywhere: the plain colour, and the legend says so
        assert v.belief_colors is None and "0.0 mm at every vertex" in v.gui["bound_legend"].content
        assert np.array_equal(v.handles["belief"].color, BELIEF_RGB)
        # the true robot: hidden until asked, then at the sliders' joints
        assert not v.true_body.visible
        v.gui["show_true"].value = True
        assert v.true_body.visible
        assert np.allclose(v.true_body.world_vertices(), wx200.posed_mesh(v.q).vertices, atol=1e-5)
        v.gui["show_cloud"].value = True
        assert np.allclose(v.handles["cloud"].points, 0.2, atol=1e-3), "the cloud of the nearest pose (1)"
        assert "pose 1" in v.gui["cloud_note"].content
        v.gui["show_cloud"].value = False
        assert v.handles["cloud"].visible is False
        v.set_joints([0.0, 0.0, 0.0, 0.0], wait=True)
        assert np.allclose([h.value for h in v.gui["sliders"]], 0.0)
        assert np.allclose(v.true_body.world_vertices(), wx200.posed_mesh(np.zeros(4)).vertices, atol=1e-5)
        assert "triangles" in v.gui["status"].content
    finally:
        v.stop()
    assert not _bound(port), "the port is free after stop"


def test_link_meshes_are_added_once_and_the_bound_colours_the_belief(box_arm_run):
    import trimesh

    model, robot, ds = open_run(box_arm_run)
    assert model.has_bound  # a fast run keeps its error bound
    v = SelfModelViewer(model, robot, ds, box_arm_run, port=0, resolution=24, preview_resolution=24).start()
    try:
        assert v.wait_idle(60)
        links = sorted({s.link for s in robot.visual_shapes})
        assert sorted(v.true_body.frames) == links
        added = _count_additions(v.server.scene)
        v.gui["show_true"].value = True
        for q in (0.7, -0.9):  # two slider updates
            v.gui["sliders"][0].value = q
            assert v.wait_idle(60)
            assert np.allclose(v.true_body.world_vertices(), robot.posed_mesh([q]).vertices, atol=1e-5)
        assert not [n for n in added if n.startswith("/true")], f"link meshes added again: {added}"
        assert added.count("/belief") == 2, added  # the belief is the one node made anew per slider update
        # the bound as vertex colours, through the GLB the browser gets
        _, b = model.sdf(np.asarray(v.belief_mesh.vertices), v.q, return_bound=True)
        lo, hi = v.bound_range_m
        assert np.isclose(lo, b.min()) and np.isclose(hi, b.max()) and hi > lo
        assert v.belief_colors.shape == (len(v.belief_mesh.vertices), 3) and len(np.unique(v.belief_colors, axis=0)) > 3
        glb = trimesh.load(io.BytesIO(v.handles["belief"].glb_data), file_type="glb", force="mesh", process=False)
        assert np.array_equal(np.asarray(glb.visual.vertex_colors)[:, :3], v.belief_colors)
        assert f"{1e3 * lo:.1f} mm" in v.gui["bound_legend"].content and f"{1e3 * hi:.1f} mm" in v.gui["bound_legend"].content
        assert v.gui["bound_bar"].visible
        # the checkbox turns it off (the plain colour) and on again
        v.gui["show_bound"].value = False
        assert np.array_equal(v.handles["belief"].color, BELIEF_RGB) and not v.gui["bound_bar"].visible
        v.gui["show_bound"].value = True
        assert hasattr(v.handles["belief"], "glb_data")
    finally:
        v.stop()
        robot.close()


def test_a_model_without_a_bound_shows_the_plain_colour(box_arm_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns(RunFolder.EVIDENCE, "eval.*", "tasks", "figures"))
    model, robot, _ = open_run(run)
    assert not model.has_bound
    v = SelfModelViewer(model, robot, port=0, resolution=24, preview_resolution=24).start()
    try:
        assert v.belief_colors is None and v.bound_range_m is None
        assert v.gui["show_bound"].disabled and "no error bound" in v.gui["bound_legend"].content
        assert np.array_equal(v.handles["belief"].color, BELIEF_RGB)
    finally:
        v.stop()
        robot.close()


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


def test_the_mesher_draws_the_latest_request_coarse_then_fine():
    """Requests made while a mesh is in hand replace each other; the last is drawn at the
    preview resolution, then refined once the joints rest; an error is reported, not fatal."""
    import threading
    import time

    from selfmodel.viz.viewer_mesher import MeshScheduler

    drawn, errors, in_hand, release = [], [], threading.Event(), threading.Event()

    def draw(q, resolution):
        if q[0] < 0:
            raise SelfModelError("no belief there")
        drawn.append((float(q[0]), resolution))
        in_hand.set()
        release.wait(10)

    m = MeshScheduler(draw, errors.append, preview_resolution=8, resolution=16, settle_s=0.05)
    m.start()
    m.request([1.0])
    assert in_hand.wait(10)
    m.request([2.0])
    m.request([3.0])
    release.set()
    assert m.wait_idle(10)
    assert drawn == [(1.0, 8), (3.0, 8), (3.0, 16)]
    m.request([-1.0])
    assert m.wait_idle(10) and [str(e) for e in errors] == ["no belief there"]
    m.request([4.0])
    assert m.wait_idle(10) and drawn[-2:] == [(4.0, 8), (4.0, 16)], "it keeps serving after an error"
    m.stop()
    assert m.stopped
    m.request([5.0])
    time.sleep(0.2)
    assert drawn[-1] == (4.0, 16), "nothing is drawn after stop"


def test_the_three_tasks_run_through_selfmodel_tasks(wx200):
    """touch-any, touch-ee and avoid from the panel, on the exact differentiable oracle: each
    answer is checked in the true geometry, and its trajectory plays through the sliders."""
    import torch

    torch.set_num_threads(1)
    gt = GroundTruth(wx200)
    v = SelfModelViewer(DifferentiableOracle(wx200), wx200, port=0, resolution=24, preview_resolution=24).start()
    try:
        for kind, task in (("touch_any", make_tasks(wx200, 1, seed=1, kind="any")[0]),
                           ("touch_ee", make_tasks(wx200, 1, seed=1, kind="ee")[0])):
            v.set_joints(np.zeros(4), wait=True)
            v.gui["target"].value = tuple(task.center_m)
            v.gui["radius"].value = task.radius_m
            out = v.run_task(kind)
            assert "error" not in out, out
            assert out["status"] == "touched" and out["steps"] >= 30 and v.trajectory is not None
            v.play(seconds_per_step=0.0, wait=True)
            assert np.allclose(v.q, out["q_rad"], atol=0.006)  # the sliders' 0.01 steps
            if kind == "touch_any":
                assert abs(gt.sphere_distance(np.asarray(out["q_rad"]), task.center_m, task.radius_m)[0]) < 0.003
            else:
                assert gt.ee_sphere_distance(np.asarray(out["q_rad"]), task.center_m, task.radius_m)[0] < 0.003
        box = paper_obstacle(wx200)
        assert v.obstacle() == box, "the paper's obstacle by default"
        task = make_tasks(wx200, 1, seed=3, kind="avoid", obstacle=box)[0]
        v.set_joints(np.zeros(4), wait=True)
        v.gui["target"].value = tuple(task.center_m)
        out = v.run_task("avoid")
        assert "error" not in out, out
        assert out["status"] == "proposed" and v.gui["show_obstacle"].value and v.handles["obstacle"].visible
        assert v.trajectory is not None and len(v.trajectory) >= 30
        assert gt.execute(v.trajectory, box)["collision_free"]
        assert gt.ee_sphere_distance(v.trajectory[-1], task.center_m, task.radius_m)[0] < 0.003
        # a start inside the obstacle: one line in the panel, nothing played
        v.gui["obstacle"].value = (0.0, 0.0, 0.05)
        out = v.run_task("avoid")
        assert "obstacle overlaps" in out["error"] and "failed" in v.gui["task_note"].content
    finally:
        v.stop()


def test_tasks_of_a_learned_run_and_its_damage_diagnosis(staged_run):
    model, robot, ds = open_run(staged_run)
    v = SelfModelViewer(model, robot, ds, staged_run, port=0, resolution=24, preview_resolution=24).start()
    try:
        assert not v.gui["touch_ee"].disabled, "the run's EE head is loaded"
        v.gui["target"].value = (0.25, 0.1, 0.2)
        out = v.run_task("touch_ee")
        assert "error" not in out and out["status"] in ("touched", "unreachable"), out
        assert "joint turn stuck at 45.0 deg" in v.gui["damage"].content
    finally:
        v.stop()
        robot.close()
    summary = damage_summary(staged_run)
    assert "damage experiment" in summary and "Recovery" not in summary  # the experiment holds its own recovery


def test_without_an_ee_head_the_ee_tasks_say_what_is_missing(box_arm_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("ee_*", "eval.*", "tasks", "figures"))
    model, robot, _ = open_run(run)
    v = SelfModelViewer(model, robot, None, run, port=0, resolution=16, preview_resolution=16).start()
    try:
        assert v.gui["touch_ee"].disabled and v.gui["avoid"].disabled and not v.gui["touch_any"].disabled
        assert "selfmodel ee-head" in v.gui["task_note"].content
        assert "needs an end-effector predictor" in v.run_task("touch_ee")["error"]
    finally:
        v.stop()
        robot.close()


def test_cli_view_bad_input(tmp_path):
    cmd = [sys.executable, "-m", "selfmodel.cli", "view", "--run"]
    r = subprocess.run(cmd + [str(tmp_path / "nope")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cmd + [str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "run.json" in r.stderr and r.stderr.count("\n") == 1
