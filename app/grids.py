"""Runtime grid-sampler settings per task: request models (pydantic) and validation against the trained BEV.

A task grid is metric, ego frame: ``xbound = (x_min, x_max, step)``, ``ybound`` likewise (metres). It must lie
inside the BEV the view transformer was trained on (the grid sampler zero-pads outside it), have positive extent and
step, at least :data:`MIN_CELLS_PER_AXIS` cells per axis, and at most :data:`MAX_CELLS` cells in total (the decoders'
memory grows with the cell count).
"""
from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator

from beverse.config import BEVGrid

MIN_CELLS_PER_AXIS = 8
MAX_CELLS = 160_000
"""400 x 400 cells: twice the paper's largest task grid (map 400 x 200 at 0.15 m)."""
BYTES_PER_CELL_ESTIMATE = 4 * 32 * 48
"""Rough decoder activation memory per cell (fp32, 32 channels, ~48 live feature maps) for the error message."""
EXTENT_TOLERANCE = 1e-6


class GridError(ValueError):
    """A grid the studio refuses; the message says why."""


class Bound(BaseModel):
    """One axis: ``[min, max]`` metres with a cell size ``step`` metres."""

    model_config = ConfigDict(extra="forbid")
    # strict: a number, not a string or a bool; finite: NaN / Infinity are refused
    min: float = Field(description="lower edge, metres (ego frame)", strict=True, allow_inf_nan=False)
    max: float = Field(description="upper edge, metres (ego frame)", strict=True, allow_inf_nan=False)
    step: float = Field(description="cell size, metres", strict=True, allow_inf_nan=False)

    @model_validator(mode="after")
    def _ordered(self) -> "Bound":
        if not self.max > self.min:
            raise ValueError(f"range [{self.min}, {self.max}] is empty or inverted: max must be greater than min")
        if not self.step > 0:
            raise ValueError(f"step {self.step} must be positive")
        return self

    def as_tuple(self) -> tuple[float, float, float]:
        return (float(self.min), float(self.max), float(self.step))


class TaskGrid(BaseModel):
    """A task's grid-sampler target."""

    model_config = ConfigDict(extra="forbid")
    x: Bound
    y: Bound

    @staticmethod
    def of(grid: BEVGrid) -> "TaskGrid":
        return TaskGrid(x=Bound(min=grid.xbound[0], max=grid.xbound[1], step=grid.xbound[2]),
                        y=Bound(min=grid.ybound[0], max=grid.ybound[1], step=grid.ybound[2]))


class GridsUpdate(BaseModel):
    """``PUT /api/grids`` body: the tasks to change (others keep their grid); ``reset`` restores trained grids."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types exactly: 0 is not false
    grids: dict[str, TaskGrid] = Field(default_factory=dict)
    reset: bool = False


def to_bev_grid(spec: TaskGrid, like: BEVGrid) -> BEVGrid:
    return BEVGrid(spec.x.as_tuple(), spec.y.as_tuple(), like.zbound)


def validate_grid(task: str, grid: BEVGrid, trained_bev: BEVGrid, known_tasks: tuple[str, ...]) -> BEVGrid:
    """Return ``grid`` if the studio can run ``task`` on it; raise :class:`GridError` with the reason."""
    if task not in known_tasks:
        raise GridError(f"unknown task {task!r}; this model has {', '.join(known_tasks)}")
    for axis, b, t in (("x", grid.xbound, trained_bev.xbound), ("y", grid.ybound, trained_bev.ybound)):
        lo, hi, step = b
        if not all(math.isfinite(v) for v in b):
            raise GridError(f"{task}: {axis} bound ({lo}, {hi}, {step}) is not finite")
        if not hi > lo:
            raise GridError(f"{task}: {axis} range [{lo}, {hi}] is empty or inverted")
        if not step > 0:
            raise GridError(f"{task}: {axis} step {step} must be positive")
        if lo < t[0] - EXTENT_TOLERANCE or hi > t[1] + EXTENT_TOLERANCE:
            raise GridError(f"{task}: {axis} range [{lo}, {hi}] m leaves the trained BEV [{t[0]}, {t[1]}] m "
                            f"(the view transformer has no features there)")
        cells_f = (hi - lo) / step  # inf for a denormal step: test before int()
        if not cells_f <= MAX_CELLS:
            mib = cells_f * MIN_CELLS_PER_AXIS * BYTES_PER_CELL_ESTIMATE / 2 ** 20
            raise GridError(f"{task}: {axis} range [{lo}, {hi}] m at step {step} m is {cells_f:.3g} cells; that would "
                            f"need more than {mib:.3g} MiB of decoder memory; the limit is {MAX_CELLS} cells in "
                            f"total (use a coarser step)")
        cells = int(round(cells_f))
        if cells < MIN_CELLS_PER_AXIS:
            raise GridError(f"{task}: {axis} has {cells} cells at step {step} m; at least {MIN_CELLS_PER_AXIS} needed")
    nx, ny, _ = grid.nx
    total = nx * ny
    if total > MAX_CELLS:
        mib = total * BYTES_PER_CELL_ESTIMATE / 2 ** 20
        raise GridError(f"{task}: {nx} x {ny} = {total} cells would need about {mib:.0f} MiB of decoder memory; "
                        f"the limit is {MAX_CELLS} cells (use a coarser step or a smaller range)")
    return grid


def check_grids(grids: "dict[str, BEVGrid | TaskGrid]", trained: dict[str, BEVGrid], trained_bev: BEVGrid
                ) -> dict[str, BEVGrid]:
    """The one grid check of the studio (API bodies, ``PUT /api/grids``, viser sliders): every task grid validated
    (all or nothing) -> ``{task: BEVGrid}``; a :class:`TaskGrid` takes its z range from the trained grid. Raises
    :class:`GridError` naming the first task at fault."""
    tasks = tuple(trained)
    out: dict[str, BEVGrid] = {}
    for task, spec in grids.items():
        if task not in trained:
            raise GridError(f"unknown task {task!r}; this model has {', '.join(tasks)}")
        grid = to_bev_grid(spec, trained[task]) if isinstance(spec, TaskGrid) else spec
        out[task] = validate_grid(task, grid, trained_bev, tasks)
    return out
