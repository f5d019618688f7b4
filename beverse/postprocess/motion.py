"""Future instance post-processing (docs/PAPER_TO_CODE.md §8.3): centres, offset-vote grouping, Hungarian temporal consistency,
trajectories.

All maps are on the motion grid, laid out ``[..., H = rows (y), W = cols (x)]`` in the present ego frame.
Offsets and flows are (row, col) pixel displacements (channel 0 along H).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

__all__ = [
    "find_instance_centres",
    "group_pixels",
    "make_consecutive",
    "instance_segmentation",
    "make_temporally_consistent",
    "instance_trajectories",
    "motion_postprocess",
]

CENTRE_THRESHOLD: float = 0.1
NMS_KERNEL: int = 3
MAX_CENTRES: int = 100
MATCHING_THRESHOLD: float = 3.0
"""Hungarian gate in pixels: matches at distance >= this are discarded."""


def find_instance_centres(centerness: torch.Tensor, threshold: float = CENTRE_THRESHOLD,
                          kernel: int = NMS_KERNEL, max_centres: int = MAX_CENTRES) -> torch.Tensor:
    """Peaks of a centerness probability map ``[H, W]`` -> ``[K, 2]`` long (row, col).

    Values <= threshold become -1; a pixel is a centre if it equals its 3x3 max-pool and is > 0.
    [docs/QUIRKS.md #11] at most ``max_centres`` are kept, the *first in raster order*, not the highest scoring.
    """
    c = torch.where(centerness > threshold, centerness, torch.full_like(centerness, -1.0))
    pooled = F.max_pool2d(c[None, None], kernel_size=kernel, stride=1, padding=(kernel - 1) // 2)[0, 0]
    peaks = (c == pooled) & (c > 0)
    return torch.nonzero(peaks)[:max_centres]


def _pixel_grid(h: int, w: int, device: torch.device) -> torch.Tensor:
    """``[2, H, W]`` float (row, col) of every pixel."""
    rows = torch.arange(h, dtype=torch.float32, device=device).view(h, 1).expand(h, w)
    cols = torch.arange(w, dtype=torch.float32, device=device).view(1, w).expand(h, w)
    return torch.stack([rows, cols])


def group_pixels(centres: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Assign every pixel to the nearest centre of its vote (row, col) + offset.

    Args:
        centres: ``[K, 2]`` (row, col), K >= 1. offset: ``[2, H, W]`` (row, col) pixels.

    Returns ids ``[H, W]`` long in 1..K (centre order; ties go to the lower id).
    """
    _, h, w = offset.shape
    votes = (_pixel_grid(h, w, offset.device) + offset.float()).reshape(2, h * w).T  # [HW, 2]
    dist = torch.cdist(votes[None], centres.float()[None])[0]  # [HW, K]
    return (dist.argmin(dim=1) + 1).reshape(h, w)


def make_consecutive(ids: torch.Tensor) -> torch.Tensor:
    """Relabel instance ids to 0..n in ascending order, 0 staying background."""
    present = torch.unique(ids)
    present = present[present != 0]
    lut = torch.zeros(int(ids.max()) + 1 if ids.numel() else 1, dtype=torch.long, device=ids.device)
    lut[present] = torch.arange(1, present.numel() + 1, device=ids.device)
    return lut[ids.long()]


def instance_segmentation(foreground: torch.Tensor, centerness: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Per-frame instance maps (docs/PAPER_TO_CODE.md §8.3 steps 2-3).

    Args:
        foreground: ``[T, H, W]`` bool; centerness: ``[T, H, W]`` probabilities; offset: ``[T, 2, H, W]``.

    Returns ``[T, H, W]`` long, consecutive ids per frame (0 = background).
    """
    out = torch.zeros(foreground.shape, dtype=torch.long, device=foreground.device)
    for t in range(foreground.shape[0]):
        centres = find_instance_centres(centerness[t])
        if centres.shape[0] == 0:
            continue
        ids = group_pixels(centres, offset[t]) * foreground[t].long()
        out[t] = make_consecutive(ids)
    return out


def _mean_positions(grid: torch.Tensor, ids: torch.Tensor, wanted: list[int]) -> np.ndarray:
    """Mean of ``grid [2, H, W]`` over the pixels of each id in ``wanted`` -> ``[n, 2]``."""
    return np.stack([grid[:, ids == i].mean(dim=1).cpu().numpy() for i in wanted]).astype(np.float64)


def make_temporally_consistent(instance: torch.Tensor, flow: torch.Tensor,
                               threshold: float = MATCHING_THRESHOLD) -> torch.Tensor:
    """Hungarian id propagation through time (docs/PAPER_TO_CODE.md §8.3 step 4) for one sample.

    Args:
        instance: ``[T, H, W]`` per-frame consecutive ids. flow: ``[T, 2, H, W]`` (row, col) pixels, frame t -> t+1.

    Returns ``[T, H, W]`` long, ids consistent over time. Frame 0 keeps its ids; every id of frame t is moved by the
    mean flow of its pixels and matched (L2, linear_sum_assignment) to the centres of frame t+1; matches at distance
    >= ``threshold`` are dropped; unmatched t+1 ids get fresh ids (running max + 1, ascending raw id order).
    [docs/QUIRKS.md #11] if frame t or t+1 has no instance, frame t+1 is copied with its raw ids and the running max is not
    advanced (ids may then collide with earlier ones).
    """
    t_len, h, w = instance.shape
    grid = _pixel_grid(h, w, instance.device)
    out = [instance[0].long()]
    largest = int(instance[0].max()) if instance.numel() else 0
    for t in range(t_len - 1):
        prev, nxt = out[-1], instance[t + 1].long()
        prev_ids = [int(i) for i in torch.unique(prev) if i != 0]
        n_next = int(nxt.max())
        if not prev_ids or n_next == 0:
            out.append(nxt)
            continue
        warped = _mean_positions(grid + flow[t].float(), prev, prev_ids)
        next_ids = list(range(1, n_next + 1))
        centres = _mean_positions(grid, nxt, next_ids)
        dist = np.linalg.norm(centres[:, None, :] - warped[None, :, :], axis=-1)  # [n_next, n_prev]
        rows, cols = linear_sum_assignment(dist)
        good = dist[rows, cols] < threshold
        lut = torch.zeros(n_next + 1, dtype=torch.long, device=instance.device)
        matched = set()
        for r, c in zip(rows[good], cols[good]):
            lut[next_ids[r]] = prev_ids[c]
            matched.add(next_ids[r])
        present = sorted(int(i) for i in torch.unique(nxt) if i != 0)
        for raw in present:
            if raw not in matched:
                largest += 1
                lut[raw] = largest
        out.append(lut[nxt])
    return torch.stack(out)


def instance_trajectories(instance: torch.Tensor) -> dict[int, np.ndarray]:
    """Centre track of every id of frame 0 in a consistent sequence ``[T, H, W]`` -> {id: ``[n, 2]`` (col, row)}
    over the frames where the id is present (visualisation only)."""
    grid = _pixel_grid(instance.shape[1], instance.shape[2], instance.device)
    tracks: dict[int, np.ndarray] = {}
    for i in (int(v) for v in torch.unique(instance[0]) if v != 0):
        pts = [grid[:, frame == i].mean(dim=1).cpu().numpy()[::-1] for frame in instance if (frame == i).any()]
        tracks[i] = np.stack(pts).astype(np.float64)
    return tracks


def motion_postprocess(preds: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Motion head outputs -> (motion_segmentation ``[B, T, 1, H, W]`` argmax, motion_instance ``[B, T, H, W]``).

    Args:
        preds: segmentation ``[B,T,2,H,W]`` logits, instance_center ``[B,T,1,H,W]`` logits, instance_offset
            ``[B,T,2,H,W]``, optional instance_flow ``[B,T,2,H,W]`` (absent: per-frame ids, no propagation).
    """
    seg = preds["segmentation"].argmax(dim=2, keepdim=True)
    centre = torch.sigmoid(preds["instance_center"][:, :, 0])
    out = []
    for b in range(seg.shape[0]):
        inst = instance_segmentation(seg[b, :, 0] == 1, centre[b], preds["instance_offset"][b])
        if "instance_flow" in preds and inst.shape[0] > 1:
            inst = make_temporally_consistent(inst, preds["instance_flow"][b])
        out.append(inst)
    return seg, torch.stack(out)
