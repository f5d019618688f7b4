"""Fresh initialisation of a BEVerse model: the focal-loss priors and a seeded from-scratch model.

:func:`fresh_model` is the one "untrained" model of the project: ``beverse train`` re-initialises ``--reinit``
modules from it, and ``beverse eval --random-init SEED`` scores it as the untrained floor.
"""
from __future__ import annotations

import torch

from beverse.config import BEVerseConfig
from beverse.model.beverse import BEVerse

__all__ = ["apply_prior_init", "fresh_model"]


def apply_prior_init(model: BEVerse) -> None:
    """The init the official configs intend but never apply (docs/PAPER_TO_CODE.md §11, docs/QUIRKS.md #20):
    focal-loss prior bias -2.19 on the CenterPoint heatmaps and the motion centerness head. Makes from-scratch
    training start from sane losses."""
    decoders = model.pts_bbox_head.task_decoders
    with torch.no_grad():
        if "3dod" in decoders:
            decoders["3dod"].init_heatmap_bias()
        if "motion" in decoders:
            decoders["motion"].init_center_bias()


def fresh_model(cfg: BEVerseConfig, seed: int) -> BEVerse:
    """``BEVerse(cfg)`` built under ``torch.manual_seed(seed)`` with :func:`apply_prior_init` (train mode, CPU).
    The caller's torch RNG state is left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = BEVerse(cfg)
        apply_prior_init(model)
    return model
