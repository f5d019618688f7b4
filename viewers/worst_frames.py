"""Per-frame metrics across a scene, as typed rows sortable by any column: which keyframes are worst.

A pure function over a sequence of :class:`viewers.frame.StudioFrame` (:func:`scene_rows`), one
:class:`FrameRow` per frame with

* map IoU per class and mean (percent; the frame's ``map_iou``),
* detection matches and misses per class: predictions above a score threshold matched greedily (highest score
  first) to the nearest unmatched GT box of the same class within a centre distance (``x, y``, metres, default 2 m),
* depth error per camera (:mod:`beverse.metrics.depth`: expected depth vs GT depth at the feature cells' frustum
  pixels, exact sums).

:meth:`FrameRow.columns` flattens a row into ``{column: float}``; :func:`sort_rows` sorts by any column and
:func:`worst_first` puts the worst frames first (the direction of "worse" is known per column:
:func:`higher_is_worse`). :func:`summarize` gives scene totals (exact depth sums, summed detection counts).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from beverse.config import CLASS_NAMES
from beverse.metrics.depth import DepthErrorSums, SceneDepthAccumulator, cell_gt_depth, depth_error_sums
from viewers.frame import Boxes, CameraView, StudioFrame


@dataclass(frozen=True)
class MatchConfig:
    """Detection matching: predictions with ``score >= score_threshold`` match GT of the same class whose centre
    is within ``distance_m`` metres (bird's-eye ``x, y``)."""

    distance_m: float = 2.0
    score_threshold: float = 0.3


@dataclass(frozen=True)
class RowConfig:
    """What :func:`frame_row` measures: ``match`` settings; ``max_depth``: GT depths beyond it are left out of the
    depth error (None: the frame's depth-bin range when the frame has its camera part, else no limit)."""

    match: MatchConfig = MatchConfig()
    max_depth: float | None = None


@dataclass(frozen=True)
class ClassMatches:
    """Detection outcome of one class in one frame: matched predictions (tp), unmatched predictions (fp),
    unmatched GT (fn), and the summed centre distance of the matches (metres)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    distance_sum: float = 0.0

    def __add__(self, other: "ClassMatches") -> "ClassMatches":
        return ClassMatches(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn,
                            self.distance_sum + other.distance_sum)


def _class_name(label: int) -> str:
    return CLASS_NAMES[label] if 0 <= label < len(CLASS_NAMES) else f"class_{label}"


def match_detections(pred: Boxes, gt: Boxes | None, config: MatchConfig = MatchConfig()) -> dict[str, ClassMatches]:
    """Greedy centre-distance matching per class (highest score first, each to its nearest unmatched GT within
    ``config.distance_m``). Returns class name -> :class:`ClassMatches` for every class present in either set."""
    p = pred.above(config.score_threshold)
    g = gt if gt is not None else Boxes.empty()
    out: dict[str, ClassMatches] = {}
    for label in sorted(set(int(v) for v in p.labels) | set(int(v) for v in g.labels)):
        pi = np.nonzero(p.labels == label)[0]
        gi = np.nonzero(g.labels == label)[0]
        pi = pi[np.argsort(-p.scores[pi], kind="stable")]
        taken = np.zeros(len(gi), bool)
        tp, dist = 0, 0.0
        for i in pi:
            if len(gi) == 0:
                break
            d = np.linalg.norm(g.centers[gi, :2] - p.centers[i, :2], axis=1)
            d[taken] = np.inf
            j = int(np.argmin(d))
            if d[j] <= config.distance_m:
                taken[j] = True
                tp += 1
                dist += float(d[j])
        out[_class_name(label)] = ClassMatches(tp, len(pi) - tp, len(gi) - tp, dist)
    return out


def camera_depth_error(cam: CameraView, max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """GT depth at the camera's feature cells ``[fH, fW]`` (0 = none) and the absolute error of the expected depth
    there ``[fH, fW]`` metres (NaN = no GT); None when the camera has no GT depth."""
    if cam.gt_depth is None:
        return None
    fh, fw = cam.expected_depth.shape
    h, _ = cam.gt_depth.shape
    gt = cell_gt_depth(cam.gt_depth, max(h // fh, 1))
    if gt.shape != (fh, fw):
        raise ValueError(f"{cam.name}: GT depth {cam.gt_depth.shape} does not map onto the {fh}x{fw} feature grid")
    valid = gt > 0
    if max_depth is not None:
        valid &= gt <= max_depth
    err = np.where(valid, np.abs(cam.expected_depth - gt), np.nan).astype(np.float32)
    return gt, err


def frame_depth_sums(frame: StudioFrame, max_depth: float | None = None) -> dict[str, DepthErrorSums]:
    """Camera name -> depth error sums of the frame's cameras that have GT depth."""
    out = {}
    for cam in frame.cameras:
        cells = camera_depth_error(cam)
        if cells is not None:
            out[cam.name] = depth_error_sums(cam.expected_depth, cells[0], max_depth)
    return out


def _depth_range(frame: StudioFrame) -> float | None:
    if frame.part is None or len(frame.part.bins) < 2:
        return None
    bins = frame.part.bins
    return float(bins[-1] + (bins[-1] - bins[-2]) / 2.0)


@dataclass(frozen=True)
class FrameRow:
    """The metrics of one frame: where it is (``position`` in the sequence, ``index_in_scene``, token, time),
    ``map_iou`` (class -> percent, incl. ``mean``; empty without map GT), ``det`` (class -> matches), ``depth``
    (camera -> sums)."""

    position: int
    index_in_scene: int
    sample_token: str
    timestamp: float
    map_iou: dict[str, float] = field(default_factory=dict)
    det: dict[str, ClassMatches] = field(default_factory=dict)
    depth: dict[str, DepthErrorSums] = field(default_factory=dict)
    has_gt_boxes: bool = False

    def det_total(self) -> ClassMatches:
        out = ClassMatches()
        for m in self.det.values():
            out = out + m
        return out

    def depth_total(self) -> DepthErrorSums:
        out = DepthErrorSums()
        for s in self.depth.values():
            out = out + s
        return out

    def columns(self) -> dict[str, float]:
        """Flat ``{column: value}`` (NaN = not measured): ``sample``, ``time_s``, ``map_iou/<class>``,
        ``det/tp|fp|fn|precision|recall``, ``det/fp/<class>``, ``det/fn/<class>``,
        ``depth/abs_rel|rmse|mae|delta1`` (all cameras) and ``depth/<metric>/<camera>``."""
        nan = float("nan")
        out: dict[str, float] = {"sample": float(self.index_in_scene), "time_s": float(self.timestamp)}
        for k, v in self.map_iou.items():
            out[f"map_iou/{k}"] = float(v)
        t = self.det_total()
        if self.has_gt_boxes:
            out.update({"det/tp": float(t.tp), "det/fp": float(t.fp), "det/fn": float(t.fn),
                        "det/precision": t.tp / (t.tp + t.fp) if t.tp + t.fp else nan,
                        "det/recall": t.tp / (t.tp + t.fn) if t.tp + t.fn else nan})
            for cls, m in self.det.items():
                out[f"det/fp/{cls}"] = float(m.fp)
                out[f"det/fn/{cls}"] = float(m.fn)
        if self.depth:
            tot = self.depth_total().metrics()
            for metric in ("abs_rel", "rmse", "mae", "delta1"):
                out[f"depth/{metric}"] = getattr(tot, metric)
                for cam, s in self.depth.items():
                    out[f"depth/{metric}/{cam}"] = getattr(s.metrics(), metric)
        return out


def frame_row(frame: StudioFrame, position: int = 0, config: RowConfig = RowConfig()) -> FrameRow:
    """The :class:`FrameRow` of one frame."""
    max_depth = config.max_depth if config.max_depth is not None else _depth_range(frame)
    return FrameRow(position=position, index_in_scene=frame.index_in_scene, sample_token=frame.sample_token,
                    timestamp=frame.timestamp, map_iou=dict(frame.map_iou or {}),
                    det=match_detections(frame.pred_boxes, frame.gt_boxes, config.match),
                    depth=frame_depth_sums(frame, max_depth), has_gt_boxes=frame.gt_boxes is not None)


def scene_rows(frames: Iterable[StudioFrame], config: RowConfig = RowConfig()) -> list[FrameRow]:
    """One row per frame, in order."""
    return [frame_row(f, i, config) for i, f in enumerate(frames)]


LOWER_IS_WORSE_PREFIXES: tuple[str, ...] = ("map_iou/", "depth/delta1", "det/precision", "det/recall", "det/tp")
"""Columns whose low values are bad; every other metric column is worse when higher."""


def higher_is_worse(column: str) -> bool:
    return not column.startswith(LOWER_IS_WORSE_PREFIXES)


def available_columns(rows: Sequence[FrameRow]) -> list[str]:
    """Every column of any row (first-seen order)."""
    seen: dict[str, None] = {}
    for r in rows:
        for k in r.columns():
            seen.setdefault(k, None)
    return list(seen)


def sort_rows(rows: Sequence[FrameRow], column: str, descending: bool = False) -> list[FrameRow]:
    """Rows sorted by ``column`` (stable; rows where it is NaN or missing go last). ``KeyError`` naming the
    available columns for an unknown one."""
    cols = available_columns(rows)
    if rows and column not in cols:
        raise KeyError(f"unknown column {column!r}; columns: {', '.join(cols)}")

    def value(r: FrameRow) -> float:
        return r.columns().get(column, float("nan"))

    known = [r for r in rows if not math.isnan(value(r))]
    unknown = [r for r in rows if math.isnan(value(r))]
    return sorted(known, key=value, reverse=descending) + unknown


def worst_first(rows: Sequence[FrameRow], column: str) -> list[FrameRow]:
    """Rows with the worst ``column`` first (:func:`higher_is_worse` decides the direction)."""
    return sort_rows(rows, column, descending=higher_is_worse(column))


@dataclass(frozen=True)
class SceneTotals:
    """A scene's totals: ``frames``; ``det`` class -> summed matches; ``depth`` camera (and ``all``) -> exact
    metrics; ``map_iou`` class -> mean of the per-frame IoUs (frames with map GT)."""

    frames: int
    det: dict[str, ClassMatches]
    depth: dict[str, object]
    map_iou: dict[str, float]
    worst_depth_camera: str | None


def summarize(rows: Sequence[FrameRow]) -> SceneTotals:
    det: dict[str, ClassMatches] = {}
    acc = SceneDepthAccumulator()
    iou: dict[str, list[float]] = {}
    for r in rows:
        for cls, m in r.det.items():
            det[cls] = det.get(cls, ClassMatches()) + m
        acc.add(r.depth)
        for k, v in r.map_iou.items():
            iou.setdefault(k, []).append(float(v))
    return SceneTotals(len(rows), det, dict(acc.metrics()), {k: float(np.mean(v)) for k, v in iou.items()},
                       acc.worst_camera("abs_rel"))


# ----------------------------------------------------------------------------------------------------------------
# tables (viser ``gui.add_markdown``, rerun ``rr.TextDocument(..., media_type="text/markdown")``)

DEFAULT_TABLE_COLUMNS: tuple[str, ...] = ("map_iou/mean", "det/fn", "det/fp", "depth/abs_rel", "depth/rmse")


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "-"
    return f"{v:.0f}" if abs(v - round(v)) < 1e-9 and abs(v) >= 1 else f"{v:.3g}"


def worst_frames_markdown(rows: Sequence[FrameRow], column: str, n: int = 10,
                          columns: Sequence[str] = DEFAULT_TABLE_COLUMNS) -> str:
    """A markdown table of the ``n`` worst frames by ``column`` (its column first, then ``columns``; ``-`` = not
    measured). Each row names the keyframe index, which a viewer turns into a jump."""
    shown = [column] + [c for c in columns if c != column]
    lines = ["| keyframe | " + " | ".join(shown) + " |", "|---:|" + "---:|" * len(shown)]
    for r in worst_first(rows, column)[:n]:
        cols = r.columns()
        lines.append(f"| {r.index_in_scene} | " + " | ".join(_fmt(cols.get(c, float("nan"))) for c in shown) + " |")
    return "\n".join(lines)


def depth_metrics_markdown(frame: Mapping[str, DepthErrorSums], scene: Mapping[str, DepthErrorSums] | None = None
                           ) -> str:
    """Per-camera depth metrics of a frame (and of the scene so far) as a markdown table, worst AbsRel first."""
    from beverse.metrics.depth import DepthMetrics

    def metrics(sums: Mapping[str, DepthErrorSums]) -> dict[str, DepthMetrics]:
        return {c: s.metrics() for c, s in sums.items()}

    fm = metrics(frame)
    sm = metrics(scene) if scene is not None else {}
    head = "| camera | AbsRel | RMSE (m) | δ<1.25 | pixels |" + (" scene AbsRel | scene RMSE (m) |" if sm else "")
    sep = "|---|---:|---:|---:|---:|" + ("---:|---:|" if sm else "")
    order = sorted(fm, key=lambda c: -fm[c].abs_rel if fm[c].count else float("inf"))
    lines = [head, sep]
    for cam in order:
        m = fm[cam]
        row = f"| {cam} | {_fmt(m.abs_rel)} | {_fmt(m.rmse)} | {_fmt(m.delta1)} | {m.count} |"
        if sm:
            s = sm.get(cam)
            row += f" {_fmt(s.abs_rel) if s else '-'} | {_fmt(s.rmse) if s else '-'} |"
        lines.append(row)
    return "\n".join(lines)
