"""One-cycle learning-rate and beta1 schedule (mmcv "cyclic" policy with one cycle, docs/PAPER_TO_CODE.md §11).

Per iteration ``i`` of ``total`` (0-based, the value used *for* iteration ``i``):

* learning rate: cosine from ``base`` up to ``10 x base`` over the first ``int(0.4 * total)`` iterations, then
  cosine down to ``1e-4 x base`` at the end of the run;
* beta1 (Adam "momentum"): the mirrored schedule, cosine from ``beta1`` down to ``beta1 * 0.85 / 0.95`` over the same
  up phase, then back up to ``beta1``.

mmcv's cosine annealing: ``value(f) = end + (start - end) * (1 + cos(pi f)) / 2`` with ``f`` the fraction of the
phase done. Iterations at or past ``total`` keep the end value (mmcv would wrap round into a second cycle, which a
one-cycle run never reaches).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

LR_PEAK_RATIO: float = 10.0
"""Peak learning rate / base learning rate."""
LR_FINAL_RATIO: float = 1e-4
"""Final learning rate / base learning rate."""
BETA1_LOW_RATIO: float = 0.85 / 0.95
"""Lowest beta1 / base beta1 (reached at the learning-rate peak)."""
STEP_RATIO_UP: float = 0.4
"""Fraction of the iterations spent in the rising learning-rate phase."""


def annealing_cos(start: float, end: float, fraction: float) -> float:
    """Cosine interpolation from ``start`` (fraction 0) to ``end`` (fraction 1)."""
    return end + 0.5 * (start - end) * (math.cos(math.pi * fraction) + 1.0)


def up_phase_iters(total: int, step_ratio_up: float = STEP_RATIO_UP) -> int:
    """Length of the rising phase in iterations (mmcv: ``int(step_ratio_up * total)``)."""
    if total < 1:
        raise ValueError(f"total iterations must be >= 1, got {total}")
    return int(step_ratio_up * total)


def _two_phase(iteration: int, total: int, start: float, peak: float, end: float, step_ratio_up: float) -> float:
    if iteration < 0:
        raise ValueError(f"iteration must be >= 0, got {iteration}")
    up = up_phase_iters(total, step_ratio_up)
    if iteration < up:
        return annealing_cos(start, peak, iteration / up)
    if iteration >= total:
        return end
    return annealing_cos(peak, end, (iteration - up) / (total - up))


def cyclic_lr(iteration: int, total: int, base_lr: float, peak_ratio: float = LR_PEAK_RATIO,
              final_ratio: float = LR_FINAL_RATIO, step_ratio_up: float = STEP_RATIO_UP) -> float:
    """Learning rate for ``iteration`` of a ``total``-iteration one-cycle run."""
    return _two_phase(iteration, total, base_lr, base_lr * peak_ratio, base_lr * final_ratio, step_ratio_up)


def cyclic_beta1(iteration: int, total: int, base_beta1: float, low_ratio: float = BETA1_LOW_RATIO,
                 step_ratio_up: float = STEP_RATIO_UP) -> float:
    """Adam beta1 for ``iteration``: ``base -> base * low_ratio -> base`` (mirror of :func:`cyclic_lr`)."""
    return _two_phase(iteration, total, base_beta1, base_beta1 * low_ratio, base_beta1, step_ratio_up)


@dataclass
class OneCycleScheduler:
    """Sets lr and beta1 of every parameter group of an Adam-family optimizer before each iteration.

    Base values are read from the groups at construction (``initial_lr`` / ``initial_beta1`` are stored in the
    groups, so a restored optimizer keeps its bases). Call :meth:`step` with the 0-based iteration *before* the
    optimizer step of that iteration.
    """

    optimizer: torch.optim.Optimizer
    total_iters: int
    last_iter: int = -1

    def __post_init__(self) -> None:
        if self.total_iters < 1:
            raise ValueError(f"total_iters must be >= 1, got {self.total_iters}")
        for group in self.optimizer.param_groups:
            group.setdefault("initial_lr", group["lr"])
            group.setdefault("initial_beta1", group["betas"][0])

    def step(self, iteration: int) -> None:
        """Apply the values of ``iteration`` to all groups."""
        for group in self.optimizer.param_groups:
            group["lr"] = cyclic_lr(iteration, self.total_iters, group["initial_lr"])
            beta1 = cyclic_beta1(iteration, self.total_iters, group["initial_beta1"])
            group["betas"] = (beta1, group["betas"][1])
        self.last_iter = iteration

    def current_lr(self) -> float:
        """Learning rate of the first group."""
        return float(self.optimizer.param_groups[0]["lr"])

    def current_beta1(self) -> float:
        return float(self.optimizer.param_groups[0]["betas"][0])

    def state_dict(self) -> dict[str, int]:
        return {"total_iters": self.total_iters, "last_iter": self.last_iter}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Restore the position; ``total_iters`` stays the one of this run (as mmcv on resume, which rebuilds the
        phases from the new run length, so a resumed run may be extended)."""
        self.last_iter = int(state["last_iter"])
