"""A large nuScenes table set replicated from a small dataroot (``beverse generate --replicate-from``).

Scene ``g`` of the output (``g = 0 .. n_scenes - 1``) is a copy of source scene ``g % n_source`` in copy
``c = g // n_source``: every record that belongs to it (log, calibrated sensors, samples, key-frame sample_data and
ego poses, instances, annotations) gets a fresh token ``md5("<c>:<old token>")``, timestamps move by
``c * COPY_TIME_SHIFT_US``, and the links (prev/next, first/last, scene/log/instance tokens) are rewritten
consistently. Sensors, categories, attributes and visibility levels are shared; the one map record lists every log.

Like the real v1.0-trainval, each key frame of every channel is followed by ``sweeps`` non-key-frame sample_data
records (``is_key_frame`` false, their own ego pose, evenly spaced timestamps until the next key frame, linked into
the channel's prev/next chain, filenames under ``sweeps/<channel>/`` that are not written): the reader and the devkit
index and skip them exactly as on real data. With ``sweeps=10`` a sample has 77 sample_data rows (the real set has
about 76 with its 12 channels).

Images, LiDAR files, depth and maps are **shared**, not copied: ``samples/``, ``maps/`` and ``depth/`` of the output
are relative symlinks to the source's, and the replicated key frames keep the source file names. Tables are written
record by record (msgspec), so memory stays small at any size. ``splits.json`` maps every source split to the
replicated scenes of its source scenes (names ``scene-<g+1:04d>``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import msgspec

from beverse.data.nuscenes import MINI_SPLITS, SPLITS_FILE, TABLE_NAMES, DataError, NuScenesTables

__all__ = ["ReplicateOptions", "ReplicateReport", "replicate_dataroot", "COPY_TIME_SHIFT_US"]

COPY_TIME_SHIFT_US = 10_000_000_000
"""Timestamp shift (µs, about 2.8 h) between copies of a source scene."""
SHARED_FOLDERS = ("samples", "maps", "depth")
SHARED_TABLES = ("category", "attribute", "visibility", "sensor")


@dataclass(frozen=True)
class ReplicateOptions:
    """``source``/``source_version``: the small dataroot; ``out``/``version``: where and under which version
    directory name to write; ``n_scenes``: output scenes; ``sweeps``: non-key-frame sample_data records after each
    key frame of each channel."""

    source: Path
    out: Path
    n_scenes: int
    source_version: str = "v1.0-mini"
    version: str = "v1.0-trainval"
    sweeps: int = 10
    overwrite: bool = False


@dataclass
class ReplicateReport:
    n_scenes: int = 0
    n_samples: int = 0
    n_sample_data: int = 0
    n_annotations: int = 0
    table_bytes: int = 0


def _tok(copy: int, token: str) -> str:
    return hashlib.md5(f"{copy}:{token}".encode()).hexdigest() if token else ""


class _TableWriter:
    """Streams one JSON list of records to a file (one record per line)."""

    def __init__(self, path: Path) -> None:
        self.f = path.open("wb")
        self.f.write(b"[\n")
        self.n = 0
        self.enc = msgspec.json.Encoder()

    def write(self, rec: dict[str, Any]) -> None:
        if self.n:
            self.f.write(b",\n")
        self.f.write(self.enc.encode(rec))
        self.n += 1

    def close(self) -> None:
        self.f.write(b"\n]\n")
        self.f.close()


def _scene_plan(src: NuScenesTables, n_scenes: int) -> list[tuple[int, dict[str, Any]]]:
    scenes = src.table("scene")
    if not scenes:
        raise DataError(f"corrupt table {src.table_path('scene')}: no scenes to replicate")
    return [(g // len(scenes), scenes[g % len(scenes)]) for g in range(n_scenes)]


def replicate_dataroot(opts: ReplicateOptions, progress: Callable[[int], None] | None = None) -> ReplicateReport:
    """Write the replicated table set (see the module docstring); ``progress(k)`` is called per written scene."""
    if opts.n_scenes < 1 or opts.sweeps < 0:
        raise ValueError("need n_scenes >= 1 and sweeps >= 0")
    src = NuScenesTables(opts.source, opts.source_version)
    out = Path(opts.out)
    table_dir = out / opts.version
    if table_dir.exists():
        if not opts.overwrite:
            raise FileExistsError(f"{table_dir} exists (use overwrite to replace it)")
        shutil.rmtree(table_dir)
    table_dir.mkdir(parents=True)
    for name in SHARED_FOLDERS:
        target, link = Path(opts.source).resolve() / name, out / name
        if not target.exists():
            continue
        if link.is_symlink() or link.exists():
            if not link.is_symlink():
                raise FileExistsError(f"{link} exists and is not a symlink")
            link.unlink()
        link.symlink_to(os.path.relpath(target, out.resolve()), target_is_directory=True)

    plan = _scene_plan(src, opts.n_scenes)
    report = ReplicateReport(n_scenes=len(plan))
    scene_samples = {s["token"]: src.scene_sample_tokens(s["token"]) for s in src.table("scene")}
    anns_of_sample = {t: src.annotation_tokens(t) for tokens in scene_samples.values() for t in tokens}
    instances_of_scene: dict[str, list[str]] = {}
    for st, tokens in scene_samples.items():
        seen: dict[str, None] = {}
        for t in tokens:
            for a in anns_of_sample[t]:
                seen.setdefault(src.get("sample_annotation", a)["instance_token"], None)
        instances_of_scene[st] = list(seen)
    copies_of_log: dict[str, list[int]] = {}
    for copy, scene in plan:
        copies_of_log.setdefault(scene["log_token"], [])
        if copy not in copies_of_log[scene["log_token"]]:
            copies_of_log[scene["log_token"]].append(copy)
    cs_of_log: dict[str, list[str]] = {}
    for tokens in scene_samples.values():
        for t in tokens:
            log = src.get("log", src.get("scene", src.get("sample", t)["scene_token"])["log_token"])["token"]
            for sd in src.channels_of(t).values():
                cs_of_log.setdefault(log, [])
                tok = src.get("sample_data", sd)["calibrated_sensor_token"]
                if tok not in cs_of_log[log]:
                    cs_of_log[log].append(tok)

    writers = {name: _TableWriter(table_dir / f"{name}.json") for name in TABLE_NAMES}
    try:
        for name in SHARED_TABLES:
            for rec in src.table(name):
                writers[name].write(rec)
        all_logs: list[str] = []
        for log in src.table("log"):
            for copy in copies_of_log.get(log["token"], []):
                writers["log"].write({**log, "token": _tok(copy, log["token"])})
                all_logs.append(_tok(copy, log["token"]))
                for cs_token in cs_of_log.get(log["token"], []):
                    writers["calibrated_sensor"].write({**src.get("calibrated_sensor", cs_token),
                                                        "token": _tok(copy, f"{log['token']}:{cs_token}")})
        src_map = src.table("map")[0]
        writers["map"].write({**src_map, "log_tokens": all_logs})
        for g, (copy, scene) in enumerate(plan):
            _write_scene(src, writers, g, copy, scene, scene_samples[scene["token"]], anns_of_sample,
                         instances_of_scene[scene["token"]], opts.sweeps, report)
            if progress is not None:
                progress(1)
    finally:
        for w in writers.values():
            w.close()
    report.table_bytes = sum((table_dir / f"{n}.json").stat().st_size for n in TABLE_NAMES)

    splits = dict(MINI_SPLITS)
    src_splits = Path(opts.source) / opts.source_version / SPLITS_FILE
    if src_splits.is_file():
        splits.update(json.loads(src_splits.read_text()))
    by_source: dict[str, list[str]] = {}
    for g, (_, scene) in enumerate(plan):
        by_source.setdefault(scene["name"], []).append(_scene_name(g))
    out_splits = {name: [n for s in members for n in by_source.get(s, [])] for name, members in splits.items()}
    (table_dir / SPLITS_FILE).write_text(json.dumps({k: v for k, v in out_splits.items() if v}, indent=1))
    return report


def _scene_name(g: int) -> str:
    return f"scene-{g + 1:04d}"


def _write_scene(src: NuScenesTables, w: dict[str, _TableWriter], g: int, copy: int, scene: dict[str, Any],
                 samples: list[str], anns_of_sample: dict[str, list[str]], instances: list[str], sweeps: int,
                 report: ReplicateReport) -> None:
    t = lambda token: _tok(copy, token)  # noqa: E731
    shift = copy * COPY_TIME_SHIFT_US
    log = scene["log_token"]
    w["scene"].write({**scene, "token": t(scene["token"]), "log_token": t(log), "name": _scene_name(g),
                      "first_sample_token": t(scene["first_sample_token"]),
                      "last_sample_token": t(scene["last_sample_token"])})
    for inst_token in instances:
        inst = src.get("instance", inst_token)
        w["instance"].write({**inst, "token": t(inst_token),
                             "first_annotation_token": t(inst.get("first_annotation_token", "")),
                             "last_annotation_token": t(inst.get("last_annotation_token", ""))})
    chains: dict[str, list[str]] = {}  # channel -> key-frame sample_data tokens in time order
    for s_tok in samples:
        s = src.get("sample", s_tok)
        w["sample"].write({**s, "token": t(s_tok), "scene_token": t(s["scene_token"]), "prev": t(s["prev"]),
                           "next": t(s["next"]), "timestamp": s["timestamp"] + shift})
        report.n_samples += 1
        for ch, sd_tok in src.channels_of(s_tok).items():
            chains.setdefault(ch, []).append(sd_tok)
        for a_tok in anns_of_sample[s_tok]:
            a = src.get("sample_annotation", a_tok)
            w["sample_annotation"].write({**a, "token": t(a_tok), "sample_token": t(a["sample_token"]),
                                          "instance_token": t(a["instance_token"]), "prev": t(a["prev"]),
                                          "next": t(a["next"])})
            report.n_annotations += 1
    for ch, kf_tokens in chains.items():
        for rec, pose in _channel_records(src, copy, log, kf_tokens, sweeps, shift):
            w["sample_data"].write(rec)
            w["ego_pose"].write(pose)
            report.n_sample_data += 1


def _channel_records(src: NuScenesTables, copy: int, log: str, kf_tokens: list[str], sweeps: int,
                     shift: int) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """The channel's key frames and sweeps of one scene copy, in time order, linked prev/next."""
    entries: list[tuple[dict[str, Any], int, str, bool]] = []  # (key-frame record, timestamp, token, is key)
    for k, sd_tok in enumerate(kf_tokens):
        sd = src.get("sample_data", sd_tok)
        entries.append((sd, sd["timestamp"] + shift, _tok(copy, sd_tok), True))
        if k + 1 < len(kf_tokens):
            nxt = src.get("sample_data", kf_tokens[k + 1])["timestamp"]
            step = (nxt - sd["timestamp"]) / (sweeps + 1)
            for j in range(sweeps):
                ts = sd["timestamp"] + int(round(step * (j + 1))) + shift
                entries.append((sd, ts, _tok(copy, f"sweep:{sd_tok}:{j}"), False))
    for i, (sd, ts, token, key) in enumerate(entries):
        pose = src.get("ego_pose", sd["ego_pose_token"])
        pose_token = _tok(copy, sd["ego_pose_token"]) if key else _tok(copy, f"sweep-pose:{token}")
        rec = {**sd, "token": token, "sample_token": _tok(copy, sd["sample_token"]), "ego_pose_token": pose_token,
               "calibrated_sensor_token": _tok(copy, f"{log}:{sd['calibrated_sensor_token']}"), "timestamp": ts,
               "is_key_frame": key, "prev": entries[i - 1][2] if i > 0 else "",
               "next": entries[i + 1][2] if i + 1 < len(entries) else ""}
        if not key:
            name = Path(sd["filename"])
            rec["filename"] = str(Path("sweeps") / name.parent.name / f"{name.stem}__sweep{ts}{name.suffix}")
        yield rec, {**pose, "token": pose_token, "timestamp": ts}
