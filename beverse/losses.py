"""Training losses of BEVerse (docs/PAPER_TO_CODE.md §6): CenterPoint detection, semantic map, future instance motion.

Every loss function returns a ``dict[str, Tensor]`` whose keys contain ``"loss"``; :func:`total_loss` applies the
task weights and sums every such key (the mmdet convention, docs/PAPER_TO_CODE.md §6).

Frames: detection targets live on the detection grid ``DetHeadConfig.grid`` (rows = y, cols = x, ego frame);
motion labels are already aligned to the present ego frame (docs/PAPER_TO_CODE.md §7.6).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F

from beverse.config import CLASS_NAMES, DetHeadConfig, HeadConfig, MapHeadConfig, MotionHeadConfig
from beverse.data.depth import depth_bin_targets

__all__ = [
    "clamped_sigmoid",
    "gaussian_focal_loss",
    "gaussian_radius",
    "gaussian_kernel",
    "draw_gaussian",
    "Penalty",
    "CenterPointTargets",
    "det_targets",
    "det_loss",
    "map_loss",
    "motion_frame_masks",
    "motion_loss",
    "scale_task_losses",
    "total_loss",
    "TASK_DET",
    "TASK_MAP",
    "TASK_MOTION",
]

# ---------------------------------------------------------------------------------------------------------------
# Constants that config.py does not carry (module-level defaults, docs/PAPER_TO_CODE.md §1.4 / §1.6 / §6).
# ---------------------------------------------------------------------------------------------------------------
SIGMOID_CLAMP: float = 1e-4
"""Clamp of the heatmap / centerness sigmoid: [1e-4, 1 - 1e-4]."""
FOCAL_ALPHA: float = 2.0
FOCAL_GAMMA: float = 4.0
FOCAL_EPS: float = 1e-12
MAX_OBJS: int = 500
"""CenterPoint ``max_objs`` (dense_reg 1)."""
GAUSSIAN_OVERLAP: float = 0.1
MIN_RADIUS: int = 2
BBOX_LOSS_WEIGHT: float = 0.25
"""L1 weight of the CenterPoint box regression."""
CODE_SIZE: int = 10
"""Regression target: dx, dy, z_gravity, log x/y/z size, sin yaw, cos yaw, vx, vy."""
REG_HEADS: tuple[str, ...] = ("reg", "height", "dim", "rot", "vel")
"""Head keys concatenated (in this order) into the 10-channel box prediction."""
VELOCITY_COLUMNS: slice = slice(8, 10)
"""Columns vx, vy of the 10-channel box code."""
HEATMAP: str = "heatmap"
IGNORE_INDEX: int = 255

# Task names (config.TASKS) and motion dictionary keys.
TASK_MAP, TASK_DET, TASK_MOTION = "map", "3dod", "motion"
SEGMENTATION, INSTANCE, CENTERNESS, OFFSET, FLOW = "segmentation", "instance", "centerness", "offset", "flow"
PRED_CENTER, PRED_OFFSET, PRED_FLOW = "instance_center", "instance_offset", "instance_flow"
PRESENT_MU, PRESENT_LOG_SIGMA = "present_mu", "present_log_sigma"
FUTURE_MU, FUTURE_LOG_SIGMA = "future_mu", "future_log_sigma"


class Penalty(enum.Enum):
    """Penalty of one regression residual r: ``L1`` |r| (every BEVerse regression), ``L2`` r^2.

    ``L2`` exists for a training aid that is not in BEVerse (``beverse train --velocity-l2-iters``,
    docs/DEMO_MODEL_DEFECTS.md section 1): under L1 the many static targets (velocity exactly 0) pull a small
    prediction back as hard as a mover pushes, and a temporal model trained from the demo checkpoint never exposes
    the displacement between frames; under r^2 a static target's pull shrinks with the prediction."""

    L1 = "l1"
    L2 = "l2"

    def __call__(self, residual: torch.Tensor) -> torch.Tensor:
        """Elementwise penalty of ``residual`` (same shape)."""
        return residual.abs() if self is Penalty.L1 else residual.square()


# ---------------------------------------------------------------------------------------------------------------
# Focal loss and gaussian targets
# ---------------------------------------------------------------------------------------------------------------
def clamped_sigmoid(logits: torch.Tensor) -> torch.Tensor:
    """sigmoid(logits) clamped to [1e-4, 1 - 1e-4] (CenterPoint ``clip_sigmoid``)."""
    return torch.sigmoid(logits).clamp(min=SIGMOID_CLAMP, max=1.0 - SIGMOID_CLAMP)


def gaussian_focal_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = FOCAL_ALPHA,
                        gamma: float = FOCAL_GAMMA, eps: float = FOCAL_EPS) -> torch.Tensor:
    """CornerNet Gaussian focal loss, element-wise (no reduction).

    Args:
        pred: probabilities (already clamped sigmoid), any shape.
        target: gaussian targets in [0, 1], same shape; peaks are exactly 1.

    Returns ``-log(p) (1-p)^alpha`` where target == 1 and ``-log(1-p) p^alpha (1-y)^gamma`` elsewhere.
    """
    pos = target.eq(1).to(pred.dtype)
    neg_weight = (1.0 - target).pow(gamma)
    pos_loss = -(pred + eps).log() * (1.0 - pred).pow(alpha) * pos
    neg_loss = -(1.0 - pred + eps).log() * pred.pow(alpha) * neg_weight * (1.0 - pos)
    return pos_loss + neg_loss


def gaussian_radius(height: float, width: float, min_overlap: float = GAUSSIAN_OVERLAP) -> float:
    """CenterNet gaussian radius (cells) of a ``height x width`` box: the minimum of the three overlap cases."""
    o = min_overlap
    b1 = height + width
    c1 = width * height * (1 - o) / (1 + o)
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - o) * width * height
    r2 = (b2 + math.sqrt(b2 ** 2 - 16 * c2)) / 2
    b3 = -2 * o * (height + width)
    c3 = (o - 1) * width * height
    r3 = (b3 + math.sqrt(b3 ** 2 - 16 * o * c3)) / 2
    return min(r1, r2, r3)


def gaussian_kernel(radius: int) -> torch.Tensor:
    """``[2r+1, 2r+1]`` Gaussian with sigma (2r+1)/6, peak 1 at the centre, values < float64 eps * max zeroed."""
    diameter = 2 * radius + 1
    sigma = diameter / 6.0
    ax = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-(ax.view(-1, 1) ** 2 + ax.view(1, -1) ** 2) / (2 * sigma * sigma))
    g[g < torch.finfo(torch.float64).eps * g.max()] = 0
    return g.to(torch.float32)


def draw_gaussian(heatmap: torch.Tensor, col: int, row: int, radius: int) -> None:
    """Element-wise max of :func:`gaussian_kernel` (radius) centred on cell (row, col) into ``heatmap [H, W]``,
    clipped at the borders (in place)."""
    h, w = heatmap.shape
    g = gaussian_kernel(radius).to(heatmap)
    left, right = min(col, radius), min(w - col, radius + 1)
    top, bottom = min(row, radius), min(h - row, radius + 1)
    region = heatmap[row - top:row + bottom, col - left:col + right]
    patch = g[radius - top:radius + bottom, radius - left:radius + right]
    region.copy_(torch.maximum(region, patch))


# ---------------------------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class CenterPointTargets:
    """Per task group g (``cfg.tasks`` order) lists of batched targets.

    heatmaps[g]: ``[B, n_cls_g, H, W]``; anno_boxes[g]: ``[B, MAX_OBJS, 10]`` (dx, dy, z_gravity, log sizes,
    sin, cos, vx, vy); inds[g]: ``[B, MAX_OBJS]`` long, flat cell index row * W + col; masks[g]: ``[B, MAX_OBJS]``
    uint8 (1 = a real object).
    """

    heatmaps: list[torch.Tensor]
    anno_boxes: list[torch.Tensor]
    inds: list[torch.Tensor]
    masks: list[torch.Tensor]


def _group_class_ids(cfg: DetHeadConfig) -> list[list[int]]:
    return [[CLASS_NAMES.index(name) for name in group] for group in cfg.tasks]


def _sample_targets(boxes: torch.Tensor, labels: torch.Tensor, cfg: DetHeadConfig
                    ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
    """Targets of one sample. ``boxes [n, 9]`` ego frame, bottom z; ``labels [n]`` global class ids."""
    grid = cfg.grid
    h, w = grid.shape
    x_lo, y_lo = grid.xbound[0], grid.ybound[0]
    step_x, step_y = grid.xbound[2], grid.ybound[2]
    boxes = boxes.detach().to("cpu", torch.float32)
    labels = labels.detach().to("cpu")
    z_gravity = boxes[:, 2] + boxes[:, 5] * 0.5
    # Continuous centre cell coordinates in float32 (as the official float32 tensor arithmetic).
    cx_all = (boxes[:, 0] - x_lo) / step_x
    cy_all = (boxes[:, 1] - y_lo) / step_y
    # [docs/QUIRKS.md #12] integer cell by truncation toward zero, so coordinates in (-1, 0) land in cell 0.
    col_all = cx_all.to(torch.int32)
    row_all = cy_all.to(torch.int32)
    heatmaps, annos, inds, masks = [], [], [], []
    for class_ids in _group_class_ids(cfg):
        heat = torch.zeros(len(class_ids), h, w)
        anno = torch.zeros(MAX_OBJS, CODE_SIZE)
        ind = torch.zeros(MAX_OBJS, dtype=torch.long)
        mask = torch.zeros(MAX_OBJS, dtype=torch.uint8)
        # Class-major order inside the group, stored order inside a class (mmdet3d task masks).
        members = [(local, int(i)) for local, cid in enumerate(class_ids)
                   for i in torch.nonzero(labels == cid).flatten().tolist()]
        for k, (local, i) in enumerate(members[:MAX_OBJS]):
            sx, sy, sz, yaw, vx, vy = boxes[i, 3:9].tolist()
            width, length = sx / step_x, sy / step_y
            if not (width > 0 and length > 0):
                continue
            radius = max(MIN_RADIUS, int(gaussian_radius(length, width, GAUSSIAN_OVERLAP)))
            col, row = int(col_all[i]), int(row_all[i])
            if not (0 <= col < w and 0 <= row < h):
                continue
            draw_gaussian(heat[local], col, row, radius)
            ind[k] = row * w + col
            mask[k] = 1
            anno[k, 0] = cx_all[i] - col
            anno[k, 1] = cy_all[i] - row
            anno[k, 2] = z_gravity[i]
            anno[k, 3:] = torch.tensor([math.log(sx), math.log(sy), math.log(sz),
                                        math.sin(yaw), math.cos(yaw), vx, vy])
        heatmaps.append(heat)
        annos.append(anno)
        inds.append(ind)
        masks.append(mask)
    return heatmaps, annos, inds, masks


def det_targets(gt_boxes: Sequence[torch.Tensor], gt_labels: Sequence[torch.Tensor],
                cfg: DetHeadConfig) -> CenterPointTargets:
    """CenterPoint targets (docs/PAPER_TO_CODE.md §6.1) for a batch.

    Args:
        gt_boxes: per sample ``[n, 9]`` (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy), ego frame.
        gt_labels: per sample ``[n]`` global class ids (``config.CLASS_NAMES``).
        cfg: detection head config (grid, task groups).

    Returns batched :class:`CenterPointTargets` on the device of the first box tensor.
    """
    device = gt_boxes[0].device if len(gt_boxes) else torch.device("cpu")
    per_sample = [_sample_targets(b, l, cfg) for b, l in zip(gt_boxes, gt_labels)]
    n_groups = len(cfg.tasks)
    stacked = [[torch.stack([s[field][g] for s in per_sample]).to(device) for g in range(n_groups)]
               for field in range(4)]
    return CenterPointTargets(*stacked)


def det_loss(preds: Sequence[Mapping[str, torch.Tensor]], targets: CenterPointTargets,
             cfg: DetHeadConfig, velocity_penalty: Penalty = Penalty.L1) -> dict[str, torch.Tensor]:
    """CenterPoint losses (docs/PAPER_TO_CODE.md §6.1), one heatmap and one box loss per task group.

    The box loss is the code-weighted L1 of the 10 code channels; ``velocity_penalty`` ``L2`` squares the residual
    of the two velocity channels instead (a training aid, see :class:`Penalty`; BEVerse: ``L1``).

    Args:
        preds: per group dict with reg ``[B,2,H,W]``, height ``[B,1,H,W]``, dim ``[B,3,H,W]`` (log sizes),
            rot ``[B,2,H,W]`` (sin, cos), vel ``[B,2,H,W]``, heatmap ``[B,n_cls,H,W]`` (logits).
        targets: from :func:`det_targets`.

    Returns ``{"task{g}.loss_heatmap", "task{g}.loss_bbox"}`` for every group g.
    """
    out: dict[str, torch.Tensor] = {}
    for g, pred in enumerate(preds):
        heat_t = targets.heatmaps[g]
        heat_p = clamped_sigmoid(pred[HEATMAP])
        num_pos = max(float(heat_t.eq(1).sum()), 1.0)
        out[f"task{g}.loss_heatmap"] = gaussian_focal_loss(heat_p, heat_t).sum() / num_pos

        box_p = torch.cat([pred[k] for k in REG_HEADS], dim=1)  # [B, 10, H, W]
        b, c = box_p.shape[:2]
        box_p = box_p.permute(0, 2, 3, 1).reshape(b, -1, c)
        ind = targets.inds[g]
        gathered = box_p.gather(1, ind.unsqueeze(-1).expand(-1, -1, c))  # [B, MAX_OBJS, 10]
        target = targets.anno_boxes[g]
        mask = targets.masks[g].unsqueeze(-1).expand_as(target).to(gathered.dtype)
        not_nan = ~torch.isnan(target)
        mask = mask * not_nan.to(mask.dtype)
        target = torch.where(not_nan, target, torch.zeros_like(target))
        weights = mask * gathered.new_tensor(cfg.code_weights)
        num = targets.masks[g].float().sum()
        residual = gathered - target
        per = residual.abs()
        if velocity_penalty is not Penalty.L1:
            per = torch.cat([per[..., :VELOCITY_COLUMNS.start], velocity_penalty(residual[..., VELOCITY_COLUMNS]),
                             per[..., VELOCITY_COLUMNS.stop:]], dim=-1)
        box = (per * weights).sum() / (num + 1e-4)
        out[f"task{g}.loss_bbox"] = BBOX_LOSS_WEIGHT * box
    return out


# ---------------------------------------------------------------------------------------------------------------
# Semantic map
# ---------------------------------------------------------------------------------------------------------------
def map_loss(logits: torch.Tensor, semantic_indices: torch.Tensor, cfg: MapHeadConfig) -> dict[str, torch.Tensor]:
    """Class-weighted cross-entropy averaged over *all* pixels (docs/PAPER_TO_CODE.md §6.2).

    Args:
        logits: ``[B, C, H, W]`` on the map grid; semantic_indices: ``[B, H, W]`` long class ids.

    Returns ``{"loss_semantic_seg": scalar}`` (task weight applied later by :func:`total_loss`).
    """
    weight = logits.new_tensor(cfg.class_weights)
    per_pixel = F.cross_entropy(logits, semantic_indices.long(), weight=weight, reduction="none")
    return {"loss_semantic_seg": per_pixel.mean()}


# ---------------------------------------------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------------------------------------------
def motion_frame_masks(img_is_valid: torch.Tensor, n_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """'past_valid' masks (docs/PAPER_TO_CODE.md §6.3).

    Args:
        img_is_valid: ``[B, R + n_frames - 1]`` bool, past..present..future (R = receptive field).
        n_frames: present + future frames T.

    Returns (frame_mask ``[B, T]`` bool: valid future frames of samples whose past is fully valid,
    sample_mask ``[B]`` bool: past fully valid; used by the KL loss).
    """
    valid = img_is_valid.bool()
    receptive = valid.shape[1] - n_frames + 1
    past_valid = valid[:, :receptive].all(dim=1)
    frame_mask = valid[:, receptive - 1:].clone()
    frame_mask[~past_valid] = False
    return frame_mask, past_valid


def _discounts(n_frames: int, discount: float, like: torch.Tensor) -> torch.Tensor:
    return discount ** torch.arange(n_frames, dtype=like.dtype, device=like.device)


def _zero(like: torch.Tensor) -> torch.Tensor:
    """A zero that stays attached to the graph of ``like``."""
    return like.sum() * 0.0


def _motion_seg_loss(logits: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor,
                     cfg: MotionHeadConfig) -> torch.Tensor:
    b, t, c, h, w = logits.shape
    weight = logits.new_tensor(cfg.class_weights)
    ce = F.cross_entropy(logits.reshape(b * t, c, h, w), target.reshape(b * t, h, w).long(), weight=weight,
                         ignore_index=IGNORE_INDEX, reduction="none").reshape(b, t, h * w)
    ce = ce * _discounts(t, cfg.future_discount, ce).view(1, t, 1)
    kept = ce[frame_mask]  # [n_valid, H*W]
    if kept.shape[0] == 0:
        return _zero(logits)
    k = int(cfg.top_k_ratio * h * w)
    top = torch.topk(kept, k, dim=1).values
    return top.mean()


def _motion_center_loss(logits: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor,
                        cfg: MotionHeadConfig) -> torch.Tensor:
    t = logits.shape[1]
    disc = _discounts(t, cfg.future_discount, logits).view(1, t)
    loss = gaussian_focal_loss(clamped_sigmoid(logits), target).flatten(2).sum(-1) * disc  # [B, T]
    n_pos = target.eq(1).flatten(2).sum(-1).to(logits.dtype) * disc  # [B, T]
    loss = torch.where(frame_mask, loss, torch.zeros_like(loss))
    num = torch.where(frame_mask, n_pos, torch.zeros_like(n_pos)).sum().clamp(min=1.0)
    return loss.sum() / num


def _motion_vector_loss(pred: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor,
                        cfg: MotionHeadConfig, penalty: Penalty = Penalty.L1) -> torch.Tensor:
    """L1 (or ``penalty``) summed over the 2 channels, discounted, averaged over instance pixels of valid frames."""
    t = pred.shape[1]
    valid = (target[:, :, 0] != IGNORE_INDEX) & (target[:, :, 1] != IGNORE_INDEX)  # [B, T, H, W]
    valid = valid & frame_mask[:, :, None, None]
    err = penalty(pred - target).sum(dim=2)  # [B, T, H, W]
    err = err * _discounts(t, cfg.future_discount, err).view(1, t, 1, 1)
    n = valid.sum()
    if n == 0:
        return _zero(pred)
    return err[valid].sum() / n


def _kl_loss(preds: Mapping[str, torch.Tensor], sample_mask: torch.Tensor) -> torch.Tensor:
    """KL(future || present) of diagonal Gaussians with log std-devs, summed over channels (docs/PAPER_TO_CODE.md §6.3)."""
    mu_p, ls_p = preds[PRESENT_MU], preds[PRESENT_LOG_SIGMA]
    mu_f, ls_f = preds[FUTURE_MU], preds[FUTURE_LOG_SIGMA]
    kl = ls_p - ls_f - 0.5 + (torch.exp(2 * ls_f) + (mu_f - mu_p) ** 2) / (2 * torch.exp(2 * ls_p))
    kl = kl.sum(dim=1)  # [B, h, w]
    kl = kl[sample_mask]
    if kl.shape[0] == 0:
        return _zero(mu_p) + _zero(mu_f) + _zero(ls_p) + _zero(ls_f)
    return kl.mean()


def motion_loss(preds: Mapping[str, torch.Tensor], labels: Mapping[str, torch.Tensor],
                future_egomotions: torch.Tensor | None, img_is_valid: torch.Tensor,
                cfg: MotionHeadConfig, flow_penalty: Penalty = Penalty.L1) -> dict[str, torch.Tensor]:
    """Motion losses (docs/PAPER_TO_CODE.md §6.3 / §6.4), each already multiplied by its loss weight.

    Args:
        preds: segmentation ``[B,T,2,H,W]``, instance_center ``[B,T,1,H,W]`` (logits), instance_offset
            ``[B,T,2,H,W]``, optional instance_flow ``[B,T,2,H,W]`` and, in training, present/future mu and
            log_sigma ``[B,L,h,w]``.
        labels: present-frame-aligned labels (docs/PAPER_TO_CODE.md §7.6): segmentation ``[B,T,H,W]`` (0/1/255), centerness
            ``[B,T,1,H,W]``, offset ``[B,T,2,H,W]``, flow ``[B,T,2,H,W]`` (255 = ignore).
        future_egomotions: ``[B, R+T-1, 6]``; not used (labels arrive already aligned), kept for signature parity.
        img_is_valid: ``[B, R+T-1]`` bool.
        flow_penalty: of the flow residual (BEVerse: ``L1``; ``L2`` is a training aid, see :class:`Penalty`).

    Returns loss_motion_seg (x seg_weight), loss_motion_centerness, loss_motion_offset, and when flow is
    predicted loss_motion_flow, and when the distributions are present loss_motion_prob (x prob_weight).
    """
    del future_egomotions
    seg = preds[SEGMENTATION]
    frame_mask, sample_mask = motion_frame_masks(img_is_valid.to(seg.device), seg.shape[1])
    out = {
        "loss_motion_seg": cfg.seg_weight * _motion_seg_loss(seg, labels[SEGMENTATION], frame_mask, cfg),
        "loss_motion_centerness": _motion_center_loss(preds[PRED_CENTER], labels[CENTERNESS], frame_mask, cfg),
        "loss_motion_offset": _motion_vector_loss(preds[PRED_OFFSET], labels[OFFSET], frame_mask, cfg),
    }
    if PRED_FLOW in preds and FLOW in labels:
        out["loss_motion_flow"] = _motion_vector_loss(preds[PRED_FLOW], labels[FLOW], frame_mask, cfg,
                                                       flow_penalty)
    if all(k in preds for k in (PRESENT_MU, PRESENT_LOG_SIGMA, FUTURE_MU, FUTURE_LOG_SIGMA)):
        out["loss_motion_prob"] = cfg.prob_weight * _kl_loss(preds, sample_mask)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Task weighting
# ---------------------------------------------------------------------------------------------------------------
def _task_weights(head: HeadConfig) -> dict[str, float]:
    weights: dict[str, float] = {}
    if head.det is not None:
        weights[TASK_DET] = head.det.loss_weight
    if head.map is not None:
        weights[TASK_MAP] = head.map.loss_weight
    if head.motion is not None:
        weights[TASK_MOTION] = head.motion.loss_weight
    return weights


def scale_task_losses(task_losses: Mapping[str, Mapping[str, torch.Tensor]],
                      head: HeadConfig) -> dict[str, torch.Tensor]:
    """Flatten ``{task: {name: loss}}`` into ``{"task.name": weight_task * loss}`` plus ``"<task>_sum"`` logging
    entries (detached; their names contain no "loss", so :func:`total_loss` skips them)."""
    weights = _task_weights(head)
    out: dict[str, torch.Tensor] = {}
    for task, losses in task_losses.items():
        if task not in weights:
            raise KeyError(f"task {task!r} is not enabled in the head config ({', '.join(weights)})")
        scaled = {f"{task}.{name}": weights[task] * value for name, value in losses.items()}
        out.update(scaled)
        terms = [v.detach().reshape(()) for k, v in scaled.items() if "loss" in k]
        if terms:
            out[f"{task}_sum"] = torch.stack(terms).sum()
    return out


def total_loss(task_losses: Mapping[str, Mapping[str, torch.Tensor]], head: HeadConfig) -> torch.Tensor:
    """Sum of every task-weighted entry whose name contains "loss" (weights: head.det/map/motion.loss_weight)."""
    scaled = scale_task_losses(task_losses, head)
    terms = [v for k, v in scaled.items() if "loss" in k]
    if not terms:
        raise ValueError("no loss entries")
    return torch.stack([t.reshape(()) for t in terms]).sum()


# ---------------------------------------------------------------------------------------------------------------
# Auxiliary depth supervision (not in BEVerse: BEVDepth-style, optional, used for the CPU demo checkpoint)
# ---------------------------------------------------------------------------------------------------------------
def depth_loss(depth: torch.Tensor, gt_depth: torch.Tensor, dbound: tuple[float, float, float]) -> torch.Tensor:
    """Cross-entropy of the view transformer's depth distribution at cells with a ground-truth depth.

    depth: ``[B, N, D, fH, fW]`` probabilities (softmax over D); gt_depth: ``[B, N, fH, fW]`` metres, 0 = none.
    The target bin is the frustum depth ``d0 + k step`` nearest to the ground truth; cells without depth or outside
    the bins do not count. Returns the mean over counted cells (0 when there are none).
    """
    if depth.shape[:2] + depth.shape[3:] != gt_depth.shape:
        raise ValueError(f"depth {tuple(depth.shape)} and gt_depth {tuple(gt_depth.shape)} do not match")
    bins, valid = depth_bin_targets(gt_depth, dbound)
    if not bool(valid.any()):
        return depth.sum() * 0.0
    p = depth.gather(2, bins.unsqueeze(2)).squeeze(2)  # [B, N, fH, fW]
    return -torch.log(p[valid].clamp_min(1e-6)).mean()
