"""The training log (``OUT/log.jsonl`` of ``beverse train``): reading and merging.

One JSON object per line, written every ``--log-every`` iterations: ``iteration`` (1-based count of finished
iterations), ``lr``, the window means of every loss term (``<task>.<term>``), the per-task sums (``3dod_sum``,
``map_sum``, ``motion_sum``), ``loss``, ``grad_norm`` and timings. A run resumed from its last save logs the
iterations after that save again; :func:`read_log` keeps one row per iteration, the one logged last (the resumed
run's, which is the one its weights continue from).

``python -m beverse.train_log A.jsonl [B.jsonl ...] --out MERGED.jsonl`` merges logs in that order (a later file's
row replaces an earlier one of the same iteration).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["read_log", "write_log"]


def read_log(*paths: str | Path) -> list[dict[str, Any]]:
    """Rows of the logs ``paths``, read in order, one per iteration (the last one read wins), sorted by iteration.

    A line that is not a JSON object with an integer ``iteration`` raises ``ValueError`` naming file and line (a
    run killed mid-write leaves at most its last line cut: that one is skipped)."""
    rows: dict[int, dict[str, Any]] = {}
    for path in paths:
        lines = Path(path).read_text().splitlines()
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                if n == len(lines):  # a cut last line
                    continue
                raise ValueError(f"{path}:{n}: not JSON ({exc.msg})") from None
            if not isinstance(row, dict) or not isinstance(row.get("iteration"), int):
                raise ValueError(f"{path}:{n}: a log row needs an integer 'iteration'")
            rows[row["iteration"]] = row
    return [rows[k] for k in sorted(rows)]


def write_log(rows: list[dict[str, Any]], path: str | Path) -> None:
    """Write ``rows`` as a log file (one JSON object per line)."""
    Path(path).write_text("".join(json.dumps(r) + "\n" for r in rows))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m beverse.train_log", description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", help="log files, oldest first")
    p.add_argument("--out", required=True, help="merged log to write (may be one of the inputs)")
    args = p.parse_args(argv)
    rows = read_log(*args.logs)
    write_log(rows, args.out)
    span = f"iterations {rows[0]['iteration']}-{rows[-1]['iteration']}" if rows else "no rows"
    print(f"wrote {args.out}: {len(rows)} rows, {span}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
