"""`selfmodel plan-poses`: valid poses, ordered so the motion between them is short (a 2-opt
local optimum no worse than nearest neighbour), the straight moves checked, an exact CSV."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BOX_ARM_URDF
from selfmodel.cli import main
from selfmodel.collect.plan_poses import blocked_moves, plan_poses, read_poses_csv, two_opt, write_poses_csv
from selfmodel.errors import SelfModelError
from selfmodel.robots import RobotSpec, load_robot


@pytest.fixture(scope="module")
def box_arm(tmp_path_factory):
    d = tmp_path_factory.mktemp("box_arm")
    (d / "box_arm.urdf").write_text(BOX_ARM_URDF)
    r = load_robot(RobotSpec(name="box_arm", urdf_path=str(d / "box_arm.urdf"), active_joints=("turn",),
                             ee_link="arm", bounds_m=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))))
    yield r
    r.close()


def weighted(robot, q):
    return float(np.abs(np.diff(q / (robot.q_upper_rad - robot.q_lower_rad), axis=0)).sum())


def test_plan_is_the_sampled_valid_poses_in_a_short_order(wx200):
    n = 120
    plan = plan_poses(wx200, n, seed=4)
    bounds = wx200.scene_bounds()
    drawn = wx200.sample_valid(n, np.random.default_rng(4), bounds)
    assert plan.q_rad.shape == (n, 4) and plan.joint_names == wx200.joint_names
    # a permutation of the seeded valid poses
    np.testing.assert_array_equal(np.sort(plan.q_rad, axis=0), np.sort(drawn, axis=0))
    assert all(wx200.is_valid(q, bounds) for q in plan.q_rad)
    # the first pose is the one nearest to home, and the order is much shorter than the drawn one
    x = drawn / (wx200.q_upper_rad - wx200.q_lower_rad)
    home = np.clip(np.zeros(4), wx200.q_lower_rad, wx200.q_upper_rad) / (wx200.q_upper_rad - wx200.q_lower_rad)
    np.testing.assert_array_equal(plan.q_rad[0], drawn[np.argmin(np.abs(x - home).sum(axis=1))])
    assert plan.weighted == pytest.approx(weighted(wx200, plan.q_rad))
    assert plan.weighted_sampled == pytest.approx(weighted(wx200, drawn))
    assert plan.weighted < 0.4 * plan.weighted_sampled
    assert plan.travel_rad < 0.4 * plan.travel_sampled_rad
    assert plan.travel_sampled_rad == pytest.approx(np.abs(np.diff(drawn, axis=0)).sum())
    assert plan.two_opt_converged and plan.moves_checked
    # the same seed gives the same plan
    np.testing.assert_array_equal(plan_poses(wx200, n, seed=4, check_step_rad=None).q_rad, plan.q_rad)


def test_two_opt_reaches_a_local_optimum_no_worse_than_its_start():
    rng = np.random.default_rng(0)
    x = rng.random((40, 3))
    start = np.arange(40)
    order, passes, converged = two_opt(x, start)
    length = lambda o: np.abs(np.diff(x[o], axis=0)).sum()  # noqa: E731
    assert converged and order[0] == 0 and sorted(order) == list(range(40))
    assert length(order) < 0.6 * length(start)
    for i in range(1, 39):  # no reversal of any stretch shortens it further
        for j in range(i + 1, 40):
            o = order.copy()
            o[i : j + 1] = o[i : j + 1][::-1]
            assert length(o) >= length(order) - 1e-9
    limited, _, done = two_opt(x, start, budget=50)
    assert not done and length(order) <= length(limited) <= length(start)


def test_blocked_moves_are_the_straight_moves_through_invalid_poses(box_arm):
    # bounds that cut off the arm pointing along +x (turn near 0): both ends valid, the middle not
    bounds = (np.array([-0.45, -0.45, 0.0]), np.array([0.2, 0.45, 0.84]))
    q = np.array([[-1.4], [1.4], [1.2]])
    assert all(box_arm.is_valid(v, bounds) for v in q) and not box_arm.is_valid([0.0], bounds)
    assert blocked_moves(box_arm, q, bounds) == [0]
    plan = plan_poses(box_arm, 20, seed=0, bounds_m=bounds)
    turns = plan.q_rad[:, 0]
    crossing = [i for i in range(19) if np.sign(turns[i]) != np.sign(turns[i + 1])]
    assert list(plan.blocked_moves) == crossing and len(crossing) >= 1


def test_csv_round_trip_is_exact_and_never_overwrites_silently(box_arm, tmp_path):
    plan = plan_poses(box_arm, 7, seed=2)
    path = write_poses_csv(tmp_path / "poses.csv", plan)
    text = path.read_text().splitlines()
    assert text[0] == "turn" and len(text) == 8
    names, q = read_poses_csv(path, box_arm.joint_names)
    assert names == ("turn",)
    np.testing.assert_array_equal(q, plan.q_rad)
    with pytest.raises(SelfModelError, match="output file exists"):
        write_poses_csv(path, plan_poses(box_arm, 3, seed=9))
    np.testing.assert_array_equal(read_poses_csv(path)[1], plan.q_rad)
    write_poses_csv(path, plan_poses(box_arm, 3, seed=9), overwrite=True)
    assert len(read_poses_csv(path)[1]) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]  # no temporary file left
    with pytest.raises(SelfModelError, match="lacks the joint column"):
        read_poses_csv(path, ["waist"])


def test_cli_writes_the_plan_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "poses.csv"
    assert main(["plan-poses", "--robot", "wx200", "--n", "40", "--out", str(out), "--seed", "1"]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "joint travel" in text and "after 2-opt" in text and "moves" in text
    names, q = read_poses_csv(out)
    assert names == ("waist", "shoulder", "elbow", "wrist_angle") and q.shape == (40, 4)
    before = out.read_bytes()
    for args, needle in (
        (["--n", "40", "--out", str(out)], "output file exists"),
        (["--n", "0", "--out", str(tmp_path / "b.csv")], "--n must be at least 1"),
        (["--n", "5", "--out", str(tmp_path / "no" / "c.csv")], "folder does not exist"),
        (["--n", "5", "--out", str(tmp_path / "d.csv"), "--bounds", "0", "0", "0", "-1", "1", "1"], "min < max"),
    ):
        assert main(["plan-poses", "--robot", "wx200", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("selfmodel: error: ") and needle in err[0], err
    assert out.read_bytes() == before and not (tmp_path / "b.csv").exists() and not (tmp_path / "d.csv").exists()
    assert main(["plan-poses", "--robot", "wx200", "--n", "5", "--out", str(out), "--overwrite", "--check-step-rad", "0"]) == 0
    assert "not checked" in capsys.readouterr().out and len(read_poses_csv(out)[1]) == 5
