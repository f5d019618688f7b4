"""``python -m bench.probe_server``: the fault scenarios of issue 14 against a ``beverse serve`` started here
(sample_data, nano, viewers off, loopback, free port), each timed; prints one JSON object.

* ``abandoned``: 4 uncached predicts whose clients give up after 0.5 s, then a cached predict (the issue measured
  27.8 s for that cached predict before the fix, 0.04 s normally) and how long until the queue is empty;
* ``recordings``: 8 recordings at once and a cached BEV PNG during them (8.96 s before the fix);
* ``flood``: 12 uncached predicts at once against the queue bound (how many are shed with 503, their Retry-After);
* ``echo``: the reply size for a 900 KB scene name (900 KB before the fix);
* ``sigterm``: seconds from SIGTERM to exit, and whether any child process or port outlived it.

Timings depend on the machine's load: give them with the command that produced them.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import time
from pathlib import Path

import httpx

from bench.load import REPO, start_server
from beverse import cli_args


async def _abandoned(url: str, tokens: list[str], cached: str) -> dict:
    async with httpx.AsyncClient(base_url=url, timeout=0.5) as c:
        replies = await asyncio.gather(*(c.post(f"/api/samples/{t}/predict", json={}) for t in tokens),
                                       return_exceptions=True)
    gave_up = sum(isinstance(r, httpx.TimeoutException) for r in replies)
    async with httpx.AsyncClient(base_url=url, timeout=600) as c:
        t0 = time.monotonic()
        r = await c.post(f"/api/samples/{cached}/predict", json={})
        cached_s = time.monotonic() - t0
        t0 = time.monotonic()
        while (await c.get("/api/health")).json()["queue"]["pending"] > 0:
            await asyncio.sleep(0.1)
        drain_s = time.monotonic() - t0
        queue = (await c.get("/api/health")).json()["queue"]
    return {"clients_gave_up": gave_up, "cached_predict_s": round(cached_s, 3), "cached_status": r.status_code,
            "queue_empty_after_s": round(drain_s, 2), "cancelled_total": queue["cancelled"]}


async def _recordings(url: str, scene: str, cached: str) -> dict:
    async with httpx.AsyncClient(base_url=url, timeout=900) as c:
        recs = [asyncio.ensure_future(c.post("/api/recordings", json={"scene": scene, "start": 2, "stop": 4}))
                for _ in range(8)]
        await asyncio.sleep(0.3)
        t0 = time.monotonic()
        png = await c.get(f"/api/samples/{cached}/bev/map_pred.png")
        png_s = time.monotonic() - t0
        statuses = sorted(r.status_code for r in await asyncio.gather(*recs))
        for name in (await c.get("/api/recordings")).json():
            await c.delete(f"/api/recordings/{name}")
    return {"cached_png_s": round(png_s, 3), "png_status": png.status_code, "recording_statuses": statuses}


async def _flood(url: str, tokens: list[str]) -> dict:
    async with httpx.AsyncClient(base_url=url, timeout=900) as c:
        t0 = time.monotonic()
        replies = await asyncio.gather(*(c.post(f"/api/samples/{t}/predict", json={}) for t in tokens))
        wall = time.monotonic() - t0
    shed = [r for r in replies if r.status_code == 503]
    return {"requests": len(replies), "ok": sum(r.status_code == 200 for r in replies), "shed_503": len(shed),
            "retry_after_s": sorted({int(r.headers["retry-after"]) for r in shed}), "wall_s": round(wall, 2)}


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m bench.probe_server", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataroot", type=Path, default=REPO / "sample_data")
    p.add_argument("--max-queue", type=cli_args.positive_int, default=None)
    args = p.parse_args()
    proc, url = start_server(args.dataroot, "v1.0-mini", "nano", None, 1024, None, max_queue=args.max_queue)
    out: dict = {"url": url}
    try:
        scenes = httpx.get(url + "/api/scenes", timeout=30).json()
        tokens = [s["token"] for sc in scenes
                  for s in httpx.get(f"{url}/api/scenes/{sc['token']}/samples", timeout=30).json()]
        cached = tokens[2]
        assert httpx.post(f"{url}/api/samples/{cached}/predict", json={}, timeout=600).status_code == 200
        assert httpx.get(f"{url}/api/samples/{cached}/bev/map_pred.png", timeout=600).status_code == 200
        out["abandoned"] = asyncio.run(_abandoned(url, tokens[40:44], cached))
        out["recordings"] = asyncio.run(_recordings(url, scenes[0]["name"], cached))
        out["flood"] = asyncio.run(_flood(url, tokens[80:92]))
        big = httpx.post(url + "/api/recordings", json={"scene": "A" * 900_000}, timeout=60)
        out["echo"] = {"input_bytes": 900_000, "status": big.status_code, "reply_bytes": len(big.content)}
        import psutil

        kids = psutil.Process(proc.pid).children(recursive=True)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
        out["sigterm"] = {"exit_code": code, "exit_s": round(time.monotonic() - t0, 2),
                          "children_left": sum(k.is_running() and k.status() != psutil.STATUS_ZOMBIE for k in kids)}
    finally:
        if proc.poll() is None:
            proc.kill()
    out["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
