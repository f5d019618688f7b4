"""``beverse eval``: inference over a dataset and the three metrics of docs/PAPER_TO_CODE.md §9.

* detection: decoded boxes (``beverse.postprocess.detection``) formatted as a nuScenes submission
  (``OUT/results_nusc.json``) and scored by the official devkit ``DetectionEval`` (``beverse.metrics.detection``);
  reported as the devkit does (0..1). Without the devkit (or without a nuScenes dataroot behind the dataset) the
  det metrics are null and the reason is printed.
* semantic map: IoU of divider / ped_crossing / boundary and their mean, in percent;
* motion: vehicle IoU and VPQ on the central 30 m square ("short") and the whole grid ("long"), in percent, on the
  samples whose frames are all valid, against the present-aligned (un-augmented) labels.

``OUT/metrics.json`` = ``{"det": {mAP, NDS, mATE, mASE, mAOE, mAVE, mAAE}, "map": {divider, ped_crossing,
boundary, mIoU}, "motion": {iou_short, iou_long, vpq_short, vpq_long}}``, printed as a table too.

The model runs through the one streamed forward (:class:`beverse.streaming.StreamingForward`) when the items
name their input frames (``meta["frame_tokens"]``: :class:`beverse.data.dataset.BEVerseDataset` in evaluation
mode) and the dataset is not augmented: walking a scene's keyframes in order, each input frame's 6 images are
encoded once and its BEV is reused by the next keyframes (6 images per keyframe, not 18), with the same outputs as
``model(batch)`` (``tests/test_pipeline_eval.py``). ``--recompute`` (``streamed=False``) runs ``model(batch)`` on
all S x 6 images of every keyframe instead.

The devkit evaluates whole scenes (it checks that the predictions cover exactly the samples of its split), so the
detection metrics are computed on a custom split made of the scenes whose samples were all evaluated, through a
temporary view of the dataroot (symbolic links plus a ``splits.json``); the dataroot itself is not modified.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from beverse import cli_args
from beverse.batch import (HAS_INVALID_FRAME, META, MOTION_INSTANCE, MOTION_SEGMENTATION, SEMANTIC_INDICES, collate,
                           to_device)
from beverse.cache import ByteLRU
from beverse.config import PRESETS, BEVerseConfig, get_config
from beverse.data.dataset import BEVerseDataset
from beverse.data.motion_labels import aligned_motion_labels
from beverse.data.versions import resolve_version
from beverse.distributed import gather_to_main, setup_distributed, shard_indices, teardown_distributed, world
from beverse.loading import add_runtime_arguments, load_model
from beverse.metrics.detection import evaluate_nuscenes_detection, write_submission
from beverse.metrics.map_iou import MapIoU
from beverse.metrics.motion import MotionMetrics
from beverse.postprocess.detection import decode_detections, ego_to_lidar, to_nuscenes_results
from beverse.postprocess.motion import motion_postprocess
from beverse.postprocess.semantic_map import semantic_indices
from beverse.streaming import StreamingForward

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_CHECKPOINT = REPO_ROOT / "sample_data" / "checkpoints" / "nano.pth"
"""Default ``--checkpoint`` of the ``nano`` preset."""
DEMO_CONFIG = "nano"

RESULTS_FILE = "results_nusc.json"
METRICS_FILE = "metrics.json"
DET_EVAL_DIR = "det_eval"
DEVKIT_LOG = "devkit.log"
"""What the devkit prints (its per-class table) goes to ``OUT/det_eval/devkit.log``."""
STREAM_CACHE_BYTES = 256 << 20
"""Byte budget of the streamed eval's per-frame cache (the past frames of the next keyframes: Tiny holds ~7 MB a
frame, so ~36 frames; least recently used dropped first)."""
EVAL_SPLIT_NAME = "beverse_eval"
"""Name of the custom devkit split written into the temporary dataroot view."""

DET_KEYS: tuple[str, ...] = ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
MAP_KEYS: tuple[str, ...] = ("divider", "ped_crossing", "boundary", "mIoU")
MOTION_KEYS: tuple[str, ...] = ("iou_short", "iou_long", "vpq_short", "vpq_long")
_TP_ERRORS: dict[str, str] = {"mATE": "trans_err", "mASE": "scale_err", "mAOE": "orient_err", "mAVE": "vel_err",
                              "mAAE": "attr_err"}



# ---------------------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=cli_args.choice_of(*PRESETS),
                        help="preset name (beverse.config.PRESETS)")
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", default=None,
                         help=f"model weights (default for {DEMO_CONFIG!r}: {DEMO_CHECKPOINT})")
    weights.add_argument("--random-init", type=cli_args.non_negative_int, default=None, metavar="SEED",
                         help="score a freshly initialised model (seed SEED, the trainer's from-scratch init) "
                              "instead of a checkpoint: the untrained floor")
    parser.add_argument("--dataroot", required=True, help="nuScenes-schema dataroot")
    parser.add_argument("--version", default=None, help="table folder (default: the only v1.0-* in the dataroot)")
    parser.add_argument("--split", default=None, help="scene split (default: all scenes)")
    parser.add_argument("--out", required=True, type=cli_args.creatable_dir,
                        help="output folder (results_nusc.json, metrics.json)")
    parser.add_argument("--limit", type=cli_args.positive_int, default=None, help="evaluate only the first N samples")
    parser.add_argument("--batch-size", type=cli_args.positive_int, default=1)
    parser.add_argument("--workers", type=cli_args.non_negative_int, default=0)
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None, help="torch CPU threads")
    parser.add_argument("--recompute", action="store_true",
                        help="run every keyframe's S x 6 images through the model instead of the streamed forward "
                             "(same metrics, about S times the image-encoder work)")
    add_runtime_arguments(parser)


def default_checkpoint(config_name: str) -> Path:
    """The demo checkpoint for the demo preset; other presets need ``--checkpoint``."""
    if config_name != DEMO_CONFIG:
        raise ValueError(f"--checkpoint is required for config {config_name!r} "
                         f"(only {DEMO_CONFIG!r} has a default, {DEMO_CHECKPOINT})")
    return DEMO_CHECKPOINT


# ---------------------------------------------------------------------------------------------------------------
# Accumulation
# ---------------------------------------------------------------------------------------------------------------
def _lidar2ego_matrix(meta: Mapping[str, Any]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(meta["lidar2ego_rotation"], dtype=np.float64)
    m[:3, 3] = np.asarray(meta["lidar2ego_translation"], dtype=np.float64)
    return m


@dataclass
class EvalAccumulator:
    """Detections per sample token, map IoU and motion metrics over the evaluated batches."""

    cfg: BEVerseConfig
    results: dict[str, list[dict]] = field(default_factory=dict)
    motion_samples: int = 0
    map_samples: int = 0

    def __post_init__(self) -> None:
        head = self.cfg.head
        self.map_iou = MapIoU(head.map.num_classes) if head.map is not None else None
        self.motion = MotionMetrics(head.motion.grid) if head.motion is not None else None

    def add_detections(self, preds: Sequence[Mapping[str, torch.Tensor]], metas: Sequence[Mapping[str, Any]]) -> None:
        for det, meta in zip(decode_detections(preds, self.cfg.head.det), metas):
            l2e = _lidar2ego_matrix(meta)
            boxes = ego_to_lidar(det.boxes.cpu(), torch.from_numpy(l2e[:3, :3]).float(),
                                 torch.from_numpy(l2e[:3, 3]).float())
            self.results[meta["sample_token"]] = to_nuscenes_results(
                boxes, det.scores.cpu(), det.labels.cpu(), meta["sample_token"], l2e,
                np.asarray(meta["ego2global"], dtype=np.float64))

    def add_map(self, logits: torch.Tensor, gt: torch.Tensor) -> None:
        assert self.map_iou is not None
        self.map_iou.update(semantic_indices(logits).cpu(), gt.cpu())
        self.map_samples += gt.shape[0]

    def add_motion(self, preds: Mapping[str, torch.Tensor], batch: Mapping[str, Any]) -> None:
        assert self.motion is not None
        valid = ~torch.as_tensor(batch[HAS_INVALID_FRAME]).bool().cpu()
        if not bool(valid.any()):
            return
        gt = aligned_motion_labels(batch, self.cfg, augmented=False)
        seg, inst = motion_postprocess({k: v.cpu() for k, v in preds.items()})
        self.motion.update(seg, gt[MOTION_SEGMENTATION], inst, gt[MOTION_INSTANCE], sample_valid=valid)
        self.motion_samples += int(valid.sum())

    def merge(self, other: "EvalAccumulator") -> None:
        """Add another process's shard (``torchrun``): disjoint samples, so every count and sum simply adds."""
        self.results.update(other.results)
        self.motion_samples += other.motion_samples
        self.map_samples += other.map_samples
        if self.map_iou is not None and other.map_iou is not None:
            self.map_iou.merge(other.map_iou)
        if self.motion is not None and other.motion is not None:
            self.motion.merge(other.motion)

    def null_reasons(self) -> dict[str, str]:
        """Why the map / motion metrics are null (task absent, or nothing evaluated)."""
        out = {}
        if self.map_iou is None:
            out["map"] = "the config has no map head"
        elif self.map_samples == 0:
            out["map"] = "no sample was evaluated"
        if self.motion is None:
            out["motion"] = "the config has no motion head"
        elif self.motion_samples == 0:
            out["motion"] = "no evaluated sample has all its past and future frames valid"
        return out

    def map_metrics(self) -> dict[str, float | None]:
        if self.map_iou is None or self.map_samples == 0:
            return dict.fromkeys(MAP_KEYS)
        out = self.map_iou.compute()
        iou = out["iou"]
        return {"divider": iou[1], "ped_crossing": iou[2], "boundary": iou[3], "mIoU": out["miou"]}

    def motion_metrics(self) -> dict[str, float | None]:
        if self.motion is None or self.motion_samples == 0:
            return dict.fromkeys(MOTION_KEYS)
        by_range = self.motion.compute()
        short, long = list(self.motion.ranges)  # central crop first, then the whole grid
        return {"iou_short": by_range[short]["iou"], "iou_long": by_range[long]["iou"],
                "vpq_short": by_range[short]["vpq"], "vpq_long": by_range[long]["vpq"]}


# ---------------------------------------------------------------------------------------------------------------
# Detection through the devkit
# ---------------------------------------------------------------------------------------------------------------
def complete_scenes(dataset: Any, sample_tokens: set[str]) -> list[str]:
    """Names of the dataset's scenes whose samples are all in ``sample_tokens``."""
    return [name for _, name, tokens in dataset.scenes if tokens and set(tokens) <= sample_tokens]


def _make_view(dataroot: Path, version: str, scene_names: list[str], view: Path) -> None:
    """A dataroot view under ``view``: links to every entry of ``dataroot`` and of its table folder, plus a
    ``splits.json`` holding :data:`EVAL_SPLIT_NAME` (merged with the dataroot's own custom splits)."""
    for entry in dataroot.iterdir():
        if entry.name != version:
            (view / entry.name).symlink_to(entry.resolve())
    tables = view / version
    tables.mkdir()
    splits: dict[str, list[str]] = {}
    for entry in (dataroot / version).iterdir():
        if entry.name == "splits.json":
            splits.update(json.loads(entry.read_text()))
        else:
            (tables / entry.name).symlink_to(entry.resolve())
    splits[EVAL_SPLIT_NAME] = scene_names
    (tables / "splits.json").write_text(json.dumps(splits))


def detection_metrics(result_path: Path, dataset: Any, evaluated: set[str], out_dir: Path
                      ) -> tuple[dict[str, float | None], str | None]:
    """Devkit detection metrics on the completely evaluated scenes; (null metrics, reason) when impossible."""
    dataroot, version = getattr(dataset, "dataroot", None), getattr(dataset, "version", None)
    if dataroot is None or version is None or not hasattr(dataset, "scenes"):
        return dict.fromkeys(DET_KEYS), "the dataset has no nuScenes dataroot behind it"
    scenes = complete_scenes(dataset, evaluated)
    if not scenes:
        return dict.fromkeys(DET_KEYS), ("the nuScenes devkit evaluates whole scenes and no scene was evaluated "
                                         "completely (raise --limit)")
    log_dir = out_dir / DET_EVAL_DIR
    log_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="beverse-det-view-") as tmp, \
            open(log_dir / DEVKIT_LOG, "w") as log, contextlib.redirect_stdout(log):
        view = Path(tmp)
        _make_view(Path(dataroot), version, scenes, view)
        try:
            summary = evaluate_nuscenes_detection(result_path, view, log_dir, version=version,
                                                  eval_set=EVAL_SPLIT_NAME)
        except ImportError as exc:
            return dict.fromkeys(DET_KEYS), str(exc)
        except (AssertionError, ValueError, KeyError) as exc:
            return dict.fromkeys(DET_KEYS), f"the nuScenes devkit failed: {type(exc).__name__}: {exc}"
    tp = summary.get("tp_errors", {})
    out: dict[str, float | None] = {"mAP": float(summary["mean_ap"]), "NDS": float(summary["nd_score"])}
    out.update({k: _finite_or_none(tp.get(v)) for k, v in _TP_ERRORS.items()})
    return out, None


def _finite_or_none(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------------------------------------------------------
# The evaluation
# ---------------------------------------------------------------------------------------------------------------
def streamable(dataset: Dataset) -> bool:
    """Whether a dataset's items may be streamed: not augmented (a :class:`torch.utils.data.Subset` is looked
    through). Each batch must also name its input frames (:func:`_names_frames`)."""
    while isinstance(dataset, Subset):
        dataset = dataset.dataset
    return not bool(getattr(dataset, "train", False))


def _names_frames(batch: Mapping[str, Any]) -> bool:
    metas = batch.get(META) or []
    return bool(metas) and all(isinstance(m, Mapping) and m.get("frame_tokens") for m in metas)


def evaluate(cfg: BEVerseConfig, model: nn.Module, dataset: Dataset, out_dir: str | Path, *,
             collate_fn: Callable[[list[Any]], Any] | None = None, batch_size: int = 1, workers: int = 0,
             limit: int | None = None, verbose: bool = True, streamed: bool = True,
             stream: StreamingForward | None = None) -> dict[str, dict[str, float | None]]:
    """Run ``model`` over ``dataset`` (first ``limit`` samples), write ``results_nusc.json`` and ``metrics.json``
    into ``out_dir`` and return the metrics dict (see the module docstring).

    ``streamed``: batches whose metas name their input frames go through ``stream`` (default: a
    :class:`beverse.streaming.StreamingForward` of ``model`` with a :data:`STREAM_CACHE_BYTES` cache), the others
    through ``model(batch)``; False: every batch through ``model(batch)``.

    Under ``torchrun`` (an initialised process group of W processes) each process evaluates its contiguous shard
    (:func:`beverse.distributed.shard_indices`), the accumulators are gathered and merged on rank 0, which alone
    writes the files and returns the metrics (the other ranks return ``{}``): the same numbers as one process."""
    out = Path(out_dir)
    rank, world_size = world()
    n = min(limit, len(dataset)) if limit is not None else len(dataset)
    shard = shard_indices(n, rank, world_size)
    data = dataset if (world_size == 1 and limit is None) else Subset(dataset, shard)
    loader = DataLoader(data, batch_size=batch_size, shuffle=False, num_workers=workers,
                        collate_fn=collate_fn or collate)
    device = next(model.parameters()).device
    acc = EvalAccumulator(cfg)
    head = cfg.head
    model.eval()
    if streamed and streamable(dataset) and stream is None:
        stream = StreamingForward(model, ByteLRU(STREAM_CACHE_BYTES))
    with torch.no_grad():
        for batch in tqdm(loader, desc=f"eval {cfg.name}" + (f" [rank {rank}/{world_size}]" if world_size > 1 else ""),
                          disable=not verbose, dynamic_ncols=True):
            inputs = to_device(batch, device)
            if streamed and stream is not None and _names_frames(batch):
                outputs = stream.forward_batch(inputs).outputs
            else:
                outputs = model(inputs).outputs
            if head.det is not None:
                acc.add_detections(outputs["3dod"], batch[META])
            if head.map is not None:
                acc.add_map(outputs["map"], batch[SEMANTIC_INDICES])
            if head.motion is not None:
                acc.add_motion(outputs["motion"], batch)

    parts = gather_to_main(acc)
    if parts is None:  # not rank 0: its shard went to rank 0
        return {}
    for part in parts[1:]:
        parts[0].merge(part)
    acc = parts[0]
    out.mkdir(parents=True, exist_ok=True)
    result_path = write_submission(acc.results, out / RESULTS_FILE)
    if head.det is None:
        det, reason = dict.fromkeys(DET_KEYS), "the config has no detection head"
    else:
        det, reason = detection_metrics(result_path, dataset, set(acc.results), out)
    metrics = {"det": det, "map": acc.map_metrics(), "motion": acc.motion_metrics()}
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2))
    if verbose:
        reasons = {**({"detection": reason} if reason else {}), **acc.null_reasons()}
        for task, why in reasons.items():
            print(f"{task} metrics unavailable: {why}", file=sys.stderr)
        print(format_metrics(metrics))
    return metrics


def format_metrics(metrics: Mapping[str, Mapping[str, float | None]]) -> str:
    """The metrics dict as a plain-text table (det 0..1, map / motion in percent; '-' for null)."""
    units = {"det": "", "map": " (%)", "motion": " (%)"}
    rows = [(f"{task}{units.get(task, '')}", name, "-" if v is None else f"{v:.4f}" if task == "det" else f"{v:.2f}")
            for task, values in metrics.items() for name, v in values.items()]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'task':<{w0}}  {'metric':<{w1}}  value", f"{'-' * w0}  {'-' * w1}  -----"]
    lines += [f"{a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_config(args.config)
    seed = getattr(args, "random_init", None)
    if seed is not None:
        checkpoint = None
    else:
        checkpoint = Path(args.checkpoint) if args.checkpoint else default_checkpoint(args.config)
    version = resolve_version(args.dataroot, args.version)
    info = setup_distributed(args.device)  # under torchrun: this rank's process group and device
    try:
        loaded = load_model(cfg, checkpoint, device=info.device, precision=args.precision, init_seed=seed)
        what = checkpoint if checkpoint is not None else f"untrained {cfg.name} (fresh init, seed {seed})"
        print(f"loaded {what} on {loaded.device} ({loaded.precision.value})"
              + (f", rank {info.rank} of {info.world_size}" if info.distributed else ""), file=sys.stderr)
        dataset = BEVerseDataset(args.dataroot, version, cfg, args.split, train=False)
        evaluate(cfg, loaded.model, dataset, args.out, batch_size=args.batch_size, workers=args.workers,
                 limit=args.limit, verbose=info.is_main, streamed=not args.recompute)
    finally:
        teardown_distributed()
    return 0
