"""Fast renderer of the synthetic world: 6 nuScenes-like cameras (RGB + dense depth) and a LIDAR_TOP sweep.

Frames and units
* Global (map) frame: x east, y north, z up, metres; the ground is z = 0.
* Ego frame: x forward, y left, z up; the ego pose is (x, y, yaw) on the ground (z = 0).
* Camera frame: x right, y down, z forward (OpenCV / nuScenes). Pixel (u, v) = (column, row); integer coordinates
  are pixel centres. ``depth`` is the camera z of the surface seen by a pixel, in metres (inf for sky).
* LiDAR frame (LIDAR_TOP): x = ego right, y = ego forward, z up (yaw -90 degrees, as in nuScenes).

Method: the ground is one perspective warp per camera of a top-down texture painted from the map primitives (so the
painted markings and the map JSON cannot disagree), blended with a 4x coarser copy far away against aliasing, and
fogged. Boxes (annotated agents and unannotated buildings) are drawn face by face with near-plane clipping,
Lambert shading and a real z-buffer (per-face affine inverse depth), plus "decals" (windows, wheels, stripes) drawn
on the faces. Agents cast a blurred contact shadow. The LiDAR is an analytic ray cast against the ground and the
boxes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from beverse.synth.geometry import box_corners
from beverse.synth.world import CROSSING_WIDTH, DASH_GAP, DASH_LENGTH, PARKING_WIDTH, SIDEWALK_WIDTH, World

__all__ = [
    "FULL_RESOLUTION", "NEAR_PLANE", "LIDAR_TRANSLATION", "LIDAR_YAW", "CHANNEL_ORDER",
    "Camera", "camera_rig", "yaw_matrix", "quaternion_from_matrix", "Look", "agent_look", "building_look",
    "BoxSet", "GroundTexture", "paint_ground", "CameraImage", "Renderer", "lidar_sweep",
]

FULL_RESOLUTION = (1600, 900)
"""The nuScenes camera resolution (W, H) the rig's intrinsics are given for."""
NEAR_PLANE = 0.1
"""Near clipping plane (m, camera z)."""
LIDAR_TRANSLATION = (0.986, 0.0, 1.840)
LIDAR_YAW = -math.pi / 2
CHANNEL_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
"""Order in which the rig is returned (clockwise from the front)."""

# channel -> (translation cam -> ego (m), yaw (deg), fx, cx, cy at 1600x900); square pixels (fy = fx)
_RIG: dict[str, tuple[tuple[float, float, float], float, float, float, float]] = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 1266.0, 816.0, 492.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.0, 808.0, 496.0),
    "CAM_BACK_RIGHT": ((1.03, -0.48, 1.57), -110.0, 1259.0, 807.0, 501.0),
    "CAM_BACK": ((0.03, 0.0, 1.58), 180.0, 809.0, 829.0, 481.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.0, 792.0, 492.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.0, 827.0, 450.0),
}

_SUN = np.array([-0.35, -0.45, 0.82]) / np.linalg.norm([-0.35, -0.45, 0.82])
_SKY_HORIZON = np.array([206.0, 214.0, 222.0])
_SKY_ZENITH = np.array([110.0, 150.0, 205.0])
_GRASS = (78, 112, 62)
_SIDEWALK = (168, 163, 154)
_ASPHALT = (74, 74, 77)
_CURB = (196, 196, 190)
_WHITE = (236, 236, 232)
_YELLOW = (232, 186, 42)
_FOG_START, _FOG_SCALE = 25.0, 120.0


# ----------------------------------------------------------------------------------------------------------------
# cameras


def yaw_matrix(yaw: float) -> np.ndarray:
    """3x3 rotation about +z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) with w >= 0 of a 3x3 rotation matrix."""
    m = np.asarray(r, float)
    tr = np.trace(m)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = ((m[k, j] - m[j, k]) / s, *v)
    q = np.array(q) / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return tuple(float(x) for x in q)  # type: ignore[return-value]


@dataclass(frozen=True)
class Camera:
    """A camera of the rig: ``intrinsic`` (3x3) at the stored image size; ``rotation`` / ``translation``:
    camera -> ego (column vectors, p_ego = R p_cam + t)."""

    channel: str
    intrinsic: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    width: int
    height: int


def camera_rig(width: int = 704, height: int = 396) -> tuple[Camera, ...]:
    """The 6 nuScenes-like cameras with intrinsics scaled from 1600x900 to ``width`` x ``height``.

    Cameras are level (no pitch / roll); their rotation is Rz(yaw) times the CAM_FRONT rotation
    (w, x, y, z) = (0.5, -0.5, 0.5, -0.5), i.e. camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
    """
    sx, sy = width / FULL_RESOLUTION[0], height / FULL_RESOLUTION[1]
    front = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cams = []
    for ch in CHANNEL_ORDER:
        t, yaw, f, cx, cy = _RIG[ch]
        k = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        cams.append(Camera(ch, k, yaw_matrix(math.radians(yaw)) @ front, np.array(t), width, height))
    return tuple(cams)


# ----------------------------------------------------------------------------------------------------------------
# looks

Rects = np.ndarray
"""(K, 4) rectangles (u0, u1, v0, v1) in face coordinates: u in [0, 1] across the face, v in [0, 1] upwards
(side faces: u from the rear to the front; top: u along the length from the rear, v across from the right)."""


@dataclass(frozen=True)
class Look:
    """Appearance of a box: base RGB colour and decals per face kind ('side', 'front', 'back', 'top')."""

    colour: tuple[float, float, float]
    decals: dict[str, tuple[tuple[tuple[float, float, float], Rects], ...]]
    top_colour: tuple[float, float, float] | None = None


def _r(*rects: tuple[float, float, float, float]) -> np.ndarray:
    return np.array(rects, float).reshape(-1, 4)


_CAR_COLOURS = ((226, 226, 224), (170, 172, 176), (34, 35, 38), (168, 32, 30), (38, 70, 150), (84, 86, 90),
                (192, 176, 140), (36, 98, 62), (120, 20, 40), (210, 120, 20))
_GLASS = (48, 58, 70)
_TYRE = (22, 22, 24)
_SHIRTS = ((200, 40, 40), (40, 90, 190), (230, 200, 60), (60, 150, 80), (235, 235, 235), (150, 60, 150),
           (240, 130, 40), (40, 40, 44))
_PANTS = ((30, 34, 60), (36, 36, 38), (120, 100, 70), (70, 74, 80))
_SKIN = (196, 150, 120)
_BUILDING_COLOURS = ((150, 146, 138), (176, 160, 132), (128, 88, 70), (110, 116, 124), (190, 186, 176),
                     (96, 102, 96), (160, 120, 96), (140, 150, 162))


def agent_look(category: str, style: int, has_rider: bool) -> Look:
    """Class-specific appearance of an annotated agent (nuScenes category name), varied by ``style``."""
    if category == "vehicle.car":
        col = _CAR_COLOURS[style % len(_CAR_COLOURS)]
        side = ((_GLASS, _r((0.24, 0.78, 0.56, 0.9))), (_TYRE, _r((0.12, 0.27, 0.0, 0.3), (0.73, 0.88, 0.0, 0.3))))
        front = ((_GLASS, _r((0.08, 0.92, 0.58, 0.9))), ((240, 236, 205), _r((0.06, 0.22, 0.36, 0.46),
                                                                            (0.78, 0.94, 0.36, 0.46))),
                 (_TYRE, _r((0.3, 0.7, 0.05, 0.22))))
        back = ((_GLASS, _r((0.12, 0.88, 0.6, 0.88))), ((200, 20, 22), _r((0.04, 0.2, 0.4, 0.52),
                                                                          (0.8, 0.96, 0.4, 0.52))))
        top = ((_GLASS, _r((0.55, 0.72, 0.05, 0.95))),)
        return Look(col, {"side": side, "front": front, "back": back, "top": top})
    if category == "vehicle.truck":
        cargo = ((236, 236, 232), (200, 200, 196), (214, 120, 30), (60, 90, 140))[style % 4]
        cab = ((190, 30, 30), (40, 70, 150), (236, 236, 232), (40, 40, 44))[(style // 4) % 4]
        side = ((cab, _r((0.8, 1.0, 0.0, 0.78))), (_GLASS, _r((0.84, 0.98, 0.5, 0.72))),
                ((40, 40, 42), _r((0.0, 0.8, 0.0, 0.16))),
                (_TYRE, _r((0.06, 0.16, 0.0, 0.15), (0.2, 0.3, 0.0, 0.15), (0.84, 0.94, 0.0, 0.15))))
        front = ((cab, _r((0.0, 1.0, 0.0, 0.78))), (_GLASS, _r((0.08, 0.92, 0.45, 0.72))),
                 ((240, 236, 205), _r((0.05, 0.2, 0.18, 0.26), (0.8, 0.95, 0.18, 0.26))))
        back = ((90, 90, 92), _r((0.49, 0.51, 0.15, 0.98))), ((200, 20, 22), _r((0.03, 0.13, 0.1, 0.16),
                                                                                 (0.87, 0.97, 0.1, 0.16)))
        return Look(cargo, {"side": side, "front": front, "back": back})
    if category.startswith("vehicle.bus"):
        col = ((38, 96, 176), (232, 232, 228), (226, 180, 30), (176, 36, 36))[style % 4]
        side = ((_GLASS, _r((0.03, 0.97, 0.45, 0.82))), ((250, 250, 250), _r((0.03, 0.97, 0.36, 0.4))),
                (_TYRE, _r((0.12, 0.2, 0.0, 0.22), (0.74, 0.82, 0.0, 0.22))))
        front = ((_GLASS, _r((0.05, 0.95, 0.32, 0.86))), ((245, 150, 20), _r((0.15, 0.85, 0.88, 0.96))))
        back = ((_GLASS, _r((0.1, 0.9, 0.6, 0.85))),)
        return Look(col, {"side": side, "front": front, "back": back}, top_colour=(200, 200, 200))
    if category == "vehicle.trailer":
        col = ((222, 222, 218), (186, 188, 190), (150, 40, 30))[style % 3]
        side = (((34, 34, 36), _r((0.0, 1.0, 0.0, 0.26))), ((60, 110, 170), _r((0.05, 0.95, 0.55, 0.6))),
                (_TYRE, _r((0.05, 0.14, 0.0, 0.24), (0.16, 0.25, 0.0, 0.24))))
        ends = (((34, 34, 36), _r((0.0, 1.0, 0.0, 0.26))),)
        return Look(col, {"side": side, "front": ends, "back": ends})
    if category == "vehicle.construction":
        col = (232, 170, 24)
        side = (((30, 30, 32), _r((0.0, 1.0, 0.0, 0.24))), (_GLASS, _r((0.5, 0.78, 0.55, 0.88))),
                ((30, 30, 32), _r((0.08, 0.16, 0.24, 0.5), (0.3, 0.38, 0.24, 0.5))))
        front = (((30, 30, 32), _r((0.0, 1.0, 0.0, 0.24))), (_GLASS, _r((0.3, 0.7, 0.55, 0.88))),
                 ((30, 30, 32), _r((0.0, 0.12, 0.24, 0.32), (0.24, 0.36, 0.24, 0.32), (0.48, 0.6, 0.24, 0.32),
                                   (0.72, 0.84, 0.24, 0.32))))
        return Look(col, {"side": side, "front": front, "back": front[:1]}, top_colour=(60, 60, 62))
    if category.startswith("human.pedestrian"):
        if category.endswith("construction_worker"):
            shirt, pants = (246, 196, 20), _PANTS[1]
        else:
            shirt, pants = _SHIRTS[style % len(_SHIRTS)], _PANTS[(style // 8) % len(_PANTS)]
        hair = ((40, 30, 24), (90, 60, 30), (20, 20, 20), (150, 120, 80))[style % 4]
        band = ((pants, _r((0.0, 1.0, 0.0, 0.47))), (_SKIN, _r((0.0, 1.0, 0.86, 1.0))))
        back = ((pants, _r((0.0, 1.0, 0.0, 0.47))), (hair, _r((0.0, 1.0, 0.86, 1.0))))
        return Look(shirt, {"side": band, "front": band, "back": back}, top_colour=hair)
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        frame = ((30, 30, 34), (150, 30, 30), (40, 70, 150), (200, 200, 200))[style % 4]
        if category == "vehicle.motorcycle":
            frame = ((20, 20, 22), (160, 20, 20), (30, 30, 80))[style % 3]
        wheels = (_TYRE, _r((0.0, 0.3, 0.0, 0.38), (0.7, 1.0, 0.0, 0.38)))
        if has_rider:
            rider = _SHIRTS[(style // 4) % len(_SHIRTS)]
            side = (((250, 250, 250), _r((0.3, 0.7, 0.1, 0.32))), wheels, (rider, _r((0.25, 0.7, 0.5, 0.88))),
                    (_SKIN, _r((0.35, 0.6, 0.88, 1.0))))
            ends = ((rider, _r((0.15, 0.85, 0.5, 0.88))), (_SKIN, _r((0.25, 0.75, 0.88, 1.0))),
                    (_TYRE, _r((0.35, 0.65, 0.0, 0.4))))
            return Look(frame, {"side": side, "front": ends, "back": ends}, top_colour=rider)
        return Look(frame, {"side": (((200, 200, 200), _r((0.3, 0.7, 0.15, 0.4))), wheels),
                            "front": ((_TYRE, _r((0.3, 0.7, 0.0, 0.5))),),
                            "back": ((_TYRE, _r((0.3, 0.7, 0.0, 0.5))),)})
    if category == "movable_object.trafficcone":
        band = (((246, 246, 246), _r((0.0, 1.0, 0.45, 0.62))), ((30, 30, 30), _r((0.0, 1.0, 0.0, 0.06))))
        return Look((246, 104, 20), {"side": band, "front": band, "back": band})
    if category == "movable_object.barrier":
        if style % 2 == 0:
            stripes = ((200, 30, 30), _r(*[(i / 6, (i + 1) / 6, 0.12, 0.95) for i in range(0, 6, 2)]))
            face = (stripes, ((40, 40, 40), _r((0.0, 1.0, 0.0, 0.12))))
            return Look((238, 238, 238), {"side": face, "front": face, "back": face})
        face = (((120, 120, 116), _r((0.0, 1.0, 0.0, 0.15))),)
        return Look((176, 176, 170), {"side": face, "front": face, "back": face})
    return Look((128, 128, 128), {})


def building_look(style: int, size: np.ndarray) -> Look:
    """A building: base colour, a window grid on its walls (floors 3.3 m, bays 3.2 m) and a darker roof."""
    col = _BUILDING_COLOURS[style % len(_BUILDING_COLOURS)]
    glass = (62, 74, 88) if style % 3 else (48, 52, 60)
    w, l, h = (float(x) for x in size)
    floors = max(int(h // 3.3), 1)

    def grid(length: float) -> np.ndarray:
        bays = max(int(length // 3.2), 1)
        us = (np.arange(bays) + 0.25) / bays
        vs = (np.arange(floors) * 3.3 + 1.0) / h
        uu, vv = np.meshgrid(us, vs)
        du, dv = 0.5 / bays, 1.5 / h
        return np.stack([uu.ravel(), uu.ravel() + du, vv.ravel(), np.minimum(vv.ravel() + dv, 0.98)], -1)

    dark = tuple(c * 0.6 for c in col)
    return Look(col, {"side": ((glass, grid(l)),), "front": ((glass, grid(w)),), "back": ((glass, grid(w)),),
                      "top": ()}, top_colour=dark)  # type: ignore[arg-type]


@dataclass
class BoxSet:
    """Boxes to draw: bottom centres (N, 3) global, sizes (N, 3) = (w, l, h), yaws (N,), looks, ids (N,).

    ``ids`` >= 0 identify annotated agents (visibility is counted for them); buildings use -3.
    ``shadow`` (N,) marks boxes that cast a contact shadow.
    """

    center_bottom: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    looks: list[Look]
    ids: np.ndarray
    shadow: np.ndarray

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def concat(parts: list["BoxSet"]) -> "BoxSet":
        parts = [p for p in parts if len(p)]
        if not parts:
            z = np.zeros((0, 3))
            return BoxSet(z, z.copy(), np.zeros(0), [], np.zeros(0, int), np.zeros(0, bool))
        return BoxSet(np.concatenate([p.center_bottom for p in parts]), np.concatenate([p.size for p in parts]),
                      np.concatenate([p.yaw for p in parts]), sum((p.looks for p in parts), []),
                      np.concatenate([p.ids for p in parts]), np.concatenate([p.shadow for p in parts]))


# ----------------------------------------------------------------------------------------------------------------
# ground texture


@dataclass
class GroundTexture:
    """Top-down RGB texture of the ground. Pixel (col, row) shows the global point (x0 + col * res, y1 - row * res);
    ``far`` is the same area at ``4 * res``, pre-filtered."""

    near: np.ndarray
    far: np.ndarray
    x0: float
    y1: float
    res: float

    def affine(self, far: bool = False) -> np.ndarray:
        """3x3 map from texture pixel (col, row, 1) to global (x, y, 1)."""
        r = self.res * (4 if far else 1)
        return np.array([[r, 0.0, self.x0], [0.0, -r, self.y1], [0.0, 0.0, 1.0]])


class _Painter:
    def __init__(self, img: np.ndarray, x0: float, y1: float, res: float):
        self.img, self.x0, self.y1, self.res = img, x0, y1, res

    def px(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, float)
        uv = np.stack([(p[..., 0] - self.x0) / self.res, (self.y1 - p[..., 1]) / self.res], -1)
        return np.round(uv * 8).astype(np.int32)

    def fill(self, polys: list[np.ndarray], colour: tuple[int, int, int]) -> None:
        if polys:
            cv2.fillPoly(self.img, [self.px(p) for p in polys], colour, lineType=cv2.LINE_AA, shift=3)

    def strip(self, a: np.ndarray, b: np.ndarray, width: float, colour: tuple[int, int, int]) -> None:
        """Filled rectangle of ``width`` m centred on segment a-b."""
        self.fill([_segment_rect(a, b, width)], colour)


def _segment_rect(a: np.ndarray, b: np.ndarray, width: float) -> np.ndarray:
    d = b - a
    n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9) * width / 2
    return np.stack([a - n, b - n, b + n, a + n])


def _dash_segments(points: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Dash pieces (DASH_LENGTH on, DASH_GAP off, starting with a dash) along a straight polyline."""
    a, b = points[0], points[-1]
    length = float(np.hypot(*(b - a)))
    u = (b - a) / max(length, 1e-9)
    out, s = [], 0.0
    while s < length:
        e = min(s + DASH_LENGTH, length)
        out.append((a + u * s, a + u * e))
        s += DASH_LENGTH + DASH_GAP
    return out


def paint_ground(world: World, bounds: tuple[float, float, float, float], seed: int, res: float = 0.1) -> GroundTexture:
    """Paint the ground of ``bounds`` = (x0, y0, x1, y1) (global m) at ``res`` m/px: grass, sidewalks with curbs,
    asphalt, zebra crossings, double yellow road dividers and dashed white lane dividers (from the map primitives).
    """
    x0, y0, x1, y1 = bounds
    w, h = int(math.ceil((x1 - x0) / res)) + 1, int(math.ceil((y1 - y0) / res)) + 1
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _GRASS
    p = _Painter(img, x0, y1, res)
    net = world.network_rect
    sw = SIDEWALK_WIDTH
    outer = np.array([net[0] + (-sw, -sw), net[1] + (sw, -sw), net[2] + (sw, sw), net[3] + (-sw, sw)])
    p.fill([outer], _SIDEWALK)
    p.fill([net], _ASPHALT)
    for blk in world.blocks:
        p.fill([blk], _SIDEWALK)
        inner = np.array([blk[0] + (sw, sw), blk[1] + (-sw, sw), blk[2] + (-sw, -sw), blk[3] + (sw, -sw)])
        p.fill([inner], _GRASS)
    # parking strips: slightly lighter asphalt
    strips = []
    for st in world.stretches:
        hw = st.road.half_width
        for side in (1.0, -1.0):
            a = st.point(st.lo, side * (hw - PARKING_WIDTH / 2))
            b = st.point(st.hi, side * (hw - PARKING_WIDTH / 2))
            strips.append(_segment_rect(a, b, PARKING_WIDTH))
    p.fill(strips, (82, 82, 84))
    for b in world.buildings:
        c, (bw, bl, _) = b.center, b.size
        p.fill([np.array([c + (-bl / 2, -bw / 2), c + (bl / 2, -bw / 2), c + (bl / 2, bw / 2), c + (-bl / 2, bw / 2)])],
               (60, 60, 60))
    # curbs along every road edge (on the sidewalk side)
    rings = [net] + list(world.blocks)
    for ring in rings:
        inward = 1.0 if ring is not net else -1.0
        for k in range(4):
            a, b = ring[k], ring[(k + 1) % 4]
            d = (b - a) / np.hypot(*(b - a))
            n = np.array([-d[1], d[0]]) * inward * 0.12
            p.strip(a + n, b + n, 0.24, _CURB)
    # zebra crossings: 0.5 m bars along the road, 0.5 m apart, across the whole road
    bars = []
    for cr in world.crossings:
        c = cr.polygon.mean(axis=0)
        f = np.array([math.cos(cr.heading), math.sin(cr.heading)])
        r = np.array([-f[1], f[0]])
        half_across = float(np.hypot(*(cr.polygon[3] - cr.polygon[0]))) / 2
        for t in np.arange(-half_across + 0.5, half_across - 0.4, 1.0):
            a, b = c + r * (t + 0.25) - f * CROSSING_WIDTH / 2, c + r * (t + 0.25) + f * CROSSING_WIDTH / 2
            bars.append(_segment_rect(a, b, 0.5))
    p.fill(bars, _WHITE)
    yellow = []
    for dv in world.road_dividers:
        a, b = dv.points[0], dv.points[-1]
        d = (b - a) / np.hypot(*(b - a))
        n = np.array([-d[1], d[0]])
        yellow += [_segment_rect(a + n * 0.11, b + n * 0.11, 0.12), _segment_rect(a - n * 0.11, b - n * 0.11, 0.12)]
    p.fill(yellow, _YELLOW)
    dashes = [_segment_rect(a, b, 0.15) for dv in world.lane_dividers for a, b in _dash_segments(dv.points)]
    p.fill(dashes, _WHITE)
    # grain: fine noise plus a low-frequency tone variation
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6A0D]))
    grain = rng.integers(-4, 5, size=(h, w), dtype=np.int16)
    low = cv2.resize(rng.normal(0.0, 4.0, size=(h // 64 + 2, w // 64 + 2)).astype(np.float32), (w, h),
                     interpolation=cv2.INTER_CUBIC).astype(np.int16)
    out = img.astype(np.int16) + (grain + low)[..., None]
    near = np.clip(out, 0, 255).astype(np.uint8)
    far = cv2.resize(near, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
    return GroundTexture(near, cv2.GaussianBlur(far, (3, 3), 0.8), x0, y1, res)


# ----------------------------------------------------------------------------------------------------------------
# frame rendering

# face kind, corner indices (origin, u end, v end, the 4th), outward normal in the box frame (length x, width y)
_FACES = (
    ("side", (7, 3, 4, 0), (0.0, 1.0, 0.0)),
    ("side", (6, 2, 5, 1), (0.0, -1.0, 0.0)),
    ("front", (2, 3, 1, 0), (1.0, 0.0, 0.0)),
    ("back", (7, 6, 4, 5), (-1.0, 0.0, 0.0)),
    ("top", (5, 1, 4, 0), (0.0, 0.0, 1.0)),
)


@dataclass
class CameraImage:
    """One rendered camera: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (inf = sky), and per row of
    the drawn :class:`BoxSet`: ``visible_px`` (pixels it owns after occlusion) and ``silhouette_px`` (pixels of its
    unoccluded silhouette), both counted inside this image."""

    channel: str
    rgb: np.ndarray
    depth: np.ndarray
    visible_px: np.ndarray
    silhouette_px: np.ndarray


class _CameraState:
    """Per-camera constants: pixel grids, ground depth / distance, sky and fog images."""

    def __init__(self, cam: Camera):
        self.cam = cam
        h, w = cam.height, cam.width
        k = cam.intrinsic
        self.fx, self.fy, self.cx, self.cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        self.u, self.v = u, v
        rays = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        ego_rays = rays @ cam.rotation.T.astype(np.float32)
        rz = ego_rays[..., 2]
        ground = rz < -1e-6
        height = float(cam.translation[2])
        with np.errstate(divide="ignore"):
            depth = np.where(ground, height / np.maximum(-rz, 1e-9), np.inf).astype(np.float32)
        self.ground_depth = depth
        dist = depth * np.hypot(ego_rays[..., 0], ego_rays[..., 1])
        self.ground_mask = ground
        fog = 1.0 - np.exp(-np.maximum(np.where(ground, dist, 1e9) - _FOG_START, 0.0) / _FOG_SCALE)
        self.fog = fog.astype(np.float32)[..., None]
        self.far_w = np.clip((np.where(ground, dist, 1e9) - 10.0) / 18.0, 0.0, 1.0).astype(np.float32)[..., None]
        elev = np.clip(rz / np.linalg.norm(ego_rays, axis=-1), 0.0, 1.0)[..., None]
        sky = _SKY_HORIZON + (_SKY_ZENITH - _SKY_HORIZON) * np.sqrt(elev / 0.6).clip(0, 1)
        self.sky = sky.astype(np.float32)
        self.fog_colour = _SKY_HORIZON.astype(np.float32)


def _clip_near(poly: np.ndarray, near: float = NEAR_PLANE) -> np.ndarray:
    """Sutherland-Hodgman clip of a 3D polygon (k, 3) against camera z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders frames of one scene: the ground texture and the cameras are fixed, boxes change per frame."""

    def __init__(self, cameras: tuple[Camera, ...], ground: GroundTexture, max_distance: float = 140.0):
        self.cameras = cameras
        self.ground = ground
        self.max_distance = max_distance
        self.states = [_CameraState(c) for c in cameras]

    def render(self, ego_pose: np.ndarray, boxes: BoxSet) -> list[CameraImage]:
        """Render all cameras for the ego pose (x, y, yaw) (global frame, on the ground)."""
        ego_r = yaw_matrix(float(ego_pose[2]))
        ego_t = np.array([ego_pose[0], ego_pose[1], 0.0])
        corners = box_corners(boxes.center_bottom, boxes.size, boxes.yaw) if len(boxes) else np.zeros((0, 8, 3))
        out = []
        for st in self.states:
            r_cg = st.cam.rotation.T @ ego_r.T  # global -> camera
            t_cg = -r_cg @ ego_t - st.cam.rotation.T @ st.cam.translation
            out.append(self._render_camera(st, r_cg, t_cg, boxes, corners))
        return out

    def _ground(self, st: _CameraState, r_cg: np.ndarray, t_cg: np.ndarray) -> np.ndarray:
        k = st.cam.intrinsic
        base = k @ np.column_stack([r_cg[:, 0], r_cg[:, 1], t_cg])
        size = (st.cam.width, st.cam.height)
        imgs = []
        for far, tex in ((False, self.ground.near), (True, self.ground.far)):
            hmat = base @ self.ground.affine(far)
            imgs.append(cv2.warpPerspective(tex, hmat, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                            borderValue=_GRASS).astype(np.float32))
        g = imgs[0] + (imgs[1] - imgs[0]) * st.far_w
        g = g + (st.fog_colour - g) * st.fog
        return np.where(st.ground_mask[..., None], g, st.sky)

    def _render_camera(self, st: _CameraState, r_cg: np.ndarray, t_cg: np.ndarray, boxes: BoxSet,
                       corners: np.ndarray) -> CameraImage:
        cam = st.cam
        h, w = cam.height, cam.width
        rgb = self._ground(st, r_cg, t_cg)
        zbuf = st.ground_depth.copy()
        ids = np.full((h, w), -1, np.int32)
        n = len(boxes)
        visible = np.zeros(n, np.int64)
        silhouette = np.zeros(n, np.int64)
        if n:
            cc = corners @ r_cg.T + t_cg  # (N, 8, 3) camera frame
            zmax = cc[..., 2].max(axis=1)
            dist = np.linalg.norm(cc.mean(axis=1), axis=1)
            cand = np.nonzero((zmax > NEAR_PLANE) & (dist < self.max_distance))[0]
            keep = []
            for b in cand:
                pts = cc[b]
                front = pts[pts[:, 2] > NEAR_PLANE]
                uv = front[:, :2] / front[:, 2:3] * (st.fx, st.fy) + (st.cx, st.cy)
                if (pts[:, 2] <= NEAR_PLANE).any():
                    keep.append(b)  # straddles the camera plane: test after clipping
                elif uv[:, 0].max() >= 0 and uv[:, 0].min() < w and uv[:, 1].max() >= 0 and uv[:, 1].min() < h:
                    keep.append(b)
            shadow = np.zeros((h, w), np.uint8)
            for b in keep:
                if boxes.shadow[b]:
                    self._shadow(st, shadow, cc[b], r_cg, boxes.size[b])
            if shadow.any():
                shadow = cv2.GaussianBlur(shadow, (0, 0), 2.0)
                rgb *= (1.0 - 0.5 / 255.0 * shadow.astype(np.float32))[..., None]
            rgb_u8 = np.clip(rgb, 0, 255).astype(np.uint8)
            for b in keep:
                silhouette[b] = self._draw_box(st, rgb_u8, zbuf, ids, b, cc[b], r_cg, boxes)
            drawn = ids >= 0
            if drawn.any():
                visible = np.bincount(ids[drawn], minlength=n).astype(np.int64)
        else:
            rgb_u8 = np.clip(rgb, 0, 255).astype(np.uint8)
        return CameraImage(cam.channel, rgb_u8, zbuf, visible, silhouette)

    def _project(self, st: _CameraState, pts: np.ndarray) -> np.ndarray:
        return pts[..., :2] / pts[..., 2:3] * (st.fx, st.fy) + (st.cx, st.cy)

    def _shadow(self, st: _CameraState, canvas: np.ndarray, cc: np.ndarray, r_cg: np.ndarray, size: np.ndarray) -> None:
        bottom = cc[[2, 3, 7, 6]]  # front-right, front-left, rear-left, rear-right (camera frame, z = 0 plane)
        centre = bottom.mean(axis=0)
        grown = centre + (bottom - centre) * (1.0 + 0.5 / max(float(min(size[0], size[1])), 0.3))
        poly = grown if (grown[:, 2] > NEAR_PLANE).all() else _clip_near(grown)
        if len(poly) < 3:
            return
        uv = self._project(st, poly)
        if np.abs(uv).max() > 1e5:
            return
        cv2.fillPoly(canvas, [np.round(uv * 16).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=4)

    def _draw_box(self, st: _CameraState, rgb: np.ndarray, zbuf: np.ndarray, ids: np.ndarray, b: int,
                  cc: np.ndarray, r_cg: np.ndarray, boxes: BoxSet) -> int:
        """Draw the camera-facing faces of box ``b`` (corners ``cc`` in the camera frame); returns the pixel count
        of its unoccluded silhouette in this image."""
        look = boxes.looks[b]
        yaw = float(boxes.yaw[b])
        c, s = math.cos(yaw), math.sin(yaw)
        box_id = b  # the id buffer holds BoxSet rows
        dist = float(np.linalg.norm(cc.mean(axis=0)))
        fog = 1.0 - math.exp(-max(dist - _FOG_START, 0.0) / _FOG_SCALE)
        total = 0
        for kind, (io, iu, iv, i4), nrm in _FACES:
            n_glob = np.array([c * nrm[0] - s * nrm[1], s * nrm[0] + c * nrm[1], nrm[2]])
            n_cam = r_cg @ n_glob
            poly = cc[[io, iu, i4, iv]]
            npd = float(n_cam @ poly[0])
            if npd >= -1e-9:
                continue  # back face (or edge-on)
            shade = 0.58 + 0.42 * max(0.0, float(n_glob @ _SUN))
            base = look.top_colour if (kind == "top" and look.top_colour is not None) else look.colour
            region = self._fill_face(st, rgb, zbuf, ids, poly, n_cam, npd, self._tint(base, shade, fog, st), box_id)
            if region is None:
                continue
            (y0, y1, x0, x1), win, count = region
            total += count
            if not win.any():
                continue
            origin, du, dv = cc[io], cc[iu] - cc[io], cc[iv] - cc[io]
            for colour, rects in look.decals.get(kind, ()):
                if len(rects) == 0:
                    continue
                quads = np.stack([rects[:, [0, 2]], rects[:, [1, 2]], rects[:, [1, 3]], rects[:, [0, 3]]], 1)
                pts3 = origin + quads[..., :1] * du + quads[..., 1:] * dv  # (K, 4, 3)
                polys = []
                ok = (pts3[..., 2] > NEAR_PLANE).all(axis=1)
                if ok.any():
                    uv = self._project(st, pts3[ok]) - (x0, y0)
                    polys += list(np.round(uv * 16).astype(np.int32))
                for q in pts3[~ok]:
                    qc = _clip_near(q)
                    if len(qc) >= 3:
                        polys.append(np.round((self._project(st, qc) - (x0, y0)) * 16).astype(np.int32))
                if not polys:
                    continue
                dmask = np.zeros(win.shape, np.uint8)
                cv2.fillPoly(dmask, polys, 1, lineType=cv2.LINE_8, shift=4)
                sel = win & dmask.view(bool)
                rgb[y0:y1, x0:x1][sel] = self._tint(colour, shade, fog, st)
        return total

    @staticmethod
    def _tint(colour: tuple[float, float, float], shade: float, fog: float, st: _CameraState) -> np.ndarray:
        col = np.asarray(colour, np.float32) * shade
        col = col + (st.fog_colour - col) * fog
        return np.clip(col, 0, 255).astype(np.uint8)

    def _fill_face(self, st: _CameraState, rgb: np.ndarray, zbuf: np.ndarray, ids: np.ndarray, poly: np.ndarray,
                   n_cam: np.ndarray, npd: float, colour: np.ndarray, box_id: int):
        """z-buffered fill of one planar face; returns ((y0, y1, x0, x1), winning mask, silhouette count) or None."""
        if not (poly[:, 2] > NEAR_PLANE).all():
            poly = _clip_near(poly)
            if len(poly) < 3:
                return None
        uv = self._project(st, poly)
        h, w = zbuf.shape
        x0, x1 = max(int(math.floor(uv[:, 0].min())), 0), min(int(math.ceil(uv[:, 0].max())) + 1, w)
        y0, y1 = max(int(math.floor(uv[:, 1].min())), 0), min(int(math.ceil(uv[:, 1].max())) + 1, h)
        if x0 >= x1 or y0 >= y1:
            return None
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(mask, [np.round((uv - (x0, y0)) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        m = mask.view(bool)
        count = int(np.count_nonzero(m))
        if count == 0:
            return None
        a = n_cam[0] / st.fx / npd
        bb = n_cam[1] / st.fy / npd
        c0 = (n_cam[2] - n_cam[0] * st.cx / st.fx - n_cam[1] * st.cy / st.fy) / npd
        inv = a * st.u[y0:y1, x0:x1] + bb * st.v[y0:y1, x0:x1] + np.float32(c0)
        depth = 1.0 / np.maximum(inv, 1e-4)
        zr = zbuf[y0:y1, x0:x1]
        win = m & (depth < zr)
        zr[win] = depth[win]
        rgb[y0:y1, x0:x1][win] = colour
        ids[y0:y1, x0:x1][win] = box_id
        return (y0, y1, x0, x1), win, count


# ----------------------------------------------------------------------------------------------------------------
# lidar


def lidar_sweep(lidar_to_global: np.ndarray, boxes: BoxSet, n_beams: int = 32, n_azimuth: int = 360,
                max_range: float = 70.0) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one sweep; returns points (M, 5) float32 = (x, y, z, intensity, ring) in the LiDAR frame and the
    index (M,) of the box each point hit (-1 = ground).

    Beams span elevations -30.67 .. +10.67 degrees (HDL-32E-like), azimuths uniform over 360 degrees.
    """
    elev = np.radians(np.linspace(-30.67, 10.67, n_beams))
    az = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
    ee, aa = np.meshgrid(elev, az, indexing="ij")
    d_l = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(n_beams), n_azimuth).astype(np.float32)
    rot, origin = lidar_to_global[:3, :3], lidar_to_global[:3, 3]
    d_g = d_l @ rot.T
    t_best = np.full(len(d_g), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d_g[:, 2] < -1e-9, -origin[2] / d_g[:, 2], np.inf)
    t_best = np.minimum(t_best, t_ground)
    hit = np.full(len(d_g), -1, np.int64)
    if len(boxes):
        rel = boxes.center_bottom[:, :2] - origin[:2]
        reach = np.hypot(rel[:, 0], rel[:, 1]) - np.hypot(boxes.size[:, 0], boxes.size[:, 1]) / 2
        for b in np.nonzero(reach < max_range)[0]:
            c, s = math.cos(-boxes.yaw[b]), math.sin(-boxes.yaw[b])
            rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            o = rz @ (origin - boxes.center_bottom[b])
            d = d_g @ rz.T
            w, l, h = boxes.size[b]
            lo, hi = np.array([-l / 2, -w / 2, 0.0]), np.array([l / 2, w / 2, h])
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            t = np.where(tmin > 0, tmin, np.inf)
            ok = (tmax >= tmin) & (t < t_best)
            t_best[ok] = t[ok]
            hit[ok] = b
    valid = t_best < max_range
    pts = d_l[valid] * t_best[valid][:, None]
    hit = hit[valid]
    intensity = np.where(hit >= 0, 40.0, 12.0).astype(np.float32)
    out = np.column_stack([pts.astype(np.float32), intensity, ring[valid]]).astype(np.float32)
    return out, hit
