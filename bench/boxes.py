"""``beverse bench boxes``: how many predicted boxes a studio user sees per keyframe, with and without the display
de-duplication (:mod:`beverse.postprocess.display`), and how much that count jumps between consecutive keyframes
(the "flicker" a stakeholder sees), next to the GT count.

The keyframes go through the studio's frame pipeline with the display de-duplication off (the official
post-processing's boxes as decoded); each keyframe's boxes are then de-duplicated by the same function the studio
uses, and both are counted above ``--score`` (the studio's default threshold 0.3). Not a timing: counts only.

Velocities (the "velocity [0, 0] for every box" defect): every GT box moving faster than ``MOVING_MPS`` is matched to
the highest-scored shown (de-duplicated) box of its class whose centre is within ``MATCH_M``; the result gives the
GT and predicted speeds of those pairs (median), the share of them predicted as moving and, over those, the cosine
between the predicted and the GT direction of motion (median). ``--no-temporal`` runs the studio's "temporal off"
switch (the present frame repeated, no ego-motion): what the model predicts without any past frame. ``--mirror x|y``
mirrors every input along that BEV axis at test time, the GT with it (a mirrored world drives on the other side of
the road): a velocity read from motion keeps its direction (cosine +1), one read from the side of the road turns
around (cosine -1).

Headings (the turned and reversed boxes): every GT box whose class has an orientation (all but traffic cones, as the
nuScenes metric) is matched the same way (any speed); the result gives the heading error of those pairs in degrees
(median, share within ``HEADING_RIGHT_DEG`` and share turned around, more than ``180 - HEADING_RIGHT_DEG``), per
class. A barrier's heading is taken modulo 180 degrees (the nuScenes orientation period of barriers).

Boxes on the ego car (the "bus on the ego" defect): shown boxes whose BEV footprint overlaps the ego car the viewers
draw (:mod:`viewers.ego_car`: 4.6 x 1.9 m, rear 1.0 m behind the ego origin), raw and de-duplicated, per keyframe;
counted twice: any overlap, and overlaps larger than ``ON_EGO_MIN_M2`` (visibly over the car, not touching it).
"""
from __future__ import annotations

import argparse
import statistics
from typing import Any

import numpy as np

from bench.common import add_model_arguments, default_checkpoint, emit, machine, table
from beverse import cli_args
from beverse.config import CLASS_NAMES


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_model_arguments(p)
    p.add_argument("--scene", default=None, help="scene name (default: the first)")
    p.add_argument("--keyframes", type=cli_args.positive_int, default=20, help="first N keyframes (default 20)")
    p.add_argument("--score", type=float, default=0.3, help="score threshold of the shown boxes (default 0.3)")
    p.add_argument("--mirror", choices=MIRRORS, default="none",
                   help="mirror every input (and its GT) along this BEV axis: x -> -x or y -> -y (default: none)")
    p.add_argument("--no-temporal", action="store_true",
                   help="the studio's temporal-off switch: the present frame repeated instead of the past frames")


MIRRORS = ("none", "x", "y")
"""``--mirror`` choices: no mirror, x -> -x (``BevAug.flip_vertical``), y -> -y (``BevAug.flip_horizontal``)."""
MOVING_MPS = 1.0
"""A GT box faster than this (m/s) counts as moving."""
MATCH_M = 2.0
"""Largest centre distance (m, BEV) of a prediction matched to a GT box."""


def _match(pred: Any, gt: Any, i: int) -> int | None:
    """Index of the highest-scored box of ``pred`` of GT box ``i``'s class whose BEV centre is within
    :data:`MATCH_M` of it, or None."""
    cand = np.flatnonzero((pred.labels == gt.labels[i])
                          & (np.linalg.norm(pred.centers[:, :2] - gt.centers[i, :2], axis=1) <= MATCH_M))
    return int(cand[np.argmax(pred.scores[cand])]) if len(cand) else None


def velocity_pairs(pred: Any, gt: Any, score: float) -> list[tuple[float, float, int, float]]:
    """(GT speed, predicted speed, class id, direction cosine), speeds in m/s, for every GT box of ``gt`` moving
    faster than :data:`MOVING_MPS` that has a prediction of ``pred`` (score >= ``score``, same class, BEV centre
    within :data:`MATCH_M`; the highest-scored one). The cosine is between the two (vx, vy); 0 for a predicted
    velocity of exactly 0."""
    pred = pred.above(score)
    out = []
    for i in np.flatnonzero(np.linalg.norm(gt.velocity, axis=1) > MOVING_MPS):
        j = _match(pred, gt, i)
        if j is not None:
            g, p = float(np.linalg.norm(gt.velocity[i])), float(np.linalg.norm(pred.velocity[j]))
            cos = float(np.dot(gt.velocity[i], pred.velocity[j]) / (g * p)) if p > 0 else 0.0
            out.append((g, p, int(gt.labels[i]), cos))
    return out


HEADING_RIGHT_DEG = 30.0
"""A heading error below this (degrees) counts as right; above 180 minus it, as turned around."""
NO_HEADING = ("traffic_cone",)
"""Classes without an orientation (the nuScenes metric ignores their yaw)."""
HALF_TURN = ("barrier",)
"""Classes whose heading is taken modulo 180 degrees (nuScenes orientation period pi)."""


def heading_pairs(pred: Any, gt: Any, score: float) -> list[tuple[float, int]]:
    """(heading error in degrees, class id) for every GT box of ``gt`` whose class has an orientation that has a
    prediction of ``pred`` (score >= ``score``, same class, BEV centre within :data:`MATCH_M`; the highest-scored
    one). The error is the absolute yaw difference wrapped to [0, 180] (to [0, 90] for :data:`HALF_TURN` classes)."""
    pred = pred.above(score)
    out = []
    for i in range(len(gt)):
        name = CLASS_NAMES[int(gt.labels[i])]
        if name in NO_HEADING:
            continue
        j = _match(pred, gt, i)
        if j is not None:
            period = 180.0 if name in HALF_TURN else 360.0
            d = abs(float(np.degrees(pred.yaw[j] - gt.yaw[i]))) % period
            out.append((min(d, period - d), int(gt.labels[i])))
    return out


def _headings(pairs: list[tuple[float, int]], by_class: bool = True) -> dict[str, Any]:
    if not pairs:
        return {"matched": 0}
    err = np.asarray([e for e, _ in pairs])
    out: dict[str, Any] = {"matched": len(pairs), "error_deg_median": float(np.median(err)),
                           "share_right": float(np.mean(err < HEADING_RIGHT_DEG)),
                           "share_turned_around": float(np.mean(err > 180.0 - HEADING_RIGHT_DEG))}
    if by_class:
        out["by_class"] = {CLASS_NAMES[k]: _headings([q for q in pairs if q[1] == k], by_class=False)
                           for k in sorted({q[1] for q in pairs})}
    return out


def ego_footprint() -> np.ndarray:
    """The drawn ego car as a BEV box ``[5]`` (x, y, x_size, y_size, yaw) in the ego frame."""
    from viewers.ego_car import LENGTH, REAR_OVERHANG, WIDTH
    return np.array([LENGTH / 2 - REAR_OVERHANG, 0.0, LENGTH, WIDTH, 0.0])


ON_EGO_MIN_M2 = 0.1
"""Overlap (m^2, BEV) from which a box counts as visibly over the drawn ego car, not just touching it."""


def ego_overlaps(boxes: Any, score: float) -> np.ndarray:
    """BEV overlap areas (m^2) with :func:`ego_footprint` of the boxes of ``boxes`` (:class:`viewers.frame.Boxes`)
    scored >= ``score``, ``[k]``."""
    import torch

    from beverse.postprocess.detection import rotated_intersection_pairs
    keep = boxes.scores >= score
    if not keep.any():
        return np.zeros(0)
    bev = np.concatenate([boxes.centers[keep, :2], boxes.sizes[keep, :2], boxes.yaw[keep, None]], 1)
    ego = np.broadcast_to(ego_footprint(), bev.shape)
    return rotated_intersection_pairs(torch.tensor(bev), torch.tensor(ego)).numpy()


def on_ego(boxes: Any, score: float, min_overlap_m2: float = 0.0) -> int:
    """How many boxes of ``boxes`` scored >= ``score`` overlap :func:`ego_footprint` by more than
    ``min_overlap_m2`` square metres (BEV)."""
    return int((ego_overlaps(boxes, score) > min_overlap_m2).sum())


def _velocities(pairs: list[tuple[float, float, int, float]], by_class: bool = True) -> dict[str, Any]:
    if not pairs:
        return {"matched_moving": 0}
    g, p, c, cos = np.asarray(pairs).T
    moving = p > MOVING_MPS / 2
    out: dict[str, Any] = {"matched_moving": len(pairs), "gt_speed_median": float(np.median(g)),
                           "pred_speed_median": float(np.median(p)),
                           "abs_speed_error_median": float(np.median(np.abs(p - g))),
                           "share_predicted_moving": float(np.mean(moving)),
                           "direction_cosine_median": float(np.median(cos[moving])) if moving.any() else None}
    if by_class:
        out["by_class"] = {CLASS_NAMES[k]: _velocities([q for q in pairs if q[2] == k], by_class=False)
                           for k in sorted({q[2] for q in pairs})}
    return out


def _jumps(counts: list[int]) -> dict[str, float]:
    d = np.abs(np.diff(np.asarray(counts, np.int64))) if len(counts) > 1 else np.zeros(1, np.int64)
    return {"mean": float(np.mean(counts)), "max_jump": int(d.max()), "median_jump": float(np.median(d))}


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from beverse.data.augmentation import BevAug
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model
    from beverse.postprocess.detection import Detections
    from beverse.postprocess.display import DisplayDedupConfig, dedupe_for_display
    from viewers.backend import FrameRequest
    from viewers.dataset_view import DatasetView
    from viewers.frame import Boxes
    from viewers.frame_builder import FrameOptions
    from viewers.pipeline import FramePipeline

    checkpoint = default_checkpoint(args)
    loaded = load_model(args.config, checkpoint, "cpu", "fp32")
    mirror = args.mirror
    dataset = BEVerseDataset(args.dataroot, args.version, loaded.model.cfg, split=None, train=False,
                             eval_bev_aug=BevAug(flip_vertical=mirror == "x", flip_horizontal=mirror == "y"))
    source = DatasetView(dataset)
    scene = source.scene(args.scene) if args.scene else source.scenes()[0]
    pipe = FramePipeline(loaded.model, source, options=FrameOptions(display_dedup=DisplayDedupConfig()))
    on = DisplayDedupConfig(enabled=True)
    rows = []
    pairs: list[tuple[float, float, int, float]] = []
    headings: list[tuple[float, int]] = []
    request = FrameRequest(temporal=not args.no_temporal)
    try:
        for token in scene.sample_tokens[: 2 if args.quick else args.keyframes]:
            f = pipe.frame(token, request)
            b = f.pred_boxes
            boxes9 = np.concatenate([b.centers[:, :2], (b.centers[:, 2] - b.sizes[:, 2] / 2)[:, None], b.sizes,
                                     b.yaw[:, None], b.velocity], 1)
            deduped = dedupe_for_display(Detections(torch.as_tensor(boxes9), torch.as_tensor(b.scores),
                                                    torch.as_tensor(b.labels)), on)
            shown = Boxes.from_bottom_boxes(deduped.boxes.numpy(), deduped.labels.numpy(), deduped.scores.numpy())
            if f.gt_boxes is not None:
                pairs += velocity_pairs(shown, f.gt_boxes, args.score)
                headings += heading_pairs(shown, f.gt_boxes, args.score)
            row = {"keyframe": f.index_in_scene, "raw": int((b.scores >= args.score).sum()),
                   "deduplicated": int((deduped.scores >= args.score).sum()),
                   "gt": None if f.gt_boxes is None else len(f.gt_boxes)}
            for kind, boxes in (("raw", b), ("deduplicated", shown)):
                overlaps = ego_overlaps(boxes, args.score)
                row[f"{kind}_on_ego"] = int((overlaps > 0).sum())
                row[f"{kind}_over_ego"] = int((overlaps > ON_EGO_MIN_M2).sum())
            rows.append(row)
    finally:
        pipe.close()
    res: dict[str, Any] = {
        "bench": "boxes", "config": args.config, "checkpoint": None if checkpoint is None else str(checkpoint),
        "scene": scene.name, "score": args.score, "temporal": request.temporal, "mirror": mirror, "keyframes": rows,
        "raw": _jumps([r["raw"] for r in rows]), "deduplicated": _jumps([r["deduplicated"] for r in rows]),
        "velocity": _velocities(pairs), "heading": _headings(headings), "machine": machine(),
        "on_ego": {k: sum(r[f"{k}_on_ego"] for r in rows) for k in ("raw", "deduplicated")},
        "over_ego": {k: sum(r[f"{k}_over_ego"] for r in rows) for k in ("raw", "deduplicated")},
    }
    if all(r["gt"] is not None for r in rows):
        res["gt"] = _jumps([r["gt"] for r in rows])
    return res


def render(r: dict[str, Any]) -> str:
    keys = [k for k in ("raw", "deduplicated", "gt") if k in r]
    rows = [[k, r[k]["mean"], r[k]["max_jump"], r[k]["median_jump"]] for k in keys]
    weights = r["checkpoint"] or "random weights (no checkpoint given or found)"
    switches = "" if r.get("temporal", True) else ", temporal off (present frame repeated)"
    if r.get("mirror", "none") != "none":
        switches += f", inputs and GT mirrored ({r['mirror']} -> -{r['mirror']})"
    return (f"bench boxes: {r['config']} ({weights}) on {r['scene']}, {len(r['keyframes'])} keyframes, "
            f"score >= {r['score']}{switches}\n"
            + table(["boxes", "mean per keyframe", "largest jump", "median jump"], rows) + "\n"
            + f"boxes on the ego car, all keyframes: {r['on_ego']['raw']} raw, {r['on_ego']['deduplicated']} "
            f"de-duplicated; by more than {ON_EGO_MIN_M2} m^2: {r['over_ego']['raw']} raw, "
            f"{r['over_ego']['deduplicated']} de-duplicated\n" + _render_velocity(r) + "\n" + _render_heading(r))


def _render_velocity(r: dict[str, Any]) -> str:
    v = r["velocity"]
    if not v["matched_moving"]:
        return f"velocity: no GT box moving faster than {MOVING_MPS} m/s has a shown prediction within {MATCH_M} m"
    return (f"velocity: {v['matched_moving']} GT boxes moving > {MOVING_MPS} m/s with a shown prediction within "
            f"{MATCH_M} m: GT speed median {v['gt_speed_median']:.2f} m/s, predicted {v['pred_speed_median']:.2f}, "
            f"|error| median {v['abs_speed_error_median']:.2f}; {100 * v['share_predicted_moving']:.0f} % predicted "
            f"moving (> {MOVING_MPS / 2} m/s){_cosine(v)}" + "".join(
                f"\n  {name}: {c['matched_moving']} matched, GT {c['gt_speed_median']:.2f} m/s, predicted "
                f"{c['pred_speed_median']:.2f}, {100 * c['share_predicted_moving']:.0f} % moving{_cosine(c)}"
                for name, c in v["by_class"].items()))


def _render_heading(r: dict[str, Any]) -> str:
    h = r["heading"]
    if not h["matched"]:
        return f"heading: no GT box with an orientation has a shown prediction within {MATCH_M} m"

    def line(c: dict[str, Any]) -> str:
        return (f"median error {c['error_deg_median']:.0f} deg, {100 * c['share_right']:.0f} % within "
                f"{HEADING_RIGHT_DEG:.0f} deg, {100 * c['share_turned_around']:.0f} % turned around")
    return (f"heading: {h['matched']} GT boxes with a shown prediction within {MATCH_M} m: {line(h)}"
            + "".join(f"\n  {name}: {c['matched']} matched, {line(c)}" for name, c in h["by_class"].items()))


def _cosine(v: dict[str, Any]) -> str:
    c = v.get("direction_cosine_median")
    return "" if c is None else f", direction cosine median {c:.2f}"


def main(args: argparse.Namespace) -> int:
    emit(run(args), args, render)
    return 0
