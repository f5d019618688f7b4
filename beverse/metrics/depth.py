"""Depth metrics of the view transformer's depth distributions against GT depth images, per camera, per frame and
per scene.

Metrics over the valid GT pixels ``g > 0`` (optionally ``g <= max_depth``) with prediction ``d``:

* AbsRel = mean(|d - g| / g)
* RMSE = sqrt(mean((d - g)^2)) metres
* MAE = mean(|d - g|) metres
* delta < 1.25 = fraction of pixels with max(d / g, g / d) < 1.25

They are kept as **sums with counts** (:class:`DepthErrorSums`), so adding frames or cameras gives the exact
metric of the union of their pixels (not a mean of per-frame means).

Inputs are depth maps on the same pixels. The model's expected depth lives on the ``[fH, fW]`` feature grid;
GT depth images are network-input pixels ``[H, W]`` (``beverse.data.depth``: uint16 mm PNGs resampled by
``depth_to_network_input``, 0 = no depth). :func:`cell_gt_depth` samples the GT at the pixel each frustum ray of
the feature grid passes through (``beverse.data.depth.cell_depth_targets``, the same pixels the depth loss uses),
so ``per_camera_depth_metrics(expected [N, fH, fW], cell_gt_depth(gt [N, H, W], downsample))`` compares them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from beverse.data.depth import cell_depth_targets

__all__ = ["DELTA_THRESHOLD", "DepthErrorSums", "DepthMetrics", "depth_error_sums", "per_camera_depth_sums",
           "per_camera_depth_metrics", "cell_gt_depth", "SceneDepthAccumulator"]

DELTA_THRESHOLD = 1.25


@dataclass(frozen=True)
class DepthMetrics:
    """Metrics of one set of pixels; NaN when ``count`` is 0. ``abs_rel`` (ratio), ``rmse`` / ``mae`` (metres),
    ``delta1`` (fraction in [0, 1] with max ratio < 1.25), ``count`` (valid GT pixels)."""

    abs_rel: float
    rmse: float
    mae: float
    delta1: float
    count: int


@dataclass(frozen=True)
class DepthErrorSums:
    """Additive sums of a set of pixels: ``count``, sum |d - g| / g, sum (d - g)^2, sum |d - g|, count of
    max(d / g, g / d) < 1.25. ``a + b`` is the sums of the union."""

    count: int = 0
    abs_rel_sum: float = 0.0
    sq_err_sum: float = 0.0
    abs_err_sum: float = 0.0
    delta1_count: int = 0

    def __add__(self, other: "DepthErrorSums") -> "DepthErrorSums":
        return DepthErrorSums(self.count + other.count, self.abs_rel_sum + other.abs_rel_sum,
                              self.sq_err_sum + other.sq_err_sum, self.abs_err_sum + other.abs_err_sum,
                              self.delta1_count + other.delta1_count)

    def metrics(self) -> DepthMetrics:
        if self.count == 0:
            nan = float("nan")
            return DepthMetrics(nan, nan, nan, nan, 0)
        n = float(self.count)
        return DepthMetrics(self.abs_rel_sum / n, math.sqrt(self.sq_err_sum / n), self.abs_err_sum / n,
                            self.delta1_count / n, self.count)


def depth_error_sums(pred: np.ndarray, gt: np.ndarray, max_depth: float | None = None) -> DepthErrorSums:
    """Sums of one depth map ``pred [H, W]`` metres against ``gt [H, W]`` metres (0 = no GT; pixels with
    ``gt > max_depth`` are left out when given). Raises ``ValueError`` on a shape mismatch, negative or non-finite
    GT, or a non-finite / non-positive prediction at a valid GT pixel."""
    d = np.asarray(pred, np.float64)
    g = np.asarray(gt, np.float64)
    if d.shape != g.shape:
        raise ValueError(f"prediction {d.shape} and GT {g.shape} must have the same shape")
    if not np.isfinite(g).all() or (g < 0).any():
        raise ValueError("GT depth must be finite and >= 0 (0 = no GT)")
    valid = g > 0
    if max_depth is not None:
        valid &= g <= float(max_depth)
    d, g = d[valid], g[valid]
    if d.size and (not np.isfinite(d).all() or (d <= 0).any()):
        raise ValueError("predicted depth must be finite and > 0 where there is GT")
    err = d - g
    ratio = np.maximum(d / g, g / d) if d.size else d
    return DepthErrorSums(int(d.size), float((np.abs(err) / g).sum()), float((err ** 2).sum()),
                          float(np.abs(err).sum()), int((ratio < DELTA_THRESHOLD).sum()))


def per_camera_depth_sums(pred: np.ndarray, gt: np.ndarray, max_depth: float | None = None
                          ) -> list[DepthErrorSums]:
    """``pred [N_cam, H, W]`` and ``gt [N_cam, H, W]`` (0 = no GT) -> one :class:`DepthErrorSums` per camera."""
    d, g = np.asarray(pred), np.asarray(gt)
    if d.ndim != 3 or d.shape != g.shape:
        raise ValueError(f"expected [N_cam, H, W] prediction and GT of one shape, got {d.shape} and {g.shape}")
    return [depth_error_sums(d[i], g[i], max_depth) for i in range(d.shape[0])]


def per_camera_depth_metrics(pred: np.ndarray, gt: np.ndarray, cameras: Sequence[str] | None = None,
                             max_depth: float | None = None) -> dict[str, DepthMetrics]:
    """``pred [N_cam, H, W]`` and ``gt [N_cam, H, W]`` -> camera name (or its index as a string) -> metrics."""
    sums = per_camera_depth_sums(pred, gt, max_depth)
    names = [str(i) for i in range(len(sums))] if cameras is None else list(cameras)
    if len(names) != len(sums):
        raise ValueError(f"{len(names)} camera names for {len(sums)} cameras")
    return {n: s.metrics() for n, s in zip(names, sums)}


def cell_gt_depth(gt: np.ndarray, downsample: int) -> np.ndarray:
    """GT depth on network-input pixels ``[..., H, W]`` -> the GT at the feature cells' frustum pixels
    ``[..., fH, fW]`` (``fH = H / downsample``; ``beverse.data.depth.cell_depth_targets``)."""
    g = np.asarray(gt, np.float32)
    flat = g.reshape(-1, *g.shape[-2:])
    cells = np.stack([cell_depth_targets(x, downsample) for x in flat])
    return cells.reshape(*g.shape[:-2], *cells.shape[-2:])


class SceneDepthAccumulator:
    """Exact per-camera and all-camera depth metrics over the frames of a scene: ``add(frame_sums)`` with one
    ``{camera: DepthErrorSums}`` per frame; ``metrics()`` -> camera -> :class:`DepthMetrics` plus ``"all"``."""

    ALL = "all"

    def __init__(self) -> None:
        self.sums: dict[str, DepthErrorSums] = {}
        self.frames = 0

    def add(self, frame_sums: Mapping[str, DepthErrorSums]) -> None:
        for cam, s in frame_sums.items():
            if cam == self.ALL:
                raise ValueError(f"camera name {self.ALL!r} is reserved for the total")
            self.sums[cam] = self.sums.get(cam, DepthErrorSums()) + s
        self.frames += 1

    def extend(self, frames: Iterable[Mapping[str, DepthErrorSums]]) -> "SceneDepthAccumulator":
        for f in frames:
            self.add(f)
        return self

    def total(self) -> DepthErrorSums:
        out = DepthErrorSums()
        for s in self.sums.values():
            out = out + s
        return out

    def metrics(self) -> dict[str, DepthMetrics]:
        out = {cam: s.metrics() for cam, s in self.sums.items()}
        out[self.ALL] = self.total().metrics()
        return out

    def worst_camera(self, metric: str = "abs_rel") -> str | None:
        """The camera with the highest ``metric`` (``abs_rel``, ``rmse``, ``mae``; for ``delta1`` the lowest);
        None without any valid pixel."""
        m = {c: getattr(v, metric) for c, v in self.metrics().items() if c != self.ALL and v.count > 0}
        if not m:
            return None
        return (min if metric == "delta1" else max)(m, key=m.__getitem__)
