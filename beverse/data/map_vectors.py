"""nuScenes map-expansion reader and the map-vector extraction of BEVerse (docs/PAPER_TO_CODE.md §7.5), on Shapely >= 2.

Reader: ``<dataroot>/maps/expansion/<location>.json`` (map expansion v1.3): nodes, lines, polygons and the layers
this module needs (``road_divider``, ``lane_divider``, ``ped_crossing``, ``road_segment``, ``lane``). Locations are
loaded lazily, one file per location actually used.

Extraction, for one ego pose (everything returned in the ego-aligned local frame, metres: x forward, y left):

* patch centred at the ego (x, y) in global coordinates, ``patch_size`` = (extent along y, extent along x)
  (102.4 m x 102.4 m in BEVerse: the *detection* grid extent [docs/QUIRKS.md #16]), rotated by the ego yaw in degrees;
* **divider** (label 0): ``road_divider`` + ``lane_divider`` lines clipped to the rotated patch, rotated by -yaw
  about the ego and shifted to the ego origin;
* **ped crossing** (label 1): the two longest edges (squared length) of each ``ped_crossing`` exterior ring,
  each clipped and transformed the same way;
* **boundary** (label 2): ``road_segment`` and ``lane`` polygons (clipped, local frame), unioned; exterior rings
  oriented clockwise and interior rings counter-clockwise, each clipped to the local box shrunk by 0.2 m,
  multi-lines line-merged;
* every LineString (parts of multi-lines separately) is resampled at 1 m arc length, distances 0, 1, 2, ... <
  length: the end point is dropped [docs/QUIRKS.md #16]; z = 0 is appended.

Real-size maps: the geometries of a layer are built once per location (:meth:`MapExpansion.layer_geometries`) with
a Shapely ``STRtree`` over them; a sample clips only the records whose bounding box meets its patch, taken in record
order, so the vectors are identical to clipping every record (``spatial_index=False``) and a sample costs about the
same on any map size.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely import STRtree, affinity, ops
from shapely.geometry import (GeometryCollection, LinearRing, LineString, MultiLineString, MultiPolygon, Polygon,
                              box)
from shapely.geometry.base import BaseGeometry

from beverse.data.nuscenes import DataError, load_json

__all__ = [
    "MAP_LABELS",
    "REQUIRED_MAP_KEYS",
    "MapVector",
    "MapExpansion",
    "MapStore",
    "patch_polygon",
    "sample_line",
    "line_parts",
    "extract_map_vectors",
]

MAP_LABELS: dict[str, int] = {"divider": 0, "ped_crossing": 1, "boundary": 2}
"""Vector labels (the rasterized class index is label + 1)."""

DIVIDER_LAYERS: tuple[str, ...] = ("road_divider", "lane_divider")
BOUNDARY_LAYERS: tuple[str, ...] = ("road_segment", "lane")
BOUNDARY_MARGIN = 0.2  # m, the local box of the contours is the patch shrunk by this much
SAMPLE_STEP = 1.0  # m, arc-length resampling step
MIN_MAP_VERSION = "1.3"

REQUIRED_MAP_KEYS: tuple[str, ...] = (
    "version", "canvas_edge", "polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
    "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
    "lane_connector", "arcline_path_3", "connectivity",
)
"""Keys the devkit's ``NuScenesMap`` requires in an expansion file."""


@dataclass(frozen=True)
class MapVector:
    """One map element as a polyline: ``points`` [n, 3] (x, y, z=0) metres in the (augmented) ego frame."""

    points: np.ndarray
    label: int


class MapExpansion:
    """One location's map expansion JSON, with the devkit's line/polygon extraction."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        data = load_json(self.path)
        if not isinstance(data, dict):
            raise DataError(f"corrupt map file {self.path}: expected a JSON object")
        missing = [k for k in REQUIRED_MAP_KEYS if k not in data]
        if missing:
            raise DataError(f"corrupt map file {self.path}: missing key(s) {', '.join(missing)}")
        if not isinstance(data["version"], str) or data["version"] < MIN_MAP_VERSION:
            raise DataError(f"outdated map file {self.path}: version {data['version']!r} < {MIN_MAP_VERSION}")
        try:
            self.nodes: dict[str, tuple[float, float]] = {n["token"]: (float(n["x"]), float(n["y"]))
                                                          for n in data["node"]}
            self.lines: dict[str, dict[str, Any]] = {r["token"]: r for r in data["line"]}
            self.polygons: dict[str, dict[str, Any]] = {r["token"]: r for r in data["polygon"]}
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"corrupt map file {self.path}: bad node/line/polygon record ({exc})") from exc
        self.layers: dict[str, list[dict[str, Any]]] = {k: data[k] for k in REQUIRED_MAP_KEYS
                                                        if isinstance(data[k], list)}
        self._geoms: dict[tuple[str, str], LayerGeometries] = {}
        self._geoms_lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_geoms"], state["_geoms_lock"] = {}, None  # rebuilt where needed (a lock does not pickle)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._geoms_lock = threading.Lock()

    def _coords(self, tokens: list[str]) -> list[tuple[float, float]]:
        try:
            return [self.nodes[t] for t in tokens]
        except KeyError as exc:
            raise DataError(f"corrupt map file {self.path}: unknown node token {exc}") from None

    def extract_line(self, line_token: str) -> LineString:
        """Devkit ``extract_line``: the line through its nodes (global frame)."""
        try:
            rec = self.lines[line_token]
        except KeyError:
            raise DataError(f"corrupt map file {self.path}: unknown line token {line_token!r}") from None
        coords = self._coords(rec["node_tokens"])
        return LineString(coords) if len(coords) >= 2 else LineString()

    def extract_polygon(self, polygon_token: str) -> Polygon:
        """Devkit ``extract_polygon``: exterior ring with holes (global frame)."""
        try:
            rec = self.polygons[polygon_token]
        except KeyError:
            raise DataError(f"corrupt map file {self.path}: unknown polygon token {polygon_token!r}") from None
        exterior = self._coords(rec["exterior_node_tokens"])
        holes = [self._coords(h["node_tokens"]) for h in rec.get("holes", [])]
        if len(exterior) < 3:
            return Polygon()
        return Polygon(exterior, [h for h in holes if len(h) >= 3])

    def layer(self, name: str) -> list[dict[str, Any]]:
        return self.layers.get(name, [])

    def layer_geometries(self, kind: str, layer: str) -> "LayerGeometries":
        """The layer's geometries, built once (``kind``: ``line``, ``polygon`` or ``ped_edges``)."""
        key = (kind, layer)
        if key not in self._geoms:
            with self._geoms_lock:
                if key not in self._geoms:
                    self._geoms[key] = LayerGeometries.build(self, kind, layer)
        return self._geoms[key]


@dataclass(frozen=True)
class LayerGeometries:
    """The usable geometries of one map layer in record order (global frame), with an STRtree over them.

    ``line``: each record's line (empty ones dropped); ``polygon``: each record's polygon (empty or invalid ones
    dropped); ``ped_edges``: the two longest edges (squared length, stable order) of each ped-crossing exterior.
    """

    geoms: tuple[BaseGeometry, ...]
    tree: STRtree

    @classmethod
    def build(cls, m: "MapExpansion", kind: str, layer: str) -> "LayerGeometries":
        geoms: list[BaseGeometry] = []
        for rec in m.layer(layer):
            if kind == "line":
                line = m.extract_line(rec["line_token"])
                if not line.is_empty:
                    geoms.append(line)
            elif kind == "polygon":
                poly = m.extract_polygon(rec["polygon_token"])
                if not (poly.is_empty or not poly.is_valid):
                    geoms.append(poly)
            elif kind == "ped_edges":
                poly = m.extract_polygon(rec["polygon_token"])
                if poly.is_empty:
                    continue
                xy = np.asarray(poly.exterior.coords)[:, :2]  # closed ring: last == first
                sq = np.square(xy[1:] - xy[:-1]).sum(1)
                geoms.extend(LineString(xy[i:i + 2]) for i in np.argsort(sq, kind="stable")[-2:])
            else:
                raise ValueError(f"unknown geometry kind {kind!r}")
        return cls(tuple(geoms), STRtree(geoms))

    def candidates(self, patch: Polygon, spatial_index: bool = True) -> list[BaseGeometry]:
        """Geometries whose bounding box meets ``patch`` (all of them without the index), in record order."""
        if not spatial_index:
            return list(self.geoms)
        return [self.geoms[i] for i in sorted(self.tree.query(patch).tolist())]


class MapStore:
    """Lazily loaded map expansions of a dataroot (``maps/expansion/<location>.json``)."""

    def __init__(self, dataroot: str | Path) -> None:
        self.dataroot = Path(dataroot)
        self._maps: dict[str, MapExpansion] = {}

    def path_of(self, location: str) -> Path:
        return self.dataroot / "maps" / "expansion" / f"{location}.json"

    def get(self, location: str) -> MapExpansion:
        if location not in self._maps:
            self._maps[location] = MapExpansion(self.path_of(location))
        return self._maps[location]


# ----------------------------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------------------------

def patch_polygon(patch_box: tuple[float, float, float, float], patch_angle: float) -> Polygon:
    """Devkit ``get_patch_coord``: rectangle of ``patch_box`` = (x, y, height along y, width along x), rotated by
    ``patch_angle`` degrees about its centre (global frame)."""
    x, y, h, w = patch_box
    return affinity.rotate(box(x - w / 2.0, y - h / 2.0, x + w / 2.0, y + h / 2.0), patch_angle,
                           origin=(x, y), use_radians=False)


def _to_local(geom: BaseGeometry, patch_box: tuple[float, float, float, float], patch_angle: float) -> BaseGeometry:
    x, y = patch_box[0], patch_box[1]
    geom = affinity.rotate(geom, -patch_angle, origin=(x, y), use_radians=False)
    return affinity.affine_transform(geom, [1.0, 0.0, 0.0, 1.0, -x, -y])


def line_parts(geom: BaseGeometry) -> list[LineString]:
    """The non-empty LineStrings of a (multi-)line or collection (points of a clipped line are dropped)."""
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):  # LinearRing included
        return [LineString(geom.coords)]
    if isinstance(geom, (MultiLineString, GeometryCollection)):
        return [p for g in geom.geoms for p in line_parts(g)]
    return []


def _polygon_parts(geom: BaseGeometry) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, (MultiPolygon, GeometryCollection)):
        return [p for g in geom.geoms for p in _polygon_parts(g)]
    return []


def sample_line(line: LineString, step: float = SAMPLE_STEP) -> np.ndarray:
    """Points [n, 2] at arc lengths 0, step, 2 step, ... < length (the end point is dropped [docs/QUIRKS.md #16])."""
    distances = np.arange(0.0, line.length, step)
    if distances.size == 0:
        return np.zeros((0, 2))
    pts = shapely.line_interpolate_point(line, distances)
    return shapely.get_coordinates(pts)[:, :2].astype(np.float64)


# ----------------------------------------------------------------------------------------------------------------
# Layers (devkit explorer semantics)
# ----------------------------------------------------------------------------------------------------------------

def _layer_lines(m: MapExpansion, layer: str, patch_box, patch_angle: float,
                 spatial_index: bool = True) -> list[BaseGeometry]:
    patch = patch_polygon(patch_box, patch_angle)
    out: list[BaseGeometry] = []
    for line in m.layer_geometries("line", layer).candidates(patch, spatial_index):
        clipped = line.intersection(patch)
        if not clipped.is_empty:
            out.append(_to_local(clipped, patch_box, patch_angle))
    return out


def _layer_polygons(m: MapExpansion, layer: str, patch_box, patch_angle: float,
                    spatial_index: bool = True) -> list[Polygon]:
    patch = patch_polygon(patch_box, patch_angle)
    out: list[Polygon] = []
    for poly in m.layer_geometries("polygon", layer).candidates(patch, spatial_index):
        clipped = poly.intersection(patch)
        if not clipped.is_empty:
            out.extend(_polygon_parts(_to_local(clipped, patch_box, patch_angle)))
    return out


def _ped_crossing_edges(m: MapExpansion, patch_box, patch_angle: float,
                        spatial_index: bool = True) -> list[BaseGeometry]:
    patch = patch_polygon(patch_box, patch_angle)
    out: list[BaseGeometry] = []
    for edge in m.layer_geometries("ped_edges", "ped_crossing").candidates(patch, spatial_index):
        clipped = edge.intersection(patch)
        if not clipped.is_empty:
            out.append(_to_local(clipped, patch_box, patch_angle))
    return out


def _boundary_contours(roads: list[Polygon], lanes: list[Polygon],
                       patch_size: tuple[float, float]) -> list[BaseGeometry]:
    union = ops.unary_union([ops.unary_union(roads), ops.unary_union(lanes)])
    polys = _polygon_parts(union)
    max_x, max_y = patch_size[1] / 2.0, patch_size[0] / 2.0
    local = box(-max_x + BOUNDARY_MARGIN, -max_y + BOUNDARY_MARGIN, max_x - BOUNDARY_MARGIN, max_y - BOUNDARY_MARGIN)
    out: list[BaseGeometry] = []
    # all exteriors first, then all interiors (BEVerse order)
    rings: list[tuple[LinearRing, bool]] = [(p.exterior, True) for p in polys]
    rings += [(r, False) for p in polys for r in p.interiors]
    for ring, is_exterior in rings:
        # exterior rings clockwise, interior rings counter-clockwise (Shapely 2: build a reversed ring)
        if ring.is_ccw == is_exterior:
            ring = LinearRing(list(ring.coords)[::-1])
        lines = ring.intersection(local)
        if isinstance(lines, MultiLineString):
            lines = ops.linemerge(lines)
        out.append(lines)
    return out


def extract_map_vectors(m: MapExpansion, ego_translation: np.ndarray, ego_yaw: float,
                        patch_size: tuple[float, float] = (102.4, 102.4),
                        spatial_index: bool = True) -> list[MapVector]:
    """Map vectors around an ego pose (docs/PAPER_TO_CODE.md §7.5), in the ego-aligned local frame.

    Args:
        m: the location's map.
        ego_translation: ego position [>= 2] in the global (map) frame, metres.
        ego_yaw: ego heading in radians (devkit ``quaternion_yaw`` of the ego pose).
        patch_size: (extent along y, extent along x) of the query patch, metres.
        spatial_index: clip only the records the layer's STRtree finds near the patch (same vectors; False clips
            every record, the reference the tests compare with).

    Returns the vectors in BEVerse's order: dividers (road then lane), ped-crossing edges, boundaries; each with
    ``points`` [n, 3] (n may be 0 or 1 for short pieces; the rasterizer drops those).
    """
    patch_box = (float(ego_translation[0]), float(ego_translation[1]), float(patch_size[0]), float(patch_size[1]))
    angle = math.degrees(ego_yaw)
    groups: list[tuple[int, list[BaseGeometry]]] = []
    for layer in DIVIDER_LAYERS:
        groups.append((MAP_LABELS["divider"], _layer_lines(m, layer, patch_box, angle, spatial_index)))
    groups.append((MAP_LABELS["ped_crossing"], _ped_crossing_edges(m, patch_box, angle, spatial_index)))
    roads = _layer_polygons(m, BOUNDARY_LAYERS[0], patch_box, angle, spatial_index)
    lanes = _layer_polygons(m, BOUNDARY_LAYERS[1], patch_box, angle, spatial_index)
    groups.append((MAP_LABELS["boundary"], _boundary_contours(roads, lanes, patch_size)))
    vectors: list[MapVector] = []
    for label, geoms in groups:
        for g in geoms:
            for part in line_parts(g):
                pts = sample_line(part)
                vectors.append(MapVector(np.concatenate([pts, np.zeros((len(pts), 1))], 1), label))
    return vectors
