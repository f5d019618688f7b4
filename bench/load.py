"""``beverse bench load`` / ``python -m bench.load``: concurrent clients against one studio API server.

``--clients`` (16) asyncio clients (httpx) loop until ``--duration`` (60 s) is over, each picking at random (own
seeded RNG) among: predict (``POST /api/samples/{t}/predict``, half of them with a per-request task grid), depth
probes (random camera and pixel), BEV layer PNGs (random layer and horizon step) and server-wide grid changes
(``PUT /api/grids``, including resets). The sample tokens are the first ``--samples`` keyframes of the dataset.
A 503 with ``Retry-After`` (the server's bounded model queue shedding load) is counted apart, as ``shed_503``,
and the client waits that long before its next request; it is neither an error nor among the 5xx.
Reported: requests/s, p50/p90/p99 latency (overall and per kind), errors (transport errors, timeouts and any
non-2xx status; the goal is zero) and the server's RSS over time with the stage cache's bytes against its limit
(a longer ``--duration`` soak shows whether memory stays bounded).

Without ``--url`` the server is started here as a subprocess (``beverse serve --no-viser --no-rerun`` on
``--dataroot``, loopback, a free port, ``--cache-mb``) and stopped at the end; with ``--url`` an already running
server is used (its RSS is read if ``--server-pid`` is given). ``--warmup`` (default on) predicts every token once
before the clock starts, so the figures describe a warm server rather than the first forward passes.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from beverse import cli_args

REPO = Path(__file__).resolve().parents[1]
KINDS = ("predict", "depth", "bev_png", "grids")
WEIGHTS = (0.35, 0.25, 0.3, 0.1)
CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
LAYERS = ("det_heatmap", "map_pred", "map_gt", "map_diff", "motion_segmentation", "motion_instances",
          "motion_centerness", "motion_flow", "bev_feature_norm")
TIME_LAYERS = {"motion_segmentation", "motion_instances", "motion_centerness", "motion_flow"}


@dataclass
class Tally:
    latencies: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in KINDS})
    statuses: dict[int, int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    error_examples: list[str] = field(default_factory=list)
    shed: dict[str, int] = field(default_factory=dict)
    """Deliberate 503s with Retry-After per kind (the server's queue bound), not errors: the client waits and
    goes on."""

    def error(self, kind: str, what: str, detail: str) -> None:
        key = f"{kind}: {what}"
        self.errors[key] = self.errors.get(key, 0) + 1
        if len(self.error_examples) < 10:
            self.error_examples.append(f"{key}: {detail[:300]}")


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    k = min(len(s) - 1, max(0, int(round(q / 100 * (len(s) - 1)))))
    return s[k]


def _latency_summary(values: list[float]) -> dict[str, Any]:
    return {"n": len(values), "p50_ms": _ms(percentile(values, 50)), "p90_ms": _ms(percentile(values, 90)),
            "p99_ms": _ms(percentile(values, 99)), "max_ms": _ms(max(values) if values else None),
            "mean_ms": _ms(statistics.fmean(values) if values else None)}


def _ms(v: float | None) -> float | None:
    return None if v is None else round(v * 1e3, 1)


class Plan:
    """What the clients may ask for, read from the server itself (tokens, layers, grids, image size)."""

    def __init__(self, tokens: list[str], grids: dict[str, Any], layers: list[str], n_future: int,
                 image_wh: tuple[int, int], max_grid_choices: int | None = None) -> None:
        self.tokens, self.layers, self.n_future, self.image_wh = tokens, layers, n_future, image_wh
        self.grid_choices = self._grid_choices(grids)[:max_grid_choices]

    @staticmethod
    def _grid_choices(grids: dict[str, Any]) -> list[dict[str, Any]]:
        """A few valid per-task grids (coarser / cropped versions of the trained ones), so that grid changes
        re-run one decoder and are then served from the cache."""
        out = []
        for task, g in grids["tasks"].items():
            t = g["trained"]
            for scale, crop in ((2.0, 1.0), (1.0, 0.5)):
                x, y = t["x"], t["y"]
                cx = (x["max"] - x["min"]) * crop / 2
                cy = (y["max"] - y["min"]) * crop / 2
                mx, my = (x["min"] + x["max"]) / 2, (y["min"] + y["max"]) / 2
                out.append({task: {"x": {"min": mx - cx, "max": mx + cx, "step": x["step"] * scale},
                                   "y": {"min": my - cy, "max": my + cy, "step": y["step"] * scale}}})
        return out

    def request(self, rng: random.Random) -> tuple[str, str, str, dict[str, Any]]:
        kind = rng.choices(KINDS, WEIGHTS)[0]
        token = rng.choice(self.tokens)
        if kind == "predict":
            body: dict[str, Any] = {"score_threshold": rng.choice((0.1, 0.3, 0.5))}
            if rng.random() < 0.5:
                body["grids"] = rng.choice(self.grid_choices)
            return kind, "POST", f"/api/samples/{token}/predict", {"json": body}
        if kind == "depth":
            w, h = self.image_wh
            params = {"camera": rng.choice(CAMERAS), "u": round(rng.uniform(0, w - 1), 1),
                      "v": round(rng.uniform(0, h - 1), 1)}
            return kind, "GET", f"/api/samples/{token}/depth", {"params": params}
        if kind == "bev_png":
            layer = rng.choice(self.layers)
            t = rng.randint(0, self.n_future) if layer in TIME_LAYERS else 0
            return kind, "GET", f"/api/samples/{token}/bev/{layer}.png", {"params": {"t": t}}
        if rng.random() < 0.3:
            return kind, "PUT", "/api/grids", {"json": {"reset": True}}
        return kind, "PUT", "/api/grids", {"json": {"grids": rng.choice(self.grid_choices)}}


async def make_plan(client: httpx.AsyncClient, n_samples: int, image_wh: tuple[int, int],
                    max_grid_choices: int | None = None) -> Plan:
    scenes = (await client.get("/api/scenes")).json()
    tokens: list[str] = []
    for s in scenes:
        tokens += [x["token"] for x in (await client.get(f"/api/scenes/{s['token']}/samples")).json()]
        if len(tokens) >= n_samples:
            break
    tokens = tokens[:n_samples]
    if not tokens:
        raise RuntimeError("the server has no samples")
    grids = (await client.get("/api/grids")).json()
    probe = (await client.post(f"/api/samples/{tokens[0]}/predict", json={})).json()
    return Plan(tokens, grids, list(LAYERS), int(probe.get("n_future", 0)), image_wh, max_grid_choices)


async def client_loop(client: httpx.AsyncClient, plan: Plan, rng: random.Random, deadline: float,
                      tally: Tally) -> None:
    while time.monotonic() < deadline:
        kind, method, url, kwargs = plan.request(rng)
        t0 = time.perf_counter()
        try:
            r = await client.request(method, url, **kwargs)
        except httpx.TimeoutException as exc:
            tally.error(kind, "timeout", repr(exc))
            continue
        except httpx.HTTPError as exc:
            tally.error(kind, type(exc).__name__, repr(exc))
            continue
        dt = time.perf_counter() - t0
        tally.statuses[r.status_code] = tally.statuses.get(r.status_code, 0) + 1
        if 200 <= r.status_code < 300:
            tally.latencies[kind].append(dt)
        elif r.status_code == 503 and r.headers.get("retry-after", "").isdigit():
            tally.shed[kind] = tally.shed.get(kind, 0) + 1
            await asyncio.sleep(min(float(r.headers["retry-after"]), max(0.0, deadline - time.monotonic())))
        else:
            tally.error(kind, f"HTTP {r.status_code}", f"{method} {url} -> {r.text}")


def _rss_mib(pid: int | None) -> float | None:
    if pid is None:
        return None
    try:
        import psutil

        proc = psutil.Process(pid)
        return sum(p.memory_info().rss for p in [proc, *proc.children(recursive=True)]) / 2 ** 20
    except Exception:
        return None


async def sample_memory(client: httpx.AsyncClient, pid: int | None, every: float, deadline: float,
                        t_start: float, out: list[dict[str, Any]]) -> None:
    while True:
        cache = None
        try:
            cache = (await client.get("/api/stats", timeout=60)).json()["cache"]
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        out.append({"t_s": round(time.monotonic() - t_start, 1), "rss_mib": _round(_rss_mib(pid)),
                    "cache_mib": _round(cache["bytes"] / 2 ** 20) if cache else None,
                    "cache_limit_mib": _round(cache["capacity_bytes"] / 2 ** 20) if cache else None,
                    "evictions": cache["evictions"] if cache else None})
        if time.monotonic() >= deadline:
            return
        await asyncio.sleep(min(every, max(0.0, deadline - time.monotonic())))


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 1)


async def run_load(url: str, clients: int = 16, duration: float = 60.0, samples: int = 4, seed: int = 0,
                   warmup: bool = True, server_pid: int | None = None, rss_every: float = 5.0,
                   timeout: float = 600.0, image_wh: tuple[int, int] = (352, 128),
                   max_grid_choices: int | None = None) -> dict[str, Any]:
    """Drive ``clients`` concurrent clients against the server at ``url`` for ``duration`` seconds.

    ``image_wh``: the model's network-input size (depth probes pick pixels inside it); ``max_grid_choices``: how
    many of the alternative task grids (2 per task) requests and grid changes use (fewer: more cache hits)."""
    limits = httpx.Limits(max_connections=clients + 2, max_keepalive_connections=clients + 2)
    async with httpx.AsyncClient(base_url=url, timeout=timeout, limits=limits) as client:
        t_setup = time.monotonic()
        plan = await make_plan(client, samples, image_wh, max_grid_choices)
        if warmup:
            for token in plan.tokens:
                r = await client.post(f"/api/samples/{token}/predict", json={})
                r.raise_for_status()
        warmup_s = time.monotonic() - t_setup
        tally, memory = Tally(), []
        t_start = time.monotonic()
        deadline = t_start + duration
        rngs = [random.Random(seed * 1000 + i) for i in range(clients)]
        mem_task = asyncio.create_task(sample_memory(client, server_pid, rss_every, deadline, t_start, memory))
        await asyncio.gather(*(client_loop(client, plan, rng, deadline, tally) for rng in rngs))
        wall = time.monotonic() - t_start  # includes the requests still in flight at the deadline
        await mem_task
        health = (await client.get("/api/health")).status_code
    ok = [v for vs in tally.latencies.values() for v in vs]
    n_err = sum(tally.errors.values())
    rss = [m["rss_mib"] for m in memory if m["rss_mib"] is not None]
    cache_ok = all(m["cache_mib"] is None or m["cache_mib"] <= m["cache_limit_mib"] for m in memory)
    return {
        "bench": "load", "url": url, "clients": clients, "duration_s": duration, "wall_s": round(wall, 1),
        "warmup_s": round(warmup_s, 1), "samples": plan.tokens, "grid_choices": len(plan.grid_choices),
        "requests": len(ok) + n_err + sum(tally.shed.values()), "ok": len(ok),
        "errors": n_err, "shed_503": sum(tally.shed.values()), "shed_by_kind": dict(tally.shed),
        "server_errors_5xx": sum(n for s, n in tally.statuses.items() if s >= 500) - sum(tally.shed.values()),
        "requests_per_s": round((len(ok) + n_err + sum(tally.shed.values())) / wall, 2) if wall > 0 else None,
        "latency": _latency_summary(ok), "by_kind": {k: _latency_summary(v) for k, v in tally.latencies.items()},
        "statuses": {str(k): v for k, v in sorted(tally.statuses.items())}, "error_counts": tally.errors,
        "error_examples": tally.error_examples, "health_after": health,
        "rss_mib": {"first": rss[0] if rss else None, "peak": max(rss) if rss else None,
                    "last": rss[-1] if rss else None},
        "cache_within_limit": cache_ok, "memory": memory,
    }


# ---- the server subprocess ------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(dataroot: Path, version: str, config: str, checkpoint: Path | None, cache_mb: int,
                 threads: int | None, log: Path | None = None, timeout: float = 300.0,
                 max_queue: int | None = None) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    cmd = [sys.executable, "-m", "beverse", "serve", "--no-viser", "--no-rerun", "--host", "127.0.0.1",
           "--port", str(port), "--dataroot", str(dataroot), "--version", version, "--config", config,
           "--cache-mb", str(cache_mb)]
    if checkpoint is not None:
        cmd += ["--checkpoint", str(checkpoint)]
    if threads:
        cmd += ["--threads", str(threads)]
    if max_queue:
        cmd += ["--max-queue", str(max_queue)]
    out = open(log, "w") if log else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT if log else subprocess.DEVNULL,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode}" + (f" (see {log})" if log else ""))
        try:
            if httpx.get(f"{url}/api/health", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    stop_server(proc)
    raise TimeoutError(f"the server did not answer within {timeout:.0f} s")


def stop_server(proc: subprocess.Popen) -> int | None:
    """SIGINT (uvicorn's clean shutdown), then SIGKILL after 30 s; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


# ---- CLI ----------------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=None, help="an already running server (default: start one here)")
    p.add_argument("--server-pid", type=cli_args.positive_int, default=None, help="its process id, to read its RSS")
    p.add_argument("--dataroot", type=Path, default=REPO / "sample_data")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--config", default="nano")
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--cache-mb", type=cli_args.megabytes, default=1024, help="the server's stage cache budget")
    p.add_argument("--clients", type=cli_args.int_at_least(1, 1000), default=16)
    p.add_argument("--duration", type=cli_args.positive_float, default=60.0, help="seconds of load (a soak: e.g. 600)")
    p.add_argument("--samples", type=cli_args.positive_int, default=4,
                   help="distinct keyframes requested (more: cache churn)")
    p.add_argument("--grid-choices", type=cli_args.positive_int, default=None,
                   help="alternative task grids used by requests and grid changes (default: all 6)")
    p.add_argument("--seed", type=cli_args.non_negative_int, default=0)
    p.add_argument("--no-warmup", action="store_true", help="start the clock before every sample was predicted")
    p.add_argument("--rss-every", type=cli_args.positive_float, default=5.0, help="seconds between memory samples")
    p.add_argument("--server-log", type=Path, default=None, help="write the started server's output here")
    p.add_argument("--max-queue", type=cli_args.positive_int, default=None,
                   help="the started server's --max-queue (default: the server's)")


def render(res: dict[str, Any]) -> str:
    from bench.common import table

    lat = res["latency"]
    lines = [f"load: {res['clients']} clients x {res['wall_s']} s against {res['url']} "
             f"(samples {len(res['samples'])}, warm-up {res['warmup_s']} s)",
             f"  {res['requests']} requests, {res['requests_per_s']} req/s, errors {res['errors']}, "
             f"5xx {res['server_errors_5xx']} (+ {res['shed_503']} deliberate 503 with Retry-After), "
             f"p50 {lat['p50_ms']} ms, p99 {lat['p99_ms']} ms",
             f"  server RSS MiB first / peak / last: {res['rss_mib']['first']} / {res['rss_mib']['peak']} / "
             f"{res['rss_mib']['last']}; cache within its limit: {res['cache_within_limit']}", ""]
    rows = [[k, v["n"], v["p50_ms"], v["p90_ms"], v["p99_ms"], v["max_ms"]] for k, v in res["by_kind"].items()]
    lines.append(table(["kind", "ok", "p50 ms", "p90 ms", "p99 ms", "max ms"], rows))
    if res["error_examples"]:
        lines += ["", "errors:"] + [f"  {e}" for e in res["error_examples"]]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from bench.common import emit, machine

    duration = 5.0 if getattr(args, "quick", False) else args.duration
    proc, url, pid = None, args.url, args.server_pid
    if url is None:
        proc, url = start_server(args.dataroot, args.version, args.config, args.checkpoint, args.cache_mb,
                                 getattr(args, "threads", None), args.server_log, max_queue=args.max_queue)
        pid = proc.pid
    from beverse.config import get_config

    h, w = get_config(args.config).image_encoder.image_size
    try:
        res = asyncio.run(run_load(url, args.clients, duration, args.samples, args.seed, not args.no_warmup, pid,
                                   args.rss_every, image_wh=(w, h), max_grid_choices=args.grid_choices))
    finally:
        code = stop_server(proc) if proc is not None else None
    res.update({"dataroot": str(args.dataroot) if args.url is None else None, "config": args.config,
                "cache_mb": args.cache_mb if args.url is None else None, "server_exit_code": code,
                "machine": machine()})
    emit(res, args, render)
    return 0 if res["errors"] == 0 and res["server_errors_5xx"] == 0 else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print exactly one JSON object")
    parser.add_argument("--quick", action="store_true", help="5 s of load (smoke test)")
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                        help="the started server's torch threads")
    parser.add_argument("--save", default=None, metavar="PATH", help="also write the result object to PATH")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    raise SystemExit(main(parser.parse_args()))
