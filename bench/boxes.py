"""``beverse bench boxes``: how many predicted boxes a studio user sees per keyframe, with and without the display
de-duplication (:mod:`beverse.postprocess.display`), and how much that count jumps between consecutive keyframes
(the "flicker" a stakeholder sees), next to the GT count.

The keyframes go through the studio's frame pipeline with the display de-duplication off (the official
post-processing's boxes as decoded); each keyframe's boxes are then de-duplicated by the same function the studio
uses, and both are counted above ``--score`` (the studio's default threshold 0.3). Not a timing: counts only.
"""
from __future__ import annotations

import argparse
import statistics
from typing import Any

import numpy as np

from bench.common import add_model_arguments, default_checkpoint, emit, machine, table
from beverse import cli_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_model_arguments(p)
    p.add_argument("--scene", default=None, help="scene name (default: the first)")
    p.add_argument("--keyframes", type=cli_args.positive_int, default=20, help="first N keyframes (default 20)")
    p.add_argument("--score", type=float, default=0.3, help="score threshold of the shown boxes (default 0.3)")


def _jumps(counts: list[int]) -> dict[str, float]:
    d = np.abs(np.diff(np.asarray(counts, np.int64))) if len(counts) > 1 else np.zeros(1, np.int64)
    return {"mean": float(np.mean(counts)), "max_jump": int(d.max()), "median_jump": float(np.median(d))}


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model
    from beverse.postprocess.detection import Detections
    from beverse.postprocess.display import DisplayDedupConfig, dedupe_for_display
    from viewers.dataset_view import DatasetView
    from viewers.frame_builder import FrameOptions
    from viewers.pipeline import FramePipeline

    checkpoint = default_checkpoint(args)
    loaded = load_model(args.config, checkpoint, "cpu", "fp32")
    dataset = BEVerseDataset(args.dataroot, args.version, loaded.model.cfg, split=None, train=False)
    source = DatasetView(dataset)
    scene = source.scene(args.scene) if args.scene else source.scenes()[0]
    pipe = FramePipeline(loaded.model, source, options=FrameOptions(display_dedup=DisplayDedupConfig()))
    on = DisplayDedupConfig(enabled=True)
    rows = []
    try:
        for token in scene.sample_tokens[: 2 if args.quick else args.keyframes]:
            f = pipe.frame(token)
            b = f.pred_boxes
            boxes9 = np.concatenate([b.centers[:, :2], (b.centers[:, 2] - b.sizes[:, 2] / 2)[:, None], b.sizes,
                                     b.yaw[:, None], b.velocity], 1)
            deduped = dedupe_for_display(Detections(torch.as_tensor(boxes9), torch.as_tensor(b.scores),
                                                    torch.as_tensor(b.labels)), on)
            rows.append({"keyframe": f.index_in_scene, "raw": int((b.scores >= args.score).sum()),
                         "deduplicated": int((deduped.scores >= args.score).sum()),
                         "gt": None if f.gt_boxes is None else len(f.gt_boxes)})
    finally:
        pipe.close()
    res: dict[str, Any] = {
        "bench": "boxes", "config": args.config, "checkpoint": None if checkpoint is None else str(checkpoint),
        "scene": scene.name, "score": args.score, "keyframes": rows,
        "raw": _jumps([r["raw"] for r in rows]), "deduplicated": _jumps([r["deduplicated"] for r in rows]),
        "machine": machine(),
    }
    if all(r["gt"] is not None for r in rows):
        res["gt"] = _jumps([r["gt"] for r in rows])
    return res


def render(r: dict[str, Any]) -> str:
    keys = [k for k in ("raw", "deduplicated", "gt") if k in r]
    rows = [[k, r[k]["mean"], r[k]["max_jump"], r[k]["median_jump"]] for k in keys]
    return (f"bench boxes: {r['config']} on {r['scene']}, {len(r['keyframes'])} keyframes, score >= {r['score']}\n"
            + table(["boxes", "mean per keyframe", "largest jump", "median jump"], rows))


def main(args: argparse.Namespace) -> int:
    emit(run(args), args, render)
    return 0
