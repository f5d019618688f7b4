"""Map expansion v1.3 JSON (real schema) and the drivable-area semantic-prior mask of a synthetic world.

Global (map) frame, metres. Map lines come densified from the world (``NODE_SPACING``) (the devkit's patch queries
test line nodes only).
"""
from __future__ import annotations

import hashlib
import json
import math
import re

import cv2
import numpy as np

from beverse.synth.schema import MAP_LIST_LAYERS, round_list, token
from beverse.synth.world import LANE_WIDTH, World


__all__ = ["map_expansion", "stub_expansion", "drivable_mask", "tile_expansion"]

# ----------------------------------------------------------------------------------------------------------------
# map expansion


class _MapBuilder:
    def __init__(self, seed: int):
        self.seed = seed
        self.layers: dict[str, list] = {name: [] for name in MAP_LIST_LAYERS}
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
        mb.arcline[t] = [{"start_pose": round_list([*ln.start, ln.heading], 4),
                          "end_pose": round_list([*ln.end, ln.heading], 4),
                          "shape": "LSL", "radius": 999.0, "segment_length": [0.0, round(ln.length, 4), 0.0]}]
    incoming: dict[int, list[str]] = {ln.index: [] for ln in world.lanes}
    for c in world.connectors:
        t = con_tok[c.index]
        mb.layers["lane_connector"].append({"token": t, "polygon_token": mb.polygon(c.polygon, c.key)})
        arc = dict(c.arcline)
        arc["start_pose"] = round_list(arc["start_pose"], 4)
        arc["end_pose"] = round_list(arc["end_pose"], 4)
        arc["radius"] = round(float(arc["radius"]), 4)
        arc["segment_length"] = round_list(arc["segment_length"], 4)
        mb.arcline[t] = [arc]
        mb.connectivity[t] = {"incoming": [lane_tok[c.from_lane]], "outgoing": [lane_tok[c.to_lane]]}
        incoming[c.to_lane].append(t)
    for ln in world.lanes:
        mb.connectivity[lane_tok[ln.index]] = {"incoming": incoming[ln.index],
                                               "outgoing": [con_tok[c] for c in world.lane_out[ln.index]]}
    out: dict = {"version": "1.3", "canvas_edge": round_list(world.size, 2)}
    out.update(mb.layers)
    out["arcline_path_3"] = mb.arcline
    out["connectivity"] = mb.connectivity
    return out


def stub_expansion(size: tuple[float, float]) -> dict:
    out: dict = {"version": "1.3", "canvas_edge": [float(size[0]), float(size[1])]}
    out.update({name: [] for name in MAP_LIST_LAYERS})
    out["arcline_path_3"] = {}
    out["connectivity"] = {}
    return out


def drivable_mask(world: World, res: float = 0.1) -> np.ndarray:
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


_JSON_STRING = re.compile(r'"([^"\\]*)"')


def tile_expansion(data: dict, nx: int, ny: int) -> dict:
    """An ``nx`` x ``ny`` tiling of a map expansion (for real-size map benchmarks and tests).

    Tile (i, j) is the map shifted by (i, j) x ``canvas_edge`` metres, every record token (and every reference to
    one) replaced by ``md5("<i>,<j>:<token>")``, so references stay consistent within a tile; the canvas grows.
    """
    if nx < 1 or ny < 1:
        raise ValueError("need nx, ny >= 1")
    w, h = (float(v) for v in data["canvas_edge"])
    body = {k: v for k, v in data.items() if k not in ("version", "canvas_edge")}
    tokens = {r["token"] for v in body.values() if isinstance(v, list) for r in v if isinstance(r, dict) and "token" in r}
    text = json.dumps(body)
    out: dict = {"version": data["version"], "canvas_edge": [w * nx, h * ny]}
    for i in range(nx):
        for j in range(ny):
            tag = f"{i},{j}:"
            tile = json.loads(_JSON_STRING.sub(
                lambda mt: ('"' + hashlib.md5((tag + mt.group(1)).encode()).hexdigest() + '"'
                            if mt.group(1) in tokens else mt.group(0)), text))
            for n in tile["node"]:
                n["x"], n["y"] = n["x"] + i * w, n["y"] + j * h
            for arcs in tile["arcline_path_3"].values():
                for arc in arcs:
                    for key in ("start_pose", "end_pose"):
                        arc[key] = [arc[key][0] + i * w, arc[key][1] + j * h, *arc[key][2:]]
            for key, value in tile.items():
                if isinstance(value, list):
                    out.setdefault(key, []).extend(value)
                else:
                    out.setdefault(key, {}).update(value)
    return out

