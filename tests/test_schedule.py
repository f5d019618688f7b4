"""One-cycle lr / beta1 schedule (docs/PAPER_TO_CODE.md §11) against hand-computed values."""
import math

import pytest
import torch

from beverse.schedule import OneCycleScheduler, annealing_cos, cyclic_beta1, cyclic_lr, up_phase_iters

BASE = 2e-4


def test_annealing_cos_end_points_and_middle():
    assert annealing_cos(1.0, 3.0, 0.0) == pytest.approx(1.0)
    assert annealing_cos(1.0, 3.0, 1.0) == pytest.approx(3.0)
    assert annealing_cos(1.0, 3.0, 0.5) == pytest.approx(2.0)


def test_lr_at_start_peak_end_and_midpoints():
    total = 100
    assert up_phase_iters(total) == 40
    assert cyclic_lr(0, total, BASE) == pytest.approx(2e-4, rel=1e-12)
    assert cyclic_lr(40, total, BASE) == pytest.approx(2e-3, rel=1e-12)  # 40 %: 10 x base
    assert cyclic_lr(100, total, BASE) == pytest.approx(2e-8, rel=1e-9)  # 100 %: 1e-4 x base
    assert cyclic_lr(20, total, BASE) == pytest.approx((2e-4 + 2e-3) / 2, rel=1e-12)  # half-way up
    assert cyclic_lr(70, total, BASE) == pytest.approx((2e-3 + 2e-8) / 2, rel=1e-12)  # half-way down
    # one iteration before the end: cos((59/60) pi) close to -1
    expected = 2e-8 + 0.5 * (2e-3 - 2e-8) * (1 + math.cos(math.pi * 59 / 60))
    assert cyclic_lr(99, total, BASE) == pytest.approx(expected, rel=1e-12)


def test_lr_rises_then_falls_monotonically():
    values = [cyclic_lr(i, 50, BASE) for i in range(51)]
    up = up_phase_iters(50)
    assert all(a < b for a, b in zip(values[:up], values[1:up + 1]))
    assert all(a > b for a, b in zip(values[up:], values[up + 1:]))


def test_beta1_mirrors_the_lr():
    total = 100
    low = 0.9 * 0.85 / 0.95
    assert cyclic_beta1(0, total, 0.9) == pytest.approx(0.9)
    assert cyclic_beta1(40, total, 0.9) == pytest.approx(low)
    assert cyclic_beta1(100, total, 0.9) == pytest.approx(0.9)
    assert cyclic_beta1(20, total, 0.9) == pytest.approx((0.9 + low) / 2)


def test_scheduler_sets_optimizer_groups_and_restores_position():
    p = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([p], lr=BASE, weight_decay=0.01)
    sched = OneCycleScheduler(opt, total_iters=10)
    sched.step(4)  # peak: int(0.4 * 10) = 4
    assert opt.param_groups[0]["lr"] == pytest.approx(2e-3)
    assert opt.param_groups[0]["betas"][0] == pytest.approx(0.9 * 0.85 / 0.95)
    assert opt.param_groups[0]["betas"][1] == pytest.approx(0.999)
    sched.step(10)
    assert sched.current_lr() == pytest.approx(2e-8)
    assert sched.current_beta1() == pytest.approx(0.9)
    # bases survive in the groups, so a rebuilt scheduler on the same optimizer keeps them
    again = OneCycleScheduler(opt, total_iters=10)
    again.load_state_dict(sched.state_dict())
    assert again.last_iter == 10
    again.step(0)
    assert sched.current_lr() == pytest.approx(BASE)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        cyclic_lr(-1, 10, BASE)
    with pytest.raises(ValueError):
        cyclic_lr(0, 0, BASE)
