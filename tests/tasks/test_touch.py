"""Touch tasks on the exact oracle of the wx200: they must reach the sphere to a few millimetres."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.tasks import TouchOptions, touch_any, touch_ee
from selfmodel.query.oracle import DifferentiableOracle
from selfmodel.tasks.problems import make_tasks
from selfmodel.tasks.scoring import GroundTruth


@pytest.fixture(scope="module")
def oracle(wx200):
    torch.set_num_threads(1)
    return DifferentiableOracle(wx200)


def test_touch_any_reaches_spheres(wx200, oracle):
    gt = GroundTruth(wx200)
    for t in make_tasks(wx200, 4, seed=11, kind="any"):
        res = touch_any(oracle, t.center_m, t.radius_m)
        err = abs(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0])
        assert res.status == "touched" and err < 0.003, (t, err)
        assert np.all(res.q_rad >= wx200.q_lower_rad) and np.all(res.q_rad <= wx200.q_upper_rad)
        assert res.iterations >= 1 and res.seconds > 0


def test_touch_ee_reaches_spheres(wx200, oracle):
    gt = GroundTruth(wx200)
    for t in make_tasks(wx200, 4, seed=11, kind="ee"):
        res = touch_ee(oracle, t.center_m, t.radius_m, ee=oracle.ee_position)
        err = gt.ee_sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]
        assert res.status == "touched" and err < 0.003, (t, err)
        assert abs(res.predicted_distance_m - err) < 1e-6  # the oracle's prediction is the truth


def test_unreachable_sphere_is_reported_not_faked(oracle):
    res = touch_any(oracle, (1.5, 1.5, 1.5), 0.02, TouchOptions(starts=8, iterations=30))
    assert res.status == "unreachable" and res.predicted_distance_m > 0.5
    res = touch_ee(oracle, (0.0, 0.0, 2.0), 0.02, ee=oracle.ee_position, options=TouchOptions(starts=8, iterations=30))
    assert res.status == "unreachable"


@pytest.mark.parametrize("center", [(np.nan, 0.0, 0.3), (0.0, 0.0), "abc"])
def test_bad_targets_raise_one_line(oracle, center):
    with pytest.raises(SelfModelError) as e:
        touch_any(oracle, center, 0.02)
    assert "\n" not in str(e.value)


def test_bad_options_and_missing_ee(oracle):
    with pytest.raises(SelfModelError):
        TouchOptions(starts=0)
    with pytest.raises(SelfModelError):
        touch_any(oracle, (0.2, 0, 0.2), -1.0)
    with pytest.raises(SelfModelError):
        touch_ee(oracle, (0.2, 0, 0.2), 0.02, ee=None)


def test_pruned_pooled_search_keeps_every_start_and_its_best(wx200, oracle):
    """Starts chosen from a larger pool, pruned to a few after some steps: every start still
    answers (its best joints), the answer is the best one, and it touches."""
    gt = GroundTruth(wx200)
    t = make_tasks(wx200, 1, seed=5, kind="any")[0]
    opt = TouchOptions(starts=16, pool=64, keep=4, prune_after=2, iterations=60)
    res = touch_any(oracle, t.center_m, t.radius_m, opt)
    assert res.candidates_q_rad.shape == (16, wx200.dof)
    assert res.status == "touched" and abs(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]) < 0.003
    np.testing.assert_allclose(res.candidates_q_rad[0], res.q_rad)
    with pytest.raises(SelfModelError):
        TouchOptions(keep=-1)
    with pytest.raises(SelfModelError):
        TouchOptions(newton_m=float("nan"))


def test_newton_step_reaches_the_ee_tolerance_in_fewer_steps(wx200, oracle):
    """Touch-EE: the Gauss-Newton step on the EE distance gets below the early-stop distance in
    fewer Adam steps than Adam alone (which circles the last millimetres)."""
    its = {}
    for newton in (0.0, 0.02):
        n = []
        for t in make_tasks(wx200, 3, seed=11, kind="ee"):
            res = touch_ee(oracle, t.center_m, t.radius_m, ee=oracle.ee_position,
                           options=TouchOptions(starts=16, newton_m=newton, early_stop_m=1e-3, early_stop_count=4))
            assert res.status == "touched"
            n.append(res.iterations)
        its[newton] = sum(n)
    assert its[0.02] < its[0.0], its


def test_feasible_test_sees_the_starts_within_tolerance_first(wx200, oracle):
    """The final feasibility test runs on the starts within the tolerance when one of them
    passes; all starts are tested when none does."""
    t = make_tasks(wx200, 1, seed=11, kind="ee")[0]
    seen = []

    def accept_all(q):
        seen.append(len(q))
        return np.ones(len(q), bool)

    opt = TouchOptions(starts=16, early_stop_m=0.0)
    res = touch_ee(oracle, t.center_m, t.radius_m, ee=oracle.ee_position, options=opt, feasible=accept_all)
    near = int((np.abs(res.candidates_predicted_m) <= opt.tolerance_m).sum())
    assert res.status == "touched" and 0 < near < 16 and seen == [near] and res.feasible_starts == near
    seen.clear()
    res = touch_ee(oracle, t.center_m, t.radius_m, ee=oracle.ee_position, options=opt,
                   feasible=lambda q: (seen.append(len(q)), np.zeros(len(q), bool))[1])
    assert res.status == "unreachable" and seen == [near, 16 - near] and res.feasible_starts == 0


class _CountingOracle(DifferentiableOracle):
    """The exact oracle, recording how many joint sets each SDF call asks about."""

    def __init__(self, robot, asked: list):
        super().__init__(robot)
        self.asked = asked

    def _sdf(self, p_world, q):
        self.asked.append(int(q.shape[0]))
        return super()._sdf(p_world, q)


def test_touch_ee_ranks_its_pool_by_the_ee_distance_without_the_sdf(wx200, oracle):
    """The pool of a touch-EE search is ranked by the predicted EE distance alone (what ranks
    its answers), so the SDF is never asked at the pool's joint sets: at most at the starts;
    touch-any ranks its pool by the objective, which needs the SDF there."""
    asked = []
    counted = _CountingOracle(wx200, asked)
    t = make_tasks(wx200, 1, seed=3, kind="ee")[0]
    opt = TouchOptions(starts=8, pool=64, iterations=20)
    res = touch_ee(counted, t.center_m, t.radius_m, ee=counted.ee_position, options=opt)
    assert asked and max(asked) <= 8 and res.status == "touched"
    asked.clear()
    touch_any(counted, t.center_m, t.radius_m, opt)
    assert max(asked) == 64


def test_the_search_adam_is_torch_adam_bit_for_bit():
    """The descent's Adam (written out to avoid torch.optim's first-use import) gives exactly
    torch.optim.Adam's values, with the learning rate changed every step and after the
    pruning's selection of rows (their moments carried over)."""
    from selfmodel.tasks.touch import _Adam

    g = torch.Generator().manual_seed(0)
    x = torch.randn(16, 4, generator=g, dtype=torch.float64)
    a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    ref, ours = torch.optim.Adam([a], lr=0.05), _Adam.like(b)
    for step in range(12):
        lr = 0.05 * (0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * step / 12)))
        target = torch.randn(a.shape, generator=g, dtype=torch.float64)
        for p in (a, b):
            p.grad = None
            ((p - target) ** 2 * (1 + p.abs())).sum().backward()
        for grp in ref.param_groups:
            grp["lr"] = lr
        ref.step()
        ours.step(b, lr)
        assert torch.equal(a, b), step
        if step == 5:  # the pruning: keep some rows, with their moments
            rows = torch.tensor([3, 0, 7, 11])
            st = ref.state[a]
            a = a.detach()[rows].clone().requires_grad_(True)
            b = b.detach()[rows].clone().requires_grad_(True)
            ref = torch.optim.Adam([a], lr=lr)
            ref.state[a] = {"step": st["step"].clone(), "exp_avg": st["exp_avg"][rows].clone(),
                            "exp_avg_sq": st["exp_avg_sq"][rows].clone()}
            ours = ours.select(rows)
    assert a.shape == (4, 4) and not torch.equal(a, x[[3, 0, 7, 11]])


def test_each_task_fills_only_the_settings_left_unset(wx200):
    """Starts, pool, early stop and pruning left at None take the task's own (touch-any, touch-EE, avoid
    differ); a value the caller sets is kept; a bad task or value is refused."""
    from selfmodel.tasks.touch import TASK_DEFAULTS

    pools = []
    counted = _CountingOracle(wx200, pools)
    t = make_tasks(wx200, 1, seed=3, kind="any")[0]
    res = touch_any(counted, t.center_m, t.radius_m, TouchOptions(iterations=2))
    assert (pools[0], res.starts) == (TASK_DEFAULTS["any"]["pool"], TASK_DEFAULTS["any"]["starts"])
    pools.clear()
    res = touch_any(counted, t.center_m, t.radius_m, TouchOptions(starts=8, pool=40, iterations=2))
    assert (pools[0], res.starts) == (40, 8)
    res = touch_ee(counted, t.center_m, t.radius_m, ee=counted.ee_position, options=TouchOptions(iterations=2))
    assert res.starts == TASK_DEFAULTS["ee"]["starts"] != TASK_DEFAULTS["any"]["starts"]
    avoid = TouchOptions(starts=8).for_task("avoid")
    assert (avoid.starts, avoid.pool, avoid.early_stop_m) == (8, TASK_DEFAULTS["avoid"]["pool"],
                                                              TASK_DEFAULTS["avoid"]["early_stop_m"])
    # the pruning comes after the task's own number of steps: the SDF is asked about every start
    # that many times, then about ``keep`` of them
    for task, ask in (("any", lambda o: touch_any(counted, t.center_m, t.radius_m, o)),
                      ("ee", lambda o: touch_ee(counted, t.center_m, t.radius_m, ee=counted.ee_position, lambda_ee=0.8,
                                                lambda_sdf=0.2, options=o))):
        pools.clear()
        ask(TouchOptions(starts=20, pool=20, keep=4, iterations=8, early_stop_m=0.0))
        after = TASK_DEFAULTS[task]["prune_after"]
        assert pools == [20] * after + [4] * (9 - after), (task, pools)
    assert TASK_DEFAULTS["ee"]["prune_after"] != TASK_DEFAULTS["any"]["prune_after"]
    for bad in ({"pool": 0}, {"early_stop_m": float("nan")}, {"early_stop_m": -1.0}, {"prune_after": -1}):
        with pytest.raises(SelfModelError):
            TouchOptions(**bad)
    with pytest.raises(SelfModelError):
        TouchOptions().for_task("jump")
