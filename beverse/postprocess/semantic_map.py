"""Semantic map post-processing (docs/PAPER_TO_CODE.md §8.2): plain argmax over the class logits (no threshold)."""
from __future__ import annotations

import torch

__all__ = ["semantic_indices"]


def semantic_indices(logits: torch.Tensor) -> torch.Tensor:
    """Map logits ``[B, C, H, W]`` (map grid, rows = y) -> class indices ``[B, H, W]`` (long)."""
    return logits.argmax(dim=1)
