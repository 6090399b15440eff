"""The true surface the evaluation scores a belief on: the outer surface of the true body, not
every face of the overlapping link meshes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from selfmodel.query import OracleSelfModel
from selfmodel.query.evaluate import outer_surface, surface_metrics
from selfmodel.robots import load_robot

Q = np.array([0.3, -0.4, 0.5, 0.2])


@pytest.fixture(scope="module")
def robot():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    r = load_robot("wx200")
    yield r
    r.close()
    torch.set_num_threads(n)


def test_faces_inside_another_link_are_not_the_surface(robot):
    """Per closed shape of the posed body, the samples the mask drops lie inside another shape,
    and those more than 2 mm inside one are dropped (depths from trimesh's signed distance to
    the other shapes, an independent path; shallower overlaps, such as faces flush with another
    shape's, are within the tolerance); the exact oracle scores zero on what is kept while it
    scores far from zero on every face."""
    oracle = OracleSelfModel(robot)
    parts = [m for m in robot.posed_mesh(Q).split(only_watertight=False) if m.is_watertight]
    assert len(parts) >= 5
    dropped, total = 0, 0
    for c, part in enumerate(parts):
        pts = np.asarray(trimesh.sample.sample_surface(part, 600, seed=c)[0])
        outer = outer_surface(oracle, Q, pts)
        depth = np.max([trimesh.proximity.signed_distance(o, pts) for j, o in enumerate(parts) if j != c], axis=0)
        assert np.all(depth[~outer] > 0), c  # nothing dropped that no other shape holds
        assert np.all(~outer[depth > 0.002]), c  # deep inside another shape: not the surface
        dropped, total = dropped + int((~outer).sum()), total + len(pts)
    assert dropped / total > 0.05  # the wx200's shapes overlap (turret, joints)
    true = np.asarray(trimesh.sample.sample_surface(robot.posed_mesh(Q), 20000, seed=0)[0])
    obs = true[::10]
    outer = outer_surface(oracle, Q, true)
    kept = surface_metrics(oracle, Q, true[outer], obs)
    every = surface_metrics(oracle, Q, true, obs)
    assert kept["surface_far_share"] == 0 and kept["surface_abs_sdf"] < 2e-4
    assert every["surface_far_share"] > 0.05  # what the old definition charged the exact oracle


def test_bound_coverage_split_outside_and_inside():
    """The bound's coverage outside and inside the true body, and the planner's one-sided
    condition: true distance >= predicted - bound (a model that says 'nearer' is safe)."""
    from selfmodel.query.evaluate import bound_metrics

    true = np.array([0.02, 0.02, 0.02, 0.02, -0.01, -0.01])
    pred = np.array([0.021, 0.01, 0.035, 0.02, -0.03, -0.01])  # ok, nearer by 1 cm, farther by 1.5 cm, ok; inside: off 2 cm, ok
    bound = np.full(6, 0.005)
    base = np.zeros((6, 3))
    m = bound_metrics(np.abs(pred - true), bound, base, base, true_sdf_m=true, pred_sdf_m=pred)
    assert m["bound_coverage_outside"] == pytest.approx(0.5) and m["bound_coverage_inside"] == pytest.approx(0.5)
    assert m["bound_safe_outside"] == pytest.approx(0.75)  # only the one predicted farther than it is breaks it
    assert m["bound_coverage"] == pytest.approx(0.5) and "bound_safe_outside" not in bound_metrics(np.abs(pred - true), bound, base, base)


def test_sdf_error_points_come_from_the_outer_surface_above_the_floor(robot):
    """The base's underside rests on the floor (no camera sees it, and the surface metrics skip
    it): the SDF-error and bound points are drawn about the rest of the outer surface, each
    within 5 cm of its surface sample along the normal."""
    from selfmodel.errors import SelfModelError
    from selfmodel.query.evaluate import FLOOR_CLEARANCE_M, sdf_error_points

    oracle = OracleSelfModel(robot)
    mesh = robot.posed_mesh(Q)
    pts, tri = trimesh.sample.sample_surface(mesh, 20000, seed=1)
    pts, nrm = np.asarray(pts), np.asarray(mesh.face_normals[tri])
    outer = outer_surface(oracle, Q, pts)
    assert (outer & (pts[:, 2] <= FLOOR_CLEARANCE_M)).sum() > 100  # the underside is outer surface
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
    k, p = sdf_error_points(pts, nrm, outer, 5000, np.random.default_rng(0), lo, hi)
    assert np.all(outer[k]) and np.all(pts[k, 2] > FLOOR_CLEARANCE_M)
    off = p - pts[k]
    assert np.all(np.linalg.norm(off, axis=1) <= 0.05 + 1e-9)
    assert np.allclose(np.cross(off, nrm[k]), 0, atol=1e-9)  # along the normal
    with pytest.raises(SelfModelError, match="above the floor"):
        sdf_error_points(pts, nrm, outer & (pts[:, 2] <= FLOOR_CLEARANCE_M), 10, np.random.default_rng(0), lo, hi)


class _TwoBoxes:
    """Exact SDF of two 4 cm cubes side by side along x with a gap ``w`` between them (a
    slot), computed by trimesh from the meshes (an independent path from the mask's)."""

    def __init__(self, w):
        a = trimesh.creation.box((0.04, 0.04, 0.04))
        b = a.copy()
        a.apply_translation((-0.02 - w / 2, 0, 0.1))
        b.apply_translation((0.02 + w / 2, 0, 0.1))
        self.meshes = (a, b)

    def sdf(self, p, q):
        # trimesh: positive inside
        return -np.max([trimesh.proximity.signed_distance(m, np.asarray(p)) for m in self.meshes], axis=0)


def test_faces_of_a_narrow_slot_are_told_apart_from_the_open_surface():
    from selfmodel.query.evaluate import slot_surface

    for w, expect_slot in ((0.004, True), (0.03, False)):
        body = _TwoBoxes(w)
        a = body.meshes[0]
        pts, tri = trimesh.sample.sample_surface(a, 3000, seed=1)
        n = np.asarray(a.face_normals[tri])
        facing = n[:, 0] > 0.99  # the face towards the other box
        slot = slot_surface(body, None, np.asarray(pts), n)
        # the facing face is a slot only when the gap is narrow; the other faces are open
        # (but for their rims within 2-3 mm of the gap's edge)
        assert (slot[facing].mean() > 0.8) == expect_slot
        away = ~facing & (np.asarray(pts)[:, 0] < -0.01 - w / 2)
        assert slot[away].mean() < 0.02
        # the surface metrics split: a "belief" that fills the slot is far there, exact elsewhere
        class Filled:
            def sdf(self, p, q):
                filled = trimesh.creation.box((0.08 + w, 0.04, 0.04))
                filled.apply_translation((0, 0, 0.1))
                return -trimesh.proximity.signed_distance(filled, np.asarray(p))

        m = surface_metrics(Filled(), None, np.asarray(pts), np.asarray(pts), slot=slot)
        if expect_slot:
            assert m["open_far_share"] < 0.01 < m["surface_far_share"]
            assert m["slot_far_share"] > 0.2 and m["slot_share"] == pytest.approx(slot.mean())
