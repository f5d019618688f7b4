"""What every colour of the viewers means: one source of truth for legends, colour bars and rerun annotation contexts.

Every colour here is *computed by the function the viewers draw with* (:mod:`viewers.colors`,
:mod:`viewers.bev_layers`, :mod:`viewers.camera_panels`), never re-typed, so a legend cannot drift from the picture:

* box colours: :func:`viewers.colors.class_color` for predictions; :func:`gt_class_colors` (same hue, lighter,
  drawn **dashed**: :func:`dashed_segments`) for ground truth, so GT and predictions differ for every class;
* map classes and the map diff: :func:`viewers.bev_layers.map_rgb` / :func:`viewers.bev_layers.map_diff_rgb`
  evaluated on the class indices / (pred, GT) pairs each entry stands for;
* continuous layers (detection heatmap, centerness, lifted-point probability, expected / GT depth, depth entropy,
  depth error, BEV feature norm): :class:`ColorBar` over :func:`viewers.colors.colormap` with the value range,
  unit (probability, metres, nats) and colour map the drawing code uses;
* motion flow: :class:`ColorWheel` rendered through :func:`viewers.colors.flow_to_rgb` in the *displayed*
  orientation (forward up, ego left on the left, as :func:`viewers.bev_layers.forward_up` shows BEV images);
* motion instances: :func:`viewers.colors.instance_colors`.

Outputs: typed entries (:class:`Legend`, :class:`Swatch`, :class:`ColorBar`, :class:`ColorWheel`), RGB pictures
(:func:`render_legend`, :func:`legend_sheet`: numpy ``[H, W, 3]`` uint8 for burning into images or for viser's
``gui.add_image``), HTML (:func:`legend_html` for viser's ``gui.add_html``) and rerun annotation contexts
(:func:`box_annotation_context`, :func:`map_annotation_context`, :func:`map_diff_annotation_context`,
:func:`instance_annotation_context`, :func:`log_annotation_contexts`) with the class-id maps rerun's
``SegmentationImage`` takes (:func:`map_class_ids`, :func:`map_diff_class_ids`).

Colours computed inline elsewhere (not through a named function; the legend reads them from the drawing functions'
outputs, but they deserve a constant): ``(200, 200, 200)`` for "no label" in ``bev_layers.map_rgb`` /
``map_diff_rgb``; the depth range ``60.0`` and entropy range ``log(59)`` repeated in ``viewers.rerun_log``
(``viewers.camera_panels.MAX_DEPTH`` / ``MAX_ENTROPY`` are the constants); the probe-ray colours
(``colormap(p / max p)`` in ``viewers.viser_scene``); the probe marker ``(255, 0, 255)`` in ``camera_panels``.
"""
from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import cv2
import numpy as np

from beverse.config import CLASS_NAMES, MAP_CLASSES
from viewers import bev_layers
from viewers.camera_panels import MAX_DEPTH, MAX_ENTROPY
from viewers.colors import DIFF_COLORS, class_color, class_colors, colormap, flow_to_rgb, instance_colors
from viewers.frame import BevLayer

RGB = tuple[int, int, int]
LineStyle = Literal["fill", "solid", "dashed"]

GT_LIGHTEN = 0.55
"""GT box colour = prediction colour blended this far towards white (same hue, lighter)."""
GT_DASH_M = (0.6, 0.4)
"""GT wireframes in 3D are dashed: (dash, gap) lengths in metres (:func:`dashed_segments`)."""
GT_DASH_PX = (6.0, 4.0)
"""GT wireframes in images are dashed: (dash, gap) lengths in pixels."""
MIN_GT_PRED_DELTA_E = 25.0
"""Stated minimum CIELAB distance (Delta E 1976) between a class's prediction colour and its GT colour."""
MAX_DEPTH_ERROR = 10.0
"""Upper end (metres) of the absolute depth error colour bar (errors above saturate)."""
DEPTH_ERROR_CMAP = cv2.COLORMAP_INFERNO
"""Colour map of the depth error (not turbo, so an error image cannot be mistaken for a depth image)."""
FEATURE_NORM_CMAP = cv2.COLORMAP_JET
"""Colour map of :func:`viewers.bev_layers.feature_norm_rgb` (its code passes ``cmap=2``, which is JET)."""
NO_DEPTH_COLOR: RGB = (128, 128, 128)
"""Pixels without GT depth in :func:`gt_depth_rgb` / :func:`depth_error_rgb` (neutral grey: neither colour map
reaches it, and an error of 0 is black in inferno)."""
VELOCITY_ARROW_MIN_SPEED = 0.2
"""Predicted boxes slower than this (m/s) get no velocity arrow (viser and rerun draw one of 1 s of travel)."""
FUTURE_STEP_S = 0.5
"""Seconds between prediction horizon steps (nuScenes keyframes, 2 Hz)."""


# ----------------------------------------------------------------------------------------------------------------
# typed entries


@dataclass(frozen=True)
class Swatch:
    """One categorical colour: ``label`` drawn as ``color``; ``style`` says how the viewers draw it (filled area,
    solid line, dashed line); ``class_id`` is the id rerun's annotation context gives it (None when not a class)."""

    label: str
    color: RGB
    style: LineStyle = "fill"
    class_id: int | None = None


@dataclass(frozen=True)
class ColorBar:
    """A continuous layer: values in ``[vmin, vmax]`` (``unit``) through OpenCV colour map ``cmap``
    (:func:`viewers.colors.colormap`); values outside saturate. ``relative``: ``vmax`` is per image (e.g. a
    percentile), so the ticks are fractions of it and ``unit`` says of what."""

    label: str
    unit: str
    vmin: float
    vmax: float
    ticks: tuple[float, ...]
    cmap: int = cv2.COLORMAP_TURBO
    relative: bool = False

    def colors(self, values: np.ndarray | Sequence[float]) -> np.ndarray:
        """Values ``[...]`` -> ``[..., 3]`` uint8, exactly as the layer is drawn."""
        return colormap(np.asarray(values, np.float32), self.vmin, self.vmax, self.cmap)

    def tick_colors(self) -> np.ndarray:
        """``[len(ticks), 3]`` colours at the ticks."""
        return self.colors(np.asarray(self.ticks, np.float32))

    def ramp(self, n: int = 256) -> np.ndarray:
        """``[n, 3]`` colours from vmin to vmax."""
        return self.colors(np.linspace(self.vmin, self.vmax, n, dtype=np.float32))


@dataclass(frozen=True)
class ColorWheel:
    """Motion flow: hue = direction of motion as the BEV picture shows it (forward up, ego-left left), saturation =
    speed relative to the fastest flow of the frame (white = still)."""

    label: str = "motion direction"
    note: str = "hue: direction (forward up); paler: slower (relative to the frame's fastest); white: still"

    @staticmethod
    def picture_flow(d_down: np.ndarray, d_right: np.ndarray) -> np.ndarray:
        """A displacement in the forward-up picture (``d_down`` rows, ``d_right`` columns) -> the tensor-layout
        flow ``[2, ...]`` (row = +y cells, col = +x cells) it stands for. The picture's row grows with -x and its
        column with -y (:func:`viewers.bev_layers.forward_up`), so ``(dr, dc) = (-d_right, -d_down)``."""
        return np.stack([-np.asarray(d_right, np.float32), -np.asarray(d_down, np.float32)])

    def color_of(self, forward: float, left: float, max_norm: float = 1.0) -> RGB:
        """Colour of an ego-frame motion (metres or cells along +x forward, +y left) as the viewers draw it."""
        flow = np.array([[[left]], [[forward]]], np.float32)  # tensor layout: row = +y, col = +x
        return tuple(int(c) for c in flow_to_rgb(flow, max_norm)[0, 0])  # type: ignore[return-value]

    def image(self, size: int = 96, background: RGB = (255, 255, 255)) -> np.ndarray:
        """``[size, size, 3]`` wheel: the colour at each picture offset from the centre (radius = the frame's
        fastest flow), ``background`` outside the disc."""
        c = (size - 1) / 2.0
        rr_, cc_ = np.mgrid[0:size, 0:size].astype(np.float32)
        d_down, d_right = rr_ - c, cc_ - c
        out = flow_to_rgb(self.picture_flow(d_down, d_right), max_norm=c)
        out[np.hypot(d_down, d_right) > c] = background
        return out


@dataclass(frozen=True)
class Legend:
    """The legend of one layer or box set: ``key`` (a :class:`viewers.frame.BevLayer` value or one of
    :data:`OTHER_KEYS`), a ``title``, categorical ``swatches`` and / or a colour ``bar`` / ``wheel``, and a ``note``
    (transparency, units, how it is drawn)."""

    key: str
    title: str
    swatches: tuple[Swatch, ...] = ()
    bar: ColorBar | None = None
    wheel: ColorWheel | None = None
    note: str = ""


OTHER_KEYS: tuple[str, ...] = ("pred_boxes", "pred_velocity", "gt_boxes", "boxes", "expected_depth", "depth_entropy",
                               "gt_depth", "depth_abs_error", "lifted_points", "probe_ray")
"""Legend keys that are not BEV layers."""


# ----------------------------------------------------------------------------------------------------------------
# colours that have no drawing function yet (depth debugging panels, GT boxes)


def gt_class_color(label: int) -> RGB:
    """GT colour of a class id: :func:`viewers.colors.class_color` lightened by :data:`GT_LIGHTEN`."""
    c = np.asarray(class_color(int(label)), np.float64)
    return tuple(int(round(v)) for v in c + (255.0 - c) * GT_LIGHTEN)  # type: ignore[return-value]


def gt_class_colors(labels: np.ndarray | Sequence[int]) -> np.ndarray:
    """``[n]`` class ids -> ``[n, 3]`` uint8 GT colours (draw GT boxes with these, dashed: :func:`dashed_segments`)."""
    pred = class_colors(np.asarray(labels)).astype(np.float64)
    return np.round(pred + (255.0 - pred) * GT_LIGHTEN).astype(np.uint8).reshape(-1, 3)


def dashed_segments(segments: np.ndarray, dash: float, gap: float, owner: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Split segments ``[k, 2, D]`` (D = 2 pixels or 3 metres) into dashes of length ``dash`` separated by ``gap``
    (each segment starts with a dash; a last partial dash is kept). Returns dashes ``[m, 2, D]`` and, per dash, the
    index into ``owner`` (or into ``segments`` when ``owner`` is None) ``[m]``."""
    segs = np.asarray(segments, np.float64)
    if dash <= 0 or gap < 0:
        raise ValueError(f"dash must be > 0 and gap >= 0 (got {dash}, {gap})")
    if segs.ndim != 3 or segs.shape[1] != 2:
        raise ValueError(f"segments must be [k, 2, D], got {segs.shape}")
    own = np.arange(len(segs)) if owner is None else np.asarray(owner)
    period = dash + gap
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    length = np.linalg.norm(d, axis=-1)
    n = np.where(length > 0, np.ceil(length / period), 0).astype(np.int64)  # dashes per segment
    if not n.sum():
        return np.zeros((0, 2, segs.shape[-1]), np.float32), np.zeros(0, np.int64)
    seg = np.repeat(np.arange(len(segs)), n)
    first = np.cumsum(n) - n
    start = (np.arange(len(seg)) - first[seg]) * period  # [m] distance of each dash's start along its segment
    end = np.minimum(start + dash, length[seg])
    unit = d[seg] / length[seg, None]
    out = np.stack([a[seg] + unit * start[:, None], a[seg] + unit * end[:, None]], 1)
    return out.astype(np.float32), own[seg].astype(np.int64)


def gt_depth_rgb(gt_depth: np.ndarray, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """GT depth ``[H, W]`` metres (0 = none) -> the expected-depth colour scale (turbo, 0..max_depth), no GT grey."""
    gt = np.asarray(gt_depth, np.float32)
    out = colormap(gt, 0.0, max_depth)
    out[~(gt > 0)] = NO_DEPTH_COLOR
    return out


def depth_error_rgb(abs_error: np.ndarray, max_error: float = MAX_DEPTH_ERROR) -> np.ndarray:
    """Absolute depth error ``[H, W]`` metres (NaN = no GT) -> inferno 0..max_error, no GT grey."""
    err = np.asarray(abs_error, np.float32)
    out = colormap(err, 0.0, max_error, DEPTH_ERROR_CMAP)
    out[~np.isfinite(err)] = NO_DEPTH_COLOR
    return out


def horizon_label(step: int) -> str:
    """Prediction horizon step -> ``"now"`` / ``"+0.5 s"`` / ``"+1.0 s"`` ... (steps are :data:`FUTURE_STEP_S`)."""
    return "now" if int(step) == 0 else f"+{int(step) * FUTURE_STEP_S:.1f} s"


# ----------------------------------------------------------------------------------------------------------------
# the legends


def _rgb(a: np.ndarray) -> RGB:
    return tuple(int(v) for v in np.asarray(a).reshape(3))  # type: ignore[return-value]


def class_swatches(gt: bool = False) -> tuple[Swatch, ...]:
    """One swatch per detection class: prediction colours (solid) or GT colours (dashed)."""
    ids = np.arange(len(CLASS_NAMES))
    cols = gt_class_colors(ids) if gt else class_colors(ids)
    return tuple(Swatch(name, _rgb(c), "dashed" if gt else "solid", i) for i, (name, c) in enumerate(zip(CLASS_NAMES, cols)))


MAP_NO_LABEL = bev_layers.IGNORE
"""Class id of map cells without ground truth (the map label value 255)."""


def map_swatches() -> tuple[Swatch, ...]:
    """Map classes (and 'no label') with the colours :func:`viewers.bev_layers.map_rgb` draws."""
    ids = np.array(list(range(len(MAP_CLASSES))) + [MAP_NO_LABEL])
    cols = bev_layers.map_rgb(ids[None])[0]
    names = [n.replace("_", " ") for n in MAP_CLASSES] + ["no label"]
    return tuple(Swatch(n, _rgb(c), "fill", int(i)) for n, c, i in zip(names, cols, ids))


MAP_DIFF_CASES: tuple[tuple[str, str, int, int, int], ...] = (
    # (DIFF_COLORS key, label, class id, example pred, example GT)
    ("agree_background", "both background", 0, 0, 0),
    ("true_positive", "correct class (TP)", 1, 1, 1),
    ("false_positive", "predicted, GT background (FP)", 2, 1, 0),
    ("false_negative", "missed GT (FN)", 3, 0, 1),
    ("wrong_class", "both foreground, other class", 4, 1, 2),
    ("no_label", "no GT label", MAP_NO_LABEL, 1, MAP_NO_LABEL),
)
"""The outcomes of a map cell (prediction vs GT), their class ids in :func:`map_diff_class_ids` and one (pred, GT)
pair that produces each."""


def map_diff_swatches() -> tuple[Swatch, ...]:
    """Map diff outcomes with the colours :func:`viewers.bev_layers.map_diff_rgb` draws for an example pair."""
    pred = np.array([[c[3] for c in MAP_DIFF_CASES]])
    gt = np.array([[c[4] for c in MAP_DIFF_CASES]])
    cols = bev_layers.map_diff_rgb(pred, gt)[0]
    return tuple(Swatch(label, _rgb(c), "fill", cid) for (_, label, cid, _, _), c in zip(MAP_DIFF_CASES, cols))


def probability_bar(label: str) -> ColorBar:
    return ColorBar(label, "probability", 0.0, 1.0, (0.0, 0.25, 0.5, 0.75, 1.0))


def depth_bar(max_depth: float = MAX_DEPTH, label: str = "depth") -> ColorBar:
    step = 10.0 if max_depth > 30 else 5.0
    ticks = tuple(float(t) for t in np.arange(0.0, max_depth + 1e-6, step))
    return ColorBar(label, "m", 0.0, max_depth, ticks)


def entropy_bar(max_entropy: float = MAX_ENTROPY) -> ColorBar:
    ticks = tuple(float(t) for t in np.arange(0.0, max_entropy - 0.5, 1.0)) + (round(max_entropy, 2),)
    return ColorBar("depth entropy", "nats", 0.0, max_entropy, ticks)


def depth_error_bar(max_error: float = MAX_DEPTH_ERROR) -> ColorBar:
    ticks = tuple(float(t) for t in np.linspace(0.0, max_error, 6))
    return ColorBar("|expected - GT| depth", "m", 0.0, max_error, ticks, DEPTH_ERROR_CMAP)


def all_legends(max_depth: float = MAX_DEPTH, max_entropy: float = MAX_ENTROPY,
                max_error: float = MAX_DEPTH_ERROR) -> dict[str, Legend]:
    """Every legend, keyed by BEV layer value or :data:`OTHER_KEYS` (insertion order = display order)."""
    inst_ids = np.arange(1, 9)
    inst = tuple(Swatch(f"id {i}", _rgb(c), "fill", int(i)) for i, c in zip(inst_ids, instance_colors(inst_ids)))
    fg = tuple(int(v) for v in bev_layers.segmentation_rgb(np.ones((1, 1), bool))[0, 0])
    out = [
        Legend("pred_boxes", "predicted boxes (solid)", class_swatches(False),
               note="class colour; label = class + score; line on top: the front"),
        Legend("pred_velocity", "velocity arrows (predicted)",
               note=f"class colour; 1 s of travel; none < {VELOCITY_ARROW_MIN_SPEED:g} m/s"),
        Legend("gt_boxes", "GT boxes (dashed, lighter)", class_swatches(True),
               note="same hue as the class, lighter; line on top: the front"),
        Legend(BevLayer.DET_HEATMAP.value, "detection heatmap", bar=probability_bar("object centre"),
               note="max over classes"),
        Legend(BevLayer.MAP_PRED.value, "map prediction", map_swatches(), note="background transparent in 3D"),
        Legend(BevLayer.MAP_GT.value, "map GT", map_swatches(), note="background transparent in 3D"),
        Legend(BevLayer.MAP_DIFF.value, "map pred vs GT", map_diff_swatches()),
        Legend(BevLayer.MOTION_SEGMENTATION.value, "motion segmentation",
               (Swatch("vehicle (predicted)", fg, "fill", 1),), note="background transparent"),
        Legend(BevLayer.MOTION_INSTANCES.value, "motion instances", inst,
               note="one colour per instance id, kept over the future steps"),
        Legend(BevLayer.MOTION_CENTERNESS.value, "instance centerness", bar=probability_bar("instance centre")),
        Legend(BevLayer.MOTION_FLOW.value, "motion flow", wheel=ColorWheel()),
        Legend(BevLayer.BEV_FEATURE_NORM.value, "BEV feature norm",
               bar=ColorBar("feature L2 norm", "of the 99.5th percentile", 0.0, 1.0, (0.0, 0.5, 1.0),
                            FEATURE_NORM_CMAP, relative=True), note="scale per frame"),
        Legend("expected_depth", "expected depth", bar=depth_bar(max_depth, "expected depth")),
        Legend("gt_depth", "GT depth", bar=depth_bar(max_depth, "GT depth"), note="grey: no GT"),
        Legend("depth_entropy", "depth entropy", bar=entropy_bar(max_entropy),
               note=f"max = log(bins) = {max_entropy:.2f}: uniform"),
        Legend("depth_abs_error", "depth error", bar=depth_error_bar(max_error), note="grey: no GT"),
        Legend("lifted_points", "lifted frustum points", bar=probability_bar("depth-bin probability")),
        Legend("probe_ray", "depth probe ray", bar=ColorBar("bin probability", "of the ray's max", 0.0, 1.0,
                                                            (0.0, 0.5, 1.0), relative=True),
               note="points along one camera ray, not a trajectory"),
    ]
    return {lg.key: lg for lg in out}


def legend_for(key: str | BevLayer, **kwargs: float) -> Legend:
    """The legend of one key; ``KeyError`` naming the valid keys."""
    k = key.value if isinstance(key, BevLayer) else str(key)
    legends = all_legends(**kwargs)
    if k not in legends:
        raise KeyError(f"no legend {k!r}; legends: {', '.join(legends)}")
    return legends[k]


# ----------------------------------------------------------------------------------------------------------------
# pictures

FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_SCALE = 0.42
TITLE_SCALE = 0.48
ROW_H = 18
PAD = 6
TEXT_COLOR: RGB = (20, 20, 20)
BORDER_COLOR: RGB = (170, 170, 170)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = TEXT_SCALE, color: RGB = TEXT_COLOR,
          thickness: int = 1) -> None:
    cv2.putText(img, text, (int(org[0]), int(org[1])), FONT, scale, color, thickness, cv2.LINE_AA)


def _text_width(text: str, scale: float = TEXT_SCALE, thickness: int = 1) -> int:
    return cv2.getTextSize(text, FONT, scale, thickness)[0][0]


def _fit_text(text: str, width: int, scale: float = TEXT_SCALE) -> str:
    if _text_width(text, scale) <= width:
        return text
    while text and _text_width(text + "..", scale) > width:
        text = text[:-1]
    return text + ".."


def _draw_swatch(img: np.ndarray, sw: Swatch, x: int, y: int, size: int = 12) -> None:
    """A swatch with its top-left at (x, y): a filled square with a grey border, or a line sample."""
    c = tuple(int(v) for v in sw.color)
    if sw.style == "fill":
        cv2.rectangle(img, (x, y), (x + size, y + size), c, -1)
        cv2.rectangle(img, (x, y), (x + size, y + size), BORDER_COLOR, 1)
        return
    # line sample on a dark chip so light (GT) colours stay visible
    w = 2 * size
    cv2.rectangle(img, (x, y), (x + w, y + size), (60, 60, 60), -1)
    ym = y + size // 2
    if sw.style == "solid":
        cv2.line(img, (x + 2, ym), (x + w - 2, ym), c, 2, cv2.LINE_AA)
    else:
        for s in range(x + 2, x + w - 2, 7):
            cv2.line(img, (s, ym), (min(s + 4, x + w - 2), ym), c, 2, cv2.LINE_AA)


def _tick_text(v: float) -> str:
    return f"{v:.0f}" if abs(v - round(v)) < 1e-6 else f"{v:.2g}"


BAR_HEIGHT = 12


def bar_geometry(width: int) -> tuple[int, int]:
    """(x0, x1) pixel columns of a colour bar's ramp inside a legend picture of ``width`` (used by tests and
    anyone reading values back off a burned-in bar)."""
    return PAD + 4, width - PAD - 4


def render_legend(legend: Legend, width: int = 240, background: RGB = (255, 255, 255)) -> np.ndarray:
    """One legend as an RGB picture ``[h, width, 3]`` uint8: title, swatch rows (two columns when they fit), a
    colour bar with ticks and unit, or the flow wheel with direction labels, then the note."""
    rows: list[tuple[str, object]] = [("title", legend.title)]
    sw = list(legend.swatches)
    col_fit = max((_text_width(s.label) + (16 if s.style == "fill" else 28) for s in sw), default=0)
    two_cols = len(sw) > 4 and col_fit + 4 <= (width - 2 * PAD) // 2
    per_row = 2 if two_cols else 1
    for i in range(0, len(sw), per_row):
        rows.append(("swatches", sw[i:i + per_row]))
    if legend.bar is not None:
        rows.append(("bar", legend.bar))
    if legend.wheel is not None:
        rows.append(("wheel", legend.wheel))
    if legend.note:
        rows.append(("note", legend.note))
    heights = {"title": ROW_H + 2, "swatches": ROW_H, "bar": BAR_HEIGHT + 2 * ROW_H, "wheel": 84, "note": ROW_H}
    h = PAD + sum(heights[k] for k, _ in rows) + PAD // 2
    img = np.empty((h, width, 3), np.uint8)
    img[:] = background
    y = PAD
    for kind, val in rows:
        if kind == "title":
            _text(img, _fit_text(str(val), width - 2 * PAD, TITLE_SCALE), (PAD, y + 13), TITLE_SCALE, thickness=1)
        elif kind == "swatches":
            col_w = (width - 2 * PAD) // per_row
            for j, s in enumerate(val):  # type: ignore[arg-type]
                x = PAD + j * col_w
                _draw_swatch(img, s, x, y + 2)
                off = 16 if s.style == "fill" else 28
                _text(img, _fit_text(s.label, col_w - off - 4), (x + off, y + 13))
        elif kind == "bar":
            bar: ColorBar = val  # type: ignore[assignment]
            x0, x1 = bar_geometry(width)
            ramp = bar.ramp(x1 - x0)
            img[y + 2: y + 2 + BAR_HEIGHT, x0:x1] = ramp[None]
            cv2.rectangle(img, (x0 - 1, y + 1), (x1, y + 2 + BAR_HEIGHT), BORDER_COLOR, 1)
            for t in bar.ticks:
                tx = int(round(x0 + (t - bar.vmin) / max(bar.vmax - bar.vmin, 1e-12) * (x1 - 1 - x0)))
                cv2.line(img, (tx, y + 2 + BAR_HEIGHT), (tx, y + 6 + BAR_HEIGHT), TEXT_COLOR, 1)
                s = _tick_text(t)
                tw = _text_width(s, 0.36)
                _text(img, s, (int(np.clip(tx - tw // 2, 0, width - tw)), y + BAR_HEIGHT + 17), 0.36)
            unit = f"{bar.label} ({bar.unit})"
            _text(img, _fit_text(unit, width - 2 * PAD), (PAD, y + BAR_HEIGHT + 2 * ROW_H - 2), 0.38)
        elif kind == "wheel":
            wheel: ColorWheel = val  # type: ignore[assignment]
            size = 64
            cx = PAD + 40
            img[y + 12: y + 12 + size, cx: cx + size] = wheel.image(size, background)
            _text(img, "forward", (cx + size // 2 - 24, y + 9), 0.36)
            _text(img, "left", (PAD, y + 12 + size // 2 + 4), 0.36)
            _text(img, "right", (cx + size + 4, y + 12 + size // 2 + 4), 0.36)
            _text(img, "back", (cx + size // 2 - 14, y + 12 + size + 10), 0.33)
            _text(img, "white: still", (cx + size + 48, y + 24), 0.36)
            _text(img, "pale: slow", (cx + size + 48, y + 42), 0.36)
        else:
            _text(img, _fit_text(str(val), width - 2 * PAD, 0.36), (PAD, y + 12), 0.36, (90, 90, 90))
        y += heights[kind]
    cv2.rectangle(img, (0, 0), (width - 1, h - 1), BORDER_COLOR, 1)
    return img


@dataclass(frozen=True)
class SheetLayout:
    """Where each legend of a :func:`legend_sheet` sits: key -> (x, y, w, h) pixels."""

    boxes: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)


def legend_sheet(legends: Sequence[Legend], width: int, column_width: int = 240, gap: int = 4,
                 background: RGB = (255, 255, 255), max_height: int | None = None
                 ) -> tuple[np.ndarray, SheetLayout]:
    """Several legends packed into columns (each legend into the currently shortest column), as one RGB picture
    ``[h, width, 3]`` and where each legend landed. ``max_height`` fixes the height (legends that do not fit are
    left out: check the layout)."""
    n_cols = max(1, (width + gap) // (column_width + gap))
    col_w = (width - gap * (n_cols - 1)) // n_cols
    pics = [(lg.key, render_legend(lg, col_w, background)) for lg in legends]
    heights = [0] * n_cols
    placed: dict[str, tuple[int, int, int, int]] = {}
    for key, pic in pics:
        c = int(np.argmin(heights))
        if max_height is not None and heights[c] + pic.shape[0] > max_height:
            continue
        placed[key] = (c * (col_w + gap), heights[c], pic.shape[1], pic.shape[0])
        heights[c] += pic.shape[0] + gap
    h = max_height if max_height is not None else max(max(heights) - gap, 1)
    sheet = np.empty((h, width, 3), np.uint8)
    sheet[:] = background
    for key, pic in pics:
        if key in placed:
            x, y, w, hh = placed[key]
            sheet[y:y + hh, x:x + w] = pic
    return sheet, SheetLayout(placed)


def _hex(c: Sequence[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(v) for v in c))


def legend_html(legend: Legend) -> str:
    """A legend as self-contained HTML (inline styles, the wheel as a PNG data URI) for viser's ``gui.add_html``."""
    parts = [f'<div class="beverse-legend" data-key="{html.escape(legend.key)}" '
             f'style="font:12px sans-serif;margin:2px 0 6px 0">',
             f"<b>{html.escape(legend.title)}</b><br>"]
    for s in legend.swatches:
        if s.style == "fill":
            chip = (f'<span style="display:inline-block;width:11px;height:11px;background:{_hex(s.color)};'
                    f'border:1px solid #aaa;vertical-align:middle"></span>')
        else:
            chip = (f'<span style="display:inline-block;width:20px;height:0;border-top:3px {s.style} '
                    f'{_hex(s.color)};vertical-align:middle;background:#3c3c3c"></span>')
        parts.append(f'<span data-color="{_hex(s.color)}" style="display:inline-block;margin-right:8px">'
                     f"{chip} {html.escape(s.label)}</span>")
    if legend.bar is not None:
        b = legend.bar
        stops = ", ".join(f"{_hex(c)} {100.0 * i / 10:.0f}%" for i, c in enumerate(b.colors(np.linspace(b.vmin, b.vmax, 11))))
        span = max(b.vmax - b.vmin, 1e-12)
        ticks = "".join(f'<span style="position:absolute;left:{100.0 * (t - b.vmin) / span:.1f}%;'
                        f'transform:translateX(-{100.0 * (t - b.vmin) / span:.0f}%)">{html.escape(_tick_text(t))}</span>'
                        for t in b.ticks)
        parts.append(f'<div style="height:10px;background:linear-gradient(to right, {stops});border:1px solid #aaa">'
                     f'</div><div style="position:relative;height:14px;font-size:11px">{ticks}</div>'
                     f'<span style="color:#444">{html.escape(b.label)} ({html.escape(b.unit)})</span>')
    if legend.wheel is not None:
        ok, png = cv2.imencode(".png", legend.wheel.image(64)[..., ::-1])
        assert ok
        uri = "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()
        parts.append(f'<img src="{uri}" width="64" height="64" alt="flow colour wheel"> '
                     f"<span>{html.escape(legend.wheel.note)}</span>")
    if legend.note:
        parts.append(f'<div style="color:#666">{html.escape(legend.note)}</div>')
    parts.append("</div>")
    return "".join(parts)


# ----------------------------------------------------------------------------------------------------------------
# rerun


def map_class_ids(indices: np.ndarray) -> np.ndarray:
    """Map class indices ``[H, W]`` -> uint8 class ids for ``rr.SegmentationImage`` (0..3, everything else
    :data:`MAP_NO_LABEL`); same layout (apply :func:`viewers.bev_layers.forward_up` as for the RGB layers)."""
    idx = np.asarray(indices, np.int64)
    return np.where((idx >= 0) & (idx < len(MAP_CLASSES)), idx, MAP_NO_LABEL).astype(np.uint8)


def map_diff_class_ids(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Prediction vs GT indices ``[H, W]`` -> uint8 outcome ids of :data:`MAP_DIFF_CASES` (the same decision as
    :func:`viewers.bev_layers.map_diff_rgb`; ``map_diff_swatches`` colours them identically)."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and GT {gt.shape} differ in shape")
    out = np.zeros(pred.shape, np.uint8)
    fg_p, fg_g = pred > 0, (gt > 0) & (gt != MAP_NO_LABEL)
    out[fg_p & fg_g & (pred == gt)] = 1
    out[fg_p & fg_g & (pred != gt)] = 4
    out[fg_p & (gt == 0)] = 2
    out[~fg_p & fg_g] = 3
    out[gt == MAP_NO_LABEL] = MAP_NO_LABEL
    return out


def _context(swatches: Sequence[Swatch]):
    import rerun as rr

    return rr.AnnotationContext([rr.ClassDescription(info=rr.AnnotationInfo(id=int(s.class_id), label=s.label,
                                                                           color=tuple(int(v) for v in s.color)))
                                 for s in swatches if s.class_id is not None])


def box_annotation_context(gt: bool = False):
    """``rr.AnnotationContext``: detection class id -> class name and the prediction colour (or ``"GT <name>"`` and
    the GT colour). Log boxes with ``class_ids=labels`` and no explicit colours / labels under it."""
    sw = class_swatches(gt)
    if gt:
        sw = tuple(Swatch(f"GT {s.label}", s.color, s.style, s.class_id) for s in sw)
    return _context(sw)


def map_annotation_context():
    """``rr.AnnotationContext`` for :func:`map_class_ids` images (class names, :func:`map_swatches` colours)."""
    return _context(map_swatches())


def map_diff_annotation_context():
    """``rr.AnnotationContext`` for :func:`map_diff_class_ids` images."""
    return _context(map_diff_swatches())


def instance_annotation_context(max_id: int = 255):
    """``rr.AnnotationContext`` for motion instance-id images (uint8 / uint16): ``id k`` in
    :func:`viewers.colors.instance_colors`, 0 = background (white)."""
    ids = np.arange(0, max_id + 1)
    cols = instance_colors(ids)
    return _context([Swatch("background" if i == 0 else f"instance {i}", _rgb(c), "fill", int(i))
                     for i, c in zip(ids, cols)])


def annotation_contexts(cameras: Sequence[str] | None = None) -> dict[str, object]:
    """Entity path -> annotation context for the studio's rerun layout (:mod:`viewers.rerun_log`): 3D and projected
    pred / GT boxes, map pred / GT / diff segmentation, motion instances. Log each once, ``static=True``."""
    from beverse.config import CAMERA_NAMES
    from viewers.rerun_log import bev_entity, camera_entity

    pred, gt = box_annotation_context(False), box_annotation_context(True)
    out: dict[str, object] = {"world/ego/pred_boxes": pred, "world/ego/pred_fronts": pred, "world/ego/gt_boxes": gt}
    for cam in (CAMERA_NAMES if cameras is None else cameras):
        out[f"{camera_entity(cam)}/pred_boxes"] = pred
        out[f"{camera_entity(cam)}/gt_boxes"] = gt
    out[bev_entity(BevLayer.MAP_PRED)] = map_annotation_context()
    out[bev_entity(BevLayer.MAP_GT)] = map_annotation_context()
    out[bev_entity(BevLayer.MAP_DIFF)] = map_diff_annotation_context()
    out[bev_entity(BevLayer.MOTION_INSTANCES)] = instance_annotation_context()
    return out


def log_annotation_contexts(rec, cameras: Sequence[str] | None = None) -> None:
    """Log :func:`annotation_contexts` into a ``rr.RecordingStream`` (static; call once per recording, e.g. in
    ``viewers.rerun_log.log_static``)."""
    for path, ctx in annotation_contexts(cameras).items():
        rec.log(path, ctx, static=True)


def swatch_lut(swatches: Sequence[Swatch]) -> np.ndarray:
    """``[256, 3]`` uint8 class id -> colour of the swatches (unlisted ids black): what rerun draws for a
    segmentation image under the matching annotation context."""
    lut = np.zeros((256, 3), np.uint8)
    for s in swatches:
        if s.class_id is not None and 0 <= s.class_id < 256:
            lut[s.class_id] = s.color
    return lut


def with_colorbar(image: np.ndarray, bar: ColorBar, title: str | None = None, bar_height: int = 10,
                  background: RGB = (255, 255, 255)) -> np.ndarray:
    """``image [H, W, 3]`` with a title line above (optional) and ``bar``'s ramp, ticks and unit below, as one
    picture ``[H + extra, W, 3]`` (for panels shown without a separate legend, e.g. the depth-debugging view)."""
    img = np.asarray(image, np.uint8)
    h, w = img.shape[:2]
    parts = []
    if title:
        head = np.empty((ROW_H + 2, w, 3), np.uint8)
        head[:] = background
        _text(head, _fit_text(title, w - 2 * PAD, TITLE_SCALE), (PAD, 14), TITLE_SCALE)
        parts.append(head)
    parts.append(img)
    foot = np.empty((bar_height + 2 * ROW_H - 2, w, 3), np.uint8)
    foot[:] = background
    x0, x1 = bar_geometry(w)
    foot[3:3 + bar_height, x0:x1] = bar.ramp(max(x1 - x0, 1))[None]
    for t in bar.ticks:
        tx = int(round(x0 + (t - bar.vmin) / max(bar.vmax - bar.vmin, 1e-12) * (x1 - 1 - x0)))
        cv2.line(foot, (tx, 3 + bar_height), (tx, 6 + bar_height), TEXT_COLOR, 1)
        sx = _tick_text(t)
        tw = _text_width(sx, 0.36)
        _text(foot, sx, (int(np.clip(tx - tw // 2, 0, w - tw)), bar_height + 17), 0.36)
    _text(foot, _fit_text(f"{bar.label} ({bar.unit})", w - 2 * PAD, 0.36), (PAD, bar_height + 2 * ROW_H - 6), 0.36)
    parts.append(foot)
    return np.concatenate(parts, 0)


def depth_debug_panels(cam, max_depth: float = MAX_DEPTH, max_entropy: float = MAX_ENTROPY,
                       max_error: float = MAX_DEPTH_ERROR) -> dict[str, np.ndarray]:
    """The depth-debugging pictures of one :class:`viewers.frame.CameraView` at network-input size ``[H, W]``
    (feature-grid maps upsampled nearest, so each cell is the block of pixels it covers), each with its colour bar:
    ``expected_depth`` (m), ``depth_entropy`` (nats), and when the camera has GT depth ``gt_depth`` (m, same scale)
    and ``depth_abs_error`` (m, at the feature cells' frustum pixels; grey = no GT)."""
    from viewers.worst_frames import camera_depth_error

    h, w = cam.image.shape[:2]

    def up(rgb: np.ndarray) -> np.ndarray:
        return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_NEAREST)

    legends = all_legends(max_depth, max_entropy, max_error)
    out = {
        "expected_depth": with_colorbar(up(legends["expected_depth"].bar.colors(cam.expected_depth)),
                                        legends["expected_depth"].bar, f"{cam.name}: expected depth"),
        "depth_entropy": with_colorbar(up(legends["depth_entropy"].bar.colors(cam.entropy)),
                                       legends["depth_entropy"].bar, f"{cam.name}: depth entropy"),
    }
    cells = camera_depth_error(cam)
    if cells is not None:
        out["gt_depth"] = with_colorbar(gt_depth_rgb(cam.gt_depth, max_depth), legends["gt_depth"].bar,
                                        f"{cam.name}: GT depth")
        out["depth_abs_error"] = with_colorbar(up(depth_error_rgb(cells[1], max_error)),
                                               legends["depth_abs_error"].bar, f"{cam.name}: |expected - GT|")
    return out


def legend_panel_html(keys: Sequence[str | BevLayer]) -> str:
    """The HTML of several legends (in ``keys`` order) for one viser ``gui.add_html`` panel; set the handle's
    ``content`` to a new value when the visible layers change."""
    return "".join(legend_html(legend_for(k)) for k in keys)


# ----------------------------------------------------------------------------------------------------------------
# labels on demand: few, readable, never stacked


def box_label(label: int, score: float | None = None) -> str:
    """``"car 0.82"`` (class name with spaces; the score with 2 decimals when given; GT boxes: no score)."""
    name = CLASS_NAMES[int(label)] if 0 <= int(label) < len(CLASS_NAMES) else f"class {int(label)}"
    name = name.replace("_", " ")
    return name if score is None else f"{name} {float(score):.2f}"


def label_selection(centers: np.ndarray, scores: np.ndarray, max_labels: int = 8,
                    max_distance_m: float | None = 40.0, min_separation_m: float = 4.0) -> np.ndarray:
    """Which boxes get a label in a 3D view: highest score first among boxes whose centre ``[n, 3]`` (ego frame)
    lies within ``max_distance_m`` of the ego in ``x, y``, skipping any within ``min_separation_m`` of one already
    chosen (so labels never pile up), at most ``max_labels``. Returns indices ``[k]`` in choice order."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)[:, :2]
    sc = np.asarray(scores, np.float64).reshape(-1)
    if len(c) != len(sc):
        raise ValueError(f"{len(c)} centres but {len(sc)} scores")
    order = np.argsort(-sc, kind="stable")
    chosen: list[int] = []
    for i in order:
        if len(chosen) >= max_labels:
            break
        if max_distance_m is not None and np.hypot(*c[i]) > max_distance_m:
            continue
        if chosen and np.min(np.hypot(*(c[chosen] - c[i]).T)) < min_separation_m:
            continue
        chosen.append(int(i))
    return np.asarray(chosen, np.int64)


def place_labels(anchors: np.ndarray, sizes: np.ndarray, priority: np.ndarray, bounds: tuple[int, int],
                 max_labels: int = 8, offset: tuple[int, int] = (6, -6)) -> list[tuple[int, tuple[int, int, int, int]]]:
    """Non-overlapping label rectangles in a picture: anchors ``[n, 2]`` (x, y pixels), text sizes ``[n, 2]``
    (w, h pixels, padding included), higher ``priority`` first; each label sits at ``anchor + offset`` (its
    bottom-left corner), inside ``bounds`` (W, H). Returns ``(index, (x, y, w, h))`` of the placed labels."""
    anchors = np.asarray(anchors, np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    placed: list[tuple[int, tuple[int, int, int, int]]] = []
    W, H = bounds
    for i in np.argsort(-np.asarray(priority, np.float64).reshape(-1), kind="stable"):
        if len(placed) >= max_labels:
            break
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        x, y = int(anchors[i, 0]) + offset[0], int(anchors[i, 1]) + offset[1] - h
        if x < 0 or y < 0 or x + w >= W or y + h >= H:
            continue
        if any(not (x + w < px or px + pw < x or y + h < py or py + ph < y) for _, (px, py, pw, ph) in placed):
            continue
        placed.append((int(i), (x, y, w, h)))
    return placed


def legends_for_layers(layers: Mapping[BevLayer, object] | Sequence[BevLayer]) -> list[Legend]:
    """The legends of the BEV layers a frame has (in :func:`all_legends` order)."""
    keys = {(l.value if isinstance(l, BevLayer) else str(l)) for l in layers}
    return [lg for k, lg in all_legends().items() if k in keys]
