"""``beverse bench e2e``: per-stage time of a preset's forward, GFLOPs, streaming vs recompute-all, re-decode.

* **recompute-all**: ``model(batch)``: all S x 6 images through the image-view encoder, lift + splat of every frame,
  temporal model, multi-task head.
* **streaming** (what the studio does per new keyframe, with the studio's own implementation,
  :class:`beverse.streaming.StreamingForward`): the past frames' per-frame BEV maps come from its cache (here: those
  of the recompute-all run of the same batch); only the new frame's 6 images are encoded, lifted and splatted, then
  the temporal model and the heads run. Its outputs are checked against recompute-all.
* **re-decode**: after a grid change of one task (its x range shifted by 5 cells: same cell count as the trained
  grid), only that task runs again from the cached present BEV (and cached shared feature):
  ``model.decode(out, grids, tasks=(task,))``. Checked: re-decoding on the unchanged grid reproduces the outputs.
* **fused vs reference**: the timed model is ``beverse.inference.fuse.fuse(model)`` (BN folded, sibling
  convolutions merged, present-frame-only temporal model; same function). The streaming frame and the re-decodes
  are timed again with the reference model (the modules' plain forwards) in the same process, on the same inputs,
  and the outputs of the two are compared.
* **post-processing** (``beverse.postprocess``): CenterPoint decode + NMS, map argmax, motion instances, timed
  separately; ``frame_s`` is the network only (image encoder .. decoders).

Random weights (eval mode), random images on the nuScenes-like rig of :mod:`beverse.testing`, batch 1, fp32.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import statistics
import sys
import time
from dataclasses import replace
from typing import Any

import torch

from bench.common import emit, machine, peak_rss_mib, table
from bench.precision import bf16_frame_metrics
from beverse import cli_args
from beverse.config import PRESETS, BEVGrid, get_config
from beverse.info import count_flops
from beverse.loading import DeviceError, resolve_device
from beverse.inference.fuse import fuse
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.streaming import CALIBRATION_KEYS, Kind, StreamingForward
from beverse.testing import random_batch

try:  # post-processing may not exist in every checkout
    from beverse.postprocess.detection import decode_detections
    from beverse.postprocess.motion import motion_postprocess
    from beverse.postprocess.semantic_map import semantic_indices
    HAVE_POSTPROCESS = True
except ImportError:  # pragma: no cover
    HAVE_POSTPROCESS = False

GOALS = {"frame_s": 0.5, "streaming_speedup": 2.5, "redecode_fraction": 0.10}
_CUDA = torch.cuda.is_available()


def now() -> float:
    """``time.perf_counter()`` after the GPU's queued work has finished (CUDA kernels run asynchronously)."""
    if _CUDA and torch.cuda.is_initialized():
        torch.cuda.synchronize()
    return time.perf_counter()


def shifted_grid(grid: BEVGrid, cells: int = 5) -> BEVGrid:
    """The same grid with its x range moved by ``cells`` cells (a slider move that keeps the cost)."""
    d = grid.xbound[2] * cells
    return replace(grid, xbound=(grid.xbound[0] + d, grid.xbound[1] + d, grid.xbound[2]))


def streaming_forward(model: BEVerse, batch: dict[str, Any], past_bev: torch.Tensor) -> StageOutputs:
    """One new keyframe through the studio's streamed forward (:class:`beverse.streaming.StreamingForward`): the
    past frames' BEV ``[1, S-1, C, H, W]`` sit in its cache as the studio holds them, the new frame's 6 images are
    encoded, lifted and splatted, then the temporal model and every head run (timings per stage in the result)."""
    if batch["imgs"].shape[0] != 1:
        raise ValueError("the streamed forward takes one sample (batch 1)")
    stream = StreamingForward(model)
    s = batch["imgs"].shape[1]
    keys = [f"past-{i}" for i in range(s - 1)] + ["present"]
    for i, key in enumerate(keys[:-1]):
        stream.cache.put((Kind.BEV_FRAME, key), past_bev[0, i])
    item = {k: batch[k][0] for k in (*CALIBRATION_KEYS, "imgs", "future_egomotions", "img_is_valid", "aug_transform")
            if batch.get(k) is not None}
    return stream.forward_item(item, keys, timings={}, cache_outputs=False)


def postprocess(model: BEVerse, outputs: dict[str, Any]) -> dict[str, float]:
    """Time each task's post-processing (seconds)."""
    times: dict[str, float] = {}
    if not HAVE_POSTPROCESS:
        return times
    cfg = model.cfg.head
    if "3dod" in outputs:
        t0 = now()
        decode_detections(outputs["3dod"], cfg.det)
        times["3dod_postprocess"] = now() - t0
    if "map" in outputs:
        t0 = now()
        semantic_indices(outputs["map"])
        times["map_postprocess"] = now() - t0
    if "motion" in outputs:
        t0 = now()
        motion_postprocess(outputs["motion"])
        times["motion_postprocess"] = now() - t0
    return times


def max_diff(a: Any, b: Any) -> float:
    """Largest |a - b| over nested tensors / lists / dicts of equal structure."""
    if isinstance(a, torch.Tensor):
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    if isinstance(a, dict):
        return max((max_diff(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (list, tuple)):
        return max((max_diff(x, y) for x, y in zip(a, b)), default=0.0)
    return 0.0


def max_abs(a: Any) -> float:
    if isinstance(a, torch.Tensor):
        return float(a.double().abs().max()) if a.numel() else 0.0
    if isinstance(a, dict):
        return max((max_abs(v) for v in a.values()), default=0.0)
    if isinstance(a, (list, tuple)):
        return max((max_abs(v) for v in a), default=0.0)
    return 0.0


def redecode(model: BEVerse, base: StageOutputs, task: str, grid: BEVGrid) -> tuple[float, StageOutputs]:
    """Re-run one task on ``grid`` from the cached present BEV / shared feature; returns (seconds, outputs)."""
    out = StageOutputs(present_bev=base.present_bev, shared_feature=base.shared_feature,
                       task_features=dict(base.task_features), outputs=dict(base.outputs), grids=dict(base.grids))
    t0 = now()
    model.decode(out, grids={task: grid}, tasks=(task,))
    return now() - t0, out


def redecode_times(model: BEVerse, base: StageOutputs, task: str, grid: BEVGrid, reps: int, warmup: int
                   ) -> list[float]:
    """Seconds of ``reps`` re-decodes of ``task`` on ``grid`` (after ``warmup`` untimed ones)."""
    for _ in range(warmup):
        redecode(model, base, task, grid)
    return [redecode(model, base, task, grid)[0] for _ in range(reps)]


def head_flops(cfg: Any) -> dict[str, float]:
    """GFLOPs of the multi-task head per part (shared encoder, each task's sampler + encoder + decoder), on ``meta``."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        model = BEVerse(cfg).eval()
        grid = cfg.view_transformer.grid
        present = torch.zeros(1, cfg.view_transformer.context_channels, grid.nx[1], grid.nx[0])
    out = StageOutputs(present_bev=present)
    res: dict[str, float] = {}
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            out.shared_feature = model.pts_bbox_head.encode_shared(present)
        if cfg.head.shared_feature:
            res["task_encoder"] = fc.get_total_flops() / 1e9
        for task in cfg.head.tasks:
            with FlopCounterMode(display=False) as fc:
                model.decode(out, tasks=(task,))
            res[task] = fc.get_total_flops() / 1e9
    return res


def reference_run(model: BEVerse, batch: dict[str, Any], fused_stream: StageOutputs, reps: int, warmup: int,
                  grids: dict[str, BEVGrid]) -> dict[str, Any]:
    """The streaming frame and the re-decodes with the reference (unfused) module forwards, same inputs."""
    times: list[float] = []
    stages: list[dict[str, float]] = []
    past = fused_stream.bev_frames[:, :-1]
    for i in range(warmup + reps):
        t0 = now()
        out = streaming_forward(model, batch, past)
        if i >= warmup:
            times.append(now() - t0)
            stages.append(dict(out.timings))
    redec = {task: _stats(redecode_times(model, out, task, shifted_grid(grids[task]), reps, warmup))
             for task in model.cfg.head.tasks}
    keys = list(dict.fromkeys(k for d in stages for k in d))
    return {"streaming_s": _stats(times), "stages": {k: _stats([d.get(k, 0.0) for d in stages]) for k in keys},
            "redecode_s": redec,
            "max_abs_diff_vs_fused": {"present_bev": max_diff(out.present_bev, fused_stream.present_bev),
                                      "outputs": max_diff(out.outputs, fused_stream.outputs)},
            "max_abs_outputs": max_abs(out.outputs)}


def _stats(xs: list[float]) -> dict[str, float]:
    return {"min": min(xs), "median": statistics.median(xs), "reps": len(xs)}


def apply_overrides(cfg: Any, overrides: list[str]) -> Any:
    """``["head.motion.n_future=2", ...]`` -> a derived config (``dataclasses.replace`` along the dotted path; values
    are Python literals). The name gets the overrides appended."""
    for item in overrides:
        path, _, text = item.partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        keys = path.strip().split(".")

        def set_in(obj: Any, ks: list[str]) -> Any:
            if not hasattr(obj, ks[0]):
                raise SystemExit(f"--set {item}: {type(obj).__name__} has no field {ks[0]!r}")
            if len(ks) == 1:
                return replace(obj, **{ks[0]: value})
            return replace(obj, **{ks[0]: set_in(getattr(obj, ks[0]), ks[1:])})

        cfg = set_in(cfg, keys)
    if overrides:
        cfg = replace(cfg, name=cfg.name + "[" + ",".join(overrides) + "]")
    return cfg


def quick_config(name: str):
    """The preset with about 4x fewer image pixels (smoke tests only; every stage still runs)."""
    cfg = get_config(name)
    h, w = cfg.image_encoder.image_size
    size = (max(32, h // 2 // 32 * 32), max(32, w // 2 // 32 * 32))  # the backbone needs multiples of 32
    return replace(cfg, name=f"{name}-quick", image_encoder=replace(cfg.image_encoder, image_size=size))


def run_preset(name: str, reps: int, warmup: int, quick: bool = False, autocast: str | None = None,
               overrides: list[str] | None = None, device: torch.device = torch.device("cpu")) -> dict[str, Any]:
    cfg = apply_overrides(quick_config(name) if quick else get_config(name), overrides or [])
    torch.manual_seed(0)
    reference_model = BEVerse(cfg).eval().to(device)
    model = fuse(reference_model)  # the pooling runs in fp32 under autocast (beverse.model.view_transformer)
    batch = random_batch(cfg, device=device)
    if quick:  # smoke test: one rep of a randomly initialised preset, no warm-up
        warmup = 0
    full_t: list[dict[str, float]] = []
    stream_t: list[dict[str, float]] = []
    full_total, stream_total = [], []
    ref: StageOutputs | None = None
    stream: StageOutputs | None = None
    amp = (torch.autocast("cpu", dtype=getattr(torch, autocast)) if autocast else contextlib.nullcontext())
    with torch.inference_mode(), amp:
        for i in range(warmup + reps):
            t0 = now()
            full = model(batch)
            dt_full = now() - t0
            past = full.bev_frames[:, :-1].clone()  # the cache the studio would hold for the past frames
            t0 = now()
            stream = streaming_forward(model, batch, past)
            dt_stream = now() - t0
            if ref is None:
                ref = full
            if i >= warmup:
                full_t.append({**full.timings, **postprocess(model, full.outputs)})
                stream_t.append({**stream.timings, **postprocess(model, stream.outputs)})
                full_total.append(dt_full)
                stream_total.append(dt_stream)
        assert ref is not None and stream is not None
        # re-decode of each task after a grid change, and the unchanged-grid identity check
        grids = model.pts_bbox_head.default_grids()
        redec: dict[str, list[float]] = {}
        redec_check: dict[str, float] = {}
        for task in cfg.head.tasks:
            redec[task] = redecode_times(model, stream, task, shifted_grid(grids[task]), reps, warmup)
            _, same = redecode(model, stream, task, grids[task])
            redec_check[task] = max_diff(same.outputs[task], stream.outputs[task])

        reference = None if autocast else reference_run(reference_model, batch, stream, reps, warmup, grids)
        past = ref.bev_frames[:, :-1]  # fused bf16 vs fp32 streaming frames (bench.precision)
        bf16 = {} if autocast or device.type != "cpu" else bf16_frame_metrics(reference_model, lambda m: streaming_forward(m, batch, past),
                                                      reps, warmup)

    autocast_check = None
    if autocast:  # accuracy of the reduced-precision run against fp32, relative to each output's magnitude
        with torch.inference_mode():
            ref32 = model(batch)
        autocast_check = {"present_bev_max_abs_diff": max_diff(ref.present_bev, ref32.present_bev),
                          "present_bev_max_abs": float(ref32.present_bev.abs().max()),
                          "outputs_max_abs_diff": max_diff(ref.outputs, ref32.outputs),
                          "outputs_max_abs": max_abs(ref32.outputs)}
    stages = list(dict.fromkeys(k for d in full_t + stream_t for k in d))
    per_stage = {k: {"recompute_all": _stats([d.get(k, 0.0) for d in full_t]),
                     "streaming": _stats([d.get(k, 0.0) for d in stream_t])} for k in stages}
    post_keys = [k for k in stages if k.endswith("_postprocess")]
    flops = count_flops(cfg)
    s = cfg.receptive_field
    stream_gflops = flops["total"] - (s - 1) / s * (flops["image_encoder"] + flops["view_transformer"])
    frame = _stats(stream_total)
    full_stats = _stats(full_total)
    redec_stats = {t: _stats(v) for t, v in redec.items()}
    slowest = max(redec_stats, key=lambda t: redec_stats[t]["median"])
    res = {
        "config": cfg.name, "device": str(device), "reps": reps, "warmup": warmup, "images_recompute_all": s * 6, "images_streaming": 6,
        "stages": per_stage,
        "recompute_all_s": full_stats, "streaming_s": frame,
        "postprocess_s": {"recompute_all": sum(per_stage[k]["recompute_all"]["median"] for k in post_keys),
                          "streaming": sum(per_stage[k]["streaming"]["median"] for k in post_keys)},
        "frame_s": frame["median"], "frame_min_s": frame["min"],
        "streaming_speedup": full_stats["median"] / frame["median"],
        "streaming_speedup_min": full_stats["min"] / frame["min"],
        "redecode_s": redec_stats, "redecode_slowest_task": slowest,
        "redecode_fraction": redec_stats[slowest]["median"] / frame["median"],
        "gflops": {k: v for k, v in flops.items()}, "gflops_streaming": stream_gflops,
        "gflops_heads": head_flops(cfg),
        "gflops_per_s_streaming": stream_gflops / frame["median"],
        "checks": {"streaming_vs_recompute_present_bev": max_diff(stream.present_bev, ref.present_bev),
                   "streaming_vs_recompute_outputs": max_diff(stream.outputs, ref.outputs),
                   "redecode_same_grid": redec_check,
                   "redecode_max_abs_diff": max(redec_check.values(), default=0.0)},
        "peak_rss_mib": peak_rss_mib(), "autocast": autocast, "autocast_vs_fp32": autocast_check,
        "params": reference_model.trainable_parameters(),
        "reference": reference,
        **bf16,
    }
    # the goals are set for the nano preset on 2 cores; other presets report the same numbers without a verdict
    res["goals"] = {k: {"goal": g, "value": res[k], "met": (res[k] <= g if k != "streaming_speedup" else res[k] >= g)}
                    for k, g in GOALS.items()} if cfg.name.startswith("nano") else {}
    return res


def render(r: dict[str, Any]) -> str:
    rows = []
    for k, v in r["stages"].items():
        rows.append([k, v["recompute_all"]["min"] * 1e3, v["recompute_all"]["median"] * 1e3,
                     v["streaming"]["min"] * 1e3, v["streaming"]["median"] * 1e3])
    rows.append(["**network total**", r["recompute_all_s"]["min"] * 1e3, r["recompute_all_s"]["median"] * 1e3,
                 r["streaming_s"]["min"] * 1e3, r["streaming_s"]["median"] * 1e3])
    lines = [f"### {r['config']}{' (autocast ' + r['autocast'] + ')' if r.get('autocast') else ''} ({r['reps']} reps after {r['warmup']} warm-up; {r['params']:,} params; "
             f"peak RSS {r['peak_rss_mib']:.0f} MiB)\n",
             table(["stage (ms)", f"recompute-all ({r['images_recompute_all']} img) min", "median",
                    "streaming (6 img) min", "median"], rows), ""]
    g = r["gflops"]
    lines.append("GFLOPs (2 per MAC, recompute-all): " + ", ".join(f"{k} {v:.1f}" for k, v in g.items())
                 + f"; streaming {r['gflops_streaming']:.1f} ({r['gflops_per_s_streaming']:.0f} GFLOP/s achieved); heads by "
                 "part: " + ", ".join(f"{k} {v:.2f}" for k, v in r.get("gflops_heads", {}).items()))
    lines.append("")
    lines.append(table(["re-decode after a grid change (ms)", "min", "median", "fraction of streaming frame"],
                       [[t, v["min"] * 1e3, v["median"] * 1e3, v["median"] / r["frame_s"]]
                        for t, v in r["redecode_s"].items()]))
    lines.append("")
    gl = r["goals"] if str(r["config"]).startswith("nano") else {}
    if gl:
        lines.append("goals: " + "; ".join(f"{k} = {v['value']:.3g} (goal {'<=' if k != 'streaming_speedup' else '>='} "
                                           f"{v['goal']}: {'met' if v['met'] else 'MISSED'})" for k, v in gl.items()))
    else:
        lines.append(f"frame_s {r['frame_s']:.3g} s, streaming_speedup {r['streaming_speedup']:.3g}, redecode_fraction "
                     f"{r['redecode_fraction']:.3g} (the goals are for nano)")
    ref = r.get("reference")
    if ref:
        fr = r["stages"]
        rows = [[k, v["median"] * 1e3, fr[k]["streaming"]["median"] * 1e3,
                 v["median"] / max(fr[k]["streaming"]["median"], 1e-12)]
                for k, v in ref["stages"].items() if k in fr and v["median"] > 2e-4]
        rows.append(["**streaming frame**", ref["streaming_s"]["median"] * 1e3, r["frame_s"] * 1e3,
                     ref["streaming_s"]["median"] / r["frame_s"]])
        rows += [[f"re-decode {t}", v["median"] * 1e3, r["redecode_s"][t]["median"] * 1e3,
                  v["median"] / r["redecode_s"][t]["median"]] for t, v in ref["redecode_s"].items()]
        lines += ["", "fused inference vs the reference module forwards (streaming, same inputs, medians):", "",
                  table(["stage (ms)", "reference", "fused", "speed-up"], rows),
                  f"fused vs reference max |diff|: present BEV {ref['max_abs_diff_vs_fused']['present_bev']:.2g}, "
                  f"outputs {ref['max_abs_diff_vs_fused']['outputs']:.2g} (max |output| {ref['max_abs_outputs']:.3g})", ""]
    c = r["checks"]
    lines.append(f"checks: streaming vs recompute-all max |diff| present BEV {c['streaming_vs_recompute_present_bev']:.2g}, "
                 f"outputs {c['streaming_vs_recompute_outputs']:.2g}; re-decode on the same grid "
                 f"{c['redecode_max_abs_diff']:.2g}; post-processing (streaming) {r['postprocess_s']['streaming'] * 1e3:.1f} ms")
    if r.get("autocast_vs_fp32"):
        a = r["autocast_vs_fp32"]
        lines.append(f"{r['autocast']} vs fp32: present BEV max |diff| {a['present_bev_max_abs_diff']:.3g} (max |x| "
                     f"{a['present_bev_max_abs']:.3g}), outputs {a['outputs_max_abs_diff']:.3g} (max |x| {a['outputs_max_abs']:.3g})")
    return "\n".join(lines)


def render_all(res: dict[str, Any]) -> str:
    return (f"## End to end (machine {res['machine']['cpu']}, {res['machine']['torch_threads']} threads)\n\n"
            + "\n\n".join(render(r) for r in res["results"]))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="nano", type=cli_args.comma_list_of(*PRESETS),
                   help="comma list of presets: " + ", ".join(PRESETS))
    p.add_argument("--warmup", type=cli_args.non_negative_int, default=None,
                   help="untimed runs first (default 1 for nano, 0 otherwise)")
    p.add_argument("--device", default="cpu", type=cli_args.choice_of("auto", "cpu", "cuda"),
                   help="where the model and inputs live (auto: cuda when available); times wait for the GPU")
    p.add_argument("--autocast", default=None, choices=["bfloat16"],
                   help="run under torch.autocast('cpu', dtype) (AMX/AVX512-BF16 CPUs); reports the error vs fp32")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="derive the config, e.g. --set head.motion.n_future=2 (repeatable; for proposals)")


def main(args: argparse.Namespace) -> int:
    names = [c for c in args.config.split(",") if c]
    try:
        device = resolve_device(args.device)
    except DeviceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results = []
    for name in names:
        heavy = not name.startswith("nano")
        reps = 1 if args.quick else (args.reps or (1 if heavy else 5))
        warmup = args.warmup if args.warmup is not None else (0 if heavy else 1)
        results.append(run_preset(name, reps, warmup, quick=args.quick, autocast=args.autocast,
                                  overrides=args.set, device=device))
    head = results[0]
    res = {"bench": "e2e", "quick": bool(args.quick), "machine": machine(), "results": results,
           "config": head["config"], "frame_s": head["frame_s"], "streaming_speedup": head["streaming_speedup"],
           "redecode_fraction": head["redecode_fraction"], "goals": head["goals"],
           **{k: v for k, v in head.items() if "bf16" in k or k == "fp32_frame_s"}}
    emit(res, args, render_all)
    return 0
