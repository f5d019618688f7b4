"""``beverse bench pool``: BEV pooling (docs/PAPER_TO_CODE.md §4.3) of the project against two reference formulations.

Methods, all summing the same frustum points into the same cells (``[F, C, H = y, W = x]``):

* ``ours``: :meth:`TransformerLSS.splat`. Inference uses the cached sparse-CSR :class:`PoolingPlan` (built once per
  calibration, reused while it is unchanged); with gradients the same plan, through its own backward (``M^T @ g`` for
  the context, one dot product per non-zero for the depth). ``ours_new_rig`` (forward+backward only) builds the
  plan on every call, as training does: each augmented sample has its own calibration.
* ``cumsum``: the Lift-Splat-Shoot formulation as LSS/BEVerse run it without the CUDA kernel, written here from its
  description: geometry every call, lift (outer product depth x context), voxel indices by truncation, drop points
  outside the grid, sort by a linear cell rank, the cumulative-sum trick (cumsum over the sorted features, keep the
  last row of each run, difference the kept rows) with its custom autograd backward (each point receives its run's
  gradient), scatter of the run sums into the dense grid. ``cumsum_ranks_given`` times the same without the
  geometry, index and sort work (as if it were cached).
* ``naive``: lift + geometry + voxel indices + boolean filter + ``index_add_`` (plain autograd).

Exactness: every method is compared with a float64 ``index_add_`` of the same points (forward) and with the float64
gradients of ``sum(out * g)`` for a fixed random ``g`` (backward).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Callable

import torch

from bench.common import emit, interleaved, machine, table
from beverse import cli_args
from beverse.config import DET_GRID, BEVGrid, ViewTransformerConfig
from beverse.model.view_transformer import CameraGeometry, TransformerLSS, frustum_to_ego
from beverse.testing import nuscenes_like_rig


@dataclass(frozen=True)
class PoolShape:
    name: str
    image_size: tuple[int, int]  # network input (H, W); features are 1/16
    channels: int
    grid: BEVGrid = DET_GRID
    dbound: tuple[float, float, float] = (1.0, 60.0, 1.0)
    cameras: int = 6


SHAPES = {
    "tiny": PoolShape("tiny", (256, 704), 64),  # 6 x 59 x 16 x 44, 64 ch -> 128 x 128
    "nano": PoolShape("nano", (128, 352), 32, DET_GRID.with_resolution(1.6)),  # 6 x 59 x 8 x 22, 32 ch -> 64 x 64
}


# ---- reference formulations ------------------------------------------------------------------------------------
class QuickCumsum(torch.autograd.Function):
    """Cumulative-sum trick: ``x [M, C]`` sorted by ``ranks [M]`` -> (one sum per run of equal ranks, run ranks).

    Forward: prefix sums, keep the last row of each run, difference consecutive kept rows. Backward: the gradient of
    a run sum is copied to every member of the run (the sum's derivative w.r.t. each summand is 1).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, ranks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        last = torch.ones(ranks.shape[0], dtype=torch.bool, device=ranks.device)
        last[:-1] = ranks[1:] != ranks[:-1]
        kept = x.cumsum(0)[last]
        sums = torch.cat([kept[:1], kept[1:] - kept[:-1]])
        run_of_point = torch.cumsum(last, 0) - last.long()  # index of the run each point belongs to
        ctx.save_for_backward(run_of_point)
        run_ranks = ranks[last]
        ctx.mark_non_differentiable(run_ranks)
        return sums, run_ranks

    @staticmethod
    def backward(ctx, grad_sums: torch.Tensor, _grad_ranks: Any) -> tuple[torch.Tensor, None]:
        (run_of_point,) = ctx.saved_tensors
        return grad_sums[run_of_point], None


def lift_volume(depth: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """Outer product ``depth [F, N, D, h, w] x context [F, N, C, h, w] -> [F, N, D, h, w, C]``."""
    return depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)


def cell_indices(points: torch.Tensor, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """LSS voxel indices of ``points [M, 3]``: ``(x, y, z) [M, 3]`` int64 (truncation toward zero) and the kept mask."""
    lower = torch.tensor([b[0] for b in (grid.xbound, grid.ybound, grid.zbound)], dtype=points.dtype)
    step = torch.tensor(grid.dx, dtype=points.dtype)
    idx = ((points - lower) / step).long()
    nx = torch.tensor(grid.nx)
    kept = ((idx >= 0) & (idx < nx)).all(dim=1)
    return idx, kept


def _lift_and_rank(depth: torch.Tensor, context: torch.Tensor, cams: CameraGeometry, frustum: torch.Tensor,
                   grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What both reference formulations do first, every call: lift the volume ``[P, C]``, geometry, truncating cell
    indices and the linear rank ``((frame * nz + iz) * ny + iy) * nx + ix`` of every point ``[P]``, kept mask ``[P]``."""
    f, c = depth.shape[0], context.shape[2]
    nx, ny, nz = grid.nx
    vol = lift_volume(depth, context).reshape(-1, c)
    points = frustum_to_ego(frustum, cams).reshape(-1, 3)
    idx, kept = cell_indices(points, grid)
    frame = torch.arange(f).view(f, 1).expand(f, points.shape[0] // f).reshape(-1)
    ranks = ((frame * nz + idx[:, 2]) * ny + idx[:, 1]) * nx + idx[:, 0]
    return vol, ranks, kept


def lss_cumsum_pool(depth: torch.Tensor, context: torch.Tensor, cams: CameraGeometry, frustum: torch.Tensor,
                    grid: BEVGrid) -> torch.Tensor:
    """The LSS ``voxel_pooling`` with the cumsum trick, geometry included: -> ``[F, C * nz, ny, nx]``."""
    f, c = depth.shape[0], context.shape[2]
    nx, ny, nz = grid.nx
    vol, ranks, kept = _lift_and_rank(depth, context, cams, frustum, grid)
    vol, ranks = vol[kept], ranks[kept]
    order = ranks.argsort()
    sums, run_ranks = QuickCumsum.apply(vol[order], ranks[order])
    out = sums.new_zeros(f * nz * ny * nx, c)
    out = out.index_copy(0, run_ranks, sums)  # one write per occupied cell (LSS: final[b, z, x, y] = x)
    return out.view(f, nz, ny, nx, c).permute(0, 4, 1, 2, 3).reshape(f, c * nz, ny, nx)


def cumsum_prepared(depth: torch.Tensor, context: torch.Tensor, prep: dict[str, torch.Tensor], grid: BEVGrid
                    ) -> torch.Tensor:
    """The cumsum trick with kept points, their sort order and ranks given (geometry work cached)."""
    f, c = depth.shape[0], context.shape[2]
    nx, ny, nz = grid.nx
    vol = lift_volume(depth, context).reshape(-1, c)
    sums, run_ranks = QuickCumsum.apply(vol[prep["order"]], prep["sorted_ranks"])
    out = sums.new_zeros(f * nz * ny * nx, c).index_copy(0, run_ranks, sums)
    return out.view(f, nz, ny, nx, c).permute(0, 4, 1, 2, 3).reshape(f, c * nz, ny, nx)


def prepare_cumsum(cams: CameraGeometry, frustum: torch.Tensor, grid: BEVGrid) -> dict[str, torch.Tensor]:
    f = cams.rots.shape[0]
    nx, ny, nz = grid.nx
    points = frustum_to_ego(frustum, cams).reshape(-1, 3)
    idx, kept = cell_indices(points, grid)
    frame = torch.arange(f).view(f, 1).expand(f, points.shape[0] // f).reshape(-1)
    flat = torch.nonzero(kept).squeeze(1)
    ranks = ((frame[flat] * nz + idx[flat, 2]) * ny + idx[flat, 1]) * nx + idx[flat, 0]
    order = ranks.argsort()
    return {"order": flat[order], "sorted_ranks": ranks[order]}


def naive_scatter_pool(depth: torch.Tensor, context: torch.Tensor, cams: CameraGeometry, frustum: torch.Tensor,
                       grid: BEVGrid) -> torch.Tensor:
    """Lift + geometry + boolean filter + ``index_add_``: -> ``[F, C * nz, ny, nx]``."""
    f, c = depth.shape[0], context.shape[2]
    nx, ny, nz = grid.nx
    vol, ranks, kept = _lift_and_rank(depth, context, cams, frustum, grid)
    out = vol.new_zeros(f * nz * ny * nx, c).index_add(0, ranks[kept], vol[kept])
    return out.view(f, nz, ny, nx, c).permute(0, 4, 1, 2, 3).reshape(f, c * nz, ny, nx)


# ---- the benchmark ---------------------------------------------------------------------------------------------
def make_inputs(shape: PoolShape, frames: int = 1, seed: int = 0) -> dict[str, Any]:
    vt = ViewTransformerConfig(dbound=shape.dbound, context_channels=shape.channels, grid=shape.grid)
    transformer = TransformerLSS(8, shape.image_size, vt)
    d, fh, fw = transformer.frustum.shape[:3]
    rig = nuscenes_like_rig(shape.image_size)
    cams = CameraGeometry(*(rig[k].expand(frames, *rig[k].shape).clone()
                            for k in ("rots", "trans", "intrins", "post_rots", "post_trans")))
    g = torch.Generator().manual_seed(seed)
    depth = torch.randn(frames, shape.cameras, d, fh, fw, generator=g).softmax(dim=2)
    context = torch.randn(frames, shape.cameras, shape.channels, fh, fw, generator=g)
    grad_out = torch.randn(frames, shape.channels * shape.grid.nx[2], shape.grid.nx[1], shape.grid.nx[0], generator=g)
    return {"transformer": transformer, "cams": cams, "depth": depth, "context": context, "grad_out": grad_out,
            "frustum": transformer.frustum.detach()}


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


def run_shape(shape: PoolShape, reps: int, frames: int = 1, backward: bool = True) -> dict[str, Any]:
    inp = make_inputs(shape, frames)
    tr, cams, depth, context, grad_out, frustum = (inp[k] for k in
                                                   ("transformer", "cams", "depth", "context", "grad_out", "frustum"))
    grid = shape.grid

    # float64 reference (same points, same cells) and its gradients
    d64 = depth.double().requires_grad_(True)
    c64 = context.double().requires_grad_(True)
    ref = naive_scatter_pool(d64, c64, cams, frustum, grid)
    (ref * grad_out.double()).sum().backward()
    ref_gd, ref_gc = d64.grad, c64.grad
    ref = ref.detach()

    # one-time plan build of ours (first call with this calibration), then reuse
    import time
    tr._plans.clear()
    with torch.inference_mode():
        t0 = time.perf_counter()
        tr.splat(depth, context, cams)
        plan_build_s = time.perf_counter() - t0
    prep = prepare_cumsum(cams, frustum, grid)

    def ours() -> torch.Tensor:
        with torch.inference_mode():
            return tr.splat(depth, context, cams)

    def cumsum() -> torch.Tensor:
        with torch.inference_mode():
            return lss_cumsum_pool(depth, context, cams, frustum, grid)

    def cumsum_given() -> torch.Tensor:
        with torch.inference_mode():
            return cumsum_prepared(depth, context, prep, grid)

    def naive() -> torch.Tensor:
        with torch.inference_mode():
            return naive_scatter_pool(depth, context, cams, frustum, grid)

    fwd: dict[str, Callable[[], torch.Tensor]] = {"ours": ours, "cumsum": cumsum, "cumsum_ranks_given": cumsum_given,
                                                  "naive": naive}
    results: dict[str, Any] = {"shape": shape.name, "frames": frames, "cameras": shape.cameras,
                               "depth_bins": int(depth.shape[2]), "feature_hw": list(depth.shape[3:]),
                               "channels": shape.channels, "grid": list(grid.shape), "points": depth.numel(),
                               "plan_build_ms": plan_build_s * 1e3, "forward": {}, "forward_backward": {}}
    stats = tr.plan_stats.copy()
    timings = interleaved(fwd, reps=reps, warmup=1)
    results["plan_reused"] = tr.plan_stats["reused"] > stats["reused"]
    for name, fn in fwd.items():
        out = fn()
        results["forward"][name] = {**timings[name].as_dict(1e3), "max_abs_diff": _max_diff(out, ref)}

    if backward:
        def fb(pool: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> Callable[[], tuple]:
            def run() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
                d = depth.clone().requires_grad_(True)
                c = context.clone().requires_grad_(True)
                out = pool(d, c)
                (out * grad_out).sum().backward()
                return out.detach(), d.grad, c.grad
            return run

        def splat_new_rig(d: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            tr._plans.clear()  # as in augmented training: every sample brings its own calibration
            return tr.splat(d, c, cams)

        fwd_bwd = {
            "ours": fb(lambda d, c: tr.splat(d, c, cams)),  # the cached plan, its own backward
            "ours_new_rig": fb(splat_new_rig),  # the plan built on every call
            "cumsum": fb(lambda d, c: lss_cumsum_pool(d, c, cams, frustum, grid)),
            "naive": fb(lambda d, c: naive_scatter_pool(d, c, cams, frustum, grid)),
        }
        timings = interleaved(fwd_bwd, reps=reps, warmup=1)
        for name, fn in fwd_bwd.items():
            out, gd, gc = fn()
            results["forward_backward"][name] = {
                **timings[name].as_dict(1e3), "max_abs_diff": _max_diff(out, ref),
                "grad_depth_max_abs_diff": _max_diff(gd, ref_gd), "grad_context_max_abs_diff": _max_diff(gc, ref_gc)}
    results["ref_max_abs"] = float(ref.abs().max())
    f = results["forward"]
    results["speedup_vs_cumsum"] = f["cumsum"]["median"] / f["ours"]["median"]
    results["speedup_vs_cumsum_min"] = f["cumsum"]["min"] / f["ours"]["min"]
    results["speedup_vs_cumsum_ranks_given"] = f["cumsum_ranks_given"]["median"] / f["ours"]["median"]
    results["speedup_vs_naive"] = f["naive"]["median"] / f["ours"]["median"]
    if backward:
        b = results["forward_backward"]
        results["train_speedup_vs_cumsum"] = b["cumsum"]["median"] / b["ours"]["median"]
    return results


def render(res: dict[str, Any]) -> str:
    lines = [f"## BEV pooling ({res['reps']} reps, min and median; machine {res['machine']['cpu']}, "
             f"{res['machine']['torch_threads']} threads)"]
    for r in res["shapes"]:
        lines.append(f"\n### {r['shape']}: {r['frames']} frame(s) x {r['cameras']} cams x {r['depth_bins']} depths x "
                     f"{r['feature_hw'][0]}x{r['feature_hw'][1]}, {r['channels']} ch -> {r['grid'][0]}x{r['grid'][1]} "
                     f"(max |ref| {r['ref_max_abs']:.3g}; plan build once {r['plan_build_ms']:.1f} ms, "
                     f"reused: {r['plan_reused']})\n")
        rows = []
        for name, v in r["forward"].items():
            rows.append([name, "forward (inference)", v["min"], v["median"], f"{v['max_abs_diff']:.2g}", "", ""])
        for name, v in r["forward_backward"].items():
            rows.append([name, "forward+backward", v["min"], v["median"], f"{v['max_abs_diff']:.2g}",
                         f"{v['grad_depth_max_abs_diff']:.2g}", f"{v['grad_context_max_abs_diff']:.2g}"])
        lines.append(table(["method", "pass", "min ms", "median ms", "max_abs_diff", "grad depth diff",
                            "grad context diff"], rows))
        lines.append(f"\nspeedup of ours (median): vs cumsum {r['speedup_vs_cumsum']:.1f}x (min/min "
                     f"{r['speedup_vs_cumsum_min']:.1f}x), vs cumsum with ranks given "
                     f"{r['speedup_vs_cumsum_ranks_given']:.1f}x, vs naive {r['speedup_vs_naive']:.1f}x"
                     + (f"; training pass vs cumsum {r['train_speedup_vs_cumsum']:.2f}x"
                        if "train_speedup_vs_cumsum" in r else ""))
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shapes", default="tiny,nano", type=cli_args.comma_list_of(*SHAPES),
                   help="comma list of: " + ", ".join(SHAPES))
    p.add_argument("--frames", type=cli_args.int_at_least(1, 64), default=1, help="frames pooled per call (Tiny's forward pools 3)")
    p.add_argument("--no-backward", action="store_true")


def main(args: argparse.Namespace) -> int:
    reps = 1 if args.quick else (args.reps or 7)
    names = ["nano"] if args.quick else [s for s in args.shapes.split(",") if s]
    shapes = [run_shape(SHAPES[n], reps, args.frames, backward=not args.no_backward) for n in names]
    head = next((s for s in shapes if s["shape"] == "tiny"), shapes[0])
    res = {"bench": "pool", "quick": bool(args.quick), "reps": reps, "machine": machine(), "shapes": shapes,
           "headline_shape": head["shape"], "speedup_vs_cumsum": head["speedup_vs_cumsum"],
           "max_abs_diff": head["forward"]["ours"]["max_abs_diff"],  # ours vs the float64 reference
           "max_abs_diff_all": {m: max(s[p][m]["max_abs_diff"] for s in shapes for p in ("forward", "forward_backward")
                                       if m in s[p]) for m in head["forward"]},
           "goal_speedup": 30.0}
    res["goal_met"] = res["speedup_vs_cumsum"] >= res["goal_speedup"]
    emit(res, args, render)
    return 0
