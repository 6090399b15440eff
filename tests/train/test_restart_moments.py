"""Adam's moments of rows that begin to learn late (a part found partway through training):
restarted, their first steps are the learning rate's size; left as they are, several times it."""

from __future__ import annotations

import torch

from selfmodel.train.loop import _restart_moments


def _steps_after_a_late_start(restart: bool) -> torch.Tensor:
    """Row 0 learns from the start; row 1 gets no gradient for 500 steps, then the same steady
    gradient as row 0. The size of row 1's next 50 steps, in learning rates."""
    g = torch.Generator().manual_seed(0)
    w = torch.nn.Parameter(torch.zeros(2, 8))
    opt = torch.optim.Adam([w], lr=1e-3)
    for step in range(550):
        if step == 500 and restart:
            _restart_moments(opt, [(w, [1])])
        grad = 1.0 + 0.1 * torch.randn(2, 8, generator=g)
        if step < 500:
            grad[1] = 0.0
        w.grad = grad
        before = w.detach().clone()
        opt.step()
        if step == 500:
            sizes = []
        if step >= 500:
            sizes.append((w.detach() - before)[1].abs().mean() / 1e-3)
    return torch.stack(sizes)


def test_rows_that_start_late_step_the_learning_rate_after_a_restart():
    stale = _steps_after_a_late_start(restart=False)
    fresh = _steps_after_a_late_start(restart=True)
    assert stale.max() > 3.0  # the premise: left alone, the late rows overshoot
    assert fresh.max() < 1.5 and fresh.mean() > 0.3


def test_a_restart_leaves_the_other_rows_and_unknown_parameters_alone():
    w = torch.nn.Parameter(torch.zeros(3, 2))
    v = torch.nn.Parameter(torch.zeros(4))
    opt = torch.optim.Adam([w], lr=1e-2)
    w.grad = torch.ones(3, 2)
    opt.step()
    kept = {k: t.clone() for k, t in opt.state[w].items()}
    assert _restart_moments(opt, [(w, [2]), (v, [0])]) == 1  # v has no optimizer state
    assert torch.equal(opt.state[w]["exp_avg"][:2], kept["exp_avg"][:2])
    assert torch.equal(opt.state[w]["exp_avg"][2], torch.zeros(2))
    assert torch.allclose(opt.state[w]["exp_avg_sq"][2], kept["exp_avg_sq"][:2].mean(0))


def test_a_row_restarted_from_its_own_gradient_steps_the_learning_rate_whatever_its_size():
    """Row 1's gradients are 1,000 times smaller than row 0's (a slide's axis beside revolute
    axes): restarted with the other rows' second moment it barely moves; restarted from its own
    gradient, it steps about the learning rate."""
    def late_row_steps(own: bool) -> torch.Tensor:
        g = torch.Generator().manual_seed(0)
        w = torch.nn.Parameter(torch.zeros(2, 4))
        opt = torch.optim.Adam([w], lr=1e-3)
        sizes = []
        for step in range(600):
            grad = (1.0 + 0.1 * torch.randn(2, 4, generator=g)) * torch.tensor([[1.0], [1e-3]])
            if step < 500:
                grad[1] = 0.0
            if step == 500:
                _restart_moments(opt, [(w, [1])], {id(w): grad.clone()} if own else None)
            w.grad = grad
            before = w.detach().clone()
            opt.step()
            if step >= 500:
                sizes.append((w.detach() - before)[1].abs().mean() / 1e-3)
        return torch.stack(sizes)

    assert late_row_steps(own=False).max() < 0.01  # the premise: the others' moment freezes it
    fresh = late_row_steps(own=True)
    assert fresh.max() < 1.5 and fresh[50:].mean() > 0.5
