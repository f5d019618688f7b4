"""Value types for ``argparse`` options: each one checks its value when the command line is parsed, so a bad flag
ends in one ``error: argument --flag: ...`` line and exit code 2 (argparse's own error path), never a traceback.

Use them as ``parser.add_argument("--port", type=port, ...)``. Every callable raises
:class:`argparse.ArgumentTypeError` with a message that says what was wrong and what is accepted.
"""
from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import Callable

MAX_PORT = 65535


def _int(text: str) -> int:
    try:
        return int(str(text).strip(), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{_show(text)} is not an integer") from None


def _float(text: str) -> float:
    try:
        value = float(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a finite number")
    return value


def _show(text: object, limit: int = 80) -> str:
    """``text`` quoted and cut to ``limit`` characters (an error line stays one short line)."""
    s = str(text)
    return repr(s if len(s) <= limit else s[:limit] + "...")


def port(text: str) -> int:
    """A TCP port 1..65535, or 0 (= any free port)."""
    value = _int(text)
    if not 0 <= value <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"{value} is not a TCP port (1..{MAX_PORT}, or 0 for any free port)")
    return value


def int_at_least(minimum: int, maximum: int | None = None) -> Callable[[str], int]:
    """An integer in ``minimum..maximum`` (no upper bound when ``maximum`` is None)."""
    def parse(text: str) -> int:
        value = _int(text)
        if value < minimum or (maximum is not None and value > maximum):
            bound = f"{minimum}..{maximum}" if maximum is not None else f">= {minimum}"
            raise argparse.ArgumentTypeError(f"{value} is out of range (expected an integer {bound})")
        return value
    parse.__name__ = "integer"  # argparse names the type in its own messages
    return parse


positive_int = int_at_least(1)
"""An integer >= 1."""
non_negative_int = int_at_least(0)
"""An integer >= 0."""


def float_in(minimum: float, maximum: float, *, include_min: bool = True) -> Callable[[str], float]:
    """A finite number in ``[minimum, maximum]`` (``(minimum, maximum]`` with ``include_min=False``)."""
    def parse(text: str) -> float:
        value = _float(text)
        low_ok = value >= minimum if include_min else value > minimum
        if not low_ok or value > maximum:
            interval = f"{'[' if include_min else '('}{minimum:g}, {maximum:g}]"
            raise argparse.ArgumentTypeError(f"{value:g} is out of range (expected a number in {interval})")
        return value
    parse.__name__ = "number"
    return parse


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value:g} must be > 0")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value:g} must be >= 0")
    return value


def megabytes(text: str) -> int:
    """A size in MiB, an integer >= 1 (returned in MiB)."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} MiB is too small (expected at least 1)")
    if value > 2 ** 40:
        raise argparse.ArgumentTypeError(f"{value} MiB is more than any machine has")
    return value


def existing_dir(text: str) -> Path:
    """A folder that exists."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{_show(text)} does not exist")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a folder")
    return path


def existing_file(text: str) -> Path:
    """A regular file that exists (or a link to one)."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{_show(text)} does not exist")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a file")
    return path


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def creatable_dir(text: str) -> Path:
    """A folder that exists, or that can be created: nothing on the way is a file and the nearest existing
    ancestor is a writable folder. Nothing is created here."""
    if not str(text).strip():
        raise argparse.ArgumentTypeError("an empty path is not a folder")
    path = Path(text)
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{_show(text)} exists and is not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{_show(text)} is not writable")
        return path
    base = _nearest_existing(path)
    if not base.is_dir():
        raise argparse.ArgumentTypeError(f"{_show(text)} cannot be created: {_show(base)} is a file")
    if not os.access(base, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{_show(text)} cannot be created: {_show(base)} is not writable")
    return path


def creatable_file(text: str) -> Path:
    """A file path whose folder exists or can be created, and that is not itself a folder."""
    if not str(text).strip():
        raise argparse.ArgumentTypeError("an empty path is not a file name")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{_show(text)} is a folder, not a file")
    creatable_dir(str(path.parent) if str(path.parent) else ".")
    return path


def file_with_suffix(suffix: str) -> Callable[[str], Path]:
    """:func:`creatable_file` whose name ends in ``suffix`` (e.g. ``.rrd``)."""
    def parse(text: str) -> Path:
        path = creatable_file(text)
        if path.suffix != suffix:
            raise argparse.ArgumentTypeError(f"{_show(text)} must end in {suffix}")
        return path
    parse.__name__ = f"{suffix} file"
    return parse


def host(text: str) -> str:
    """A host name or IP address to bind (letters, digits, ``.``, ``-``, ``:``; no scheme or port)."""
    value = str(text).strip()
    if not value or len(value) > 253 or not re.fullmatch(r"[A-Za-z0-9.\-:\[\]%]+", value):
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a host name or IP address")
    return value.strip("[]")


def percent_or_bytes(text: str) -> str:
    """A memory limit as rerun takes it: ``N%`` (1..100 % of the machine's RAM) or a size ``N``, ``NKB``,
    ``NMB``, ``NGB`` (case-insensitive, ``i`` allowed: ``2GiB``)."""
    value = str(text).strip()
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*%", value)
    if m:
        pct = float(m.group(1))
        if not 0 < pct <= 100:
            raise argparse.ArgumentTypeError(f"{_show(text)}: a percentage must be in (0, 100]")
        return f"{m.group(1)}%"
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([KMGT]i?B|B)?", value, flags=re.IGNORECASE)
    if not m or float(m.group(1)) <= 0:
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a memory limit (e.g. 25%, 2GB, 512MiB)")
    return value.replace(" ", "")


def choice_of(*choices: str) -> Callable[[str], str]:
    """One of ``choices`` (for options whose choices are computed, e.g. model presets)."""
    def parse(text: str) -> str:
        if text not in choices:
            raise argparse.ArgumentTypeError(f"{_show(text)} is not one of {', '.join(choices)}")
        return text
    parse.__name__ = "choice"
    return parse


def comma_list_of(*choices: str) -> Callable[[str], str]:
    """A comma-separated list of ``choices`` (at least one); the text is returned as given (callers split it)."""
    def parse(text: str) -> str:
        items = [t.strip() for t in str(text).split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError("an empty list (expected a comma-separated list of "
                                             f"{', '.join(choices)})")
        bad = [t for t in items if t not in choices]
        if bad:
            raise argparse.ArgumentTypeError(f"{', '.join(_show(b, 40) for b in bad[:5])} not among "
                                             f"{', '.join(choices)}")
        return text
    parse.__name__ = "list"
    return parse
