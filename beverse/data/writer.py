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

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from beverse.data.render import (
    LIDAR_TRANSLATION, LIDAR_YAW, BoxSet, Camera, Renderer, agent_look, building_look, camera_rig, lidar_sweep,
    paint_ground, quaternion_from_matrix, yaw_matrix,
)
from beverse.data.world import (
    LANE_WIDTH, SAMPLE_PERIOD_S, AgentTrack, SceneSim, World, attribute_name, build_world, simulate_scene,
)

__all__ = [
    "LOCATION", "OTHER_LOCATIONS", "MAP_MASK_FILENAME", "SCENE_NAMES", "MINI_VAL_SCENES", "CATEGORIES",
    "ATTRIBUTES", "VISIBILITY_LEVELS", "LIDAR_CHANNEL", "GenerateOptions", "GenerationReport", "OutputExistsError",
    "token", "map_expansion", "generate_dataset", "visibility_token", "scene_name",
]

LOCATION = "boston-seaport"
"""The synthetic world borrows this real map name (the devkit's NuScenesMap accepts only the 4 real ones)."""
OTHER_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
MAP_MASK_FILENAME = "maps/36092f0b03a857c6a3403e25b4b7aab3.png"
"""The real semantic-prior file name of boston-seaport (the devkit's BitMap looks for it)."""
SCENE_NAMES = ("scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-0916",
               "scene-1077", "scene-1094", "scene-1100")
"""The official v1.0-mini scene names, in the order scenes are named (so 4 scenes give 3 mini_train + 1 mini_val)."""
MINI_VAL_SCENES = ("scene-0103", "scene-0916")
LIDAR_CHANNEL = "LIDAR_TOP"
ANNOTATION_RANGE = 65.0
"""Agents are annotated within this distance (m, horizontal) of the ego, if seen by a camera or the LiDAR."""
MIN_SEEN_PIXELS = 8
"""An agent counts as seen by the cameras at a keyframe with at least this many visible pixels (all cameras)."""
SEEN_HYSTERESIS = 2
"""Keyframes (0.5 s each) an annotated agent may stay unseen (see :func:`_add_annotations`)."""
RENDER_RANGE = 140.0
TEXTURE_MARGIN = 150.0
BASE_TIMESTAMP_US = 1_533_151_600_000_000

CATEGORIES: tuple[tuple[str, str], ...] = (
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.personal_mobility", "Personal mobility devices."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("animal", "All animals."),
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
)
"""The 23 nuScenes categories (name, description); descriptions are short paraphrases."""

ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

VISIBILITY_LEVELS: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

_MAP_LIST_LAYERS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                    "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                    "lane_connector")


def token(*parts: object) -> str:
    """Deterministic 32-hex token from a descriptive key."""
    return hashlib.md5(":".join(str(p) for p in parts).encode()).hexdigest()


def visibility_token(visible_px: int, silhouette_px: int) -> str:
    """nuScenes visibility bin ('1'..'4') of the fraction of the silhouette that is visible (all cameras)."""
    if silhouette_px <= 0:
        return "1"
    frac = visible_px / silhouette_px
    return "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"


def _round(values: np.ndarray | list[float], nd: int) -> list[float]:
    return [round(float(v), nd) + 0.0 for v in values]


def _yaw_quaternion(yaw: float) -> list[float]:
    return _round([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], 8)


# ----------------------------------------------------------------------------------------------------------------
# map expansion


class _MapBuilder:
    def __init__(self, seed: int):
        self.seed = seed
        self.layers: dict[str, list] = {name: [] for name in _MAP_LIST_LAYERS}
        self.arcline: dict[str, list] = {}
        self.connectivity: dict[str, dict] = {}

    def tok(self, *key: object) -> str:
        return token("map", self.seed, *key)

    def nodes(self, pts: np.ndarray, key: str) -> list[str]:
        out = []
        for k, (x, y) in enumerate(np.asarray(pts, float)):
            t = self.tok("node", key, k)
            self.layers["node"].append({"token": t, "x": round(float(x), 4), "y": round(float(y), 4)})
            out.append(t)
        return out

    def polygon(self, ring: np.ndarray, key: str, holes: tuple[np.ndarray, ...] = ()) -> str:
        t = self.tok("polygon", key)
        self.layers["polygon"].append({
            "token": t, "exterior_node_tokens": self.nodes(ring, f"{key}:ext"),
            "holes": [{"node_tokens": self.nodes(h, f"{key}:hole{i}")} for i, h in enumerate(holes)]})
        return t

    def line(self, pts: np.ndarray, key: str) -> tuple[str, list[str]]:
        t = self.tok("line", key)
        nodes = self.nodes(pts, f"{key}:line")
        self.layers["line"].append({"token": t, "node_tokens": nodes})
        return t, nodes


def map_expansion(world: World) -> dict:
    """The map-expansion v1.3 JSON of a world (all layer keys; stop lines, traffic lights, road blocks and car parks
    are empty)."""
    mb = _MapBuilder(world.seed)
    da_tok = mb.tok("drivable_area", 0)
    mb.layers["drivable_area"].append({"token": da_tok, "polygon_tokens": [
        mb.polygon(world.network_rect, "drivable", tuple(b[::-1] for b in world.blocks))]})
    seg_tok: dict[tuple[str, int], str] = {}
    for it in world.intersections:
        t = mb.tok("road_segment", "intersection", it.index)
        seg_tok[("i", it.index)] = t
        mb.layers["road_segment"].append({"token": t, "polygon_token": mb.polygon(it.polygon, f"inter{it.index}"),
                                          "is_intersection": True, "drivable_area_token": da_tok})
    for st in world.stretches:
        t = mb.tok("road_segment", "stretch", st.index)
        seg_tok[("s", st.index)] = t
        mb.layers["road_segment"].append({"token": t, "polygon_token": mb.polygon(st.polygon, f"stretch{st.index}"),
                                          "is_intersection": False, "drivable_area_token": da_tok})
    for cr in world.crossings:
        mb.layers["ped_crossing"].append({"token": mb.tok("ped_crossing", cr.index),
                                          "polygon_token": mb.polygon(cr.polygon, f"crossing{cr.index}"),
                                          "road_segment_token": seg_tok[("s", cr.stretch)]})
    for wk in world.walkways:
        mb.layers["walkway"].append({"token": mb.tok("walkway", wk.index),
                                     "polygon_token": mb.polygon(wk.exterior, f"walkway{wk.index}", wk.holes)})
    divider_nodes: dict[tuple[int, float], tuple[list[str], str]] = {}
    for dv in world.road_dividers:
        line_tok, nodes = mb.line(dv.points, f"road_divider{dv.index}")
        mb.layers["road_divider"].append({"token": mb.tok("road_divider", dv.index), "line_token": line_tok,
                                          "road_segment_token": seg_tok[("s", dv.stretch)]})
        divider_nodes[(dv.stretch, 0.0)] = (nodes, "DOUBLE_SOLID_YELLOW")
    for dv in world.lane_dividers:
        line_tok, nodes = mb.line(dv.points, f"lane_divider{dv.index}")
        mb.layers["lane_divider"].append({
            "token": mb.tok("lane_divider", dv.index), "line_token": line_tok,
            "lane_divider_segments": [{"node_token": n, "segment_type": "SINGLE_DASHED_WHITE"} for n in nodes]})
        divider_nodes[(dv.stretch, round(dv.lateral, 3))] = (nodes, "SINGLE_DASHED_WHITE")
    lane_tok = {ln.index: mb.tok("lane", ln.key) for ln in world.lanes}
    con_tok = {c.index: mb.tok("lane_connector", c.key) for c in world.connectors}
    for ln in world.lanes:
        across = np.array([math.sin(ln.heading), -math.cos(ln.heading)]) * LANE_WIDTH / 2
        from_line, _ = mb.line(np.stack([ln.start - across, ln.start + across]), f"{ln.key}:from")
        to_line, _ = mb.line(np.stack([ln.end - across, ln.end + across]), f"{ln.key}:to")

        def segments(lateral: float) -> list[dict]:
            found = divider_nodes.get((ln.stretch, round(lateral, 3)))
            return [] if found is None else [{"node_token": n, "segment_type": found[1]} for n in found[0]]

        left_lat = ln.lateral - ln.lateral_sign * LANE_WIDTH / 2
        right_lat = ln.lateral + ln.lateral_sign * LANE_WIDTH / 2
        t = lane_tok[ln.index]
        mb.layers["lane"].append({"token": t, "polygon_token": mb.polygon(ln.polygon, ln.key), "lane_type": "CAR",
                                  "from_edge_line_token": from_line, "to_edge_line_token": to_line,
                                  "left_lane_divider_segments": segments(left_lat),
                                  "right_lane_divider_segments": segments(right_lat)})
        mb.arcline[t] = [{"start_pose": _round([*ln.start, ln.heading], 4),
                          "end_pose": _round([*ln.end, ln.heading], 4),
                          "shape": "LSL", "radius": 999.0, "segment_length": [0.0, round(ln.length, 4), 0.0]}]
    incoming: dict[int, list[str]] = {ln.index: [] for ln in world.lanes}
    for c in world.connectors:
        t = con_tok[c.index]
        mb.layers["lane_connector"].append({"token": t, "polygon_token": mb.polygon(c.polygon, c.key)})
        arc = dict(c.arcline)
        arc["start_pose"] = _round(arc["start_pose"], 4)
        arc["end_pose"] = _round(arc["end_pose"], 4)
        arc["radius"] = round(float(arc["radius"]), 4)
        arc["segment_length"] = _round(arc["segment_length"], 4)
        mb.arcline[t] = [arc]
        mb.connectivity[t] = {"incoming": [lane_tok[c.from_lane]], "outgoing": [lane_tok[c.to_lane]]}
        incoming[c.to_lane].append(t)
    for ln in world.lanes:
        mb.connectivity[lane_tok[ln.index]] = {"incoming": incoming[ln.index],
                                               "outgoing": [con_tok[c] for c in world.lane_out[ln.index]]}
    out: dict = {"version": "1.3", "canvas_edge": _round(world.size, 2)}
    out.update(mb.layers)
    out["arcline_path_3"] = mb.arcline
    out["connectivity"] = mb.connectivity
    return out


def _stub_expansion(size: tuple[float, float]) -> dict:
    out: dict = {"version": "1.3", "canvas_edge": [float(size[0]), float(size[1])]}
    out.update({name: [] for name in _MAP_LIST_LAYERS})
    out["arcline_path_3"] = {}
    out["connectivity"] = {}
    return out


def _drivable_mask(world: World, res: float = 0.1) -> np.ndarray:
    """uint8 drivable-area mask (255 inside), ``res`` m/px, row 0 at the top (max y), as the devkit's MapMask."""
    w, h = int(math.ceil(world.size[0] / res)), int(math.ceil(world.size[1] / res))
    mask = np.zeros((h, w), np.uint8)

    def px(ring: np.ndarray) -> np.ndarray:
        return np.round(np.stack([ring[:, 0] / res, (world.size[1] - ring[:, 1]) / res], -1)).astype(np.int32)

    cv2.fillPoly(mask, [px(world.network_rect)], 255)
    cv2.fillPoly(mask, [px(b) for b in world.blocks], 0)
    return mask


# ----------------------------------------------------------------------------------------------------------------
# dataset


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
        _write_json(out / "maps" / "expansion" / f"{loc}.json", _stub_expansion(world.size))
    cv2.imwrite(str(out / MAP_MASK_FILENAME), _drivable_mask(world), [cv2.IMWRITE_PNG_BILEVEL, 1])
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
            "translation": _round(c.translation, 6), "rotation": _round(quaternion_from_matrix(c.rotation), 8),
            "camera_intrinsic": [_round(row, 6) for row in c.intrinsic]})
    calib[LIDAR_CHANNEL] = token("calibrated_sensor", seed, si, LIDAR_CHANNEL)
    tables.rows["calibrated_sensor"].append({
        "token": calib[LIDAR_CHANNEL], "sensor_token": token("sensor", LIDAR_CHANNEL),
        "translation": list(LIDAR_TRANSLATION), "rotation": _yaw_quaternion(LIDAR_YAW), "camera_intrinsic": []})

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
                                    "rotation": _yaw_quaternion(float(ego[2])),
                                    "translation": _round([ego[0], ego[1], 0.0], 4)})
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
                        "translation": _round([x, y, agent.size[2] / 2], 4), "size": _round(agent.size, 4),
                        "rotation": _yaw_quaternion(float(yaw)), "prev": ann[i - 1] if i > 0 else "",
                        "next": ann[i + 1] if i + 1 < len(ks) else "", "num_lidar_pts": f.lidar_pts,
                        "num_radar_pts": 0})
                    counts = report.annotations_per_class
                    counts[agent.category] = counts.get(agent.category, 0) + 1
                run += 1
            k = k1
    for rows in per_sample:
        tables.rows["sample_annotation"] += rows
