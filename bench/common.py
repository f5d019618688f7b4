"""Shared helpers of the benchmarks: repeated timing (min and median), RSS peaks, machine description, tables.

Timings on this machine are noisy (2 shared cores, bursts of 2-3x slow-down): every measurement reports min and
median over repetitions, baselines are re-run in the same process, and nothing ever fails on a time.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import torch


@dataclass
class Timing:
    """Seconds of each repetition (after warm-up)."""

    samples: list[float] = field(default_factory=list)

    @property
    def min(self) -> float:
        return min(self.samples)

    @property
    def median(self) -> float:
        return statistics.median(self.samples)

    def as_dict(self, scale: float = 1.0) -> dict[str, float]:
        return {"min": self.min * scale, "median": self.median * scale, "reps": len(self.samples)}


def measure(fn: Callable[[], Any], reps: int = 5, warmup: int = 1) -> tuple[Timing, Any]:
    """Call ``fn`` ``warmup`` times, then ``reps`` timed times; returns the timing and the last result."""
    result = None
    for _ in range(warmup):
        result = fn()
    timing = Timing()
    for _ in range(max(1, reps)):
        t0 = time.perf_counter()
        result = fn()
        timing.samples.append(time.perf_counter() - t0)
    return timing, result


def interleaved(fns: dict[str, Callable[[], Any]], reps: int = 5, warmup: int = 1) -> dict[str, Timing]:
    """Time several callables round-robin (A B C A B C ...), so a slow burst of the VM hits all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    timings = {name: Timing() for name in fns}
    for _ in range(max(1, reps)):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            timings[name].samples.append(time.perf_counter() - t0)
    return timings


# ---- memory --------------------------------------------------------------------------------------------------
def _status_kib(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_mib() -> float | None:
    """Current resident set size (MiB), or None where /proc is unavailable."""
    kib = _status_kib("VmRSS")
    return None if kib is None else kib / 1024.0


def peak_rss_mib() -> float | None:
    """Peak resident set size since the last :func:`reset_peak_rss` (VmHWM, MiB)."""
    kib = _status_kib("VmHWM")
    return None if kib is None else kib / 1024.0


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (``echo 5 > /proc/self/clear_refs``); False when not permitted.

    ``tracemalloc`` does not see torch's allocator, so peaks of torch code are measured on the RSS.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ---- machine and output ----------------------------------------------------------------------------------------
_LOAD_AT_IMPORT = [round(x, 2) for x in os.getloadavg()]


def machine() -> dict[str, Any]:
    """CPU model, cores, torch build, and the load average when the benchmark started and now (other processes on
    these 2 cores make 2-thread timings much worse; see bench/README.md)."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(default: active)"),
            "loadavg_start": _LOAD_AT_IMPORT, "loadavg_end": [round(x, 2) for x in os.getloadavg()],
            "torch": torch.__version__, "capability": torch.backends.cpu.get_cpu_capability(),
            "python": platform.python_version()}


def setup_threads(threads: int | None) -> None:
    if threads:
        torch.set_num_threads(threads)


JSON_STREAM: Any = None
"""Where :func:`print_json` writes (the CLI points it at the real stdout and sends everything else to stderr)."""


def print_json(obj: dict[str, Any]) -> None:
    """Exactly one JSON object on stdout."""
    stream = JSON_STREAM or sys.stdout
    stream.write(json.dumps(obj, default=_jsonable) + "\n")
    stream.flush()


def save_result(res: dict[str, Any], args: Any) -> None:
    """Write the result object to ``--save PATH`` (if given) as JSON."""
    path = getattr(args, "save", None)
    if path:
        with open(path, "w") as f:
            json.dump(res, f, indent=1, default=_jsonable)


def emit(res: dict[str, Any], args: Any, render: Callable[[dict[str, Any]], str]) -> None:
    """The end of every bench: save to ``--save``, then one JSON object (``--json``) or the rendered table."""
    save_result(res, args)
    if getattr(args, "json", False):
        print_json(res)
    else:
        print(render(res))


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if hasattr(x, "item"):
        return x.item()
    return str(x)


def table(headers: list[str], rows: list[list[Any]]) -> str:
    """A GitHub-markdown table (numbers right-aligned)."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            if abs(v) >= 1e4:
                return f"{v:.0f}"
            return f"{v:.3g}" if abs(v) < 1e-2 else f"{v:.4g}" if abs(v) < 100 else f"{v:.1f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |",
             "|" + "|".join("---" if i == 0 else "---:" for i in range(len(headers))) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def ms(t: Timing) -> tuple[float, float]:
    return (t.min * 1e3, t.median * 1e3)


def add_model_arguments(p: Any) -> None:
    """``--config``, ``--dataroot``, ``--version``, ``--checkpoint`` of the benchmarks that run the studio's model on a
    dataroot (default: sample_data and its demo checkpoint)."""
    from pathlib import Path

    from beverse import cli_args
    from beverse.config import PRESETS

    p.add_argument("--config", default="nano", type=cli_args.choice_of(*PRESETS), help="model preset (default nano)")
    p.add_argument("--dataroot", type=Path, default=Path("sample_data"))
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="weights (default: sample_data/checkpoints/<config>.pth if it exists, else random)")


def default_checkpoint(args: Any) -> Any:
    """``args.checkpoint``, else ``<dataroot>/checkpoints/<config>.pth`` where it exists, else None (random)."""
    if args.checkpoint is not None:
        return args.checkpoint
    ckpt = args.dataroot / "checkpoints" / f"{args.config}.pth"
    return ckpt if ckpt.is_file() else None
