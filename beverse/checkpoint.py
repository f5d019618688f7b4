"""Checkpoint loading and saving.

Official BEVerse checkpoints are mmcv dicts ``{"meta": ..., "state_dict": {...}}`` (possibly ``module.``-prefixed
keys from DistributedDataParallel). Everything is loaded with ``torch.load(..., weights_only=True)``: a pickle that
tries to run code is refused. Loading is strict by default and reports every missing, unexpected and mis-shaped key.
"""
from __future__ import annotations

import os
import pickle
import re
import tempfile
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn


class CheckpointError(RuntimeError):
    """A checkpoint could not be read or does not fit the model; the message says which and why."""


@dataclass
class LoadReport:
    """What a load found. ``ok`` is True when keys and shapes match exactly."""

    path: str
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)  # key, ckpt, model
    nonfinite: list[str] = field(default_factory=list)
    wrong_dtype: list[tuple[str, str, str]] = field(default_factory=list)  # key, ckpt dtype, model dtype
    loaded: int = 0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched or self.wrong_dtype)

    def summary(self, limit: int = 20) -> str:
        lines = [f"checkpoint {self.path}: {self.loaded} tensors loaded"]
        for title, items in (("missing in checkpoint", self.missing), ("unexpected in checkpoint", self.unexpected)):
            if items:
                lines.append(f"{len(items)} {title}:")
                lines += [f"  {k}" for k in items[:limit]] + ([f"  ... and {len(items) - limit} more"] if len(items) > limit else [])
        if self.mismatched:
            lines.append(f"{len(self.mismatched)} with a different shape (checkpoint vs model):")
            lines += [f"  {k}: {tuple(a)} vs {tuple(b)}" for k, a, b in self.mismatched[:limit]]
        if self.wrong_dtype:
            lines.append(f"{len(self.wrong_dtype)} with a dtype the model cannot take (checkpoint vs model):")
            lines += [f"  {k}: {a} vs {b}" for k, a, b in self.wrong_dtype[:limit]]
        if self.nonfinite:
            lines.append(f"{len(self.nonfinite)} tensors contain NaN/Inf: " + ", ".join(self.nonfinite[:limit]))
        return "\n".join(lines)


def read_state_dict(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint file safely; returns (state dict with ``module.`` stripped, meta dict)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Detected pickle protocol 4" for plain pickles
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"checkpoint {path} was refused by the safe loader (weights_only=True): "
                              f"{_unpickling_reason(str(exc))}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: {_first_line(exc)}") from None
    except Exception as exc:  # whatever else a damaged file makes the loader raise: still a clear message
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(obj).__name__}, not a state dict")
    meta = obj.get("meta", {}) if isinstance(obj.get("meta", {}), dict) else {}
    sd = obj.get("state_dict", obj.get("model", obj))
    if not isinstance(sd, dict) or not sd:
        raise CheckpointError(f"checkpoint {path} has no state_dict")
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            if k in ("meta", "optimizer", "epoch", "iter"):
                continue
            raise CheckpointError(f"checkpoint {path}: entry {k!r} is a {type(v).__name__}, not a tensor")
        out[k[len("module."):] if k.startswith("module.") else k] = v
    return out, meta


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__ + " (the file ends early)"


def _unpickling_reason(message: str) -> str:
    """The short reason of torch's weights-only refusal (its full text suggests ``weights_only=False``, which would
    run whatever code the file holds: never repeat that advice)."""
    found = re.search(r"Unsupported global: GLOBAL (\S+)", message)
    if found:
        return (f"it references {found.group(1)}, which a plain checkpoint never holds (a pickle that could run "
                f"code); the file is not loaded")
    found = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n|  |$)", message)
    detail = found.group(1).strip().rstrip(".") if found else message.strip().splitlines()[0][:200]
    return f"it is not a plain tensor checkpoint or it is corrupt ({detail})"


def compare_state_dict(model: nn.Module, sd: dict[str, torch.Tensor], path: str = "<memory>") -> LoadReport:
    """Key-by-key comparison of a state dict against a model."""
    own = model.state_dict()
    rep = LoadReport(path=path)
    rep.missing = [k for k in own if k not in sd]
    rep.unexpected = [k for k in sd if k not in own]
    rep.mismatched = [(k, tuple(sd[k].shape), tuple(own[k].shape)) for k in own if k in sd and sd[k].shape != own[k].shape]
    rep.wrong_dtype = [(k, str(sd[k].dtype), str(own[k].dtype)) for k in own if k in sd and (
        sd[k].is_complex() or sd[k].is_floating_point() != own[k].is_floating_point())]
    rep.nonfinite = [k for k, v in sd.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    return rep


def load_checkpoint(model: nn.Module, path: str | os.PathLike, strict: bool = True,
                    allow_nonfinite: bool = False) -> LoadReport:
    """Load ``path`` into ``model``. Strict: any missing / unexpected / mis-shaped key raises a
    :class:`CheckpointError` with the full report and leaves the model untouched. Non-finite weights are refused
    unless ``allow_nonfinite``."""
    sd, meta = read_state_dict(path)
    rep = compare_state_dict(model, sd, str(path))
    rep.meta = meta
    if strict and not rep.ok:
        raise CheckpointError("checkpoint does not match the model\n" + rep.summary())
    if rep.nonfinite and not allow_nonfinite:
        raise CheckpointError("checkpoint has non-finite weights\n" + rep.summary())
    bad = {k for k, *_ in rep.mismatched} | {k for k, *_ in rep.wrong_dtype}
    own = model.state_dict().keys()  # once: state_dict() walks every module (~750 calls made loading take ~20 s)
    usable = {k: v for k, v in sd.items() if k in own and k not in bad}
    model.load_state_dict(usable, strict=False)
    rep.loaded = len(usable)
    return rep


def save_checkpoint(model: nn.Module, path: str | os.PathLike, meta: dict[str, Any] | None = None,
                    extra: dict[str, Any] | None = None) -> None:
    """Write an mmcv-style checkpoint atomically (temp file in the same folder, then rename); tensors in the standard
    contiguous layout whatever the model's memory format."""
    obj = {"meta": meta or {}, "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, **(extra or {})}
    _atomic_save(obj, Path(path))


RESUME_KEYS = ("iteration", "scheduler")
"""Entries of a training checkpoint that a *resume state* keeps (``export_weights(resumable=True)``): the schedule
position, without the optimizer moments (which would double the file and must never be committed)."""


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, meta: dict[str, Any] | None = None,
                   half: bool = True, keep_fp32: tuple[str, ...] = ("frustum",), resumable: bool = False) -> int:
    """Write the model weights of checkpoint ``src`` (a training checkpoint: optimizer state etc. dropped) to
    ``dst``, floating tensors stored as float16 when ``half`` (except keys containing ``keep_fp32``; loading casts
    them back to the model's float32). ``meta`` is merged over the source's. ``resumable`` also keeps the schedule
    position (:data:`RESUME_KEYS`) so ``beverse train --resume dst`` continues the schedule with fresh optimizer
    moments. Returns the bytes written."""
    sd, src_meta = read_state_dict(src)
    extra: dict[str, Any] = {}
    if resumable:
        obj = torch.load(Path(src), map_location="cpu", weights_only=True)
        missing = [k for k in RESUME_KEYS if k not in obj]
        if missing:
            raise CheckpointError(f"{src} has no {', '.join(missing)}: not a training checkpoint of `beverse train`")
        extra = {k: obj[k] for k in RESUME_KEYS}
    if half:
        sd = {k: (v.half() if v.is_floating_point() and not any(s in k for s in keep_fp32) else v)
              for k, v in sd.items()}
        meta = {"stored_dtype": "float16 (cast to float32 on load)", **(meta or {})}
    _atomic_save({"meta": {**src_meta, **(meta or {})}, "state_dict": sd, **extra}, Path(dst))
    return Path(dst).stat().st_size


def _atomic_save(obj: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def manifest_lines(model: nn.Module) -> list[str]:
    """``name<TAB>shape<TAB>dtype`` per state-dict entry (the format of ``official_keys_*.tsv``)."""
    return [f"{k}\t{','.join(str(s) for s in v.shape)}\t{str(v.dtype).replace('torch.', '')}"
            for k, v in model.state_dict().items()]
