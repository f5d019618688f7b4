"""``beverse train``: the BEVerse training recipe (docs/PAPER_TO_CODE.md §6, §7.2, §11).

AdamW (weight decay 0.01), gradient clipping (L2 norm 35), the one-cycle lr / beta1 schedule of
:mod:`beverse.schedule` applied per iteration, the task-weighted losses of :mod:`beverse.losses`, motion labels
aligned to the present frame (:func:`beverse.data.labels.align_motion_labels`) before the loss and fed to the
future distribution, optional CBGS class-balanced resampling, optional ImageNet backbone initialisation.

Checkpoints (``OUT/latest.pth`` and ``OUT/epoch_<k>.pth``, written atomically) carry the model, optimizer, schedule
position and iteration; ``--resume`` continues at that iteration with the same sample order (the sampler is a
function of seed and epoch; a resumed epoch skips the batches already seen). Every iteration re-seeds torch /
numpy / random from (seed, rank, iteration), so the model's own randomness (the training latent sample) repeats
exactly; the dataset's augmentation generator is its own stream (seeded by seed and rank) and restarts on resume. ``OUT/log.jsonl`` receives one JSON line per
log step (window means of every loss), ``OUT/config.json`` the configuration.

Distributed: launched by ``torchrun`` (``RANK`` / ``WORLD_SIZE`` in the environment) it uses torch.distributed
(gloo on CPU, nccl on CUDA), DistributedDataParallel, SyncBatchNorm on CUDA and a per-rank sampler.
"""
from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from tqdm import tqdm

from beverse import cli_args
from beverse.batch import (FUTURE_EGOMOTIONS, GT_BOXES, GT_DEPTH, GT_LABELS, IMG_IS_VALID, INSTANCE_CENTERNESS,
                           INSTANCE_FLOW, INSTANCE_OFFSET, MOTION_INSTANCE, MOTION_SEGMENTATION, SEMANTIC_INDICES,
                           collate, to_device)
from beverse.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from beverse.distributed import DistInfo, launched_by_torchrun, setup_distributed, teardown_distributed
from beverse.loading import Precision, add_runtime_arguments, load_model, resolve_device, resolve_precision
from beverse.config import CLASS_NAMES, PRESETS, BEVerseConfig, ResNetConfig, SwinConfig, get_config
from beverse.losses import (TASK_DET, TASK_MAP, TASK_MOTION, Penalty, depth_loss, det_loss, det_targets,
                            map_loss, motion_loss, scale_task_losses)
from beverse.distill import make_teacher, scaled_distillation_losses, teacher_outputs
from beverse.data.dataset import TRAIN_INFO_CACHE, BEVerseDataset
from beverse.data.motion_labels import aligned_motion_labels
from beverse.data.nuscenes import DataError
from beverse.data.versions import resolve_version
from beverse.model.beverse import BEVerse
from beverse.model.init import apply_prior_init, fresh_model
from beverse.model.resnet import convert_torchvision_resnet
from beverse.model.swin import convert_imagenet_swin
from beverse.schedule import OneCycleScheduler

# ---------------------------------------------------------------------------------------------------------------
# Recipe constants (docs/PAPER_TO_CODE.md §1.2 / §11)
# ---------------------------------------------------------------------------------------------------------------
BASE_LR: float = 2e-4
WEIGHT_DECAY: float = 0.01
GRAD_CLIP_NORM: float = 35.0
EPOCHS: int = 20
PAPER_BATCH_SIZE: dict[str, int] = {"tiny": 2, "small": 1, "tiny-1f": 8, "small-1f": 4}
"""Samples per GPU of the official configs; other presets default to :data:`DEFAULT_BATCH_SIZE`."""
DEFAULT_BATCH_SIZE: int = 2

DEFAULT_SPLIT = "train"
MINI_SUFFIX, MINI_TRAIN_SPLIT = "-mini", "mini_train"
"""With a ``v1.0-mini`` dataroot the default split falls back to mini_train (unless the dataroot defines train)."""

LATEST = "latest.pth"
LOG_FILE = "log.jsonl"
CONFIG_FILE = "config.json"

# names used by beverse.losses.motion_loss for the aligned labels
LOSS_MOTION_KEYS: dict[str, str] = {MOTION_SEGMENTATION: "segmentation", MOTION_INSTANCE: "instance",
                                    INSTANCE_CENTERNESS: "centerness", INSTANCE_OFFSET: "offset",
                                    INSTANCE_FLOW: "flow"}
FUTURE_INPUT_KEYS: tuple[str, ...] = (MOTION_SEGMENTATION, INSTANCE_CENTERNESS, INSTANCE_OFFSET, INSTANCE_FLOW)
"""Per future frame the 6 channels fed to the future distribution: seg, centerness, offset (2), flow (2)."""


# ---------------------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------------------
ALL_SCENES = "all"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=cli_args.choice_of(*PRESETS),
                        help="preset name (beverse.config.PRESETS)")
    parser.add_argument("--dataroot", required=True, help="nuScenes-schema dataroot")
    parser.add_argument("--version", default=None, help="table folder, e.g. v1.0-mini (default: the only v1.0-*)")
    parser.add_argument("--split", default=DEFAULT_SPLIT,
                        help=f"scene split to train on ('{ALL_SCENES}' = every scene of the dataroot; v1.0-mini "
                             f"without a {DEFAULT_SPLIT!r} split: {MINI_TRAIN_SPLIT})")
    parser.add_argument("--out", required=True, type=cli_args.creatable_dir,
                        help="output folder (checkpoints, log.jsonl, config.json)")
    parser.add_argument("--epochs", type=cli_args.positive_int, default=EPOCHS)
    parser.add_argument("--max-iters", type=cli_args.positive_int, default=None,
                        help="total iterations (overrides --epochs; the schedule spans this many)")
    parser.add_argument("--batch-size", type=cli_args.positive_int, default=None,
                        help="samples per process (default: the paper's)")
    parser.add_argument("--lr", type=cli_args.positive_float, default=BASE_LR, help="base learning rate")
    parser.add_argument("--workers", type=cli_args.non_negative_int, default=0, help="data loader worker processes")
    parser.add_argument("--seed", type=cli_args.non_negative_int, default=0)
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--resume", type=cli_args.existing_file, default=None,
                        help="checkpoint written by this command to continue from, or a resume state of `beverse "
                             "export --resumable` (schedule position kept, optimizer moments start afresh)")
    start.add_argument("--init-from", type=cli_args.existing_file, default=None,
                        help="start from these weights (strict; e.g. the demo checkpoint) with a new optimizer and a "
                             "new schedule over --max-iters (fine-tuning); not with --resume")
    parser.add_argument("--reinit", action="append", default=[], metavar="PATTERN",
                        help="with --init-from: give the modules whose names match this glob (repeatable) their "
                             "from-scratch initialisation, e.g. 'pts_bbox_head.task_decoders.3dod.task_heads.*.vel' "
                             "(a training aid, not in the paper: revives a sub-head whose ReLUs died)")
    parser.add_argument("--train-only", action="append", default=[], metavar="PATTERN",
                        help="train only the modules whose names match this glob (repeatable); every other parameter "
                             "is frozen and every other module runs in eval mode (BN statistics kept), e.g. "
                             "'pts_bbox_head.task_decoders.3dod.task_heads.*.vel' to re-fit the velocity sub-heads on "
                             "a trained model's features (a training aid, not in the paper)")
    parser.add_argument("--swin-imagenet", type=cli_args.existing_file, default=None,
                        help="ImageNet backbone weights (official Swin release, or torchvision ResNet), non-strict")
    parser.add_argument("--cbgs", action="store_true", help="CBGS class-balanced resampling of the train set")
    parser.add_argument("--no-augment", action="store_true",
                        help="train on the deterministic evaluation transform: no image or BEV augmentation (a "
                             "training aid, not the paper's recipe; e.g. with --train-only to re-fit a sub-head)")
    parser.add_argument("--log-every", type=cli_args.positive_int, default=10, help="iterations per log line")
    parser.add_argument("--save-every", type=cli_args.non_negative_int, default=0,
                        help="also write OUT/latest.pth every N iterations (0: only at epoch ends and the end)")
    parser.add_argument("--official-init", action="store_true",
                        help="keep the official effective init (docs/QUIRKS.md #20: the -2.19 heatmap / centerness priors are "
                             "never applied upstream); by default they are applied when training from scratch")
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                        help="torch CPU threads per process")
    parser.add_argument("--depth-weight", type=cli_args.non_negative_float, default=0.0,
                        help="auxiliary depth loss weight (not in the paper; BEVDepth-style cross-entropy of the "
                             "present frame's depth distributions against the dataroot's depth/ images; 0 = off)")
    parser.add_argument("--velocity-l2-iters", type=cli_args.non_negative_int, default=0, metavar="N",
                        help="training aid, not in BEVerse: for the first N iterations the detection velocity and "
                             "motion flow losses square the residual instead of L1, so the temporal model learns to "
                             "carry the displacement between frames (docs/DEMO_MODEL_DEFECTS.md section 1); "
                             "default 0 (the official L1 throughout)")
    parser.add_argument("--distill-from", type=cli_args.existing_file, default=None, metavar="CKPT",
                        help="training aid, not in BEVerse: a frozen copy of these weights (usually the --init-from "
                             "checkpoint; give it again on --resume) decodes the same BEV frames, and the detection "
                             "boxes except velocity and the semantic map are pulled towards its outputs; every batch "
                             "norm keeps its running statistics (beverse.distill: learning without forgetting)")
    parser.add_argument("--distill-weight", type=cli_args.non_negative_float, default=1.0,
                        help="weight of the --distill-from losses (default 1)")
    parser.add_argument("--no-past-grad", action="store_true",
                        help="encode the past frames' images without autograd (saves ~2/3 of the image "
                             "encoder's backward; the present frame trains it)")
    parser.add_argument("--contiguous-weights", action="store_true",
                        help="keep convolution weights in the standard NCHW layout (default: channels-last, "
                             "the same function and a faster step; see channels_last_weights)")
    add_runtime_arguments(parser)


def channels_last_weights(module: nn.Module) -> None:
    """Store every 2-D convolution weight channels-last (NHWC) and every 3-D one channels-last-3d, in place. Same
    function (the layout only), a faster step: oneDNN runs its convolutions and their
    backward without reorders and the activations follow the weights' layout. Measured on a 2-core AVX-512 CPU,
    nano fp32, batch 2 (``beverse bench train --json``: ``channels_last_step_speedup``)."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Conv3d)):
                fmt = torch.channels_last_3d if m.weight.dim() == 5 else torch.channels_last
                m.weight.data = m.weight.data.contiguous(memory_format=fmt)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="beverse train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return parser


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``beverse train`` arguments (for tests and scripts)."""
    return build_parser().parse_args(list(argv))


# ---------------------------------------------------------------------------------------------------------------
# Distributed setup
# ---------------------------------------------------------------------------------------------------------------
def seed_everything(seed: int, rank: int = 0, iteration: int = -1) -> None:
    """Seed torch, numpy and random from (seed, rank, iteration) (iteration -1: the run's start)."""
    state = np.random.SeedSequence([seed, rank, iteration + 1]).generate_state(2)
    value = int(state[0]) | (int(state[1]) << 32)
    torch.manual_seed(value)
    np.random.seed(int(state[0]))
    random.seed(value)


def _worker_init(worker_id: int) -> None:
    """Data-loader worker seeding: numpy / random from the worker's torch seed (torch seeds workers itself)."""
    seed = torch.initial_seed() % 2 ** 32
    np.random.seed(seed)
    random.seed(seed)


# ---------------------------------------------------------------------------------------------------------------
# Samplers
# ---------------------------------------------------------------------------------------------------------------
def cbgs_indices(sample_classes: Sequence[Sequence[int]], num_classes: int,
                 rng: np.random.Generator) -> list[int]:
    """CBGS resampling (mmdet3d ``CBGSDataset``, docs/PAPER_TO_CODE.md §7.2).

    For each class c, the list of samples containing it is drawn with replacement ``int(n_c * r_c)`` times with
    ``r_c = (1 / num_classes) / (n_c / sum_k n_k)``; the draws of all classes are concatenated. Classes without any
    sample are skipped (mmdet3d would divide by zero).
    """
    per_class: list[list[int]] = [[] for _ in range(num_classes)]
    for idx, classes in enumerate(sample_classes):
        for c in sorted(set(int(c) for c in classes)):
            if 0 <= c < num_classes:
                per_class[c].append(idx)
    duplicated = sum(len(v) for v in per_class)
    if duplicated == 0:
        raise ValueError("CBGS: no sample contains any class")
    out: list[int] = []
    for members in per_class:
        if not members:
            continue
        ratio = (1.0 / num_classes) / (len(members) / duplicated)
        out += rng.choice(members, int(len(members) * ratio)).tolist()
    return out


class ClassBalancedSampler(Sampler[int]):
    """A fixed CBGS-resampled index list, shuffled each epoch (seed + epoch) and split over ranks like
    :class:`DistributedSampler` (padded by wrapping to a multiple of ``world_size``)."""

    def __init__(self, indices: Sequence[int], seed: int = 0, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True) -> None:
        if not indices:
            raise ValueError("ClassBalancedSampler needs at least one index")
        self.indices = list(indices)
        self.seed, self.rank, self.world_size, self.shuffle = seed, rank, world_size, shuffle
        self.epoch = 0
        self.num_samples = math.ceil(len(self.indices) / world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        order = list(range(len(self.indices)))
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            order = torch.randperm(len(order), generator=g).tolist()
        total = self.num_samples * self.world_size
        order = (order * math.ceil(total / len(order)))[:total]
        return iter([self.indices[i] for i in order[self.rank:total:self.world_size]])

    def __len__(self) -> int:
        return self.num_samples


class SkipFirst(Sampler[int]):
    """The indices of ``base`` without the first ``skip`` ones (resuming in the middle of an epoch)."""

    def __init__(self, base: Sampler[int], skip: int) -> None:
        self.base, self.skip = base, skip

    def __iter__(self) -> Iterator[int]:
        it = iter(self.base)
        for _ in range(self.skip):
            next(it, None)
        return it

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)  # type: ignore[arg-type]


def dataset_sample_classes(dataset: Any) -> list[list[int]]:
    """Per sample the class ids of its valid GT boxes (mmdet3d ``get_cat_ids`` with ``use_valid_flag``).

    Uses ``dataset.get_cat_ids(idx)`` when the dataset has it, else the info of :class:`BEVerseDataset`
    (``info(idx).gt_labels`` where ``valid_flag``; labels -1 = not a detection class are dropped).
    """
    getter = getattr(dataset, "get_cat_ids", None)
    if getter is not None:
        return [list(getter(i)) for i in range(len(dataset))]
    if not hasattr(dataset, "info"):
        raise TypeError(f"--cbgs needs per-sample classes: {type(dataset).__name__} has neither get_cat_ids(idx) "
                        f"nor info(idx)")
    out = []
    for i in range(len(dataset)):
        info = dataset.info(i)
        labels = np.asarray(info.gt_labels)[np.asarray(info.valid_flag, dtype=bool)]
        out.append(sorted({int(c) for c in labels if c >= 0}))
    return out


def build_sampler(dataset: Any, cbgs: bool, seed: int, info: DistInfo) -> Sampler[int]:
    """CBGS or plain shuffling sampler for this rank (both deterministic given seed and ``set_epoch``)."""
    if cbgs:
        indices = cbgs_indices(dataset_sample_classes(dataset), len(CLASS_NAMES), np.random.default_rng(seed))
        return ClassBalancedSampler(indices, seed, info.rank, info.world_size)
    return DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed)


# ---------------------------------------------------------------------------------------------------------------
# Batches, labels and losses
# ---------------------------------------------------------------------------------------------------------------
def to_float32(obj: Any) -> Any:
    """Every floating tensor of a (nested) output structure as float32 (autocast outputs are bf16 / fp16)."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() else obj
    if isinstance(obj, Mapping):
        return {k: to_float32(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_float32(v) for v in obj)
    return obj


def future_distribution_inputs(aligned: Mapping[str, torch.Tensor], n_future: int) -> torch.Tensor:
    """``[B, 6 n_future, H, W]``: frames t+1..t+n of [seg, centerness, offset_row, offset_col, flow_row,
    flow_col] (raw values, 255 included [docs/QUIRKS.md #15])."""
    parts = []
    for key in FUTURE_INPUT_KEYS:
        x = aligned[key].float()
        parts.append(x.unsqueeze(2) if x.dim() == 4 else x)
    stacked = torch.cat(parts, dim=2)[:, 1:1 + n_future]  # [B, n_future, 6, H, W]
    return stacked.flatten(1, 2)


def task_losses(cfg: BEVerseConfig, outputs: Mapping[str, Any], batch: Mapping[str, Any],
                aligned_motion: Mapping[str, torch.Tensor], motion_penalty: Penalty = Penalty.L1
                ) -> dict[str, dict[str, torch.Tensor]]:
    """Unweighted losses per enabled task (``{"3dod": {...}, "map": {...}, "motion": {...}}``).

    ``motion_penalty``: of the detection velocity and motion flow residuals (BEVerse: L1; L2 during
    ``--velocity-l2-iters``)."""
    head = cfg.head
    out: dict[str, dict[str, torch.Tensor]] = {}
    if head.det is not None:
        targets = det_targets(list(batch[GT_BOXES]), list(batch[GT_LABELS]), head.det)
        out[TASK_DET] = det_loss(outputs[TASK_DET], targets, head.det, velocity_penalty=motion_penalty)
    if head.map is not None:
        out[TASK_MAP] = map_loss(outputs[TASK_MAP], batch[SEMANTIC_INDICES], head.map)
    if head.motion is not None:
        labels = {LOSS_MOTION_KEYS[k]: v for k, v in aligned_motion.items()}
        out[TASK_MOTION] = motion_loss(outputs[TASK_MOTION], labels, batch[FUTURE_EGOMOTIONS],
                                       batch[IMG_IS_VALID], head.motion, flow_penalty=motion_penalty)
    return out


def forward_losses(model: nn.Module, cfg: BEVerseConfig, batch: Mapping[str, Any], device: torch.device,
                   depth_weight: float = 0.0, precision: Precision = Precision.FP32,
                   motion_penalty: Penalty = Penalty.L1, teacher: BEVerse | None = None,
                   distill_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One training forward: align motion labels (on the batch's device before the move), run the model with the
    future labels, compute the task-weighted losses (plus ``depth_weight`` x the auxiliary depth loss on the present
    frame when the batch has ``gt_depth``). Returns (total loss, every scaled entry).

    ``precision`` bf16 / fp16: the model's forward runs under autocast (parameters stay float32: the optimizer
    updates fp32 master weights); its outputs are cast to float32 and every loss is computed outside autocast in
    float32. ``motion_penalty``: see :func:`task_losses`. ``teacher`` (with ``distill_weight`` > 0): a frozen
    model whose detection and map outputs on the same BEV frames the student's are pulled towards
    (:mod:`beverse.distill`; ``distill.*`` entries)."""
    aligned = aligned_motion_labels(batch, cfg, augmented=True)
    batch = to_device(batch, device)
    aligned = to_device(aligned, device)
    motion_kwargs = None
    if cfg.head.motion is not None and cfg.n_future > 0 and aligned:
        motion_kwargs = {"future_distribution_inputs": future_distribution_inputs(aligned, cfg.n_future)}
    with precision.autocast(device):
        staged = model(batch, motion_kwargs=motion_kwargs)
        taught = teacher_outputs(teacher, staged, batch) if teacher is not None and distill_weight > 0 else None
    outputs = to_float32(staged.outputs)
    scaled = scale_task_losses(task_losses(cfg, outputs, batch, aligned, motion_penalty), cfg.head)
    if taught is not None:
        scaled.update(scaled_distillation_losses(outputs, to_float32(taught), distill_weight))
    if depth_weight > 0 and GT_DEPTH in batch:
        scaled["depth.loss_depth"] = depth_weight * depth_loss(staged.depth[:, -1].float(), batch[GT_DEPTH],
                                                               cfg.view_transformer.dbound)
    terms = [v.reshape(()) for k, v in scaled.items() if "loss" in k]
    return torch.stack(terms).sum(), scaled


# ---------------------------------------------------------------------------------------------------------------
# Model initialisation
# ---------------------------------------------------------------------------------------------------------------
def reinit_modules(model: BEVerse, patterns: Sequence[str], seed: int = 0) -> list[str]:
    """Give every module of ``model`` whose qualified name matches one of the ``fnmatch`` ``patterns`` (and all of its
    children) the parameters and buffers a from-scratch ``BEVerse(model.cfg)`` built under ``seed`` has (priors of
    :func:`apply_prior_init` included). Returns the matched module names; ``ValueError`` if a pattern matches none."""
    matched = match_modules(model, patterns, "--reinit")
    fresh_state = fresh_model(model.cfg, seed).state_dict()
    own = model.state_dict()
    with torch.no_grad():
        for key, value in own.items():
            if any(key.startswith(n + ".") for n in matched):
                value.copy_(fresh_state[key].to(value.device, value.dtype))
    return matched


def match_modules(model: BEVerse, patterns: Sequence[str], flag: str) -> list[str]:
    """Qualified names of the modules of ``model`` matching any ``fnmatch`` pattern, in pattern order;
    ``ValueError`` naming ``flag`` when a pattern matches none."""
    names = [n for n, _ in model.named_modules() if n]
    matched: list[str] = []
    for pat in patterns:
        hits = [n for n in names if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise ValueError(f"{flag} {pat!r} matches no module of {model.cfg.name} "
                             f"(module names look like {names[len(names) // 2]!r})")
        matched += [n for n in hits if n not in matched]
    return matched


def freeze_except(model: BEVerse, patterns: Sequence[str]) -> list[nn.Module]:
    """Freeze every parameter of ``model`` outside the modules matching ``patterns`` (``requires_grad`` False) and
    return the matching modules; :func:`set_train_mode` then keeps the rest in eval mode."""
    names = match_modules(model, patterns, "--train-only")
    modules = dict(model.named_modules())
    keep = [modules[n] for n in names if not any(n.startswith(o + ".") for o in names if o != n)]
    trainable = {id(p) for m in keep for p in m.parameters()}
    if not trainable:
        raise ValueError(f"--train-only {list(patterns)} matches modules without parameters")
    for p in model.parameters():
        p.requires_grad_(id(p) in trainable)
    return keep


def set_train_mode(model: nn.Module, trainable: Sequence[nn.Module], frozen_bn: bool = False) -> None:
    """``model.train()``, or with ``--train-only`` (``trainable`` not empty): eval mode everywhere except the
    trainable modules, so frozen batch norms keep their statistics and the features are the inference ones.
    ``frozen_bn`` (with ``--distill-from``): every batch norm in eval mode, trainable ones included (running
    statistics used and kept, affine parameters still trained), so the student computes what it computes at
    inference and starts exactly at the teacher's outputs."""
    if not trainable:
        model.train()
    else:
        model.eval()
        for m in trainable:
            m.train()
    if frozen_bn:
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


def load_imagenet_backbone(model: BEVerse, path: str | os.PathLike) -> tuple[list[str], list[str]]:
    """Non-strict ImageNet initialisation of ``model.img_backbone``: the official Microsoft Swin release
    (converted with ``convert_imagenet_swin``) for a Swin backbone, a torchvision state dict for ResNet.

    Returns (missing, unexpected) key lists of the backbone load.
    """
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a state dict, found {type(obj).__name__}")
    backbone_cfg = model.cfg.image_encoder.backbone
    if isinstance(backbone_cfg, SwinConfig):
        sd = convert_imagenet_swin(obj)
    elif isinstance(backbone_cfg, ResNetConfig):
        sd = convert_torchvision_resnet(obj.get("state_dict", obj))
    else:
        raise TypeError(f"no ImageNet conversion for {type(backbone_cfg).__name__}")
    own = model.img_backbone.state_dict()
    usable = {k: v for k, v in sd.items() if k in own and own[k].shape == v.shape}
    result = model.img_backbone.load_state_dict(usable, strict=False)
    unexpected = sorted(set(sd) - set(usable))
    return list(result.missing_keys), unexpected


# ---------------------------------------------------------------------------------------------------------------
# The trainer
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class LogWindow:
    """Sums of the logged values since the last log line."""

    sums: dict[str, float] = field(default_factory=dict)
    count: int = 0
    seconds: float = 0.0
    data_seconds: float = 0.0

    def add(self, values: Mapping[str, float], seconds: float, data_seconds: float) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.count += 1
        self.seconds += seconds
        self.data_seconds += data_seconds

    def means(self) -> dict[str, float]:
        return {k: v / max(self.count, 1) for k, v in self.sums.items()}


def build_train_dataset(cfg: BEVerseConfig, args: argparse.Namespace, rank: int = 0) -> Dataset:
    """The training set of ``args`` (version defaults to the dataroot's only ``v1.0-*`` folder): augmented, the
    augmentation seeded by (seed, rank), unless ``args.no_augment`` (the evaluation transform, items with no box
    kept)."""
    version = resolve_version(args.dataroot, args.version)
    seed = args.seed * 1000 + rank
    depth = getattr(args, "depth_weight", 0.0) > 0
    def dataset(split: str | None) -> BEVerseDataset:
        return BEVerseDataset(args.dataroot, version, cfg, split, train=not getattr(args, "no_augment", False),
                              seed=seed, depth_targets=depth,
                              info_cache=TRAIN_INFO_CACHE)

    try:
        return dataset(None if args.split == ALL_SCENES else args.split)
    except DataError:
        # nuScenes-mini has no "train" split: its training scenes are "mini_train"
        if not (args.split == DEFAULT_SPLIT and version.endswith(MINI_SUFFIX)):
            raise
        return dataset(MINI_TRAIN_SPLIT)


class Trainer:
    """Everything of one training run: model (DDP-wrapped when distributed), optimizer, schedule, data.

    ``dataset`` / ``collate_fn`` / ``model`` may be given (tests); otherwise the dataset of ``args`` is built.
    """

    def __init__(self, cfg: BEVerseConfig, args: argparse.Namespace, dataset: Dataset | None = None,
                 collate_fn: Callable[[list[Any]], Any] | None = None, model: BEVerse | None = None) -> None:
        self.cfg, self.args = cfg, args
        self.info = setup_distributed(getattr(args, "device", "auto"))
        self.precision = resolve_precision(getattr(args, "precision", "fp32"), self.info.device)
        if args.threads:
            torch.set_num_threads(args.threads)
        seed_everything(args.seed, self.info.rank)
        self.out = Path(args.out)
        self.dataset = dataset if dataset is not None else build_train_dataset(cfg, args, self.info.rank)
        self.collate_fn = collate_fn or collate
        self.batch_size = args.batch_size or PAPER_BATCH_SIZE.get(cfg.name, DEFAULT_BATCH_SIZE)
        self.sampler = build_sampler(self.dataset, args.cbgs, args.seed, self.info)
        self.iters_per_epoch = math.ceil(len(self.sampler) / self.batch_size)  # type: ignore[arg-type]
        if self.iters_per_epoch == 0:
            raise ValueError("the training set is empty")
        self.total_iters = args.max_iters or args.epochs * self.iters_per_epoch

        weights_loaded = False
        if model is not None:
            module = model
        elif args.resume or getattr(args, "init_from", None):
            # the weights come from the checkpoint (strict); optimizer and schedule of --resume in resume()
            if args.resume and getattr(args, "init_from", None):
                raise ValueError("--resume and --init-from exclude each other (--resume continues a run, "
                                 "--init-from starts a new one from weights)")
            module = load_model(cfg, args.resume or args.init_from, device=self.info.device,
                                fuse=False).model.train()
            weights_loaded = True
        else:
            module = BEVerse(cfg)
        if not getattr(args, "official_init", False) and not weights_loaded:
            apply_prior_init(module)
        if getattr(args, "reinit", None):
            if not getattr(args, "init_from", None):
                raise ValueError("--reinit needs --init-from (it re-initialises part of loaded weights)")
            names = reinit_modules(module, args.reinit, args.seed)
            self._print(f"re-initialised {len(names)} modules from scratch: {', '.join(names[:8])}"
                        + (" ..." if len(names) > 8 else ""))
        if args.swin_imagenet:
            missing, unexpected = load_imagenet_backbone(module, args.swin_imagenet)
            self._print(f"ImageNet backbone init from {args.swin_imagenet}: "
                        f"{len(missing)} missing, {len(unexpected)} unused keys")
        module.to(self.info.device)
        if self.info.distributed and self.info.device.type == "cuda":
            module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
        module.past_frames_grad = not getattr(args, "no_past_grad", False)
        if not getattr(args, "contiguous_weights", False):
            channels_last_weights(module)
        self.trainable: list[nn.Module] = []
        if getattr(args, "train_only", None):
            self.trainable = freeze_except(module, args.train_only)
            n = sum(p.numel() for p in module.parameters() if p.requires_grad)
            self._print(f"training only {len(self.trainable)} modules ({n:,} parameters); the rest is frozen")
        self.module: BEVerse = module
        self.model: nn.Module = module
        self.teacher: BEVerse | None = None
        if getattr(args, "distill_from", None):
            self.teacher = make_teacher(load_model(cfg, args.distill_from, device=self.info.device,
                                                   fuse=False).model)
            if not getattr(args, "contiguous_weights", False):
                channels_last_weights(self.teacher)
            self._print(f"distilling the detection boxes (velocity excepted) and the map from {args.distill_from} "
                        f"(weight {args.distill_weight})")
        if self.info.distributed:
            ids = [self.info.local_rank] if self.info.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(module, device_ids=ids, find_unused_parameters=True)
        params = [p for p in module.parameters() if p.requires_grad]
        # the fused kernel (CPU and CUDA): the same update, 35 vs 150-200 ms per nano step on 2 CPU cores
        self.optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=WEIGHT_DECAY,
                                           fused=self.info.device.type in ("cpu", "cuda"))
        self.scheduler = OneCycleScheduler(self.optimizer, self.total_iters)
        self.iteration = 0
        if args.resume:
            self.resume(args.resume, weights=not weights_loaded)

    # ---- utilities ------------------------------------------------------------------------------------------
    def _print(self, msg: str) -> None:
        if self.info.is_main:
            tqdm.write(msg, file=sys.stderr)

    def _barrier(self) -> None:
        if self.info.distributed:
            dist.barrier()

    def _reduce_means(self, values: dict[str, float]) -> dict[str, float]:
        """Average logged values over ranks (every rank calls this at the same iterations)."""
        if not self.info.distributed or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64,
                         device=self.info.device if self.info.device.type == "cuda" else "cpu")
        dist.all_reduce(t)
        return {k: float(v) / self.info.world_size for k, v in zip(keys, t.tolist())}

    # ---- checkpoints ----------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Atomic checkpoint of model, optimizer, schedule and position (main process only)."""
        if not self.info.is_main:
            return
        meta = {"config": self.cfg.name, "iteration": self.iteration,
                "epoch": self.iteration // self.iters_per_epoch, "total_iters": self.total_iters}
        extra = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "iteration": self.iteration}
        save_checkpoint(self.module, path, meta=meta, extra=extra)

    def resume(self, path: str | os.PathLike, weights: bool = True) -> None:
        """Restore model (strict; ``weights=False``: already loaded), optimizer, schedule position and iteration
        from a checkpoint of :meth:`save`."""
        if weights:
            load_checkpoint(self.module, path, strict=True)
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if "iteration" not in obj:
            raise CheckpointError(f"{path} has no iteration: not a training checkpoint or resume state "
                                  "(weights only? use --init-from)")
        if "optimizer" not in obj:  # a resume state (beverse export --resumable): moments rebuild from zero
            self._print(f"{path} is a resume state without optimizer moments: AdamW restarts its moments")
        else:
            self.optimizer.load_state_dict(obj["optimizer"])
        for group in self.optimizer.param_groups:  # the optimizer state may be on another device
            for p in group["params"]:
                for k, v in self.optimizer.state.get(p, {}).items():
                    if isinstance(v, torch.Tensor) and k != "step":  # on the parameter's device and layout
                        self.optimizer.state[p][k] = (torch.empty_like(p).copy_(v) if v.shape == p.shape
                                                      else v.to(p.device))
        if "scheduler" in obj:
            self.scheduler.load_state_dict(obj["scheduler"])
        self.iteration = int(obj["iteration"])
        self._print(f"resumed from {path} at iteration {self.iteration}")

    # ---- one step -------------------------------------------------------------------------------------------
    def train_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """Forward, backward, clip, optimizer step at ``self.iteration``; returns the logged values."""
        set_train_mode(self.model, self.trainable, frozen_bn=self.teacher is not None)
        self.scheduler.step(self.iteration)
        penalty = self.motion_penalty()
        total, scaled = forward_losses(self.model, self.cfg, batch, self.info.device,
                                       getattr(self.args, "depth_weight", 0.0), self.precision, penalty,
                                       self.teacher, getattr(self.args, "distill_weight", 0.0))
        if not torch.isfinite(total):
            details = ", ".join(f"{k}={float(v):.4g}" for k, v in scaled.items())
            raise FloatingPointError(f"non-finite loss at iteration {self.iteration}: {details}")
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP_NORM, norm_type=2.0)
        self.optimizer.step()
        values = {k: float(v.detach()) for k, v in scaled.items()}
        values["loss"] = float(total.detach())
        values["grad_norm"] = float(grad_norm)
        values["velocity_l2"] = float(penalty is Penalty.L2)
        self.iteration += 1
        return values

    def motion_penalty(self) -> Penalty:
        """The velocity / flow penalty of the current iteration: L2 during ``--velocity-l2-iters``, then L1."""
        return Penalty.L2 if self.iteration < getattr(self.args, "velocity_l2_iters", 0) else Penalty.L1

    # ---- the loop -------------------------------------------------------------------------------------------
    def _loader(self, epoch: int, skip: int) -> DataLoader:
        self.sampler.set_epoch(epoch)  # type: ignore[attr-defined]
        sampler: Sampler[int] = SkipFirst(self.sampler, skip * self.batch_size) if skip else self.sampler
        workers = self.args.workers
        return DataLoader(self.dataset, batch_size=self.batch_size, sampler=sampler, num_workers=workers,
                          collate_fn=self.collate_fn, pin_memory=self.info.device.type == "cuda",
                          worker_init_fn=_worker_init if workers else None, drop_last=False)

    def _write_config(self) -> None:
        if not self.info.is_main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        payload = {"config": dataclasses.asdict(self.cfg), "args": {k: v for k, v in vars(self.args).items()},
                   "world_size": self.info.world_size, "batch_size": self.batch_size,
                   "iters_per_epoch": self.iters_per_epoch, "total_iters": self.total_iters}
        (self.out / CONFIG_FILE).write_text(json.dumps(payload, indent=2, default=str))

    def _log(self, window: LogWindow, epoch: int) -> dict[str, Any]:
        means = self._reduce_means(window.means())
        record = {"iteration": self.iteration, "epoch": epoch, "lr": self.scheduler.current_lr(),
                  "beta1": self.scheduler.current_beta1(), **means,
                  "sec_per_iter": window.seconds / max(window.count, 1),
                  "data_sec_per_iter": window.data_seconds / max(window.count, 1)}
        if self.info.is_main:
            with open(self.out / LOG_FILE, "a") as fh:
                fh.write(json.dumps(record) + "\n")
        return record

    def run(self) -> dict[str, Any]:
        """Train until ``total_iters``; returns {"iteration", "last" (logged values), "records", paths}."""
        self._write_config()
        records: list[dict[str, Any]] = []
        last: dict[str, float] = {}
        log_every = max(1, self.args.log_every)
        bar = tqdm(total=self.total_iters, initial=self.iteration, disable=not self.info.is_main,
                   desc=f"train {self.cfg.name}", dynamic_ncols=True)
        window = LogWindow()
        running: dict[str, float] = {}
        saved_at = -1
        try:
            while self.iteration < self.total_iters:
                epoch, skip = divmod(self.iteration, self.iters_per_epoch)
                iterator = iter(self._loader(epoch, skip))
                while self.iteration < self.total_iters:
                    seed_everything(self.args.seed, self.info.rank, self.iteration)
                    t0 = time.perf_counter()
                    batch = next(iterator, None)
                    if batch is None:
                        break
                    t_data = time.perf_counter() - t0
                    last = self.train_step(batch)
                    window.add(last, time.perf_counter() - t0, t_data)
                    for k in ("loss",) + tuple(f"{t}_sum" for t in self.cfg.head.tasks):
                        if k in last:
                            running[k] = last[k] if k not in running else 0.9 * running[k] + 0.1 * last[k]
                    bar.set_postfix({k.replace("_sum", ""): f"{v:.3f}" for k, v in running.items()}
                                    | {"lr": f"{self.scheduler.current_lr():.2e}"}, refresh=False)
                    bar.update(1)
                    if self.iteration % log_every == 0 or self.iteration == self.total_iters:
                        records.append(self._log(window, epoch))
                        window = LogWindow()
                    if self.iteration % self.iters_per_epoch == 0:
                        self.save(self.out / f"epoch_{self.iteration // self.iters_per_epoch}.pth")
                        self.save(self.out / LATEST)
                        saved_at = self.iteration
                        self._barrier()
                    elif getattr(self.args, "save_every", 0) and self.iteration % self.args.save_every == 0:
                        self.save(self.out / LATEST)
                        saved_at = self.iteration
                        self._barrier()
            if saved_at != self.iteration:
                self.save(self.out / LATEST)
                self._barrier()
        finally:
            bar.close()
        return {"iteration": self.iteration, "total_iters": self.total_iters, "last": last, "records": records,
                "checkpoint": str(self.out / LATEST), "log": str(self.out / LOG_FILE)}


def train(cfg: BEVerseConfig, args: argparse.Namespace, dataset: Dataset | None = None,
          collate_fn: Callable[[list[Any]], Any] | None = None, model: BEVerse | None = None) -> dict[str, Any]:
    """Run a training (see :class:`Trainer`); returns the summary of :meth:`Trainer.run`."""
    return Trainer(cfg, args, dataset=dataset, collate_fn=collate_fn, model=model).run()


def main(args: argparse.Namespace) -> int:
    cfg = get_config(args.config)
    try:
        summary = train(cfg, args)
    finally:
        teardown_distributed()
    if not launched_by_torchrun() or int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"iteration": summary["iteration"], "checkpoint": summary["checkpoint"],
                          "log": summary["log"], **{k: round(v, 5) for k, v in summary["last"].items()}}))
    return 0
