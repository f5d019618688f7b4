"""Procedural synthetic driving world, static part: road network, map elements, buildings, pedestrian graph.

Frames and units
* Global frame = map frame of the location: x east, y north, z up, metres, origin at the map's south-west corner
  (all coordinates are positive, as in the nuScenes map expansion). The ground is the plane z = 0.
* Headings / yaws are radians, counter-clockwise from +x. An agent's length axis points along its heading.
* Time: the scene starts at t = 0 s; keyframes are 0.5 s apart (2 Hz).

The world is a closed Manhattan grid of two-way roads (right-hand traffic). A road has 1 or 2 lanes per direction
(3.5 m), a parking strip (3 m) along each curb and a 4 m sidewalk behind the curb. Grid crossings are
intersections (T-junctions and corners on the outer ring); every arm has a zebra crossing just outside the
intersection. Lane dividers (dashed white) and road dividers (double yellow) stop before the crossings. Blocks hold
buildings. :func:`build_world` makes this static part from a seed; :func:`simulate_scene` puts agents of all 10
detection classes and the ego vehicle into it (:mod:`beverse.synth.agents`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from beverse.synth.geometry import Polyline, axis_rect, densify, oriented_rect, right_normal, unit, wrap_angle

__all__ = [
    "LANE_WIDTH", "PARKING_WIDTH", "SIDEWALK_WIDTH", "CROSSING_GAP", "CROSSING_WIDTH", "DASH_LENGTH", "DASH_GAP",
    "NODE_SPACING", "RIGHT_TURN", "STRAIGHT", "LEFT_TURN",
    "Road", "Intersection", "Stretch", "Lane", "Connector", "Crossing", "Divider", "Walkway",
    "Building", "PedEdge", "World", "build_world",
]

LANE_WIDTH = 3.5
PARKING_WIDTH = 3.0
SIDEWALK_WIDTH = 4.0
CROSSING_GAP = 1.0
"""Distance (m) between the intersection box edge and its zebra crossing."""
CROSSING_WIDTH = 4.0
"""Extent (m) of a zebra crossing along its road."""
DIVIDER_MARGIN = 1.0
"""Dividers stop this far (m) before a crossing."""
DASH_LENGTH = 3.0
DASH_GAP = 5.0
NODE_SPACING = 2.0
"""Maximum spacing (m) of map line nodes (the devkit's patch queries test line nodes only)."""
OUTER_MARGIN = 75.0
"""Band (m) between the outer ring road's curb and the world edge (sidewalk, buildings)."""

RIGHT_TURN, STRAIGHT, LEFT_TURN = -1, 0, 1

# ----------------------------------------------------------------------------------------------------------------
# static world


@dataclass(frozen=True)
class Road:
    """One straight grid road. ``axis`` 0 runs along x (its centre line is y = offset), 1 along y (x = offset)."""

    index: int
    axis: int
    offset: float
    lanes_per_dir: int

    @property
    def half_width(self) -> float:
        """Curb-to-centre-line distance (m)."""
        return PARKING_WIDTH + self.lanes_per_dir * LANE_WIDTH


@dataclass(frozen=True)
class Intersection:
    """Grid crossing of vertical road ``i`` and horizontal road ``j``; its box is centre +- (half_x, half_y)."""

    index: int
    i: int
    j: int
    center: np.ndarray
    half_x: float
    half_y: float
    arms: tuple[float, ...]
    """Headings (radians) of the existing arms, pointing away from the intersection."""

    def edge_distance(self, heading: float) -> float:
        """Distance from the centre to the box edge along an axis-aligned heading."""
        return self.half_x if abs(math.cos(heading)) > 0.5 else self.half_y

    @property
    def polygon(self) -> np.ndarray:
        return axis_rect(self.center[0], self.center[1], self.half_x, self.half_y)


@dataclass(frozen=True)
class Stretch:
    """Road piece between two intersections ``a`` (lower coordinate) and ``b``; ``lo``/``hi`` along the road axis."""

    index: int
    road: Road
    a: int
    b: int
    lo: float
    hi: float

    @property
    def polygon(self) -> np.ndarray:
        r = self.road
        c = (self.lo + self.hi) / 2
        if r.axis == 0:
            return axis_rect(c, r.offset, (self.hi - self.lo) / 2, r.half_width)
        return axis_rect(r.offset, c, r.half_width, (self.hi - self.lo) / 2)

    def point(self, along: float, lateral: float) -> np.ndarray:
        """Global point at ``along`` on the road axis and ``lateral`` (m) from the centre line along +y / +x."""
        if self.road.axis == 0:
            return np.array([along, self.road.offset + lateral])
        return np.array([self.road.offset + lateral, along])

    @property
    def marking_range(self) -> tuple[float, float]:
        """Axis interval covered by dividers and parking (between the two crossings)."""
        m = CROSSING_GAP + CROSSING_WIDTH + DIVIDER_MARGIN
        return self.lo + m, self.hi - m


@dataclass(frozen=True)
class Lane:
    """A driving lane on a stretch. ``index`` 0 is next to the centre line; ``direction`` +-1 along the road axis."""

    index: int
    key: str
    stretch: int
    direction: int
    lane_index: int
    start: np.ndarray
    end: np.ndarray
    heading: float
    from_intersection: int
    to_intersection: int
    polygon: np.ndarray
    lateral: float = 0.0
    """Signed offset (m) of the centre line from the road centre along the stretch's lateral axis (+y / +x)."""
    lateral_sign: float = 1.0
    """+1 if the lane's right side points along the lateral axis, else -1."""

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.end - self.start)))


@dataclass(frozen=True)
class Connector:
    """A path through an intersection from the end of ``from_lane`` to the start of ``to_lane``."""

    index: int
    key: str
    from_lane: int
    to_lane: int
    intersection: int
    turn: int
    """-1 right, 0 straight, +1 left."""
    points: np.ndarray
    arcline: dict
    """The devkit's ``arcline_path_3`` record (start/end pose, shape, radius, segment lengths)."""
    polygon: np.ndarray


@dataclass(frozen=True)
class Crossing:
    """Zebra crossing of the arm of ``intersection`` with heading ``heading`` (the arm's road runs along it)."""

    index: int
    intersection: int
    stretch: int
    heading: float
    polygon: np.ndarray


@dataclass(frozen=True)
class Divider:
    """A painted divider line: ``kind`` is ``lane`` (dashed white) or ``road`` (double yellow)."""

    index: int
    kind: str
    stretch: int
    points: np.ndarray
    lateral: float = 0.0
    """Signed offset (m) from the road centre along the stretch's lateral axis (+y / +x)."""


@dataclass(frozen=True)
class Walkway:
    """Sidewalk ring: exterior (N, 2) and holes."""

    index: int
    exterior: np.ndarray
    holes: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class Building:
    """Unannotated building box: footprint centre (x, y), size (w, l, h) with l along ``yaw``."""

    center: np.ndarray
    size: np.ndarray
    yaw: float
    style: int


@dataclass(frozen=True)
class PedEdge:
    """A pedestrian walking edge between sidewalk corner nodes ``a`` and ``b`` (path from a to b)."""

    a: int
    b: int
    path: Polyline
    crossing: bool


@dataclass
class World:
    """The static world of one map location. Everything is in the global (map) frame, metres."""

    seed: int
    size: tuple[float, float]
    roads: list[Road]
    intersections: list[Intersection]
    stretches: list[Stretch]
    lanes: list[Lane]
    connectors: list[Connector]
    crossings: list[Crossing]
    lane_dividers: list[Divider]
    road_dividers: list[Divider]
    walkways: list[Walkway]
    blocks: list[np.ndarray]
    """Non-road areas enclosed by the network (rings (4, 2)); the drivable area is ``network_rect`` minus these."""
    network_rect: np.ndarray
    buildings: list[Building]
    ped_nodes: np.ndarray
    ped_edges: list[PedEdge]
    lane_out: dict[int, list[int]] = field(default_factory=dict)
    """Lane index -> connector indices leaving its end."""

    def lane_path(self, lane: int) -> np.ndarray:
        ln = self.lanes[lane]
        return densify(ln.start, ln.end, 0.5)


def _grid_positions(rng: np.random.Generator, n: int) -> list[float]:
    pos, cur = [], OUTER_MARGIN + 15.0
    for _ in range(n):
        pos.append(cur)
        cur += float(rng.uniform(85.0, 125.0))
    return pos


def _turn_path(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float) -> tuple[np.ndarray, dict]:
    """Centre line (N, 2) and arcline record from pose (p0, h0) to (p1, h1) for straight or 90-degree turns.

    A turn is a quarter circle of radius min(forward, lateral offset) plus one straight piece (before the arc if the
    forward offset is longer, after it otherwise): exactly the devkit's 'LSL' / 'RSR' arcline shapes.
    """
    f, r = unit(h0), unit(h0 + math.pi / 2)
    d = p1 - p0
    a, b = float(d @ f), float(d @ r)
    if abs(wrap_angle(h1 - h0)) < 1e-3:
        pts = densify(p0, p1, 0.5)
        arc = {"start_pose": [*p0.tolist(), h0], "end_pose": [*p1.tolist(), h1], "shape": "LSL",
               "radius": 999.0, "segment_length": [0.0, float(np.hypot(*d)), 0.0]}
        return pts, arc
    side = 1.0 if b > 0 else -1.0
    rad = min(a, abs(b))
    phi = np.linspace(0.0, math.pi / 2, 25)
    lead = a - rad if a >= abs(b) else 0.0
    arc_local = np.stack([lead + rad * np.sin(phi), side * rad * (1 - np.cos(phi))], -1)
    pieces = []
    if lead > 1e-6:
        pieces.append(densify(np.zeros(2), np.array([lead, 0.0]), 0.5)[:-1])
    pieces.append(arc_local)
    tail = abs(b) - rad if abs(b) > a else 0.0
    if tail > 1e-6:
        pieces.append(densify(arc_local[-1], np.array([a, b]), 0.5)[1:])
    local = np.concatenate(pieces)
    pts = p0[None] + local[:, :1] * f[None] + local[:, 1:] * r[None]
    arc_len = rad * math.pi / 2
    lengths = [0.0, lead, arc_len] if lead > 0 else [arc_len, tail, 0.0]
    arc = {"start_pose": [*p0.tolist(), h0], "end_pose": [*p1.tolist(), float(wrap_angle(h1))],
           "shape": "LSL" if side > 0 else "RSR", "radius": float(rad), "segment_length": [float(x) for x in lengths]}
    return pts, arc


def _buffer_path(points: np.ndarray, width: float) -> np.ndarray:
    """Polygon ring around a path (left side forward, right side back)."""
    line = Polyline(points)
    left, right = line.offset(-width / 2).points, line.offset(width / 2).points
    return np.concatenate([right, left[::-1]])


def build_world(seed: int, n_roads_x: int = 4, n_roads_y: int = 4) -> World:
    """Build the static world (roads, map elements, buildings, pedestrian graph) from a seed.

    ``n_roads_x`` vertical roads (along y) and ``n_roads_y`` horizontal roads, 85-125 m apart.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57A71C]))
    xs, ys = _grid_positions(rng, n_roads_x), _grid_positions(rng, n_roads_y)
    roads: list[Road] = []
    for x in xs:
        roads.append(Road(len(roads), 1, x, int(rng.integers(1, 3))))
    for y in ys:
        roads.append(Road(len(roads), 0, y, int(rng.integers(1, 3))))
    vroads, hroads = roads[:n_roads_x], roads[n_roads_x:]
    size = (xs[-1] + vroads[-1].half_width + OUTER_MARGIN, ys[-1] + hroads[-1].half_width + OUTER_MARGIN)

    inter_idx: dict[tuple[int, int], int] = {}
    intersections: list[Intersection] = []
    for j, hr in enumerate(hroads):
        for i, vr in enumerate(vroads):
            arms = []
            if i < n_roads_x - 1:
                arms.append(0.0)
            if j < n_roads_y - 1:
                arms.append(math.pi / 2)
            if i > 0:
                arms.append(math.pi)
            if j > 0:
                arms.append(-math.pi / 2)
            inter_idx[(i, j)] = len(intersections)
            intersections.append(Intersection(len(intersections), i, j, np.array([vr.offset, hr.offset]),
                                              vr.half_width, hr.half_width, tuple(arms)))

    stretches: list[Stretch] = []
    for j, hr in enumerate(hroads):
        for i in range(n_roads_x - 1):
            a, b = inter_idx[(i, j)], inter_idx[(i + 1, j)]
            stretches.append(Stretch(len(stretches), hr, a, b, xs[i] + vroads[i].half_width,
                                     xs[i + 1] - vroads[i + 1].half_width))
    for i, vr in enumerate(vroads):
        for j in range(n_roads_y - 1):
            a, b = inter_idx[(i, j)], inter_idx[(i, j + 1)]
            stretches.append(Stretch(len(stretches), vr, a, b, ys[j] + hroads[j].half_width,
                                     ys[j + 1] - hroads[j + 1].half_width))

    lanes: list[Lane] = []
    lane_dividers: list[Divider] = []
    road_dividers: list[Divider] = []
    crossings: list[Crossing] = []
    for st in stretches:
        r = st.road
        base_yaw = 0.0 if r.axis == 0 else math.pi / 2
        for direction in (1, -1):
            yaw = base_yaw if direction > 0 else float(wrap_angle(base_yaw + math.pi))
            rn = right_normal(yaw)
            lateral_sign = float(rn[1] if r.axis == 0 else rn[0])  # lateral axis: +y for axis 0, +x for axis 1
            a_end, b_end = (st.lo, st.hi) if direction > 0 else (st.hi, st.lo)
            for k in range(r.lanes_per_dir):
                lat = lateral_sign * (k + 0.5) * LANE_WIDTH
                start, end = st.point(a_end, lat), st.point(b_end, lat)
                poly = oriented_rect((start + end) / 2, yaw, float(np.hypot(*(end - start))), LANE_WIDTH)
                key = f"lane:{st.index}:{'+' if direction > 0 else '-'}:{k}"
                lanes.append(Lane(len(lanes), key, st.index, direction, k, start, end, yaw,
                                  st.a if direction > 0 else st.b, st.b if direction > 0 else st.a, poly,
                                  lat, lateral_sign))
            m0, m1 = st.marking_range
            for k in range(1, r.lanes_per_dir):
                lat = lateral_sign * k * LANE_WIDTH
                pts = densify(st.point(m0, lat), st.point(m1, lat), NODE_SPACING)
                lane_dividers.append(Divider(len(lane_dividers), "lane", st.index, pts if direction > 0 else pts[::-1],
                                             lat))
        m0, m1 = st.marking_range
        road_dividers.append(Divider(len(road_dividers), "road", st.index,
                                     densify(st.point(m0, 0.0), st.point(m1, 0.0), NODE_SPACING)))
        for end, inter in ((st.lo, st.a), (st.hi, st.b)):
            sign = 1.0 if end == st.lo else -1.0
            c = end + sign * (CROSSING_GAP + CROSSING_WIDTH / 2)
            center = st.point(c, 0.0)
            heading = base_yaw if sign > 0 else float(wrap_angle(base_yaw + math.pi))
            crossings.append(Crossing(len(crossings), inter, st.index, heading,
                                      oriented_rect(center, base_yaw, CROSSING_WIDTH, 2 * r.half_width)))

    # connectors: straight from any lane, right turns from the rightmost lane, left turns from the leftmost one
    out_lanes: dict[tuple[int, int], list[Lane]] = {}
    for ln in lanes:
        arm = int(round(ln.heading / (math.pi / 2))) % 4
        out_lanes.setdefault((ln.from_intersection, arm), []).append(ln)
    connectors: list[Connector] = []
    lane_out: dict[int, list[int]] = {ln.index: [] for ln in lanes}
    for ln in lanes:
        inter = ln.to_intersection
        n = len(out_lanes.get((inter, int(round(ln.heading / (math.pi / 2))) % 4), [])) or 1
        moves = []
        for turn in (STRAIGHT, RIGHT_TURN, LEFT_TURN):
            arm = (int(round(ln.heading / (math.pi / 2))) + turn) % 4
            targets = out_lanes.get((inter, arm))
            if not targets:
                continue
            moves.append((turn, targets))
        rules = []
        for turn, targets in moves:
            by_index = {t.lane_index: t for t in targets}
            if turn == STRAIGHT and ln.lane_index in by_index:
                rules.append((turn, by_index[ln.lane_index]))
            elif turn == RIGHT_TURN and ln.lane_index == n - 1:
                rules.append((turn, by_index[max(by_index)]))
            elif turn == LEFT_TURN and ln.lane_index == 0:
                rules.append((turn, by_index[0]))
        if not rules:  # e.g. inner lane at an outer-ring corner: allow the turn anyway
            rules = [(turn, min(t, key=lambda x: abs(x.lane_index - ln.lane_index))) for turn, t in moves]
        for turn, target in rules:
            pts, arc = _turn_path(ln.end, ln.heading, target.start, target.heading)
            key = f"connector:{ln.index}:{target.index}"
            connectors.append(Connector(len(connectors), key, ln.index, target.index, inter, turn, pts, arc,
                                        _buffer_path(pts, LANE_WIDTH)))
            lane_out[ln.index].append(len(connectors) - 1)

    # blocks (areas enclosed by roads), walkways, buildings
    x_edges = [(vr.offset - vr.half_width, vr.offset + vr.half_width) for vr in vroads]
    y_edges = [(hr.offset - hr.half_width, hr.offset + hr.half_width) for hr in hroads]
    network_rect = np.array([[x_edges[0][0], y_edges[0][0]], [x_edges[-1][1], y_edges[0][0]],
                             [x_edges[-1][1], y_edges[-1][1]], [x_edges[0][0], y_edges[-1][1]]])
    blocks, walkways, buildings = [], [], []
    for j in range(n_roads_y - 1):
        for i in range(n_roads_x - 1):
            x0, x1, y0, y1 = x_edges[i][1], x_edges[i + 1][0], y_edges[j][1], y_edges[j + 1][0]
            block = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            blocks.append(block)
            sw = SIDEWALK_WIDTH
            inner = np.array([[x0 + sw, y0 + sw], [x1 - sw, y0 + sw], [x1 - sw, y1 - sw], [x0 + sw, y1 - sw]])
            walkways.append(Walkway(len(walkways), block, (inner[::-1],)))
            buildings += _block_buildings(rng, x0 + sw, y0 + sw, x1 - sw, y1 - sw)
    ox0, oy0 = network_rect[0]
    ox1, oy1 = network_rect[2]
    sw = SIDEWALK_WIDTH
    outer = np.array([[ox0 - sw, oy0 - sw], [ox1 + sw, oy0 - sw], [ox1 + sw, oy1 + sw], [ox0 - sw, oy1 + sw]])
    walkways.append(Walkway(len(walkways), outer, (network_rect[::-1].copy(),)))
    buildings += _outer_buildings(rng, ox0 - sw, oy0 - sw, ox1 + sw, oy1 + sw, size)

    ped_nodes, ped_edges = _pedestrian_graph(intersections, inter_idx, n_roads_x, n_roads_y)
    return World(seed, size, roads, intersections, stretches, lanes, connectors, crossings, lane_dividers,
                 road_dividers, walkways, blocks, network_rect, buildings, ped_nodes, ped_edges, lane_out)


def _lots(rng: np.random.Generator, lo: float, hi: float, min_len: float, max_len: float) -> list[tuple[float, float]]:
    cuts, cur = [], lo
    while hi - cur > min_len:
        n = min(float(rng.uniform(min_len, max_len)), hi - cur)
        if hi - (cur + n) < min_len:
            n = hi - cur
        cuts.append((cur, cur + n))
        cur += n
    return cuts


def _building(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float) -> Building | None:
    """A building filling the lot minus random gaps; None for an empty lot (plaza / lawn)."""
    if rng.random() < 0.12:
        return None
    gx0, gx1, gy0, gy1 = rng.uniform(0.5, 2.5, 4)
    bx0, bx1, by0, by1 = x0 + gx0, x1 - gx1, y0 + gy0, y1 - gy1
    if bx1 - bx0 < 4 or by1 - by0 < 4:
        return None
    h = float(rng.choice([rng.uniform(6, 14), rng.uniform(12, 32)]))
    return Building(np.array([(bx0 + bx1) / 2, (by0 + by1) / 2]), np.array([by1 - by0, bx1 - bx0, h]), 0.0,
                    int(rng.integers(0, 8)))


def _block_buildings(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float) -> list[Building]:
    """Buildings of an inner block (interior rectangle inside the sidewalk): one or two rows of lots."""
    out = []
    setback = float(rng.uniform(0.5, 3.0))
    x0, y0, x1, y1 = x0 + setback, y0 + setback, x1 - setback, y1 - setback
    rows = [(y0, y1)] if y1 - y0 < 45 else [(y0, (y0 + y1) / 2), ((y0 + y1) / 2, y1)]
    for ry0, ry1 in rows:
        for lx0, lx1 in _lots(rng, x0, x1, 14.0, 34.0):
            b = _building(rng, lx0, ry0, lx1, ry1)
            if b is not None:
                out.append(b)
    return out


def _outer_buildings(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float,
                     size: tuple[float, float]) -> list[Building]:
    """A row of buildings facing the outer sidewalk ring on each side (corners left open)."""
    out = []
    depth_lo, depth_hi = 12.0, 26.0
    for side in range(4):
        setback = float(rng.uniform(1.0, 4.0))
        depth = float(rng.uniform(depth_lo, depth_hi))
        if side in (0, 1):  # south / north rows along x
            lo, hi = x0, x1
        else:
            lo, hi = y0, y1
        for a, b in _lots(rng, lo, hi, 14.0, 30.0):
            if side == 0:
                bb = _building(rng, a, y0 - setback - depth, b, y0 - setback)
            elif side == 1:
                bb = _building(rng, a, y1 + setback, b, y1 + setback + depth)
            elif side == 2:
                bb = _building(rng, x0 - setback - depth, a, x0 - setback, b)
            else:
                bb = _building(rng, x1 + setback, a, x1 + setback + depth, b)
            if bb is not None:
                out.append(bb)
    return out


def _pedestrian_graph(intersections: list[Intersection], inter_idx: dict[tuple[int, int], int],
                      nx: int, ny: int) -> tuple[np.ndarray, list[PedEdge]]:
    """Sidewalk corner nodes (4 per intersection, on the sidewalk centre line) and walking edges.

    Edges: along block sides between neighbouring intersections, around each intersection corner to corner (through
    the zebra where the arm exists, plain sidewalk where it does not). Both directions are listed.
    """
    half_sw = SIDEWALK_WIDTH / 2
    signs = [(1, 1), (-1, 1), (-1, -1), (1, -1)]  # NE, NW, SW, SE
    nodes, node_id = [], {}
    for it in intersections:
        for sx, sy in signs:
            node_id[(it.index, sx, sy)] = len(nodes)
            nodes.append(it.center + np.array([sx * (it.half_x + half_sw), sy * (it.half_y + half_sw)]))
    nodes_arr = np.array(nodes)
    edges: list[PedEdge] = []

    def add(a: int, b: int, pts: np.ndarray, crossing: bool) -> None:
        edges.append(PedEdge(a, b, Polyline(pts), crossing))
        edges.append(PedEdge(b, a, Polyline(pts[::-1]), crossing))

    for it in intersections:
        c = it.center
        for heading, (s_from, s_to) in ((0.0, ((1, 1), (1, -1))), (math.pi, ((-1, 1), (-1, -1))),
                                        (math.pi / 2, ((1, 1), (-1, 1))), (-math.pi / 2, ((1, -1), (-1, -1)))):
            a, b = node_id[(it.index,) + s_from], node_id[(it.index,) + s_to]
            has_arm = any(abs(wrap_angle(heading - arm)) < 1e-6 for arm in it.arms)
            if not has_arm:
                add(a, b, np.stack([nodes_arr[a], nodes_arr[b]]), False)
                continue
            # walk along the sidewalk to the zebra centre line, cross, walk back to the other corner
            d = it.edge_distance(heading) + CROSSING_GAP + CROSSING_WIDTH / 2
            f = unit(heading)
            pa, pb = nodes_arr[a], nodes_arr[b]
            ca = c + f * d + (pa - c - f * ((pa - c) @ f))
            cb = c + f * d + (pb - c - f * ((pb - c) @ f))
            add(a, b, np.stack([pa, ca, cb, pb]), True)
        i, j = it.i, it.j
        if i + 1 < nx:
            nb = inter_idx[(i + 1, j)]
            for sy in (1, -1):
                a, b = node_id[(it.index, 1, sy)], node_id[(nb, -1, sy)]
                add(a, b, np.stack([nodes_arr[a], nodes_arr[b]]), False)
        if j + 1 < ny:
            nb = inter_idx[(i, j + 1)]
            for sx in (1, -1):
                a, b = node_id[(it.index, sx, 1)], node_id[(nb, sx, -1)]
                add(a, b, np.stack([nodes_arr[a], nodes_arr[b]]), False)
    return nodes_arr, edges
