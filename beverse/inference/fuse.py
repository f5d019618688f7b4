"""Fused inference model (placeholder while the compile step is written: returns the model; the eval-mode fused
dispatch in ``beverse.model.fused`` still applies)."""
from __future__ import annotations

from beverse.model.beverse import BEVerse


def fuse(model: BEVerse, precision=None) -> BEVerse:
    return model
