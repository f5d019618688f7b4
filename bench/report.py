"""Render saved benchmark results (``--save PATH``) as the markdown tables of bench/README.md.

``python -m bench.report RESULT.json [...]``
"""
from __future__ import annotations

import json
import sys


def render(res: dict) -> str:
    from bench import e2e, future, pool, viewer

    kind = res.get("bench")
    if kind == "pool":
        return pool.render(res)
    if kind == "future":
        return future.render(res)
    if kind == "e2e":
        return e2e.render_all(res)
    if kind == "viewer":
        return viewer.render(res)
    raise ValueError(f"unknown result kind {kind!r}")


def main(paths: list[str]) -> int:
    for path in paths:
        with open(path) as f:
            res = json.load(f)
        m = res.get("machine", {})
        print(render(res))
        print(f"\n(load average 1/5/15 min at start {m.get('loadavg_start')}, at end {m.get('loadavg_end')}; "
              f"OMP_WAIT_POLICY {m.get('omp_wait_policy', '(default: active)')})\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
