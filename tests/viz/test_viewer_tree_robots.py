"""The web viewer (server side, no browser) on the tree robots: one slider per joint of the A1's
four legs and of the panda's arm and fingers (in metres, in fine steps), the true body's link
meshes added once and their frames moved, the belief following a leg, and the tasks' panel on
the A1's end effector (its right front toe)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("viser")

from selfmodel.query.open import open_run  # noqa: E402
from selfmodel.run import RunFolder  # noqa: E402
from selfmodel.tasks import EEPredictor, make_tasks  # noqa: E402
from selfmodel.tasks.scoring import GroundTruth  # noqa: E402
from selfmodel.viz.viewer import SelfModelViewer  # noqa: E402
from test_viewer import _count_additions  # noqa: E402
from tree_fixtures import grid_cache, one_thread, tree_robot, tree_root, tree_run  # noqa: E402, F401 (fixtures)


def test_a1_legs_follow_the_sliders_and_its_toe_touches(grid_cache):  # noqa: F811
    robot, oracle = tree_robot("a1", grid_cache)
    v = SelfModelViewer(oracle, robot, port=0, resolution=64, preview_resolution=64,
                        ee_predictor=EEPredictor.exact(oracle)).start()
    try:
        assert v.wait_idle(60)
        sliders = v.gui["sliders"]
        assert [h.label for h in sliders] == list(robot.joint_names)
        assert np.allclose([h.min for h in sliders], robot.q_lower_rad) and np.allclose([h.max for h in sliders],
                                                                                         robot.q_upper_rad)
        assert sorted(v.true_body.frames) == sorted({s.link for s in robot.visual_shapes})
        added = _count_additions(v.server.scene)
        v.gui["show_true"].value = True
        j = robot.joint_names.index("FL_lower_joint")
        first = np.asarray(v.belief_mesh.vertices).copy()
        left = first[:, 1] > 0.1  # the left legs' side
        sliders[j].value = -2.5  # fold the left front shin
        assert v.wait_idle(60) and np.isclose(v.q[j], -2.5)
        now = np.asarray(v.belief_mesh.vertices)
        assert now.shape != first.shape or not np.allclose(now, first)
        assert np.allclose(now[now[:, 1] < -0.05].mean(0), first[first[:, 1] < -0.05].mean(0), atol=1e-3), \
            "the right legs stay"
        assert np.linalg.norm(now[now[:, 1] > 0.1].mean(0) - first[left].mean(0)) > 0.005, "the left side moved"
        np.testing.assert_allclose(v.belief_mesh.vertices, oracle.mesh(v.q, 64).vertices, atol=1e-6)
        assert np.allclose(v.true_body.world_vertices(), robot.posed_mesh(v.q).vertices, atol=1e-5)
        assert not [n for n in added if n.startswith("/true")], f"link meshes added again: {added}"
        # touch with the end effector (the right front toe), played through the sliders
        gt = GroundTruth(robot, oracle)
        task = make_tasks(robot, 1, seed=2, kind="ee", ground_truth=gt)[0]
        v.gui["target"].value = tuple(task.center_m)
        v.gui["radius"].value = task.radius_m
        out = v.run_task("touch_ee")
        assert "error" not in out and out["status"] == "touched", out
        assert gt.ee_sphere_distance(np.asarray(out["q_rad"]), task.center_m, task.radius_m)[0] < 0.003
        v.play(seconds_per_step=0.0, wait=True)
        assert np.allclose(v.q, out["q_rad"], atol=0.006)
    finally:
        v.stop()


def test_panda_fingers_slide_in_metres_on_a_learned_tree(grid_cache, tree_root):  # noqa: F811
    robot, _ = tree_robot("panda_hand", grid_cache)
    _, run = tree_run("panda_hand", grid_cache, tree_root)
    model, true_robot, ds = open_run(run)
    try:
        assert model.joint_kinds == ("revolute",) * 7 + ("prismatic",) * 2
        v = SelfModelViewer(model, true_robot, ds, run, port=0, resolution=24, preview_resolution=24).start()
        try:
            assert v.wait_idle(60)
            fingers = v.gui["sliders"][7:]
            assert [h.label for h in fingers] == ["panda_finger_joint1 (m)", "panda_finger_joint2 (m)"]
            assert all(h.min == 0.0 and np.isclose(h.max, 0.04) and h.step <= 0.0004 for h in fingers)
            assert all(h.step == 0.01 for h in v.gui["sliders"][:7])
            v.gui["show_true"].value = True
            n0 = v.mesh_version
            fingers[0].value = 0.03
            assert v.wait_idle(60) and v.mesh_version > n0 and np.isclose(v.q[7], 0.03)
            assert np.allclose(v.true_body.world_vertices(), true_robot.posed_mesh(v.q).vertices, atol=1e-5)
            assert v.gui["touch_ee"].disabled == (not RunFolder(run).ee_head.exists())  # (the tasks' tests train one)
            out = v.run_task("touch_any")
            assert "error" not in out, out
            assert np.all(np.asarray(out["q_rad"])[7:] <= 0.04 + 1e-9)
        finally:
            v.stop()
    finally:
        true_robot.close()
