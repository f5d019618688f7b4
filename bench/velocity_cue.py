"""``beverse bench velocity-cue``: can the motion of objects be read from the model's BEV, and at which stage?

A probe, not a timing (docs/DEMO_MODEL_DEFECTS.md, section 1). The model's own velocity can come from the side of
the road (the synthetic world drives on the right) instead of from motion; this bench asks whether the motion
itself is in the BEV maps. For each stage below a small CNN (:class:`VelocityProbe`, trained from scratch, the
model frozen) learns (vx, vy) with the official velocity L1 at the detection GT centre cells
(:func:`beverse.losses.det_targets`) of training keyframes, **each keyframe in all four BEV flips** (identity,
y -> -y, x -> -x, both: half of them drive on the left, so the side of the road tells nothing), and is scored on
held-out keyframes as they are and mirrored (y -> -y). A cue from motion keeps its direction on the mirrored ones.

Stages (``--stages``), all from the model's inference path (:func:`beverse.loading.load_model`):

* ``frames``: the per-frame BEV maps with the past ones aligned to the present by ego-motion
  (:func:`beverse.model.temporal.align_past_frames`): the temporal model's input, ``[S * C, H, W]``;
* ``present``: the present frame's map alone ``[C, H, W]``: the control (no second frame, no displacement);
* ``temporal``: the temporal model's output, the present BEV every task head reads ``[C, H, W]``.

Per task group and held-out set: GT boxes moving faster than ``MOVING_MPS`` (count, GT speed median), the probe's
speed there (median), the share predicted moving (faster than ``PREDICTED_MOVING_MPS``), the direction cosine
(median over all of them), the mean predicted speed at static GT (< ``STATIC_MPS``), and the mean L1 over every GT
box against that of predicting 0. Everything on the CPU in fp32 (the model in the studio's fp32 path).
"""
from __future__ import annotations

import argparse
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.boxes import MOVING_MPS
from bench.common import add_model_arguments, default_checkpoint, emit, machine, table
from beverse import cli_args

STAGES = ("frames", "present", "temporal")
STATIC_MPS = 0.2
"""A GT box slower than this (m/s) counts as static."""
PREDICTED_MOVING_MPS = 0.5
"""A probe output faster than this (m/s) counts as "predicted moving"."""
PROBE_CHANNELS = 64
PROBE_LR = 2e-3
PROBE_WEIGHT_DECAY = 0.01


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_model_arguments(p)
    p.add_argument("--split", default=None, help="training scenes of --dataroot (default: all)")
    p.add_argument("--val-dataroot", type=Path, default=None,
                   help="held-out dataroot, never trained on (default: --dataroot: then the scores are on training keyframes)")
    p.add_argument("--val-version", default="v1.0-mini")
    p.add_argument("--val-split", default=None, help="held-out scenes of --val-dataroot (default: all)")
    p.add_argument("--limit", type=cli_args.positive_int, default=None, help="first N training keyframes")
    p.add_argument("--val-limit", type=cli_args.positive_int, default=None, help="first N held-out keyframes")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--iters", type=cli_args.positive_int, default=1000, help="probe training steps (default 1000)")
    p.add_argument("--batch", type=cli_args.positive_int, default=16, help="keyframes per step (default 16)")
    p.add_argument("--seed", type=cli_args.non_negative_int, default=0)


@dataclass
class ProbeSet:
    """Probe inputs per stage (fp16 ``[C_stage, H, W]`` per keyframe) and the GT of each keyframe's detection
    boxes: flat centre cell ``[n]`` (row * W + col), (vx, vy) ``[n, 2]`` (m/s, present ego frame, augmented with
    the keyframe) and task group ``[n]``."""

    inputs: dict[str, list[Any]] = field(default_factory=dict)
    cells: list[Any] = field(default_factory=list)
    velocity: list[Any] = field(default_factory=list)
    group: list[Any] = field(default_factory=list)

    def extend(self, other: "ProbeSet") -> None:
        for k, v in other.inputs.items():
            self.inputs.setdefault(k, []).extend(v)
        self.cells += other.cells
        self.velocity += other.velocity
        self.group += other.group

    def __len__(self) -> int:
        return len(self.cells)


def collect(model: Any, dataset: Any, limit: int | None, stages: list[str], progress: str = "") -> ProbeSet:
    """Run the frozen ``model`` (eval mode) on the first ``limit`` keyframes of ``dataset`` and keep each stage's
    probe input and the detection targets' centre cells and velocities."""
    import torch

    from beverse.batch import AUG_TRANSFORM, FUTURE_EGOMOTIONS, GT_BOXES, GT_LABELS, IMG_IS_VALID, collate
    from beverse.losses import det_targets
    from beverse.model.beverse import Stage
    from beverse.model.temporal import align_past_frames

    cfg = model.cfg
    out = ProbeSet(inputs={s: [] for s in stages})
    n = len(dataset) if limit is None else min(limit, len(dataset))
    t0 = time.perf_counter()
    for i in range(n):
        b = collate([dataset[i]])
        with torch.no_grad():
            frames = model(b, stop_after=Stage.BEV_FRAMES).bev_frames
            if "frames" in stages:
                aligned = align_past_frames(frames, b[FUTURE_EGOMOTIONS], cfg.view_transformer.grid, b[AUG_TRANSFORM])
                out.inputs["frames"].append(aligned[0].flatten(0, 1).half())
            if "present" in stages:
                out.inputs["present"].append(frames[0, -1].half())
            if "temporal" in stages:
                present = model.spatio_temporal(frames, b[FUTURE_EGOMOTIONS], b.get(IMG_IS_VALID), b.get(AUG_TRANSFORM))
                out.inputs["temporal"].append(present[0].half())
        t = det_targets(list(b[GT_BOXES]), list(b[GT_LABELS]), cfg.head.det)
        masks = [m[0].bool() for m in t.masks]
        out.cells.append(torch.cat([ind[0][m] for ind, m in zip(t.inds, masks)]))
        out.velocity.append(torch.cat([box[0][m][:, 8:10] for box, m in zip(t.anno_boxes, masks)]))
        out.group.append(torch.cat([torch.full((int(m.sum()),), g) for g, m in enumerate(masks)]))
        if progress and (i + 1) % 100 == 0:
            print(f"{progress}: {i + 1}/{n} keyframes, {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def build_probe(in_channels: int) -> Any:
    """The probe: three conv3x3-BN-ReLU of ``PROBE_CHANNELS`` and a conv1x1 to (vx, vy) per BEV cell."""
    import torch.nn as nn

    c = PROBE_CHANNELS
    layers: list[nn.Module] = []
    for cin in (in_channels, c, c):
        layers += [nn.Conv2d(cin, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers, nn.Conv2d(c, 2, 1))


def _predict(probe: Any, data: ProbeSet, stage: str, idx: list[int]) -> tuple[Any, Any, Any]:
    """(predicted, target) velocities ``[n, 2]`` at the GT cells of keyframes ``idx`` and their groups ``[n]``."""
    import torch

    x = torch.stack([data.inputs[stage][i] for i in idx]).float()
    y = probe(x).permute(0, 2, 3, 1).flatten(1, 2)  # [B, H * W, 2]
    pred = torch.cat([y[k, data.cells[i]] for k, i in enumerate(idx)])
    return pred, torch.cat([data.velocity[i] for i in idx]), torch.cat([data.group[i] for i in idx])


def train_probe(data: ProbeSet, stage: str, iters: int, batch: int, seed: int) -> Any:
    """A fresh probe fitted to ``data``'s stage with the official velocity L1 (AdamW, one-cycle to ``PROBE_LR``)."""
    import torch

    torch.manual_seed(seed)
    rng = random.Random(seed)
    probe = build_probe(data.inputs[stage][0].shape[0])
    opt = torch.optim.AdamW(probe.parameters(), lr=PROBE_LR, weight_decay=PROBE_WEIGHT_DECAY)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=PROBE_LR, total_steps=iters, pct_start=0.1)
    probe.train()
    for _ in range(iters):
        pred, target, _ = _predict(probe, data, stage, rng.sample(range(len(data)), min(batch, len(data))))
        loss = (pred - target).abs().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return probe.eval()


def score(pred: Any, target: Any, group: Any, group_names: list[str]) -> dict[str, Any]:
    """The summary of one held-out set (see the module docstring); ``pred`` / ``target`` ``[n, 2]`` m/s."""
    import torch

    speed, gt_speed = pred.norm(dim=-1), target.norm(dim=-1)
    moving = gt_speed > MOVING_MPS
    cos = torch.nn.functional.cosine_similarity(pred, target, dim=-1)
    groups = {}
    for g, name in enumerate(group_names):
        m = moving & (group == g)
        if m.any():
            groups[name] = {"moving_gt": int(m.sum()), "gt_speed_median": float(gt_speed[m].median()),
                            "speed_median": float(speed[m].median()),
                            "predicted_moving": float((speed[m] > PREDICTED_MOVING_MPS).float().mean()),
                            "cosine_median": float(cos[m].median())}
    static = gt_speed < STATIC_MPS
    return {"groups": groups,
            "static_speed_mean": float(speed[static].mean()) if static.any() else None,
            "l1": float((pred - target).abs().sum(-1).mean()), "l1_of_zero": float(target.abs().sum(-1).mean())}


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from beverse.data.augmentation import BevAug
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model

    flips = {"identity": BevAug(), "mirror_y": BevAug(flip_horizontal=True), "mirror_x": BevAug(flip_vertical=True),
             "both": BevAug(flip_horizontal=True, flip_vertical=True)}
    held_out = ("identity", "mirror_y")
    checkpoint = default_checkpoint(args)
    model = load_model(args.config, checkpoint, "cpu", "fp32").model
    cfg = model.cfg
    if cfg.head.det is None:
        raise SystemExit(f"preset {cfg.name} has no detection head (the probe's targets are its velocities)")
    if cfg.head.det.grid != cfg.view_transformer.grid:
        raise SystemExit(f"preset {cfg.name}: the probe reads the BEV grid at the detection grid's cells, and the two "
                         f"differ ({cfg.view_transformer.grid} vs {cfg.head.det.grid})")
    val_root = args.val_dataroot or args.dataroot
    limit, val_limit = (4, 2) if args.quick else (args.limit, args.val_limit)
    iters = 3 if args.quick else args.iters
    t0 = time.perf_counter()
    train = ProbeSet()
    for name, aug in flips.items():
        ds = BEVerseDataset(args.dataroot, args.version, cfg, split=args.split, eval_bev_aug=aug)
        train.extend(collect(model, ds, limit, args.stages, progress=f"training keyframes, {name}"))
    val = {name: collect(model, BEVerseDataset(val_root, args.val_version, cfg, split=args.val_split,
                                               eval_bev_aug=flips[name]), val_limit, args.stages,
                         progress=f"held-out keyframes, {name}") for name in held_out}
    collect_s = time.perf_counter() - t0
    names = [" / ".join(g) for g in cfg.head.det.tasks]
    stages: dict[str, Any] = {}
    for stage in args.stages:
        t1 = time.perf_counter()
        probe = train_probe(train, stage, iters, args.batch, args.seed)
        with torch.no_grad():
            stages[stage] = {name: score(*_predict(probe, v, stage, list(range(len(v)))), names)
                             for name, v in val.items()}
        stages[stage]["train_seconds"] = time.perf_counter() - t1
        print(f"stage {stage}: probe trained in {stages[stage]['train_seconds']:.0f} s", flush=True)
    return {"bench": "velocity-cue", "machine": machine(), "config": cfg.name,
            "checkpoint": None if checkpoint is None else str(checkpoint),
            "dataroot": str(args.dataroot), "val_dataroot": str(val_root),
            "train_keyframes": len(train) // len(flips), "train_items": len(train),
            "val_keyframes": len(val["identity"]), "iters": iters, "batch": args.batch,
            "collect_seconds": collect_s, "stages": stages}


def render(res: dict[str, Any]) -> str:
    rows, totals = [], []
    for stage, sets in res["stages"].items():
        for name in ("identity", "mirror_y"):
            s = sets[name]
            for group, g in s["groups"].items():
                rows.append([stage, name, group, g["moving_gt"], g["gt_speed_median"], g["speed_median"],
                             g["predicted_moving"], g["cosine_median"]])
            totals.append([stage, name, s["l1"], s["l1_of_zero"],
                           "" if s["static_speed_mean"] is None else s["static_speed_mean"]])
    head = (f"velocity cue: {res['train_keyframes']} training keyframes x 4 flips, {res['val_keyframes']} held-out, "
            f"probe {res['iters']} steps of {res['batch']} ({res['checkpoint'] or 'random weights'})")
    return "\n\n".join([head, table(["stage", "held-out", "group", "moving GT", "GT m/s", "probe m/s",
                                      "predicted moving", "cosine"], rows),
                         table(["stage", "held-out", "L1 (all GT)", "L1 of predicting 0", "m/s at static GT"],
                               totals)])


def main(args: argparse.Namespace) -> int:
    emit(run(args), args, render)
    return 0
