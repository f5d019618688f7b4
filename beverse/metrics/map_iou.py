"""Accumulating per-class IoU (docs/PAPER_TO_CODE.md §9.2): the semantic-map metric and the building block of the motion IoU."""
from __future__ import annotations

import torch

__all__ = ["IntersectionOverUnion", "MapIoU"]


class IntersectionOverUnion:
    """Per-class TP / FP / FN accumulated over many updates; IoU_c = TP / (TP + FP + FN), 0 when the class is absent
    from both prediction and target.

    ``ignore_index``: target pixels with this value are skipped (None: none skipped).
    """

    def __init__(self, n_classes: int, ignore_index: int | None = None) -> None:
        self.n_classes = n_classes
        self.ignore_index = ignore_index
        self.reset()

    def reset(self) -> None:
        self.tp = torch.zeros(self.n_classes, dtype=torch.float64)
        self.fp = torch.zeros(self.n_classes, dtype=torch.float64)
        self.fn = torch.zeros(self.n_classes, dtype=torch.float64)

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        """``pred``, ``target``: integer class maps of the same shape (any leading dims)."""
        if pred.shape != target.shape:
            raise ValueError(f"shape mismatch {tuple(pred.shape)} vs {tuple(target.shape)}")
        p = pred.detach().reshape(-1).long().cpu()
        t = target.detach().reshape(-1).long().cpu()
        if self.ignore_index is not None:
            keep = t != self.ignore_index
            p, t = p[keep], t[keep]
        k = self.n_classes
        valid_p = (p >= 0) & (p < k)
        valid_t = (t >= 0) & (t < k)
        both = valid_p & valid_t
        conf = torch.bincount(t[both] * k + p[both], minlength=k * k).reshape(k, k).to(torch.float64)
        tp = conf.diag()
        self.tp += tp
        self.fp += conf.sum(0) - tp + torch.bincount(p[valid_p & ~valid_t], minlength=k).to(torch.float64)
        self.fn += conf.sum(1) - tp + torch.bincount(t[valid_t & ~valid_p], minlength=k).to(torch.float64)

    def merge(self, other: "IntersectionOverUnion") -> None:
        """Add the counts of ``other`` (another process's shard of the same evaluation)."""
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn

    def compute(self) -> torch.Tensor:
        """Per-class IoU ``[n_classes]`` in [0, 1]."""
        denom = self.tp + self.fp + self.fn
        return torch.where(denom > 0, self.tp / denom.clamp(min=1), torch.zeros_like(denom))


class MapIoU:
    """Semantic map IoU over a dataset (docs/PAPER_TO_CODE.md §9.2): classes background / divider / ped crossing / boundary;
    the reported map IoU is the mean over classes 1..n-1 (background excluded), in percent."""

    def __init__(self, n_classes: int = 4) -> None:
        self.iou = IntersectionOverUnion(n_classes)

    def reset(self) -> None:
        self.iou.reset()

    def update(self, pred_indices: torch.Tensor, gt_indices: torch.Tensor) -> None:
        """``[B, H, W]`` (or ``[H, W]``) class indices on the map grid."""
        self.iou.update(pred_indices, gt_indices)

    def merge(self, other: "MapIoU") -> None:
        self.iou.merge(other.iou)

    def compute(self) -> dict[str, object]:
        """{"iou": per-class IoU in percent (list), "miou": mean of classes 1.. in percent}."""
        ious = self.iou.compute() * 100.0
        return {"iou": ious.tolist(), "miou": float(ious[1:].mean())}
