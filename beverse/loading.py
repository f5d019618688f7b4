"""One way to get a runnable model: preset + checkpoint + device + precision -> :class:`LoadedModel`.

Every consumer (``beverse eval`` / ``train --resume`` / ``export`` / ``record`` / ``serve``, the benchmarks) loads
through :func:`load_model`, and every sub-command that runs the model takes the same ``--device`` and
``--precision`` options (:func:`add_runtime_arguments`).

* device: ``auto`` = CUDA when ``torch.cuda.is_available()``, else the CPU; ``cuda`` without CUDA is an error
  (:class:`DeviceError`), not a silent fall back.
* precision: ``auto`` = bf16 on a CPU that reports AMX-BF16 or AVX512-BF16 (``/proc/cpuinfo`` flags), fp32 on other
  CPUs; on CUDA bf16 where the GPU supports it, fp16 elsewhere. bf16 / fp16 mean autocast (weights stay float32,
  matmuls and convolutions run in the low precision); fp16 is CUDA-only.
"""
from __future__ import annotations

import argparse
import contextlib
from dataclasses import dataclass
from pathlib import Path

import torch

from beverse.checkpoint import load_checkpoint
from beverse.config import BEVerseConfig, get_config
from beverse.inference.fuse import fuse as compile_fused
from beverse.model.beverse import BEVerse
from beverse.model.init import fresh_model
from beverse.precision import (CPU_BF16_FLAGS, PRECISION_CHOICES, Precision, cpu_flags, cpu_has_bf16,
                               resolve_precision)

__all__ = ["CPU_BF16_FLAGS", "DEVICE_CHOICES", "PRECISION_CHOICES", "DeviceError", "LoadedModel", "Precision",
           "add_runtime_arguments", "cpu_flags", "cpu_has_bf16", "load_model", "resolve_device", "resolve_precision"]

DEVICE_CHOICES = ("auto", "cpu", "cuda")


class DeviceError(ValueError):
    """The requested device does not exist on this machine (e.g. ``cuda`` without CUDA)."""


@dataclass(frozen=True)
class LoadedModel:
    """A model ready to run: eval mode, on ``device``; ``precision`` is the precision it runs in."""

    model: BEVerse
    random_weights: bool
    checkpoint: str | None
    device: torch.device
    precision: Precision

    def autocast(self) -> contextlib.AbstractContextManager:
        """The autocast context of ``precision`` on ``device`` (the fused model enters it itself)."""
        return self.precision.autocast(self.device)


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` (or a ``torch.device``) -> the device; :class:`DeviceError` when
    CUDA is requested but absent or the index does not exist, ``ValueError`` for an unknown name."""
    if isinstance(name, torch.device):
        device = name
    else:
        text = str(name).strip().lower()
        if text == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            device = torch.device(text)
        except RuntimeError:
            raise ValueError(f"unknown device {name!r}; choose one of {', '.join(DEVICE_CHOICES)}") from None
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise ValueError(f"unsupported device {str(device)!r}; choose one of {', '.join(DEVICE_CHOICES)}")
    if not torch.cuda.is_available():
        raise DeviceError(f"--device {name} was requested but CUDA is not available on this machine "
                          f"(torch {torch.__version__}, built with CUDA: {torch.version.cuda or 'no'}); "
                          f"use --device cpu or --device auto")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise DeviceError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def load_model(config: str | BEVerseConfig, checkpoint: str | Path | None, device: str | torch.device = "auto",
               precision: str | Precision = "fp32", fuse: bool = True, init_seed: int | None = None) -> LoadedModel:
    """Build the preset, load ``checkpoint`` strictly (``weights_only=True``; ``None`` = random weights), switch to
    eval mode, move to ``device`` and, with ``fuse``, compile the fused inference model for ``precision``.

    Random weights with ``init_seed``: the seeded fresh initialisation of :func:`beverse.model.init.fresh_model`
    (reproducible, focal-loss priors included); without it, ``BEVerse(cfg)`` under torch's current RNG.

    Raises ``KeyError`` for an unknown preset, :class:`beverse.checkpoint.CheckpointError` for a checkpoint that
    cannot be read or does not fit, :class:`DeviceError` / ``ValueError`` for a device or precision that is not
    available."""
    cfg = get_config(config) if isinstance(config, str) else config
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    if checkpoint is not None and init_seed is not None:
        raise ValueError("a checkpoint and an init seed exclude each other (the seed initialises random weights)")
    model = BEVerse(cfg) if init_seed is None else fresh_model(cfg, init_seed)
    if checkpoint is not None:
        load_checkpoint(model, checkpoint, strict=True)
    model = model.eval().to(dev)
    if fuse:
        model = compile_fused(model, prec)
    return LoadedModel(model=model, random_weights=checkpoint is None,
                       checkpoint=None if checkpoint is None else str(checkpoint), device=dev, precision=prec)


def add_runtime_arguments(parser: argparse.ArgumentParser, default_precision: str = "auto") -> None:
    """``--device auto|cpu|cuda`` and ``--precision auto|fp32|bf16|fp16`` on a sub-command's parser
    (``args.device``, ``args.precision``: strings, resolved by :func:`load_model`)."""
    parser.add_argument("--device", default="auto", type=_device_arg,
                        help="auto (CUDA when available, else CPU), cpu, cuda or cuda:N (default: auto)")
    parser.add_argument("--precision", default=default_precision, choices=PRECISION_CHOICES,
                        help="auto (bf16 on CPUs with AMX-BF16/AVX512-BF16 and on CUDA, else fp32), fp32, bf16, "
                             f"fp16 (CUDA only); default: {default_precision}")


def _device_arg(text: str) -> str:
    value = text.strip().lower()
    if value in DEVICE_CHOICES or (value.startswith("cuda:") and value[5:].isdigit()):
        return value
    raise argparse.ArgumentTypeError(f"invalid device {text!r}: choose auto, cpu, cuda or cuda:N")
