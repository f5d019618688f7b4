"""Agent simulation of the synthetic world: the ego vehicle and agents of all 10 detection classes over one scene.

Frames and units: global (map) frame, metres, radians; the scene starts at t = 0 s and keyframes are 0.5 s apart
(2 Hz). :func:`simulate_scene` runs a simple traffic model (lane following, junction yielding, parked vehicles,
pedestrians on the sidewalk graph, construction zones) on a :class:`beverse.synth.world.World`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from beverse.synth.geometry import Polyline, unit, wrap_angle
from beverse.synth.world import (
    CROSSING_GAP, CROSSING_WIDTH, LEFT_TURN, PARKING_WIDTH, SIDEWALK_WIDTH, STRAIGHT, PedEdge, Stretch,
    World,
)

__all__ = ["SAMPLE_PERIOD_S", "SIM_DT", "EGO_SIZE", "AgentTrack", "SceneSim", "simulate_scene", "attribute_name"]

SAMPLE_PERIOD_S = 0.5
SIM_DT = 0.1
EGO_SIZE = (1.73, 4.08, 1.56)
"""Ego vehicle (w, l, h) in metres (it is not annotated, only used by the traffic model)."""

_VEHICLE_SIZES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # nuScenes category -> (mean (w, l, h), std)
    "vehicle.car": ((1.95, 4.6, 1.72), (0.1, 0.35, 0.15)),
    "vehicle.truck": ((2.5, 7.0, 2.9), (0.12, 1.2, 0.35)),
    "vehicle.bus.rigid": ((2.95, 11.2, 3.4), (0.06, 0.9, 0.15)),
    "vehicle.trailer": ((2.9, 12.0, 3.8), (0.08, 1.3, 0.2)),
    "vehicle.construction": ((2.8, 6.4, 3.2), (0.2, 0.8, 0.3)),
    "vehicle.motorcycle": ((0.8, 2.1, 1.5), (0.06, 0.12, 0.08)),
    "vehicle.bicycle": ((0.62, 1.75, 1.7), (0.05, 0.08, 0.08)),
    "human.pedestrian.adult": ((0.66, 0.72, 1.75), (0.07, 0.08, 0.09)),
    "human.pedestrian.child": ((0.5, 0.5, 1.25), (0.05, 0.05, 0.1)),
    "human.pedestrian.construction_worker": ((0.7, 0.75, 1.78), (0.06, 0.06, 0.07)),
    "movable_object.trafficcone": ((0.41, 0.41, 0.95), (0.04, 0.04, 0.1)),
    "movable_object.barrier": ((2.5, 0.55, 1.0), (0.2, 0.05, 0.06)),
}
_RIDERLESS_HEIGHT = {"vehicle.bicycle": 1.1, "vehicle.motorcycle": 1.2}

_CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")
_PEDESTRIANS = ("human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker")
_VEHICLES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.trailer", "vehicle.construction")

_MOVING_MIX = (("vehicle.car", 0.62, (7.0, 12.0)), ("vehicle.truck", 0.1, (6.0, 10.0)),
               ("vehicle.bus.rigid", 0.12, (5.5, 9.0)), ("vehicle.motorcycle", 0.07, (7.0, 12.0)),
               ("vehicle.bicycle", 0.09, (3.5, 6.0)))
_PARKED_MIX = (("vehicle.car", 0.76), ("vehicle.truck", 0.1), ("vehicle.trailer", 0.05),
               ("vehicle.bus.rigid", 0.04), ("vehicle.motorcycle", 0.05))


@dataclass
class AgentTrack:
    """One agent over a scene: states per keyframe in the global frame.

    ``states[k] = (x, y, yaw, speed)`` (metres, radians, m/s) at keyframe k; the box's bottom is on the ground, so
    its annotation centre is (x, y, h/2). ``mode`` is ``moving`` (follows a path, may stop), ``parked`` (parked
    vehicle / cycle), ``standing`` (pedestrian) or ``static`` (cones, barriers).
    """

    key: str
    category: str
    size: np.ndarray
    mode: str
    states: np.ndarray
    has_rider: bool = False
    style: int = 0


@dataclass
class SceneSim:
    """One simulated scene: ego poses (n, 3) = (x, y, yaw) per keyframe and the agent tracks."""

    index: int
    ego: np.ndarray
    agents: list[AgentTrack]
    bounds: tuple[float, float, float, float]
    """(x0, y0, x1, y1) of the region the scene's agents live in (global metres)."""


def attribute_name(track: AgentTrack, k: int) -> str | None:
    """The nuScenes attribute of a track at keyframe ``k`` (None for cones and barriers)."""
    speed = float(track.states[k, 3])
    if track.category in _CYCLES:
        return "cycle.with_rider" if track.has_rider else "cycle.without_rider"
    if track.category.startswith("human.pedestrian"):
        return "pedestrian.moving" if speed > 0.3 else "pedestrian.standing"
    if track.category.startswith("vehicle."):
        if speed > 0.5:
            return "vehicle.moving"
        return "vehicle.parked" if track.mode == "parked" else "vehicle.stopped"
    return None


def _sample_size(rng: np.random.Generator, category: str, has_rider: bool = True) -> np.ndarray:
    mean, std = _VEHICLE_SIZES[category]
    size = np.array(mean) + rng.normal(0, 1, 3) * np.array(std) * 0.7
    size = np.maximum(size, np.array(mean) * 0.7)
    if mean[0] >= 2.4:  # wide vehicles: never wider than the mean (they must fit lanes and parking strips)
        size[0] = min(size[0], mean[0])
    if category in _RIDERLESS_HEIGHT and not has_rider:
        size[2] = _RIDERLESS_HEIGHT[category]
    return np.round(size, 3)


def _choose(rng: np.random.Generator, mix: tuple) -> tuple:
    p = np.array([m[1] for m in mix])
    return mix[int(rng.choice(len(mix), p=p / p.sum()))]


Junction = tuple[float, float, int, tuple[int, int, int]]
"""A route's passage through an intersection: (s entry, s exit, intersection index, (road, direction, turn))."""


def _compatible(a: tuple[int, int, int], b: tuple[int, int, int]) -> bool:
    """Can two vehicles use an intersection at once? Same approach, or opposite approaches without left turns."""
    if a[0] != b[0]:
        return False
    return a[1] == b[1] or (a[2] != LEFT_TURN and b[2] != LEFT_TURN)


class _RouteBuilder:
    """Random walks on the lane graph (lanes joined by intersection connectors)."""

    def __init__(self, world: World):
        self.world = world

    def route(self, rng: np.random.Generator, lane: int, start_s: float, length: float,
              straight_or_right: bool = False) -> tuple[Polyline, float, list[Junction]]:
        """Path from ``start_s`` on ``lane`` that is at least ``length`` metres long.

        Returns (path starting at the lane start, start offset ``start_s``, the intersections passed)."""
        w = self.world
        pieces = [w.lane_path(lane)]
        s_end = w.lanes[lane].length
        cur = lane
        junctions: list[Junction] = []
        while s_end - start_s < length + 5.0:
            options = [w.connectors[c] for c in w.lane_out[cur]]
            if straight_or_right:
                options = [c for c in options if c.turn != LEFT_TURN] or options
            weights = np.array([2.0 if c.turn == STRAIGHT else 1.0 for c in options])
            con = options[int(rng.choice(len(options), p=weights / weights.sum()))]
            pieces.append(con.points[1:])
            con_len = Polyline(con.points).length
            ln = w.lanes[cur]
            road = w.stretches[ln.stretch].road.index
            junctions.append((s_end, s_end + con_len, con.intersection, (road, ln.direction, con.turn)))
            cur = con.to_lane
            pieces.append(w.lane_path(cur)[1:])
            s_end += con_len + w.lanes[cur].length
        return Polyline(np.concatenate(pieces)), start_s, junctions


@dataclass
class _Mover:
    """A path follower. Pedestrians (``is_pedestrian``) yield to vehicles only and keep a smaller gap."""

    path: Polyline
    s: float
    v: float
    v_des: float
    half_width: float
    half_length: float
    is_pedestrian: bool
    junctions: list[Junction] = field(default_factory=list)
    v_limit: np.ndarray | None = None  # per metre of path: curvature + braking limited speed

    @property
    def standstill_gap(self) -> float:
        return 0.4 if self.is_pedestrian else 2.0

    @property
    def headway(self) -> float:
        return 0.8 if self.is_pedestrian else 1.5

    @property
    def half_base(self) -> float:
        """Half the axle distance (m) used to place the body on the path (0 for pedestrians)."""
        return 0.0 if self.is_pedestrian else 0.6 * self.half_length

    def pose(self) -> tuple[np.ndarray, float]:
        return self.path.chord_pose(self.s, self.half_base)


def _speed_limits(path: Polyline, v_des: float, a_lat: float = 2.2, decel: float = 2.0) -> np.ndarray:
    s = np.arange(0.0, path.length + 1.0, 1.0)
    v = np.minimum(v_des, np.sqrt(a_lat / np.maximum(path.curvature(s), 1e-4)))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * decel * 1.0))
    return v


_N_DISCS = 5
_CLEARANCE = 0.5
_STOP_BEFORE_JUNCTION = CROSSING_GAP + CROSSING_WIDTH + 1.0
"""Vehicles waiting for an intersection stop this far (m) before its box, i.e. before the zebra."""


def _simulate(movers: list[_Mover], n_samples: int) -> np.ndarray:
    """Run path followers with a simple yield rule; returns states (n_movers, n_samples, 4) = x, y, yaw, speed.

    Every 0.1 s each mover looks at its own path over the next ``2 m + headway * v`` and brakes for any other mover
    (vehicles: everybody; pedestrians: vehicles and pedestrians walking the same way) whose footprint (5 discs along
    its length) comes within the two half widths + a clearance of that path. When two movers block each other, the
    one listed first goes (pedestrians are listed first, then the ego, then the other vehicles). Vehicles claim an
    intersection shortly before reaching it; while conflicting vehicles (another road, or a left turn against
    oncoming traffic) hold it, they wait before the zebra crossing.
    """
    n = len(movers)
    steps_per_sample = int(round(SAMPLE_PERIOD_S / SIM_DT))
    out = np.zeros((n, n_samples, 4))
    look_t = np.linspace(0.0, 1.0, 9)[1:]
    for m in movers:
        m.v_limit = _speed_limits(m.path, m.v_des)
    half_w = np.array([m.half_width for m in movers])
    half_l = np.array([m.half_length for m in movers])
    is_vehicle = np.array([not m.is_pedestrian for m in movers])
    disc_t = np.linspace(-1.0, 1.0, _N_DISCS)[None, :, None]
    claims: dict[int, dict[int, tuple[int, int, int]]] = {}
    for step in range((n_samples - 1) * steps_per_sample + 1):
        poses = [m.pose() for m in movers]
        pos = np.stack([p for p, _ in poses])
        yaw = np.array([y for _, y in poses])
        if step % steps_per_sample == 0:
            out[:, step // steps_per_sample] = np.column_stack([pos, yaw, [m.v for m in movers]])
        f = np.stack([np.cos(yaw), np.sin(yaw)], -1)
        discs = pos[:, None] + disc_t * np.maximum(half_l - half_w, 0.0)[:, None, None] * f[:, None]  # (n, D, 2)
        gaps = np.full((n, n), np.inf)
        wait_gap = np.full(n, np.inf)
        centre_d = np.hypot(pos[:, None, 0] - pos[None, :, 0], pos[:, None, 1] - pos[None, :, 1])
        for i, m in enumerate(movers):
            look = m.half_length + 2.0 + m.headway * m.v + m.standstill_gap
            near = centre_d[i] < look + m.half_length + half_l + _CLEARANCE + 1.0
            near[i] = False
            if m.is_pedestrian:  # vehicles and pedestrians walking the same way
                near &= is_vehicle | (np.cos(yaw - yaw[i]) > 0.5)
            cand = np.nonzero(near)[0]
            if len(cand) == 0:
                continue
            ahead_s = m.s + m.half_length * 0.5 + look_t * look
            ahead = m.path.position(ahead_s)  # (8, 2)
            diff = discs[cand][:, :, None] - ahead[None, None]  # (c, D, 8, 2)
            clearance = np.where(is_vehicle[cand], _CLEARANCE, 0.1) if m.is_pedestrian else _CLEARANCE
            reach = half_w[i] + half_w[cand] + clearance
            any_hit = ((diff ** 2).sum(-1) < (reach ** 2)[:, None, None]).any(axis=1)  # (c, 8)
            for row in np.nonzero(any_hit.any(axis=1))[0]:
                gaps[i, cand[row]] = ahead_s[int(np.argmax(any_hit[row]))] - m.s - m.half_length
        # intersections: vehicles claim a junction before entering it; claims from another approach make them wait
        for i, m in enumerate(movers):
            for s_in, s_out, inter, approach in m.junctions:
                if m.s - m.half_length > s_out:
                    claims.get(inter, {}).pop(i, None)
                    continue
                to_entry = s_in - _STOP_BEFORE_JUNCTION - (m.s + m.half_length)
                if i in claims.get(inter, {}):
                    break
                if to_entry > m.v * m.v / 6.0 + 4.0:
                    break
                holders = claims.setdefault(inter, {})
                if all(_compatible(a, approach) for a in holders.values()):
                    holders[i] = approach
                else:
                    wait_gap[i] = max(to_entry, 0.0) + m.standstill_gap * 0.5
                break
        # mutual blocking: the mover listed first has priority
        ii, jj = np.nonzero(np.isfinite(gaps) & np.isfinite(gaps.T))
        for i, j in zip(ii, jj):
            if i < j:
                gaps[i, j] = np.inf
        for i, m in enumerate(movers):
            target = min(m.v_des, float(np.interp(m.s, np.arange(len(m.v_limit)), m.v_limit)))
            g = min(float(np.min(gaps[i])), float(wait_gap[i]))
            if np.isfinite(g):
                target = min(target, max(0.0, (g - m.standstill_gap) / m.headway))
            accel = (1.0 if m.is_pedestrian else 1.8) if target > m.v else -7.0
            nv = m.v + accel * SIM_DT
            m.v = max(0.0, min(nv, target) if accel > 0 else max(nv, target))
            if np.isfinite(g) and g < m.standstill_gap * 0.5:
                m.v = 0.0
            m.s += m.v * SIM_DT
    return out


def _near(points: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    x0, y0, x1, y1 = bounds
    return (points[..., 0] >= x0) & (points[..., 0] <= x1) & (points[..., 1] >= y0) & (points[..., 1] <= y1)


def _static_states(n: int, x: float, y: float, yaw: float) -> np.ndarray:
    return np.tile(np.array([x, y, yaw, 0.0]), (n, 1))


def simulate_scene(world: World, scene_index: int, n_samples: int, seed: int) -> SceneSim:
    """Place the ego and agents of all 10 detection classes near a random ego route and simulate ``n_samples``
    keyframes at 2 Hz. Deterministic in (world, scene_index, n_samples, seed)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7E, scene_index]))
    routes = _RouteBuilder(world)
    duration = (n_samples - 1) * SAMPLE_PERIOD_S
    # ego: start on a lane, away from the world's outer corners
    cx, cy = world.size[0] / 2, world.size[1] / 2
    centre_d = np.array([np.hypot(*(ln.start - (cx, cy))) for ln in world.lanes])
    candidates = np.nonzero(centre_d < np.percentile(centre_d, 70))[0]
    ego_lane = int(rng.choice(candidates))
    ego_v = float(rng.uniform(7.0, 10.0))
    ego_start_s = float(rng.uniform(0.0, 0.6) * world.lanes[ego_lane].length)
    ego_path, ego_s0, ego_junctions = routes.route(rng, ego_lane, ego_start_s,
                                    ego_v * duration + 40.0)
    pts = ego_path.points
    margin = 110.0
    bounds = (max(float(pts[:, 0].min()) - margin, 0.0), max(float(pts[:, 1].min()) - margin, 0.0),
              min(float(pts[:, 0].max()) + margin, world.size[0]), min(float(pts[:, 1].max()) + margin, world.size[1]))
    ego_start = ego_path.position(ego_s0)

    movers_ped: list[_Mover] = []
    movers_veh: list[_Mover] = []
    ped_meta: list[tuple] = []
    veh_meta: list[tuple] = []
    static_tracks: list[AgentTrack] = []
    occupied: list[tuple[np.ndarray, float]] = [(ego_start, 8.0)]  # lanes (moving traffic)
    kerbside: list[tuple[np.ndarray, float]] = []  # parking strips and sidewalks

    def free(p: np.ndarray, r: float, taken: list[tuple[np.ndarray, float]]) -> bool:
        return all(np.hypot(*(p - q)) > r + rq for q, rq in taken)

    # staged near the ego route, so that every scene shows every class: two buses on nearby lanes, a construction
    # zone, a cone + barrier group and a parked trailer on parking strips the ego passes
    route_pts = ego_path.position(np.linspace(ego_s0, ego_s0 + 0.6 * ego_v * duration, 30))
    staged = _staged_strips(world, route_pts, bounds)
    lane_mid = np.array([(ln.start + ln.end) / 2 for ln in world.lanes])
    near_lanes = [i for i in range(len(world.lanes))
                  if np.hypot(*(route_pts - lane_mid[i]).T).min() < 50.0 and i != ego_lane]

    # moving vehicles on lanes inside the region: about one per 40 m of lane
    lane_ids = [ln.index for ln in world.lanes if _near(np.stack([ln.start, ln.end]), bounds).any()]
    lane_len = sum(world.lanes[i].length for i in lane_ids)
    n_moving = int(lane_len / 40.0)
    n_staged_buses = 2 if near_lanes else 0
    for a in range(n_staged_buses + n_moving):
        if a < n_staged_buses:
            cat, _, (v0, v1) = next(m for m in _MOVING_MIX if m[0] == "vehicle.bus.rigid")
            lane = int(rng.choice(near_lanes))
        else:
            cat, _, (v0, v1) = _choose(rng, _MOVING_MIX)
            lane = int(rng.choice(lane_ids))
        ln = world.lanes[lane]
        n_lanes = world.stretches[ln.stretch].road.lanes_per_dir
        if cat in _CYCLES and ln.lane_index != n_lanes - 1:
            continue
        s0 = float(rng.uniform(0.0, ln.length))
        size = _sample_size(rng, cat)
        p = ln.start + unit(ln.heading) * s0
        if not free(p, size[1] / 2 + 3.0, occupied):
            continue
        occupied.append((p, size[1] / 2 + 3.0))
        v_des = float(rng.uniform(v0, v1))
        path, s_start, junctions = routes.route(rng, lane, s0, v_des * duration + 20.0,
                                                straight_or_right=cat in _CYCLES)
        if cat == "vehicle.bicycle":
            path = path.offset(0.9)
        movers_veh.append(_Mover(path, s_start, v_des * float(rng.uniform(0.3, 1.0)), v_des, size[0] / 2,
                                 size[1] / 2, False, junctions))
        veh_meta.append((f"moving:{a}", cat, size, "moving", True, int(rng.integers(0, 1 << 16))))

    # parked vehicles along the parking strips, construction zones, cones, barriers
    zone_budget = int(rng.integers(0, 2))
    for st in world.stretches:
        r = st.road
        m0, m1 = st.marking_range
        for side in (1.0, -1.0):
            lat = side * (r.half_width - PARKING_WIDTH / 2)
            a_pt, b_pt = st.point(m0, lat), st.point(m1, lat)
            if not _near(np.stack([a_pt, b_pt]), bounds).any():
                continue
            axis_yaw = 0.0 if r.axis == 0 else math.pi / 2
            # parked cars face the traffic direction of their side
            travel_yaw = axis_yaw if (side < 0) == (r.axis == 0) else float(wrap_angle(axis_yaw + math.pi))
            reserved = staged.get((st.index, side))
            cur = m0 + float(rng.uniform(0.0, 6.0))
            while cur < m1 - 3.0:
                if reserved is not None and cur + 13.0 > reserved[0]:
                    start, kind = reserved
                    if kind == "zone":
                        zone = _construction_zone(rng, st, start, _STAGED_ZONE_LENGTH, lat, side, travel_yaw,
                                                  n_samples, len(static_tracks))
                        end = start + _STAGED_ZONE_LENGTH + 1.5
                    elif kind == "trailer":
                        size = _sample_size(rng, "vehicle.trailer")
                        p = st.point(start + size[1] / 2, side * (r.half_width - 0.2 - size[0] / 2))
                        zone = [AgentTrack(f"parked:{len(static_tracks)}", "vehicle.trailer", size, "parked",
                                           _static_states(n_samples, p[0], p[1], travel_yaw), False,
                                           int(rng.integers(0, 1 << 16)))]
                        end = start + size[1]
                    else:
                        zone = _cone_row(rng, st, start, m1, lat, n_samples, len(static_tracks), axis_yaw,
                                         kerbside, with_barriers=True)
                        end = start + _STAGED_ROW_LENGTH
                    static_tracks += zone
                    kerbside += [(z.states[0, :2], float(z.size[1]) / 2) for z in zone]
                    reserved = None
                    cur = end + float(rng.uniform(2.0, 6.0))
                    continue
                if zone_budget > 0 and rng.random() < 0.04 and m1 - cur > 30.0 and reserved is None:
                    zone_len = float(rng.uniform(14.0, 24.0))
                    zone = _construction_zone(rng, st, cur, zone_len, lat, side, travel_yaw, n_samples,
                                              len(static_tracks))
                    static_tracks += zone
                    kerbside += [(z.states[0, :2], float(z.size[1]) / 2) for z in zone]
                    zone_budget -= 1
                    cur += zone_len + float(rng.uniform(3.0, 8.0))
                    continue
                if rng.random() < 0.45:  # free parking space
                    cur += float(rng.uniform(4.0, 18.0))
                    continue
                cat, _ = _choose(rng, _PARKED_MIX)
                size = _sample_size(rng, cat, has_rider=False)
                c = cur + size[1] / 2
                if c + size[1] / 2 > m1 or (reserved is not None and c + size[1] / 2 > reserved[0] - 1.0):
                    cur = c + size[1] / 2 if reserved is None else reserved[0] - 13.0
                    if reserved is None:
                        break
                    continue
                curb_gap = float(rng.uniform(0.1, 0.3))  # parked with the outer side close to the curb
                p = st.point(c, side * (r.half_width - curb_gap - size[0] / 2))
                yaw = travel_yaw + float(rng.normal(0, 0.05 / size[1]))  # ends stay within ~5 cm
                if _near(p[None], bounds)[0] and free(p, size[1] / 2, kerbside):
                    kerbside.append((p, size[1] / 2))
                    static_tracks.append(AgentTrack(f"parked:{len(static_tracks)}", cat, size, "parked",
                                                    _static_states(n_samples, p[0], p[1], yaw),
                                                    False, int(rng.integers(0, 1 << 16))))
                cur = c + size[1] / 2 + float(rng.uniform(1.0, 3.5))
            # cone rows and barrier rows on the parking strip
            if rng.random() < 0.12 and (st.index, side) not in staged:
                static_tracks += _cone_row(rng, st, float(rng.uniform(m0, max(m0, m1 - 15))), m1, lat, n_samples,
                                           len(static_tracks), axis_yaw, kerbside)

    # parked bicycles on the sidewalk (building side), in small groups
    for st in world.stretches:
        if rng.random() > 0.35:
            continue
        r = st.road
        side = float(rng.choice([-1.0, 1.0]))
        lat = side * (r.half_width + SIDEWALK_WIDTH - 0.45)
        m0, m1 = st.marking_range
        c0 = float(rng.uniform(m0, m1 - 12))
        axis_yaw = 0.0 if r.axis == 0 else math.pi / 2
        for b in range(int(rng.integers(2, 6))):
            p = st.point(c0 + b * 2.0, lat)
            if not _near(p[None], bounds)[0] or not free(p, 1.0, kerbside):
                continue
            size = _sample_size(rng, "vehicle.bicycle", has_rider=False)
            kerbside.append((p, float(size[1]) / 2))
            static_tracks.append(AgentTrack(f"bike:{len(static_tracks)}", "vehicle.bicycle", size, "parked",
                                            _static_states(n_samples, p[0], p[1],
                                                           axis_yaw + float(rng.normal(0, 0.04))),
                                            False, int(rng.integers(0, 1 << 16))))

    # pedestrians: walking on the sidewalk graph (a third of them starting on a crossing), some standing
    edges_in = [e for e in world.ped_edges if _near(e.path.points, bounds).any()]
    sidewalk_len = sum(e.path.length for e in edges_in) / 2
    n_walk = int(sidewalk_len / 30.0)
    crossing_edges = [e for e in edges_in if e.crossing]
    for a in range(n_walk):
        pool = crossing_edges if (crossing_edges and rng.random() < 0.35) else edges_in
        edge = pool[int(rng.choice(len(pool)))]
        cat = "human.pedestrian.child" if rng.random() < 0.12 else "human.pedestrian.adult"
        size = _sample_size(rng, cat)
        v = float(rng.uniform(1.0, 1.6))
        path = _ped_route(rng, world, edge, v * duration + 10.0)
        offset = float(rng.uniform(0.35, 1.0))  # keep right (standing people are further out)
        path = path.offset(offset)
        s0 = float(rng.uniform(0.0, edge.path.length))
        if not free(path.position(s0), 0.5, kerbside):
            continue
        movers_ped.append(_Mover(path, s0, v, v, size[0] / 2, size[1] / 2, True))
        ped_meta.append((f"walker:{a}", cat, size, "moving", False, int(rng.integers(0, 1 << 16))))
    for a in range(max(2, n_walk // 4)):
        edge = edges_in[int(rng.choice(len(edges_in)))]
        if edge.crossing:
            continue
        p = edge.path.position(float(rng.uniform(0.0, edge.path.length)))
        fwd = unit(float(edge.path.heading(0.0)))
        p = p + np.array([-fwd[1], fwd[0]]) * float(rng.choice([-1.7, 1.7]))
        if not free(p, 0.6, kerbside):
            continue
        kerbside.append((p, 0.4))
        cat = "human.pedestrian.child" if rng.random() < 0.1 else "human.pedestrian.adult"
        size = _sample_size(rng, cat)
        static_tracks.append(AgentTrack(f"standing:{a}", cat, size, "standing",
                                        _static_states(n_samples, p[0], p[1], float(rng.uniform(-np.pi, np.pi))),
                                        False, int(rng.integers(0, 1 << 16))))

    ego_mover = _Mover(ego_path, ego_s0, ego_v * 0.8, ego_v, EGO_SIZE[0] / 2, EGO_SIZE[1] / 2, False, ego_junctions)
    movers = movers_ped + [ego_mover] + movers_veh
    states = _simulate(movers, n_samples)
    n_ped = len(movers_ped)
    ego = states[n_ped, :, :3].copy()
    agents: list[AgentTrack] = []
    for meta, st_ in zip(ped_meta, states[:n_ped]):
        agents.append(AgentTrack(meta[0], meta[1], meta[2], meta[3], st_, meta[4], meta[5]))
    for meta, st_ in zip(veh_meta, states[n_ped + 1:]):
        agents.append(AgentTrack(meta[0], meta[1], meta[2], meta[3], st_, meta[4], meta[5]))
    agents += static_tracks
    return SceneSim(scene_index, ego, agents, bounds)


_STAGED_ZONE_LENGTH = 18.0
_STAGED_ROW_LENGTH = 28.0


def _staged_strips(world: World, route_pts: np.ndarray, bounds: tuple[float, float, float, float]
                   ) -> dict[tuple[int, float], tuple[float, str]]:
    """The three parking strips closest to the ego route: (stretch, side) -> (axis start, kind); kinds are a
    construction ``zone``, a cone + barrier ``row`` and a parked ``trailer``.

    The staged item is centred on the strip point nearest to the route (clamped into the strip)."""
    ranked = []
    for st in world.stretches:
        m0, m1 = st.marking_range
        for side in (1.0, -1.0):
            lat = side * (st.road.half_width - PARKING_WIDTH / 2)
            a, b = st.point(m0, lat), st.point(m1, lat)
            if not _near(np.stack([a, b]), bounds).any():
                continue
            d = b - a
            t = np.clip(((route_pts - a) @ d) / float(d @ d), 0.0, 1.0)
            dist = np.hypot(*(a + t[:, None] * d - route_pts).T)
            k = int(np.argmin(dist))
            ranked.append((float(dist[k]), st.index, side, m0 + float(t[k]) * (m1 - m0), m0, m1))
    ranked.sort()
    out: dict[tuple[int, float], tuple[float, str]] = {}
    for kind, length in (("zone", _STAGED_ZONE_LENGTH + 4.0), ("row", _STAGED_ROW_LENGTH), ("trailer", 16.0)):
        for dist, si, side, centre, m0, m1 in ranked:
            if (si, side) in out or m1 - m0 < length + 4.0 or dist > 30.0:
                continue
            start = float(np.clip(centre - length / 2, m0 + 2.0, m1 - length - 2.0))
            out[(si, side)] = (start, kind)
            break
    return out


def _ped_route(rng: np.random.Generator, world: World, edge: PedEdge, length: float) -> Polyline:
    by_start: dict[int, list[PedEdge]] = {}
    for e in world.ped_edges:
        by_start.setdefault(e.a, []).append(e)
    pieces, total, cur = [edge.path.points], edge.path.length, edge
    while total < length + edge.path.length:
        options = [e for e in by_start[cur.b] if e.b != cur.a] or by_start[cur.b]
        cur = options[int(rng.choice(len(options)))]
        pieces.append(cur.path.points[1:])
        total += cur.path.length
    return Polyline(np.concatenate(pieces))


def _construction_zone(rng: np.random.Generator, st: Stretch, start: float, length: float, lat: float,
                       side: float, travel_yaw: float, n: int, k0: int) -> list[AgentTrack]:
    """Barriers along the lane edge of a parking-strip section, cones at both ends, a construction vehicle and
    a worker inside."""
    out: list[AgentTrack] = []
    axis_yaw = 0.0 if st.road.axis == 0 else math.pi / 2
    edge_lat = lat - side * (PARKING_WIDTH / 2 - 0.35)
    size_b = _sample_size(rng, "movable_object.barrier")
    step = float(size_b[0]) + 0.15
    for b in range(int(length // step)):
        p = st.point(start + (b + 0.5) * step, edge_lat)
        out.append(AgentTrack(f"barrier:{k0 + len(out)}", "movable_object.barrier", size_b.copy(), "static",
                              _static_states(n, p[0], p[1], axis_yaw + math.pi / 2), False, 0))
    for c in (start - 1.0, start + length + 1.0):
        for dl in (0.0, side * 1.2):
            p = st.point(c, edge_lat + dl)
            out.append(AgentTrack(f"cone:{k0 + len(out)}", "movable_object.trafficcone",
                                  _sample_size(rng, "movable_object.trafficcone"), "static",
                                  _static_states(n, p[0], p[1], float(rng.uniform(-np.pi, np.pi))), False, 0))
    size_v = _sample_size(rng, "vehicle.construction")
    if size_v[1] < length - 2.0:
        p = st.point(start + length / 2, lat + side * 0.6)  # clear of the barriers, 0.5 m over the curb
        out.append(AgentTrack(f"construction:{k0 + len(out)}", "vehicle.construction", size_v, "parked",
                              _static_states(n, p[0], p[1], travel_yaw), False, int(rng.integers(0, 1 << 16))))
    p = st.point(start + 1.5, lat + side * 0.5)
    size_w = _sample_size(rng, "human.pedestrian.construction_worker")
    out.append(AgentTrack(f"worker:{k0 + len(out)}", "human.pedestrian.construction_worker", size_w, "standing",
                          _static_states(n, p[0], p[1], float(rng.uniform(-np.pi, np.pi))), False, 0))
    return out


def _cone_row(rng: np.random.Generator, st: Stretch, start: float, end: float, lat: float, n: int, k0: int,
              axis_yaw: float, occupied: list, with_barriers: bool = False) -> list[AgentTrack]:
    """3-6 cones 2.5 m apart along a parking strip from ``start``, then (always if ``with_barriers``, else half of
    the time) 2-4 barriers; nothing beyond ``end`` (axis coordinate)."""
    out = []
    for c in range(int(rng.integers(3, 7))):
        p = st.point(start + c * 2.5, lat + float(rng.normal(0, 0.1)))
        if not all(np.hypot(*(p - q)) > 0.5 + rq for q, rq in occupied):
            continue
        out.append(AgentTrack(f"cone:{k0 + len(out)}", "movable_object.trafficcone",
                              _sample_size(rng, "movable_object.trafficcone"), "static",
                              _static_states(n, p[0], p[1], axis_yaw), False, 0))
    if with_barriers or rng.random() < 0.5:
        size_b = _sample_size(rng, "movable_object.barrier")
        for b in range(int(rng.integers(2, 5))):
            along = start + 16.0 + b * (size_b[0] + 0.2)
            if along + size_b[0] / 2 > end:
                break
            p = st.point(along, lat)
            if not all(np.hypot(*(p - q)) > 1.3 + rq for q, rq in occupied):
                continue
            out.append(AgentTrack(f"barrier:{k0 + len(out)}", "movable_object.barrier", size_b.copy(), "static",
                                  _static_states(n, p[0], p[1], axis_yaw + math.pi / 2), False, 0))
    return out
