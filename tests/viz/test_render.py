"""Headless renders: images are non-empty and show the robot where the camera model says."""

from __future__ import annotations

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.query.oracle import OracleSelfModel
from selfmodel.viz import render as R

SIZE = (128, 96)


@pytest.fixture(scope="module")
def renderer():
    r = R.Renderer()
    yield r
    r.close()


@pytest.fixture(scope="module")
def oracle(wx200):
    return OracleSelfModel(wx200)


def _bbox(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.array([cols.min(), rows.min(), cols.max(), rows.max()], float)


def _near(mask: np.ndarray, col: float, row: float, r: int = 2) -> bool:
    c, w = int(round(col)), int(round(row))
    return bool(mask[max(w - r, 0) : w + r + 1, max(c - r, 0) : c + r + 1].any())


def test_robot_lands_where_the_camera_projects_it(wx200, renderer):
    q = np.zeros(wx200.dof)  # the arm reaches along +x
    mesh = wx200.posed_mesh(q)
    cam = R.framing_camera(mesh.vertices, "iso", SIZE)
    res = renderer.render([R.Item(mesh, R.TRUE_RGBA)], cam)
    assert res.rgb.shape == (SIZE[1], SIZE[0], 3) and res.rgb.dtype == np.uint8
    robot = res.mask == 0
    assert robot.sum() > 300, "the robot covers too few pixels"
    assert (res.mask == R.FLOOR).any(), "the floor is drawn"
    # silhouette bounding box == projected vertices' bounding box, within 2 pixels
    uv, front = cam.project(mesh.vertices)
    assert front.all()
    proj = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    assert np.abs(_bbox(robot) - proj).max() <= 2.5, (_bbox(robot), proj)
    # the robot's pixels have its colour, the background is white
    assert np.abs(res.rgb[robot].mean(0) - np.array(R.TRUE_RGBA[:3]) * 255).max() < 80
    assert (res.rgb[res.mask == R.BACKGROUND] == 255).all()
    # the end effector is on the robot's pixels
    ee = wx200.ee_position(q)
    (c, r), = cam.project(ee[None])[0]
    assert _near(robot, c, r)


def test_another_pose_moves_the_robot_in_the_image(wx200, renderer):
    q0 = np.zeros(wx200.dof)
    q1 = q0.copy()
    q1[0] = np.pi / 2  # waist: the arm now reaches along +y
    both = np.concatenate([wx200.posed_mesh(q0).vertices, wx200.posed_mesh(q1).vertices])
    cam = R.framing_camera(both, "top", SIZE)
    m0 = renderer.render([R.Item(wx200.posed_mesh(q0))], cam).mask == 0
    m1 = renderer.render([R.Item(wx200.posed_mesh(q1))], cam).mask == 0
    for q, mine, other in ((q0, m0, m1), (q1, m1, m0)):
        (c, r), = cam.project(wx200.ee_position(q)[None])[0]
        assert _near(mine, c, r, 1), "the EE is drawn at its projection"
        assert not _near(other, c, r, 1), "and nothing is there in the other pose"


def test_belief_vs_true_with_the_exact_model(wx200, oracle, renderer):
    q = np.array([0.4, -0.3, 0.5, 0.2])
    img = R.render_belief_vs_true(oracle, wx200, q, views=("front",), size=SIZE, resolution=64, renderer=renderer)
    assert img.shape == (SIZE[1], 2 * SIZE[0] + 4, 3)
    left, right = img[14:, : SIZE[0]], img[14:, SIZE[0] + 4 :]  # below the labels
    # the bodies are the coloured (saturated) pixels: the floor is grey, the background white
    def body(p):
        p = p.astype(int)
        return (p.max(-1) - p.min(-1)) > 40
    b, t = body(left), body(right)
    assert b.sum() > 100 and t.sum() > 100
    assert left[b].mean(0)[0] > left[b].mean(0)[2] and right[t].mean(0)[2] > right[t].mean(0)[0], "orange vs blue"
    iou = (b & t).sum() / (b | t).sum()
    assert iou > 0.6, iou  # with the exact SDF the silhouettes agree (up to the mesh resolution)


def test_task_interpolation_and_damage_layouts(wx200, oracle, renderer, tmp_path):
    q = np.array([0.3, 0.2, 0.1, 0.0])
    target = ((0.25, -0.1, 0.15), 0.03)
    img = R.render_task(wx200, q, target=target, obstacle=((0.0, 0.0, 0.5), 0.2),
                        trajectory=np.linspace(np.zeros(4), q, 5), snapshots=3, views=("iso",), size=SIZE)
    assert img.shape == (2 * SIZE[1] + 4, 3 * SIZE[0] + 8, 3)
    green = (img[..., 1] > 150) & (img[..., 0] < 90) & (img[..., 2] < 120)
    assert green.sum() > 10, "the target sphere is drawn"
    red = (img[..., 0] > 170) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 100, "the obstacle is drawn"
    strip = R.render_interpolation(oracle, wx200, np.zeros(4), q, steps=3, size=(80, 60), resolution=32,
                                   renderer=renderer)
    assert strip.shape == (2 * 60 + 4, 3 * 80 + 8, 3)
    stick = R.box_mesh(wx200.ee_position(q) + [0.05, 0, 0], (0.1, 0.01, 0.01))
    import trimesh

    true = trimesh.util.concatenate([wx200.posed_mesh(q), stick])
    dmg = R.render_damage(oracle, None, true, q, size=(80, 60), resolution=32, renderer=renderer)
    assert dmg.shape == (60, 2 * 80 + 4, 3)
    p = R.save_png(tmp_path / "sub" / "d.png", dmg)
    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(p).convert("RGB")), dmg)
    assert [f.name for f in (tmp_path / "sub").iterdir()] == ["d.png"], "no temporary file left"


def test_bad_input(wx200, renderer):
    with pytest.raises(SelfModelError, match="unknown view"):
        R.framing_camera(np.zeros((2, 3)), "nowhere")
    with pytest.raises(SelfModelError, match="nothing to frame"):
        R.framing_camera(np.zeros((0, 3)))
    import trimesh

    with pytest.raises(SelfModelError, match="empty mesh"):
        renderer.render([R.Item(trimesh.Trimesh())], R.framing_camera(np.ones((2, 3))))
    with pytest.raises(SelfModelError, match="at least 2"):
        R.render_interpolation(None, wx200, np.zeros(4), np.zeros(4), steps=1)
