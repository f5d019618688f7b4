"""A picture of a training run: loss curves and learning rate from ``beverse train``'s log (small multiples).

Each panel: the logged window means (light) and their running mean over ``smooth`` rows (dark) against the
iteration; the x axis spans the whole schedule when its length is given, so the picture shows how far along the
run is. The y range is robust (values above the 97th percentile are drawn at the top edge; a far excursion is named), so
the first steep iterations or a spike do not flatten the rest of the curve.

``python -m viewers.figures training --log training/nano_ft10k_log.jsonl --total 10000 --out docs/training_nano_ft10k.png``
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np

__all__ = ["Panel", "DEFAULT_PANELS", "DISTILL_PANEL", "panels_for", "nice_ticks", "running_mean", "training_figure",
           "PanelGeometry"]

FONT = cv2.FONT_HERSHEY_SIMPLEX
INK = (40, 40, 40)
GRID = (225, 225, 225)
CLIP_PERCENTILE = 97.0
"""Values above this percentile of a panel are drawn at its top edge."""


@dataclass(frozen=True)
class Panel:
    """One small multiple: the log key it plots, its title and its colour (RGB)."""

    key: str
    title: str
    colour: tuple[int, int, int]


DEPTH_KEY = "depth.loss_depth"
DEFAULT_PANELS = (
    Panel("loss", "total loss", (30, 30, 30)),
    Panel("3dod_sum", "detection loss (6 groups)", (214, 96, 20)),
    Panel("map_sum", "map loss (semantic seg.)", (30, 120, 200)),
    Panel(DEPTH_KEY, "depth loss (auxiliary)", (40, 150, 80)),
    Panel("motion_sum", "motion loss", (150, 60, 170)),
    Panel("motion.loss_motion_flow", "motion flow loss", (190, 90, 150)),
    Panel("grad_norm", "gradient norm (before clipping)", (150, 110, 40)),
    Panel("lr", "learning rate", (120, 120, 120)),
)
DISTILL_PANEL = Panel("distill_sum", "distillation loss (beverse.distill)", (40, 150, 150))
"""Drawn in the depth panel's place for a run that logged distillation and no depth loss (``--distill-from``)."""


def panels_for(rows: Sequence[dict[str, Any]]) -> tuple[Panel, ...]:
    """:data:`DEFAULT_PANELS`, with :data:`DISTILL_PANEL` in place of the depth panel when ``rows`` log the
    distillation loss and never the depth loss (so the eight slots show what the run trained)."""
    logged = {k for r in rows for k, v in r.items() if v is not None}
    if DISTILL_PANEL.key in logged and DEPTH_KEY not in logged:
        return tuple(DISTILL_PANEL if p.key == DEPTH_KEY else p for p in DEFAULT_PANELS)
    return DEFAULT_PANELS


@dataclass(frozen=True)
class PanelGeometry:
    """Pixel layout of one panel: size and the plot area inside it (margins for ticks and the title)."""

    width: int = 430
    height: int = 250
    left: int = 62
    right: int = 26
    top: int = 30
    bottom: int = 34

    def x_px(self, x: np.ndarray, x0: float, x1: float) -> np.ndarray:
        """Column of data x in ``[x0, x1]`` (float pixels)."""
        return self.left + (np.asarray(x, float) - x0) / (x1 - x0) * (self.width - self.left - self.right)

    def y_px(self, y: np.ndarray, y0: float, y1: float) -> np.ndarray:
        """Row of data y in ``[y0, y1]`` (float pixels; y1 at the top)."""
        return self.height - self.bottom - (np.asarray(y, float) - y0) / (y1 - y0) * (
            self.height - self.top - self.bottom)


def nice_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """Round tick values (1, 2, 2.5 or 5 x 10^k steps) inside ``[lo, hi]``, about ``target`` of them."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    raw = (hi - lo) / max(1, target - 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    n = int(math.floor((hi - first) / step + 1e-9)) + 1
    return [round(first + i * step, 12) for i in range(n)]


def running_mean(y: np.ndarray, window: int) -> np.ndarray:
    """Centred running mean over ``window`` rows (shorter at the ends), same length as ``y``."""
    y = np.asarray(y, float)
    if window <= 1 or len(y) < 2:
        return y.copy()
    half = window // 2
    c = np.concatenate([[0.0], np.cumsum(y)])
    idx = np.arange(len(y))
    a, b = np.maximum(idx - half, 0), np.minimum(idx + half + 1, len(y))
    return (c[b] - c[a]) / (b - a)


def _fmt(v: float, step: float) -> str:
    if v == 0:
        return "0"
    if abs(v) < 1e-2 or abs(v) >= 1e5:
        return f"{v:.1e}".replace("e-0", "e-").replace("e+0", "e")
    decimals = max(0, -int(math.floor(math.log10(step))) + (1 if step / 10 ** math.floor(math.log10(step)) == 2.5
                                                             else 0))
    return f"{v:,.{decimals}f}"


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.42, colour=INK, anchor: str = "left"
          ) -> None:
    (w, h), _ = cv2.getTextSize(s, FONT, scale, 1)
    x, y = org
    if anchor == "right":
        x -= w
    elif anchor == "centre":
        x -= w // 2
    cv2.putText(img, s, (int(x), int(y + h // 2)), FONT, scale, colour, 1, cv2.LINE_AA)


def _panel(xs: np.ndarray, ys: np.ndarray, panel: Panel, x1: float, smooth: int, g: PanelGeometry,
           marks: Sequence[int] = ()) -> np.ndarray:
    img = np.full((g.height, g.width, 3), 255, np.uint8)
    _text(img, panel.title, (g.left, 12), 0.5)
    ok = np.isfinite(ys)
    xs, ys = xs[ok], ys[ok]
    if len(xs) == 0:
        _text(img, "not logged", (g.width // 2, g.height // 2), 0.5, (150, 150, 150), "centre")
        return img
    lo, hi = float(ys.min()), float(np.percentile(ys, CLIP_PERCENTILE))
    pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi) * 0.05, 1e-12)
    y0, y1 = lo - pad, hi + pad
    x0 = 0.0
    x1 = max(x1, float(xs.max()))
    yt = nice_ticks(y0, y1, 5)
    step = yt[1] - yt[0] if len(yt) > 1 else (abs(y1) or 1.0)
    for t in yt:
        r = int(round(float(g.y_px(t, y0, y1))))
        cv2.line(img, (g.left, r), (g.width - g.right, r), GRID, 1)
        _text(img, _fmt(t, step), (g.left - 6, r), 0.38, INK, "right")
    xt = nice_ticks(x0, x1, 5)
    for t in xt:
        c = int(round(float(g.x_px(t, x0, x1))))
        cv2.line(img, (c, g.top), (c, g.height - g.bottom), GRID, 1)
        _text(img, f"{int(t):,}", (c, g.height - g.bottom + 14), 0.38, INK, "centre")
    for it in marks:
        c = int(round(float(g.x_px(it, x0, x1))))
        for r in range(g.top, g.height - g.bottom, 8):
            cv2.line(img, (c, r), (c, min(r + 4, g.height - g.bottom)), (110, 110, 110), 1)
    cv2.rectangle(img, (g.left, g.top), (g.width - g.right, g.height - g.bottom), (160, 160, 160), 1)

    def line(y: np.ndarray, colour, thickness: int) -> None:
        px = g.x_px(xs, x0, x1)
        py = g.y_px(np.minimum(y, y1), y0, y1)
        pts = np.stack([px, py], 1)
        cv2.polylines(img, [np.round(pts * 4).astype(np.int32).reshape(-1, 1, 2)], False, colour, thickness,
                      cv2.LINE_AA, shift=2)

    if float(ys.max()) > y1 + 0.5 * (y1 - y0):  # name real excursions, not the noise above the percentile
        _text(img, f"clipped above: max {_fmt(float(ys.max()), step)}", (g.width - g.right - 6, g.top + 9),
              0.36, (120, 120, 120), "right")
    light = tuple(int(255 - 0.3 * (255 - c)) for c in panel.colour)
    smoothed = running_mean(ys, smooth)
    line(ys, light, 1)
    line(smoothed, panel.colour, 2)
    last = float(smoothed[-1])
    _text(img, f"now {_fmt(last, abs(last) / 100 or 1.0)}", (g.width - g.right - 4, 12), 0.4,
          panel.colour, "right")
    return img


def training_figure(rows: Sequence[dict[str, Any]], total_iters: int | None = None, title: str | None = None,
                    panels: Sequence[Panel] | None = None, smooth: int = 11, columns: int = 4,
                    geometry: PanelGeometry = PanelGeometry(),
                    marks: Sequence[tuple[int, str]] = ()) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` picture of a training log ``rows`` (:func:`beverse.train_log.read_log` order).

    ``total_iters``: the schedule length the x axes span (the last logged iteration when omitted); ``marks``:
    (iteration, label) events drawn as dashed verticals in every panel and named in the legend; ``panels``:
    :func:`panels_for` the rows when omitted."""
    if not rows:
        raise ValueError("the training log has no rows")
    panels = panels_for(rows) if panels is None else panels
    xs = np.array([r["iteration"] for r in rows], float)
    x1 = float(total_iters) if total_iters else float(xs.max())
    tiles = [_panel(xs, np.array([float(r.get(p.key, math.nan)) if r.get(p.key) is not None else math.nan
                                  for r in rows]), p, x1, smooth, geometry, [it for it, _ in marks])
             for p in panels]
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    grid = np.concatenate([np.concatenate(tiles[i:i + columns], 1) for i in range(0, len(tiles), columns)], 0)
    head = np.full((52, grid.shape[1], 3), 255, np.uint8)
    last = int(xs.max())
    progress = f"iteration {last:,}" + (f" of {total_iters:,}" if total_iters else "")
    _text(head, title or "training", (12, 16), 0.6)
    legend = f"{progress}.  Light: logged window means; dark: running mean over {smooth} rows"
    if marks:
        legend += "; dashed: " + ", ".join(f"{label} ({int(it):,})" for it, label in marks)
    _text(head, legend, (12, 38), 0.45, (90, 90, 90))
    return np.concatenate([head, grid], 0)
