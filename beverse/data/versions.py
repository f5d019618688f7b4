"""Which nuScenes table folder (``v1.0-*``) of a dataroot to read."""
from __future__ import annotations

from pathlib import Path

VERSION_PREFIX = "v1.0-"


def resolve_version(dataroot: str | Path, version: str | None = None) -> str:
    """``version`` if given, else the single ``v1.0-*`` folder of ``dataroot`` (error when none or several)."""
    if version:
        return version
    root = Path(dataroot)
    if not root.is_dir():
        raise FileNotFoundError(f"dataroot not found: {root}")
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith(VERSION_PREFIX))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)} ({', '.join(found)})"
        raise ValueError(f"{root} has {what} {VERSION_PREFIX}* table folders; pass --version")
    return found[0]
