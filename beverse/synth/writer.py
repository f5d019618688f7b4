"""Write a genuine nuScenes v1.0 dataroot (tables, images, LiDAR, map expansion v1.3) from the synthetic world.

Layout written under ``out``::

    <version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,sample_annotation,
               sample_data,scene,sensor,visibility}.json, <version>/splits.json
    samples/CAM_*/<log>__<CHANNEL>__<timestamp>.jpg        keyframe images (704x396 by default)
    samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin float32 x 5 (x, y, z, intensity, ring), LiDAR frame
    depth/CAM_*/<image stem>.png                           uint16 depth (camera z) in millimetres, 0 = none
    maps/<hash>.png                                        drivable-area mask, 0.1 m/px, origin bottom-left
    maps/expansion/<location>.json                         map expansion v1.3 (real schema) + stubs for the
                                                           other three locations

Conventions are the devkit's: quaternions (w, x, y, z); sizes (w, l, h); annotation centres at mid-height in the
global (map) frame; timestamps in microseconds, keyframes 0.5 s apart; every sensor of a sample shares its
timestamp and ego pose. Tokens are md5 hex digests of descriptive keys, so the same seed gives byte-identical tables.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from beverse.synth.agents import SAMPLE_PERIOD_S, AgentTrack, SceneSim, attribute_name, simulate_scene
from beverse.synth.maps import drivable_mask, map_expansion, stub_expansion
from beverse.synth.render import (
    LIDAR_TRANSLATION, LIDAR_YAW, BoxSet, Camera, Renderer, agent_look, building_look, camera_rig, lidar_sweep,
    paint_ground, quaternion_from_matrix, yaw_matrix,
)
from beverse.synth.schema import (
    ATTRIBUTES, CATEGORIES, LIDAR_CHANNEL, LOCATION, MAP_MASK_FILENAME, MINI_VAL_SCENES, OTHER_LOCATIONS, SCENE_NAMES,
    VISIBILITY_LEVELS, round_list, token, visibility_token, yaw_quaternion,
)
from beverse.synth.world import World, build_world

__all__ = ["GenerateOptions", "GenerationReport", "OutputExistsError", "generate_dataset", "scene_name"]

ANNOTATION_RANGE = 65.0
"""Agents are annotated within this distance (m, horizontal) of the ego, if seen by a camera or the LiDAR."""
MIN_SEEN_PIXELS = 8
"""An agent counts as seen by the cameras at a keyframe with at least this many visible pixels (all cameras)."""
SEEN_HYSTERESIS = 2
"""Keyframes (0.5 s each) an annotated agent may stay unseen (see :func:`_add_annotations`)."""
RENDER_RANGE = 140.0
TEXTURE_MARGIN = 150.0
BASE_TIMESTAMP_US = 1_533_151_600_000_000


@dataclass(frozen=True)
class GenerateOptions:
    """What to generate. ``image_size`` = (W, H) of the stored images (intrinsics are scaled from 1600x900)."""

    out: Path
    n_scenes: int = 4
    samples_per_scene: int = 40
    seed: int = 0
    version: str = "v1.0-mini"
    image_size: tuple[int, int] = (704, 396)
    jpeg_quality: int = 85
    lidar_beams: int = 32
    lidar_azimuths: int = 360
    overwrite: bool = False
    """Replace an existing synthetic dataroot of the same version (its listed files are deleted first)."""


@dataclass
class GenerationReport:
    """Counts and timings of a generation run (seconds)."""

    n_scenes: int = 0
    n_samples: int = 0
    n_annotations: int = 0
    n_instances: int = 0
    annotations_per_class: dict[str, int] = field(default_factory=dict)
    time_world_s: float = 0.0
    time_simulate_s: float = 0.0
    time_texture_s: float = 0.0
    time_render_s: float = 0.0
    time_lidar_s: float = 0.0
    time_encode_s: float = 0.0
    time_total_s: float = 0.0


@dataclass
class _Tables:
    rows: dict[str, list[dict]]

    @classmethod
    def empty(cls) -> "_Tables":
        names = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
                 "sample_annotation", "sample_data", "scene", "sensor", "visibility")
        return cls({n: [] for n in names})


def _static_tables(tables: _Tables, cameras: tuple[Camera, ...]) -> None:
    for i, (name, desc) in enumerate(CATEGORIES):
        tables.rows["category"].append({"token": token("category", name), "name": name, "description": desc,
                                        "index": i})
    for name, desc in ATTRIBUTES:
        tables.rows["attribute"].append({"token": token("attribute", name), "name": name, "description": desc})
    for tok, level, desc in VISIBILITY_LEVELS:
        tables.rows["visibility"].append({"description": desc, "token": tok, "level": level})
    for ch in [c.channel for c in cameras] + [LIDAR_CHANNEL]:
        tables.rows["sensor"].append({"token": token("sensor", ch), "channel": ch,
                                      "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"})


def _lidar_to_ego() -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = yaw_matrix(LIDAR_YAW)
    m[:3, 3] = LIDAR_TRANSLATION
    return m


def _ego_to_global(pose: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = yaw_matrix(float(pose[2]))
    m[:3, 3] = (pose[0], pose[1], 0.0)
    return m


@dataclass
class _AgentFrame:
    visible_px: int = 0
    silhouette_px: int = 0
    lidar_pts: int = 0


def _building_boxes(world: World, bounds: tuple[float, float, float, float]) -> BoxSet:
    x0, y0, x1, y1 = bounds
    sel = [b for b in world.buildings if x0 <= b.center[0] <= x1 and y0 <= b.center[1] <= y1]
    if not sel:
        return BoxSet.concat([])
    return BoxSet(np.array([[b.center[0], b.center[1], 0.0] for b in sel]), np.array([b.size for b in sel]),
                  np.array([b.yaw for b in sel]), [building_look(b.style, b.size) for b in sel],
                  np.full(len(sel), -3), np.zeros(len(sel), bool))


def _agent_boxes(agents: list[AgentTrack], looks: list, k: int, ego_xy: np.ndarray, max_dist: float) -> BoxSet:
    xy = np.array([a.states[k, :2] for a in agents]) if agents else np.zeros((0, 2))
    sel = np.nonzero(np.hypot(*(xy - ego_xy).T) < max_dist)[0] if len(xy) else np.zeros(0, int)
    if len(sel) == 0:
        return BoxSet.concat([])
    return BoxSet(np.column_stack([xy[sel], np.zeros(len(sel))]), np.array([agents[i].size for i in sel]),
                  np.array([agents[i].states[k, 2] for i in sel]), [looks[i] for i in sel], sel.astype(int),
                  np.ones(len(sel), bool))


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, separators=(",", ":")) + "\n")


def _depth_png(depth: np.ndarray) -> np.ndarray:
    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0.0)
    mm[mm > 65535] = 0
    return mm.astype(np.uint16)


class OutputExistsError(RuntimeError):
    """The output dataroot already holds tables of this version (and may not be replaced)."""


def _prepare_output(out: Path, version: str, overwrite: bool) -> None:
    """Refuse to write over existing tables unless ``overwrite``; never touch a dataroot that is not synthetic.

    With ``overwrite`` the files listed in the old ``sample_data.json`` (and their depth images) are deleted, so a
    regeneration with other settings leaves no stale files. Other content of ``out`` is kept.
    """
    tables = out / version
    if not (tables / "scene.json").exists():
        return
    if not overwrite:
        raise OutputExistsError(f"{tables} already holds a dataset; pass overwrite (--overwrite) to replace it")
    scenes = json.loads((tables / "scene.json").read_text())
    if not all(str(s.get("description", "")).startswith("SYNTHETIC") for s in scenes):
        raise OutputExistsError(f"{tables} is not a synthetic dataset; refusing to overwrite it")
    for sd in json.loads((tables / "sample_data.json").read_text()):
        path = out / sd["filename"]
        path.unlink(missing_ok=True)
        if sd["filename"].endswith(".jpg"):
            (out / "depth" / path.parent.name / (path.stem + ".png")).unlink(missing_ok=True)
    for f in tables.glob("*.json"):
        f.unlink()


def generate_dataset(opts: GenerateOptions, progress: Callable[[int], None] | None = None) -> GenerationReport:
    """Generate the dataroot described by ``opts``; ``progress(n)`` is called after each written sample."""
    t_start = time.perf_counter()
    report = GenerationReport()
    out = Path(opts.out)
    _prepare_output(out, opts.version, opts.overwrite)
    width, height = opts.image_size
    cameras = camera_rig(width, height)
    tables = _Tables.empty()
    _static_tables(tables, cameras)
    t0 = time.perf_counter()
    world = build_world(opts.seed)
    report.time_world_s = time.perf_counter() - t0
    (out / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    _write_json(out / "maps" / "expansion" / f"{LOCATION}.json", map_expansion(world))
    for loc in OTHER_LOCATIONS:
        _write_json(out / "maps" / "expansion" / f"{loc}.json", stub_expansion(world.size))
    cv2.imwrite(str(out / MAP_MASK_FILENAME), drivable_mask(world), [cv2.IMWRITE_PNG_BILEVEL, 1])
    for ch in [c.channel for c in cameras] + [LIDAR_CHANNEL]:
        (out / "samples" / ch).mkdir(parents=True, exist_ok=True)
    for c in cameras:
        (out / "depth" / c.channel).mkdir(parents=True, exist_ok=True)

    log_tokens = []
    for si in range(opts.n_scenes):
        log_tokens.append(_write_scene(opts, world, si, cameras, tables, report, out, progress))
    tables.rows["map"].append({"category": "semantic_prior", "token": token("map", opts.seed, LOCATION),
                               "filename": MAP_MASK_FILENAME, "log_tokens": log_tokens})
    for name, rows in tables.rows.items():
        _write_json(out / opts.version / f"{name}.json", rows)
    names = [s["name"] for s in tables.rows["scene"]]
    val = [n for i, n in enumerate(names) if n in MINI_VAL_SCENES or (i >= len(SCENE_NAMES) and i % 5 == 1)]
    _write_json(out / opts.version / "splits.json",
                {"synth_train": [n for n in names if n not in val], "synth_val": val})
    report.n_scenes = opts.n_scenes
    report.n_instances = len(tables.rows["instance"])
    report.n_annotations = len(tables.rows["sample_annotation"])
    report.time_total_s = time.perf_counter() - t_start
    return report


def scene_name(index: int) -> str:
    """Scene ``index`` is named from the official mini list, then ``scene-9000 + index``."""
    return SCENE_NAMES[index] if index < len(SCENE_NAMES) else f"scene-{9000 + index:04d}"


def _write_scene(opts: GenerateOptions, world: World, si: int, cameras: tuple[Camera, ...], tables: _Tables,
                 report: GenerationReport, out: Path, progress: Callable[[int], None] | None) -> str:
    seed, n = opts.seed, opts.samples_per_scene
    width, height = opts.image_size
    t0 = time.perf_counter()
    sim = simulate_scene(world, si, n, seed)
    report.time_simulate_s += time.perf_counter() - t0
    ex = sim.ego[:, :2]
    tb = (max(float(ex[:, 0].min()) - TEXTURE_MARGIN, 0.0), max(float(ex[:, 1].min()) - TEXTURE_MARGIN, 0.0),
          min(float(ex[:, 0].max()) + TEXTURE_MARGIN, world.size[0]),
          min(float(ex[:, 1].max()) + TEXTURE_MARGIN, world.size[1]))
    t0 = time.perf_counter()
    renderer = Renderer(cameras, paint_ground(world, tb, seed * 1000 + si), max_distance=RENDER_RANGE)
    report.time_texture_s += time.perf_counter() - t0
    buildings = _building_boxes(world, (tb[0] - 40, tb[1] - 40, tb[2] + 40, tb[3] + 40))
    looks = [agent_look(a.category, a.style, a.has_rider) for a in sim.agents]

    log_name = f"n900-synth-s{seed}-{si:03d}"
    log_tok = token("log", seed, si)
    scene_tok = token("scene", seed, si)
    tables.rows["log"].append({"token": log_tok, "logfile": log_name, "vehicle": "n900",
                               "date_captured": "2018-08-01", "location": LOCATION})
    calib = {}
    for c in cameras:
        calib[c.channel] = token("calibrated_sensor", seed, si, c.channel)
        tables.rows["calibrated_sensor"].append({
            "token": calib[c.channel], "sensor_token": token("sensor", c.channel),
            "translation": round_list(c.translation, 6), "rotation": round_list(quaternion_from_matrix(c.rotation), 8),
            "camera_intrinsic": [round_list(row, 6) for row in c.intrinsic]})
    calib[LIDAR_CHANNEL] = token("calibrated_sensor", seed, si, LIDAR_CHANNEL)
    tables.rows["calibrated_sensor"].append({
        "token": calib[LIDAR_CHANNEL], "sensor_token": token("sensor", LIDAR_CHANNEL),
        "translation": list(LIDAR_TRANSLATION), "rotation": yaw_quaternion(LIDAR_YAW), "camera_intrinsic": []})

    base_ts = BASE_TIMESTAMP_US + si * 3_600_000_000
    sample_toks = [token("sample", seed, si, k) for k in range(n)]
    channels = [c.channel for c in cameras] + [LIDAR_CHANNEL]
    sd_tok = {(ch, k): token("sample_data", seed, si, ch, k) for ch in channels for k in range(n)}
    frames: list[dict[int, _AgentFrame]] = []
    lidar_to_ego = _lidar_to_ego()
    for k in range(n):
        ts = base_ts + int(round(k * SAMPLE_PERIOD_S * 1e6))
        ego = sim.ego[k]
        boxes = BoxSet.concat([_agent_boxes(sim.agents, looks, k, ego[:2], RENDER_RANGE), buildings])
        t0 = time.perf_counter()
        images = renderer.render(ego, boxes)
        report.time_render_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        pts, hit = lidar_sweep(_ego_to_global(ego) @ lidar_to_ego, boxes, opts.lidar_beams, opts.lidar_azimuths)
        report.time_lidar_s += time.perf_counter() - t0
        stats: dict[int, _AgentFrame] = {}
        agent_rows = np.nonzero(boxes.ids >= 0)[0]
        for row in agent_rows:
            stats[int(boxes.ids[row])] = _AgentFrame()
        for img in images:
            for row in agent_rows:
                f = stats[int(boxes.ids[row])]
                f.visible_px += int(img.visible_px[row])
                f.silhouette_px += int(img.silhouette_px[row])
        hit_rows = hit[hit >= 0]
        hit_ids = boxes.ids[hit_rows]
        for aid, cnt in zip(*np.unique(hit_ids[hit_ids >= 0], return_counts=True)):
            stats[int(aid)].lidar_pts = int(cnt)
        frames.append(stats)
        t0 = time.perf_counter()
        for img in images:
            stem = f"{log_name}__{img.channel}__{ts}"
            fname = f"samples/{img.channel}/{stem}.jpg"
            ok, buf = cv2.imencode(".jpg", img.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality,
                                                               cv2.IMWRITE_JPEG_OPTIMIZE, 1])
            assert ok
            (out / fname).write_bytes(buf.tobytes())
            ok, buf = cv2.imencode(".png", _depth_png(img.depth), [cv2.IMWRITE_PNG_COMPRESSION, 6])
            assert ok
            (out / "depth" / img.channel / f"{stem}.png").write_bytes(buf.tobytes())
            _add_sample_data(tables, sd_tok, img.channel, k, n, sample_toks[k], calib, fname, "jpg", width, height,
                             ts, ego)
        lidar_name = f"samples/{LIDAR_CHANNEL}/{log_name}__{LIDAR_CHANNEL}__{ts}.pcd.bin"
        (out / lidar_name).write_bytes(pts.astype(np.float32).tobytes())
        _add_sample_data(tables, sd_tok, LIDAR_CHANNEL, k, n, sample_toks[k], calib, lidar_name, "pcd", 0, 0, ts, ego)
        report.time_encode_s += time.perf_counter() - t0
        tables.rows["sample"].append({"token": sample_toks[k], "timestamp": ts,
                                      "prev": sample_toks[k - 1] if k > 0 else "",
                                      "next": sample_toks[k + 1] if k + 1 < n else "", "scene_token": scene_tok})
        report.n_samples += 1
        if progress is not None:
            progress(1)
    _add_annotations(tables, sim, frames, sample_toks, seed, si, report)
    tables.rows["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n,
                                 "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                                 "name": scene_name(si),
                                 "description": f"SYNTHETIC procedural world (seed {seed}), scene {si}"})
    return log_tok


def _add_sample_data(tables: _Tables, sd_tok: dict, channel: str, k: int, n: int, sample_tok: str, calib: dict,
                     filename: str, fileformat: str, width: int, height: int, ts: int, ego: np.ndarray) -> None:
    tok = sd_tok[(channel, k)]
    tables.rows["ego_pose"].append({"token": tok, "timestamp": ts,
                                    "rotation": yaw_quaternion(float(ego[2])),
                                    "translation": round_list([ego[0], ego[1], 0.0], 4)})
    tables.rows["sample_data"].append({
        "token": tok, "sample_token": sample_tok, "ego_pose_token": tok, "calibrated_sensor_token": calib[channel],
        "timestamp": ts, "fileformat": fileformat, "is_key_frame": True, "height": height, "width": width,
        "filename": filename, "prev": sd_tok[(channel, k - 1)] if k > 0 else "",
        "next": sd_tok[(channel, k + 1)] if k + 1 < n else ""})


def _add_annotations(tables: _Tables, sim: SceneSim, frames: list[dict[int, "_AgentFrame"]], sample_toks: list[str],
                     seed: int, si: int, report: GenerationReport) -> None:
    """Instances = contiguous runs of keyframes where an agent is within ANNOTATION_RANGE of the ego and was seen
    (MIN_SEEN_PIXELS camera pixels or a LiDAR point) at most SEEN_HYSTERESIS keyframes away, so short occlusions
    are bridged (as annotators interpolate tracks) while agents hidden for long stretches are not annotated. An
    agent that reappears after a gap gets a new instance."""
    cat_tok = {name: token("category", name) for name, _ in CATEGORIES}
    attr_tok = {name: token("attribute", name) for name, _ in ATTRIBUTES}
    n = len(sample_toks)
    per_sample: list[list[dict]] = [[] for _ in range(n)]
    for aid, agent in enumerate(sim.agents):
        d = np.hypot(*(agent.states[:, :2] - sim.ego[:, :2]).T)
        seen = np.array([aid in fr and (fr[aid].visible_px >= MIN_SEEN_PIXELS or fr[aid].lidar_pts > 0)
                         for fr in frames])
        h = SEEN_HYSTERESIS
        near_seen = np.array([seen[max(0, q - h):q + h + 1].any() for q in range(n)])
        inside = (d <= ANNOTATION_RANGE) & near_seen
        k = 0
        run = 0
        while k < n:
            if not inside[k]:
                k += 1
                continue
            k1 = k
            while k1 < n and inside[k1]:
                k1 += 1
            ks = list(range(k, k1))
            if seen[k:k1].any():
                inst = token("instance", seed, si, agent.key, run)
                ann = [token("sample_annotation", seed, si, agent.key, q) for q in ks]
                tables.rows["instance"].append({"token": inst, "category_token": cat_tok[agent.category],
                                                "nbr_annotations": len(ks), "first_annotation_token": ann[0],
                                                "last_annotation_token": ann[-1]})
                for i, q in enumerate(ks):
                    f = frames[q].get(aid, _AgentFrame())
                    x, y, yaw, _ = agent.states[q]
                    attr = attribute_name(agent, q)
                    per_sample[q].append({
                        "token": ann[i], "sample_token": sample_toks[q], "instance_token": inst,
                        "visibility_token": visibility_token(f.visible_px, f.silhouette_px),
                        "attribute_tokens": [attr_tok[attr]] if attr else [],
                        "translation": round_list([x, y, agent.size[2] / 2], 4), "size": round_list(agent.size, 4),
                        "rotation": yaw_quaternion(float(yaw)), "prev": ann[i - 1] if i > 0 else "",
                        "next": ann[i + 1] if i + 1 < len(ks) else "", "num_lidar_pts": f.lidar_pts,
                        "num_radar_pts": 0})
                    counts = report.annotations_per_class
                    counts[agent.category] = counts.get(agent.category, 0) + 1
                run += 1
            k = k1
    for rows in per_sample:
        tables.rows["sample_annotation"] += rows
