"""``beverse bench data``: opening a dataroot's tables, side by side in one run, each in its own subprocess.

Measured (wall time of the open and the child's peak RSS, ``VmHWM``; ``base_rss_mib`` is the child's RSS after its
imports, before the open):

* ``index_first``: :func:`beverse.data.index.open_tables` with an empty index folder (build + map);
* ``index_second``: the same call again (the index exists: memory-mapped);
* ``dataset``: ``BEVerseDataset(...)`` on the built index (what ``beverse serve`` / ``train`` do at start);
* ``plain``: :class:`beverse.data.nuscenes.NuScenesTables` (all JSON in memory);
* ``devkit``: ``nuscenes.NuScenes(...)`` when nuscenes-devkit is importable (``make devkit``);
* ``map``: map-vector extraction per sample (``--map-poses`` random ego poses) through the STRtree and by clipping
  every record, on the dataroot's first map location and on it tiled ``--map-tiles`` x ``--map-tiles`` (6 x 6 of
  the sample map = 369k nodes, 10k polygons, 62 MB: the size of nuScenes' boston-seaport);
* ``loader``: ``--iters`` (200) batches from a ``DataLoader`` with ``--workers`` (4) workers over the training
  dataset on the index (no model): per worker RSS, USS and PSS after the first batch and at the end (psutil), and the
  parent's RSS before the workers start. ``--loader-plain`` measures the same with the plain reader.

Ratios against the devkit (the targets of issue 16: second open <= 0.2x its time and <= 0.25x its peak RSS, first
open <= 1.0x its time, < 0.5 GB per worker) are in ``ratios``. A large dataroot to run it on::

    beverse generate --replicate-from sample_data --scenes 852 --out /tmp/trainval --version v1.0-trainval
    beverse bench data --dataroot /tmp/trainval --version v1.0-trainval --json
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


REPO = Path(__file__).resolve().parents[1]
MODES = ("index_first", "index_second", "dataset", "plain", "devkit")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", type=Path, default=REPO / "sample_data")
    p.add_argument("--version", default=None, help="version directory (default: the dataroot's only one)")
    p.add_argument("--index-dir", type=Path, default=None,
                   help="parent folder for the index built here (default: a temporary folder, removed after)")
    p.add_argument("--workers", type=int, default=4, help="loader workers (default 4)")
    p.add_argument("--iters", type=int, default=200, help="loader batches (default 200)")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: " + ",".join(MODES + ("map", "loader")))
    p.add_argument("--map-tiles", type=int, default=6, help="tiling of the map for the real-size map timing")
    p.add_argument("--map-poses", type=int, default=20, help="random ego poses per map timing")
    p.add_argument("--loader-plain", action="store_true", help="also measure the loader on the plain reader")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-index-dir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-index", type=int, default=1, help=argparse.SUPPRESS)


def _rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _peak_mib() -> float:
    """This process's peak RSS: ``VmHWM`` of /proc/self/status (the high-water mark of its own address space).

    ``getrusage(RUSAGE_SELF).ru_maxrss`` is not used for the figure: Linux carries the parent's high-water mark
    over ``exec`` into the child's (a child of a 460 MB parent reports >= 460 MB), see ``ru_maxrss_mib``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _import_devkit() -> Any:
    try:
        import sklearn.metrics  # noqa: F401  (the devkit imports it at module top)
    except ImportError:  # used by one renderer only: stub it
        import types

        names = ("sklearn", "sklearn.metrics", "sklearn.metrics.pairwise")
        sk, metrics, pairwise = (types.ModuleType(n) for n in names)
        sk.metrics, metrics.pairwise = metrics, pairwise
        sys.modules.update({"sklearn": sk, "sklearn.metrics": metrics, "sklearn.metrics.pairwise": pairwise})
    from nuscenes.nuscenes import NuScenes

    return NuScenes


def _child(args: argparse.Namespace) -> dict[str, Any]:
    """One measurement, in this (child) process."""
    mode, root, version = args.child, args.dataroot, args.version
    if mode == "devkit":
        NuScenes = _import_devkit()
        base = _rss_mib()
        t0 = time.perf_counter()
        opened = NuScenes(version=version, dataroot=str(root), verbose=False)
        out = {"seconds": time.perf_counter() - t0, "samples": len(opened.sample)}
    elif mode == "loader":
        return _loader(args)
    else:  # only what the mode needs is imported (the index and the plain reader do not need torch)
        from beverse.data.index import open_tables
        from beverse.data.nuscenes import NuScenesTables

        if mode == "dataset":
            from beverse.config import get_config
            from beverse.data.dataset import BEVerseDataset
        base = _rss_mib()
        t0 = time.perf_counter()
        if mode == "plain":
            opened: Any = NuScenesTables(root, version)
            n = len(opened.table("sample"))
        elif mode == "dataset":
            opened = BEVerseDataset(root, version, get_config("nano"), index=True, index_dir=args.child_index_dir)
            n = len(opened)
        else:
            opened = open_tables(root, version, index=True, index_dir=args.child_index_dir)
            n = opened.manifest["counts"]["sample"]
        out = {"seconds": time.perf_counter() - t0, "samples": n}
    out.update(base_rss_mib=round(base, 1), peak_rss_mib=round(_peak_mib(), 1), rss_after_mib=round(_rss_mib(), 1),
               ru_maxrss_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1))
    del opened  # measured while the opened tables are alive
    return out


def _loader(args: argparse.Namespace) -> dict[str, Any]:
    import psutil
    import torch
    from torch.utils.data import DataLoader

    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset, collate

    torch.set_num_threads(1)
    ds = BEVerseDataset(args.dataroot, args.version, get_config("nano"), train=True, seed=0,
                        index=bool(args.child_index), index_dir=args.child_index_dir)
    me = psutil.Process()
    parent_rss = me.memory_info().rss / 2**20

    def workers() -> list[dict[str, float]]:
        out = []
        for c in me.children():
            try:
                m = c.memory_full_info()
                out.append({"rss_mib": m.rss / 2**20, "uss_mib": m.uss / 2**20, "pss_mib": m.pss / 2**20})
            except psutil.Error:
                pass
        return out

    loader = DataLoader(ds, batch_size=1, shuffle=True, num_workers=args.workers, collate_fn=collate,
                        generator=torch.Generator().manual_seed(0), persistent_workers=False)
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    first = workers()
    for _ in range(args.iters - 1):
        next(it)
    last = workers()
    seconds = time.perf_counter() - t0
    del it
    rnd = lambda rows: [{k: round(v, 1) for k, v in r.items()} for r in rows]  # noqa: E731
    return {"seconds": seconds, "iters": args.iters, "workers": args.workers, "index": bool(args.child_index),
            "parent_rss_before_mib": round(parent_rss, 1), "workers_first": rnd(first), "workers_last": rnd(last),
            "max_worker_rss_mib": round(max((w["rss_mib"] for w in last), default=0.0), 1),
            "max_worker_uss_mib": round(max((w["uss_mib"] for w in last), default=0.0), 1),
            "max_worker_rss_growth_mib": round(max((b["rss_mib"] - a["rss_mib"] for a, b in zip(first, last)),
                                                   default=0.0), 1)}


def _run_child(args: argparse.Namespace, mode: str, index_dir: Path, index: bool = True) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "bench.data", "--child", mode, "--dataroot", str(args.dataroot), "--version",
           args.version, "--child-index-dir", str(index_dir), "--child-index", str(int(index)),
           "--workers", str(args.workers), "--iters", str(args.iters)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["failed"],
                "returncode": proc.returncode}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _map_timing(args: argparse.Namespace, scratch: Path) -> dict[str, Any]:
    import numpy as np

    from beverse.data.map_vectors import MapExpansion, extract_map_vectors
    from beverse.synth.maps import tile_expansion

    src = sorted((args.dataroot / "maps" / "expansion").glob("*.json"), key=lambda p: -p.stat().st_size)[0]
    data = json.loads(src.read_text())
    tiled = scratch / "tiled-map.json"
    tiled.write_text(json.dumps(tile_expansion(data, args.map_tiles, args.map_tiles)))
    out: dict[str, Any] = {}
    for name, path in (("sample_map", src), ("tiled_map", tiled)):
        t0 = time.perf_counter()
        m = MapExpansion(path)
        load_s = time.perf_counter() - t0
        w, h = (float(v) for v in json.loads(path.read_text())["canvas_edge"])
        rng = np.random.default_rng(0)
        poses = [(np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h]), rng.uniform(-3.1, 3.1))
                 for _ in range(args.map_poses)]
        t0 = time.perf_counter()
        extract_map_vectors(m, *poses[0])  # builds the geometries and trees
        build_s = time.perf_counter() - t0
        row: dict[str, Any] = {"nodes": len(m.nodes), "polygons": len(m.polygons), "mb": round(path.stat().st_size / 1e6, 1),
                               "load_s": round(load_s, 3), "geometry_build_s": round(build_s, 3)}
        for label, index in (("strtree_ms", True), ("every_record_prebuilt_ms", False)):
            t0 = time.perf_counter()
            n = sum(len(extract_map_vectors(m, xy, yaw, spatial_index=index)) for xy, yaw in poses)
            row[label] = round((time.perf_counter() - t0) / len(poses) * 1e3, 2)
            row["vectors_per_sample"] = round(n / len(poses), 1)
        out[name] = row
    tiled.unlink()
    return out


def _devkit_available() -> bool:
    proc = subprocess.run([sys.executable, "-c", "import nuscenes.nuscenes"], capture_output=True, cwd=REPO)
    if proc.returncode == 0:
        return True
    proc = subprocess.run([sys.executable, "-c", "import bench.data as d; d._import_devkit()"], capture_output=True,
                          cwd=REPO)
    return proc.returncode == 0


def _version(root: Path, version: str | None) -> str:
    if version:
        return version
    found = sorted(p.name for p in root.iterdir() if (p / "scene.json").is_file()) if root.is_dir() else []
    if len(found) != 1:
        raise SystemExit(f"{root}: pass --version (found {found or 'no'} version directories)")
    return found[0]


def _table_bytes(root: Path, version: str) -> int:
    return sum(p.stat().st_size for p in (root / version).glob("*.json"))


def main(args: argparse.Namespace) -> int:
    if args.child:
        print(json.dumps(_child(args)))
        return 0
    from bench.common import emit, machine  # torch: not in the children that time the opens
    args.version = _version(args.dataroot, args.version)
    skip = {s for s in args.skip.split(",") if s}
    parent = args.index_dir or Path(tempfile.mkdtemp(prefix="bench-data-"))
    index_dir = parent / "bench-index"
    shutil.rmtree(index_dir, ignore_errors=True)
    res: dict[str, Any] = {"bench": "data", "machine": machine(), "dataroot": str(args.dataroot),
                           "version": args.version, "table_bytes": _table_bytes(args.dataroot, args.version)}
    try:
        for mode in MODES:
            if mode in skip:
                continue
            if mode == "devkit" and not _devkit_available():
                res[mode] = {"skipped": "nuscenes-devkit not importable (make devkit)"}
                continue
            if mode != "index_first" and "index_first" in skip and mode in ("index_second", "dataset"):
                _run_child(args, "index_first", index_dir)
            res[mode] = _run_child(args, mode, index_dir)
        if "map" not in skip:
            res["map"] = _map_timing(args, parent)
        if "loader" not in skip:
            res["loader"] = _run_child(args, "loader", index_dir)
            if args.loader_plain:
                res["loader_plain"] = _run_child(args, "loader", index_dir, index=False)
        res["index_bytes"] = sum(p.stat().st_size for p in index_dir.rglob("*") if p.is_file()) \
            if index_dir.exists() else None
    finally:
        if args.index_dir is None:
            shutil.rmtree(parent, ignore_errors=True)
    dk = res.get("devkit", {})
    if "seconds" in dk:
        ratios = {}
        for mode in ("index_first", "index_second", "dataset", "plain"):
            r = res.get(mode, {})
            if "seconds" in r:
                ratios[mode] = {"time": round(r["seconds"] / dk["seconds"], 4),
                                "peak_rss": round(r["peak_rss_mib"] / dk["peak_rss_mib"], 4)}
        res["ratios_to_devkit"] = ratios
    emit(res, args, _render)
    return 0


def _render(res: dict[str, Any]) -> str:
    from bench.common import table

    rows = []
    for mode in MODES:
        r = res.get(mode)
        if not r or "seconds" not in r:
            continue
        ratio = res.get("ratios_to_devkit", {}).get(mode, {})
        rows.append([mode, round(r["seconds"], 3), r["peak_rss_mib"], r["base_rss_mib"], ratio.get("time", ""),
                     ratio.get("peak_rss", "")])
    text = (f"{res['dataroot']} / {res['version']}: {res['table_bytes'] / 1e6:.0f} MB of tables\n\n"
            + table(["open", "seconds", "peak RSS MiB", "RSS after imports MiB", "time / devkit",
                     "peak RSS / devkit"], rows))
    for name, row in res.get("map", {}).items():
        text += (f"\n\n{name} ({row['nodes']} nodes, {row['polygons']} polygons, {row['mb']} MB): "
                 f"{row['strtree_ms']} ms per sample with the STRtree, {row['every_record_prebuilt_ms']} ms clipping every "
                 f"record ({row['vectors_per_sample']} vectors; geometries built once in {row['geometry_build_s']} s)")
    for key in ("loader", "loader_plain"):
        ld = res.get(key)
        if ld and "seconds" in ld:
            text += (f"\n\n{key}: {ld['iters']} batches, {ld['workers']} workers in {ld['seconds']:.1f} s; parent RSS "
                     f"{ld['parent_rss_before_mib']} MiB; per worker at the end: max RSS {ld['max_worker_rss_mib']} "
                     f"MiB, max USS {ld['max_worker_uss_mib']} MiB, max RSS growth {ld['max_worker_rss_growth_mib']} MiB")
    return text


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m bench.data", description=__doc__)
    add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--save", default=None)
    raise SystemExit(main(parser.parse_args()))
