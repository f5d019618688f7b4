"""``beverse bench viewer``: time to build one keyframe's scene and push it to viser and to rerun.

Uses the project's viewer modules: :func:`viewers.frame_builder.build_frame` (post-processing, BEV layer images,
lifted points, trajectories), :class:`viewers.viser_scene.SceneDrawer` (viser scene) and
:func:`viewers.rerun_log.log_frame` (rerun entities). The model output comes from one nano forward (random
weights) on the synthetic rig.

* **build**: ``build_frame`` (includes the detection / motion post-processing and the layer colouring).
* **viser**: ``SceneDrawer.draw`` into a local ``ViserServer`` (no client: serialisation + queueing on the server),
  and with one connected websocket client (permessage-deflate off): the time from the start of ``draw`` until that
  client has received a sentinel message sent after the frame, plus the bytes it received.
* **rerun**: ``log_frame`` + ``flush`` into an in-memory sink (encode + serialise; bytes = drained recording) and into
  an ``.rrd`` file. ``--live`` also streams to a spawned ``rerun --serve-web`` (the studio's live viewer path).

Two loads: ``default`` (the studio's FrameOptions: with random weights the depth is nearly uniform, so about one point
per pixel survives) and ``max_points`` (threshold 0: the 40,000-point cap of the studio, as peaky trained depth
distributions can give).
"""
from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.common import Timing, emit, machine, print_json, table
from beverse import cli_args
from beverse.config import PRESETS

VIEWER_MODULES: dict[str, bool] = {}
try:
    from viewers.frame_builder import FrameOptions, build_frame
    VIEWER_MODULES["frame_builder"] = True
except ImportError:  # pragma: no cover
    VIEWER_MODULES["frame_builder"] = False
try:
    from viewers.viser_scene import SceneDrawer, ViewState
    VIEWER_MODULES["viser_scene"] = True
except ImportError:  # pragma: no cover
    VIEWER_MODULES["viser_scene"] = False
try:
    from viewers.rerun_log import log_frame, log_static
    VIEWER_MODULES["rerun_log"] = True
except ImportError:  # pragma: no cover
    VIEWER_MODULES["rerun_log"] = False


def model_frame(config: str) -> tuple[Any, dict[str, Any], Any]:
    """(model, unbatched item, StageOutputs of one forward with the present frame's depth only)."""
    from beverse.config import get_config
    from beverse.model.beverse import BEVerse
    from beverse.testing import random_batch

    cfg = get_config(config)
    torch.manual_seed(0)
    model = BEVerse(cfg).eval()
    batch = random_batch(cfg)
    with torch.inference_mode():
        out = model(batch)
    # the studio keeps only the present frame's depth in the record it builds frames from
    out.depth, out.context, out.image_features = out.depth[:, -1:], out.context[:, -1:], out.image_features[:, -1:]
    item = {k: v[0] for k, v in batch.items()}
    item["meta"] = {"sample_token": "bench", "scene_token": "bench", "timestamp": 0.0}
    return model, item, out


def frame_counts(frame: Any, score_threshold: float) -> dict[str, int]:
    bev_images = sum(len(img.images) for img in frame.bev.values())
    return {"points": int(len(frame.points.points)), "pred_boxes": int(len(frame.pred_boxes)),
            "pred_boxes_shown": int(len(frame.pred_boxes.above(score_threshold))),
            "bev_layers": len(frame.bev), "bev_images": int(bev_images),
            "bev_pixels": int(sum(img.images[..., 0].size for img in frame.bev.values())),
            "cameras": len(frame.cameras), "trajectories": len(frame.trajectories)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _ViserClient:
    """A bare websocket client of a viser server: counts bytes and watches for a sentinel scene-node name.

    Wire format of viser 1.x (server -> client): 8-byte inner size, 8-byte compressed size, zstd-compressed msgpack
    of the messages, then raw binary buffers; the client announces its version as subprotocol ``viser-v<version>``.
    """

    def __init__(self, port: int) -> None:
        import viser
        import zstandard
        from websockets.sync.client import connect

        self._zstd = zstandard.ZstdDecompressor()
        self.ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=10,
                          subprotocols=[f"viser-v{viser.__version__}"])
        self.bytes = 0
        self.messages = 0
        self._want: bytes | None = None
        self._seen = threading.Event()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for msg in self.ws:
                data = msg if isinstance(msg, bytes) else msg.encode()
                self.bytes += len(data)
                self.messages += 1
                if self._want is not None and len(data) >= 16:
                    inner, comp = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
                    meta = self._zstd.decompress(data[16:16 + comp], max_output_size=inner)
                    if self._want in meta:
                        self._seen.set()
                if self._stop:
                    break
        except Exception:
            pass

    def expect(self, sentinel: str) -> None:
        self._seen.clear()
        self._want = sentinel.encode()

    def wait(self, timeout: float = 30.0) -> bool:
        return self._seen.wait(timeout)

    def close(self) -> None:
        self._stop = True
        try:
            self.ws.close()
        except Exception:
            pass


def bench_viser(frame: Any, reps: int) -> dict[str, Any]:
    import viser

    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        drawer = SceneDrawer(server.scene)
        view = ViewState()
        drawer.draw(frame, view)  # warm-up (static scene, code paths)
        no_client = Timing()
        for _ in range(reps):
            t0 = time.perf_counter()
            drawer.draw(frame, view)
            no_client.samples.append(time.perf_counter() - t0)
        client = _ViserClient(port)
        time.sleep(0.5)  # let the initial scene state arrive
        received, nbytes, draw_only = Timing(), [], Timing()
        ok = True
        for i in range(max(1, reps)):
            name = f"/bench/sentinel_{i}"
            client.expect(name)
            b0 = client.bytes
            t0 = time.perf_counter()
            drawer.draw(frame, view)
            draw_only.samples.append(time.perf_counter() - t0)
            server.scene.add_label(name, "sentinel", position=(0.0, 0.0, -50.0), visible=False)
            ok &= client.wait(30.0)
            received.samples.append(time.perf_counter() - t0)
            nbytes.append(client.bytes - b0)
        client.close()
        return {"draw_no_client_ms": no_client.as_dict(1e3), "draw_with_client_ms": draw_only.as_dict(1e3),
                "received_by_client_ms": received.as_dict(1e3), "bytes_per_frame": int(np.median(nbytes)),
                "client_received_all": bool(ok)}
    finally:
        server.stop()


def bench_rerun(frame: Any, reps: int, live: bool) -> dict[str, Any]:
    import rerun as rr

    res: dict[str, Any] = {}
    rec = rr.RecordingStream("beverse_bench")
    mem = rec.memory_recording()
    log_static(rec)
    log_frame(rec, frame)
    rec.flush()
    mem.drain_as_bytes()
    t, nbytes = Timing(), []
    for _ in range(max(1, reps)):
        t0 = time.perf_counter()
        log_frame(rec, frame)
        rec.flush()
        data = mem.drain_as_bytes()
        t.samples.append(time.perf_counter() - t0)
        nbytes.append(len(data))
    res["memory_sink_ms"] = t.as_dict(1e3)
    res["bytes_per_frame"] = int(np.median(nbytes))

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.rrd"
        rec2 = rr.RecordingStream("beverse_bench")
        rec2.save(str(path))
        log_static(rec2)
        log_frame(rec2, frame)
        rec2.flush()
        t = Timing()
        for _ in range(max(1, reps)):
            t0 = time.perf_counter()
            log_frame(rec2, frame)
            rec2.flush()
            t.samples.append(time.perf_counter() - t0)
        rec2.disconnect()
        res["rrd_file_ms"] = t.as_dict(1e3)
        res["rrd_bytes_total"] = path.stat().st_size

    if live:
        from viewers.rerun_live import RerunLive
        rl = RerunLive(web_port=_free_port(), grpc_port=_free_port())
        try:
            rl.start()
            rl.log(frame)
            t = Timing()
            for _ in range(max(1, reps)):
                t0 = time.perf_counter()
                rl.log(frame)  # log_frame + flush to the gRPC proxy
                t.samples.append(time.perf_counter() - t0)
            res["live_grpc_ms"] = t.as_dict(1e3)
        except Exception as e:  # the rerun CLI may be missing
            res["live_grpc_error"] = repr(e)
        finally:
            rl.stop()
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="nano", type=cli_args.choice_of(*PRESETS))
    p.add_argument("--live", action="store_true", help="also stream to a spawned `rerun --serve-web`")
    p.add_argument("--no-viser", action="store_true")
    p.add_argument("--no-rerun", action="store_true")


def main(args: argparse.Namespace) -> int:
    reps = 1 if args.quick else (args.reps or 5)
    missing = [k for k, v in VIEWER_MODULES.items() if not v]
    if missing:
        msg = f"viewer modules missing: {', '.join(missing)}; nothing to benchmark (see bench/README.md)"
        if args.json:
            print_json({"bench": "viewer", "error": msg, "viewer_modules": VIEWER_MODULES})
        else:
            print(msg)
        return 1
    model, item, out = model_frame(args.config)
    loads = {"default": FrameOptions(), "max_points": FrameOptions(point_threshold=0.0, max_points=40_000)}
    if args.quick:
        loads = {"default": loads["default"]}
    results: dict[str, Any] = {}
    for name, options in loads.items():
        build = Timing()
        frame = build_frame(model, item, out, options=options, random_weights=True)
        for _ in range(reps):
            t0 = time.perf_counter()
            frame = build_frame(model, item, out, options=options, random_weights=True)
            build.samples.append(time.perf_counter() - t0)
        r: dict[str, Any] = {"counts": frame_counts(frame, ViewState().score_threshold),
                             "build_frame_ms": build.as_dict(1e3)}
        if not args.no_viser:
            r["viser"] = bench_viser(frame, reps)
        if not args.no_rerun:
            r["rerun"] = bench_rerun(frame, reps, args.live and not args.quick)
        results[name] = r
    d = results["default"]
    res = {"bench": "viewer", "quick": bool(args.quick), "reps": reps, "config": args.config, "machine": machine(),
           "viewer_modules": VIEWER_MODULES, "loads": results,
           "build_frame_ms": d["build_frame_ms"]["median"],
           "viser_push_ms": d.get("viser", {}).get("received_by_client_ms", {}).get("median"),
           "rerun_log_ms": d.get("rerun", {}).get("memory_sink_ms", {}).get("median")}
    emit(res, args, render)
    return 0


def render(res: dict[str, Any]) -> str:
    rows = []
    for name, r in res["loads"].items():
        c = r["counts"]
        desc = (f"{name}: {c['points']} pts, {c['pred_boxes_shown']}/{c['pred_boxes']} boxes, "
                f"{c['bev_images']} BEV images ({c['bev_pixels']:,} px), {c['cameras']} cams")
        rows.append([desc, "build_frame (incl. post-processing)", *(r["build_frame_ms"][k] for k in ("min", "median")),
                     ""])
        if "viser" in r:
            v = r["viser"]
            rows.append(["", "viser draw (no client)", v["draw_no_client_ms"]["min"], v["draw_no_client_ms"]["median"],
                         ""])
            rows.append(["", "viser draw + received by 1 ws client", v["received_by_client_ms"]["min"],
                         v["received_by_client_ms"]["median"], f"{v['bytes_per_frame'] / 1e6:.2f} MB"])
        if "rerun" in r:
            rr_ = r["rerun"]
            rows.append(["", "rerun log_frame + flush (memory sink)", rr_["memory_sink_ms"]["min"],
                         rr_["memory_sink_ms"]["median"], f"{rr_['bytes_per_frame'] / 1e6:.2f} MB"])
            rows.append(["", "rerun log_frame + flush (.rrd file)", rr_["rrd_file_ms"]["min"],
                         rr_["rrd_file_ms"]["median"], ""])
            if "live_grpc_ms" in rr_:
                rows.append(["", "rerun live (gRPC to rerun --serve-web)", rr_["live_grpc_ms"]["min"],
                             rr_["live_grpc_ms"]["median"], ""])
            elif "live_grpc_error" in rr_:
                rows.append(["", "rerun live: " + rr_["live_grpc_error"][:80], "", "", ""])
    return (f"## Viewer push ({res['config']}, {res['reps']} reps, {res['machine']['torch_threads']} threads, "
            f"min and median)\n\n" + table(["frame", "step", "min ms", "median ms", "size"], rows))
