"""structure_errors: a learned kinematic tree scored against the true one, joint by joint."""

from __future__ import annotations

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.model.structure import structure_from_arrays
from selfmodel.query import OracleSelfModel
from selfmodel.query.evaluate import structure_errors

# a true chain a -> b -> c (revolute) and a prismatic finger d on c
NAMES = ["a", "b", "c", "d"]
PARENTS = [-1, 0, 1, 2]
PRISMATIC = [False, False, False, True]
AXES = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0]], float)
POINTS = np.array([[0, 0, 0.1], [0, 0, 0.2], [0.2, 0, 0.2], [0.3, 0, 0.2]])


def make(names=NAMES, parents=PARENTS, prismatic=PRISMATIC, axes=AXES, points=POINTS, observed=None):
    n = len(names)
    return structure_from_arrays(names, parents, prismatic, axes, points, -np.ones(n), np.ones(n),
                                 np.ones(n, bool) if observed is None else observed)


TRUE = make()


def by_name(res):
    return {r["name"]: r for r in res["joints"]}


def test_the_truth_scores_perfect():
    res = structure_errors(TRUE, TRUE)
    t = res["totals"]
    assert (t["types_right"], t["parents_right"], t["axis_deg_max"], t["line_mm_max"]) == (1.0, 1.0, 0.0, 0.0)
    assert [r["name"] for r in res["joints"]] == NAMES and t["unobserved"] == [] and t["dof"] == 4
    assert by_name(res)["d"]["line_mm"] is None  # prismatic: no axis line
    assert by_name(res)["a"]["parent"] is None and by_name(res)["b"]["true_parent"] == "a"


def test_a_permuted_joint_vector_is_matched_by_name():
    order = [2, 3, 0, 1]  # the learned vector lists c, d, a, b
    place = {old: new for new, old in enumerate(order)}
    parents = [-1 if PARENTS[o] == -1 else place[PARENTS[o]] for o in order]
    learned = make([NAMES[o] for o in order], parents, [PRISMATIC[o] for o in order], AXES[order], POINTS[order])
    t = structure_errors(learned, TRUE)["totals"]
    assert (t["types_right"], t["parents_right"], t["axis_deg_max"], t["line_mm_max"]) == (1.0, 1.0, 0.0, 0.0)
    # the same indices read in the true order would be wrong: parents are compared by name
    wrong = make([NAMES[o] for o in order], PARENTS, [PRISMATIC[o] for o in order], AXES[order], POINTS[order])
    assert structure_errors(wrong, TRUE)["totals"]["parents_right"] < 1.0


def test_a_wrong_parent():
    res = structure_errors(make(parents=[-1, 0, 0, 2]), TRUE)
    rows = by_name(res)
    assert not rows["c"]["parent_right"] and rows["c"]["parent"] == "a" and rows["c"]["true_parent"] == "b"
    assert all(rows[n]["parent_right"] for n in "abd")
    assert res["totals"]["parents_right"] == pytest.approx(0.75)


def test_a_flipped_axis_is_0_deg_and_a_point_along_it_is_on_the_line():
    axes, points = AXES.copy(), POINTS.copy()
    axes[1] *= -1
    points[1] += 0.07 * AXES[1]  # another point of the same line
    rows = by_name(structure_errors(make(axes=axes, points=points), TRUE))
    assert rows["b"]["axis_deg"] == pytest.approx(0.0, abs=1e-6)
    assert rows["b"]["line_mm"] == pytest.approx(0.0, abs=1e-6)


def test_a_tilted_axis_and_a_shifted_line():
    axes, points = AXES.copy(), POINTS.copy()
    t = np.radians(10.0)
    axes[0] = [np.sin(t), 0, np.cos(t)]  # 10 deg off z, through the true point
    points[2] += [0, 0, 0.005]  # joint c's line (along y) moved 5 mm up
    res = structure_errors(make(axes=axes, points=points), TRUE)
    rows = by_name(res)
    assert rows["a"]["axis_deg"] == pytest.approx(10.0) and rows["a"]["line_mm"] == pytest.approx(0.0, abs=1e-9)
    assert rows["c"]["line_mm"] == pytest.approx(5.0) and rows["c"]["axis_deg"] == pytest.approx(0.0, abs=1e-6)
    assert res["totals"]["axis_deg_max"] == pytest.approx(10.0)
    assert res["totals"]["axis_deg_mean"] == pytest.approx(2.5)
    assert res["totals"]["line_mm_max"] == pytest.approx(5.0)


def test_a_wrong_type_has_no_line_and_unobserved_joints_leave_the_axis_totals():
    axes = AXES.copy()
    axes[3] = [0, 0, 1]  # 90 deg off, on a joint nobody saw
    learned = make(prismatic=[False, True, False, True], axes=axes, observed=np.array([True, True, True, False]))
    res = structure_errors(learned, TRUE)
    rows = by_name(res)
    assert not rows["b"]["type_right"] and rows["b"]["kind"] == "prismatic" and rows["b"]["line_mm"] is None
    assert res["totals"]["types_right"] == pytest.approx(0.75)
    assert rows["d"]["axis_deg"] == pytest.approx(90.0) and not rows["d"]["observed"]
    assert res["totals"]["unobserved"] == ["d"] and res["totals"]["axis_deg_max"] == pytest.approx(0.0, abs=1e-6)


def test_the_oracle_tree_against_itself(wx200):
    st = OracleSelfModel(wx200).structure()
    t = structure_errors(st, st)["totals"]
    assert (t["types_right"], t["parents_right"], t["axis_deg_max"], t["line_mm_max"]) == (1.0, 1.0, 0.0, 0.0)


@pytest.mark.parametrize("learned, message", [
    (make(names=["a", "b", "c", "e"]), "other joints"),
    (make(names=["a", "b", "c", "c"]), "twice"),
    (make(parents=[-1, 0, 1, 7]), "parent 7"),
    (make(parents=[-1, 1, 1, 2]), "parent 1"),
    (make(parents=[1, 0, 1, 2]), "not a tree"),
    (make(axes=np.array([[0, 0, 1], [0, 0, 0], [0, 1, 0], [1, 0, 0]], float)), "no direction"),
    ({"joints": []}, "must be a KinematicStructure"),
])
def test_bad_input_is_one_clear_error(learned, message):
    with pytest.raises(SelfModelError, match=message):
        structure_errors(learned, TRUE)
