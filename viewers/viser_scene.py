"""Draw a :class:`viewers.frame.StudioFrame` into a viser scene (a client's ``client.scene`` or ``server.scene``).

Nodes are created once and then mutated through their handles (``handle.image``, ``.points``, ``.visible``, ...,
as viser's own examples do). Each group of nodes remembers which pieces it shows (the frame's camera part, one task
layer, the timestep, the score threshold...) and is re-sent only when one of those changed; a group that is hidden
is only hidden (its content is brought up to date when it is shown again). A grid change of one task therefore
re-sends that task's nodes only; a layer toggle sends one visibility message.

Scene tree (ego frame, +z up): ``/ego/car``, ``/grid``, ``/cameras/<CAM>`` (frustum + image), ``/boxes/pred``
(solid wireframes in class colours, at most ``ViewState.max_labels`` labels ``/boxes/pred/labels/<i>`` chosen by
:func:`viewers.legend.label_selection`, ``/boxes/pred_velocity``), ``/boxes/gt`` (dashed, GT class colours:
:func:`viewers.legend.gt_class_colors`), ``/lss/points``,
``/bev/<layer>`` (textured ground planes), ``/motion/trajectories`` and ``/motion/now``, ``/probe/ray`` and
``/probe/gt``.

BEV planes: viser's ``add_image`` maps image columns to +x and rows to +y, which is exactly the BEV tensor layout
``[H = y, W = x]`` (row 0 = most negative y), so layer images are passed unchanged.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from viewers import legend as lg
from viewers.colors import class_colors, colormap, instance_colors
from viewers.ego_car import ego_car_glb
from viewers.frame import FRAME_LAYERS, TIME_LAYERS, BevLayer, Boxes, DepthProbe, StudioFrame
from viewers.geometry3d import WIREFRAME_SEGMENTS, box_wireframe_segments, matrix_to_wxyz

CATEGORICAL_LAYERS = frozenset({BevLayer.MAP_PRED, BevLayer.MAP_GT, BevLayer.MAP_DIFF, BevLayer.MOTION_SEGMENTATION,
                                BevLayer.MOTION_INSTANCES, BevLayer.MOTION_FLOW})
"""Layers whose white background is drawn transparent, so that several can be stacked."""
LAYER_HEIGHT: dict[BevLayer, float] = {l: 0.02 + 0.02 * i for i, l in enumerate(BevLayer)}
CONTINUOUS_ALPHA = 170
CAMERA_FRUSTUM_SCALE = 1.2
MAX_LABELS = 8
"""Default number of box labels (top-N by score near the ego, :func:`viewers.legend.label_selection`)."""
LABEL_MAX_DISTANCE_M = 40.0
"""Boxes farther than this from the ego (x, y) get no label."""
LABEL_MIN_SEPARATION_M = 4.0
"""Two labelled boxes are at least this far apart (x, y): labels never pile up."""


class MapMode(str, enum.Enum):
    """Which map image the "map" layer shows."""

    PRED = "pred"
    GT = "gt"
    DIFF = "diff"


MAP_LAYER_OF_MODE = {MapMode.PRED: BevLayer.MAP_PRED, MapMode.GT: BevLayer.MAP_GT, MapMode.DIFF: BevLayer.MAP_DIFF}


class Overlay(str, enum.Enum):
    """Toggleable BEV overlays of the GUI (the map one follows :class:`MapMode`)."""

    DET_HEATMAP = "det heatmap"
    MAP = "map"
    MOTION_SEGMENTATION = "motion segmentation"
    MOTION_INSTANCES = "motion instances"
    MOTION_CENTERNESS = "motion centerness"
    MOTION_FLOW = "motion flow"
    BEV_FEATURE_NORM = "BEV feature norm (present frame)"


OVERLAY_LAYER = {Overlay.DET_HEATMAP: BevLayer.DET_HEATMAP, Overlay.MOTION_SEGMENTATION: BevLayer.MOTION_SEGMENTATION,
                 Overlay.MOTION_INSTANCES: BevLayer.MOTION_INSTANCES,
                 Overlay.MOTION_CENTERNESS: BevLayer.MOTION_CENTERNESS, Overlay.MOTION_FLOW: BevLayer.MOTION_FLOW,
                 Overlay.BEV_FEATURE_NORM: BevLayer.BEV_FEATURE_NORM}


@dataclass
class ViewState:
    """Display settings of one client (nothing here needs the model to re-run)."""

    score_threshold: float = 0.3
    timestep: int = 0
    overlays: set[Overlay] = field(default_factory=lambda: {Overlay.MAP, Overlay.MOTION_INSTANCES})
    map_mode: MapMode = MapMode.PRED
    show_pred: bool = True
    show_gt: bool = True
    show_points: bool = True
    show_cameras: bool = True
    show_trajectories: bool = True
    show_labels: bool = True
    max_labels: int = MAX_LABELS
    point_size: float = 0.12

    def visible_layers(self) -> set[BevLayer]:
        out = {OVERLAY_LAYER[o] for o in self.overlays if o in OVERLAY_LAYER}
        if Overlay.MAP in self.overlays:
            out.add(MAP_LAYER_OF_MODE[self.map_mode])
        return out


def rgba_layer(layer: BevLayer, rgb: np.ndarray) -> np.ndarray:
    """RGB ``[H, W, 3]`` -> RGBA: white transparent for categorical layers, constant alpha for the others."""
    alpha = np.full(rgb.shape[:2], CONTINUOUS_ALPHA, np.uint8)
    if layer in CATEGORICAL_LAYERS:
        alpha = np.where((rgb == 255).all(-1), 0, 235).astype(np.uint8)
    return np.concatenate([rgb, alpha[..., None]], -1)


def velocity_segments(boxes: Boxes, head: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Arrows of 1 s of motion from the top of each moving box: segments ``[k, 2, 3]`` and their box index."""
    segs, owner = [], []
    for i in range(len(boxes)):
        v = boxes.velocity[i]
        speed = float(np.linalg.norm(v))
        if speed < lg.VELOCITY_ARROW_MIN_SPEED:
            continue
        start = boxes.centers[i] + np.array([0.0, 0.0, boxes.sizes[i, 2] / 2], np.float32)
        d = np.array([v[0], v[1], 0.0], np.float32)
        end = start + d
        u = d / speed
        side = np.array([-u[1], u[0], 0.0], np.float32)
        segs += [[start, end], [end, end - head * u + 0.5 * head * side], [end, end - head * u - 0.5 * head * side]]
        owner += [i, i, i]
    if not segs:
        return np.zeros((0, 2, 3), np.float32), np.zeros(0, np.int64)
    return np.asarray(segs, np.float32), np.asarray(owner, np.int64)


def ray_position(probe: DepthProbe, depth: float) -> np.ndarray:
    """The ego point at ``depth`` metres along the probe's ray (the frustum is linear in depth)."""
    b0, b1 = float(probe.bins[0]), float(probe.bins[-1])
    return probe.ray[0] + (depth - b0) * (probe.ray[-1] - probe.ray[0]) / max(b1 - b0, 1e-6)


def _same(a: Any, b: Any) -> bool:
    """Keys equal: the same objects (identity: pieces of the cache) and equal plain values."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if a is b:
        return True
    if isinstance(a, (int, float, str, bool, type(None), enum.Enum)) and type(a) is type(b):
        return a == b
    return False


def gt_box_dashes(gt: Boxes) -> tuple[np.ndarray, np.ndarray]:
    """GT wireframes with their front marks as dashes (:data:`viewers.legend.GT_DASH_M`): ``[m, 2, 3]`` ego metres
    and the box of each."""
    segs = box_wireframe_segments(gt.centers, gt.sizes, gt.yaw)
    return lg.dashed_segments(segs, *lg.GT_DASH_M, owner=np.repeat(np.arange(len(gt)), WIREFRAME_SEGMENTS))


def legend_keys(frame: StudioFrame | None, view: ViewState) -> list[str]:
    """The legends of what ``view`` shows of ``frame`` (keys of :func:`viewers.legend.all_legends`, display order):
    box sets, the visible BEV layers, lifted points, the probe ray."""
    keys: list[str] = []
    if view.show_pred:
        keys += ["pred_boxes", "pred_velocity"]
    if view.show_gt and (frame is None or frame.gt_boxes is not None):
        keys.append("gt_boxes")
    visible = view.visible_layers()
    keys += [layer.value for layer in BevLayer if layer in visible and (frame is None or layer in frame.bev)]
    if view.show_points:
        keys.append("lifted_points")
    keys.append("probe_ray")
    return keys


class CameraPreset(str, enum.Enum):
    """Where the 3D camera looks from (buttons of the GUI)."""

    TOP_DOWN = "top-down BEV"
    FOLLOW_EGO = "follow ego"
    DRIVER = "driver's view"


@dataclass(frozen=True)
class CameraPose:
    """A viser camera pose in the ego frame: ``position``, ``look_at`` (metres), ``up`` and vertical ``fov``
    (radians)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = float(np.radians(50.0))


CAMERA_PRESETS: dict[CameraPreset, CameraPose] = {
    # straight down on the ego (forward = up in the picture: "up" is +x), the 60 m x 30 m map grid in view
    CameraPreset.TOP_DOWN: CameraPose((6.0, 0.0, 62.0), (6.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
    # a high chase view behind the ego, looking ahead
    CameraPreset.FOLLOW_EGO: CameraPose((-20.0, 0.0, 22.0), (10.0, 0.0, 0.0)),
    # from the driver's seat, looking down the road
    CameraPreset.DRIVER: CameraPose((1.2, 0.35, 1.5), (30.0, 0.35, 0.5), fov=float(np.radians(70.0))),
}
"""Poses of the presets; the first view of a tab is :data:`INITIAL_PRESET`."""
INITIAL_PRESET = CameraPreset.FOLLOW_EGO


def frustum_pixel(origin: np.ndarray, direction: np.ndarray, cameras: Any, scale: float = 0.0
                  ) -> tuple[str, float, float, float] | None:
    """Which camera image drawn on a frustum (``SceneDrawer``: ``scale`` = :data:`CAMERA_FRUSTUM_SCALE`) a click
    ray (ego ``origin [3]``, ``direction [3]``) hits first, and where: ``(camera, u, v, distance)`` with ``u, v``
    network-input pixels; None when it hits no image. viser draws a frustum of vertical ``fov`` and ``aspect`` with
    its image plane at camera depth ``z = scale / cbrt(tan(fov/2)^2 aspect / 3)`` (half height ``tan(fov/2) z``,
    OpenCV axes: x right, y down)."""
    scale = scale or CAMERA_FRUSTUM_SCALE
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    best = None
    for cam in cameras:
        h, w = cam.image.shape[:2]
        t_half = float(np.tan(np.arctan2(h / 2.0, cam.intrinsic[1, 1])))
        aspect = w / h
        z = scale / np.cbrt(t_half * t_half * aspect / 3.0)
        rot, pos = np.asarray(cam.cam_to_ego[:3, :3], np.float64), np.asarray(cam.cam_to_ego[:3, 3], np.float64)
        oc, dc = rot.T @ (o - pos), rot.T @ d  # the ray in the camera's axes
        if abs(dc[2]) < 1e-9:
            continue
        t = (z - oc[2]) / dc[2]
        if t <= 0:
            continue
        hit = oc + t * dc
        fx, fy = hit[0] / (t_half * aspect * z), hit[1] / (t_half * z)  # -1..1 across the plane
        if abs(fx) > 1 or abs(fy) > 1:
            continue
        if best is None or t < best[3]:
            best = (cam.name, float((fx + 1) / 2 * w - 0.5), float((fy + 1) / 2 * h - 0.5), float(t))
    return best


_NO_SEGMENT = np.zeros((1, 2, 3), np.float32)


def _segment_colors(cols: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(cols, np.uint8).reshape(-1, 3)[:, None], 2, 1)


class SceneDrawer:
    """Keeps the handles of one scene API and brings them up to date with a frame and a view.

    ``sent`` lists the node groups updated by the last :meth:`draw` (content, not just visibility); tests and the
    benchmark read it.
    """

    def __init__(self, scene: Any) -> None:
        self.scene = scene
        self._h: dict[str, Any] = {}
        self._shown: dict[str, Any] = {}
        self._labels: list[Any] = []
        self._static_done = False
        self.draw_count = 0
        self.sent: list[str] = []

    def draw_static(self) -> None:
        """Ground grid and ego car (once)."""
        if self._static_done:
            return
        self.scene.set_up_direction("+z")
        self.scene.add_grid("/grid", width=110.0, height=110.0, plane="xy", cell_size=5.0, section_size=10.0,
                            position=(0.0, 0.0, -0.01))
        self.scene.add_glb("/ego/car", ego_car_glb())
        self._static_done = True

    # -- bookkeeping ------------------------------------------------------------------------------------------
    def _stale(self, group: str, key: Any) -> bool:
        return group not in self._shown or not _same(self._shown[group], key)

    def _done(self, group: str, key: Any) -> None:
        self._shown[group] = key
        self.sent.append(group)

    def _visible(self, name: str, visible: bool) -> None:
        h = self._h.get(name)
        if h is not None:
            h.visible = bool(visible)

    def _segments(self, name: str, segs: np.ndarray, colors: Any, thickness: float, visible: bool) -> None:
        """Line segments ``[k, 2, 3]`` (k may be 0: the node is hidden) with colours ``[k, 2, 3]`` or one RGB."""
        has = len(segs) > 0
        pts = np.asarray(segs, np.float32).reshape(-1, 2, 3) if has else _NO_SEGMENT
        cols = colors if has else (0, 0, 0)
        if isinstance(cols, tuple):
            cols = np.tile(np.asarray(cols, np.uint8), (len(pts), 2, 1))
        h = self._h.get(name)
        if h is None:
            self._h[name] = self.scene.add_line_segments(name, points=pts, colors=cols, thickness=thickness,
                                                         thickness_units="screen", visible=visible and has)
            return
        h.points = pts
        h.colors = np.asarray(cols, np.uint8)
        h.visible = bool(visible and has)

    def _cloud(self, name: str, points: np.ndarray, colors: np.ndarray, size: float, visible: bool) -> None:
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        cols = np.asarray(colors, np.uint8).reshape(-1, 3)
        h = self._h.get(name)
        if h is None:
            self._h[name] = self.scene.add_point_cloud(name, points=pts, colors=cols, point_size=size,
                                                       point_shape="circle", precision="float32",
                                                       visible=visible and len(pts) > 0)
            return
        h.points = pts
        h.colors = cols
        h.point_size = size
        h.visible = bool(visible and len(pts) > 0)

    # -- the frame --------------------------------------------------------------------------------------------
    def draw(self, frame: StudioFrame, view: ViewState) -> list[str]:
        """Bring every node up to date with ``frame`` and ``view``; returns the groups whose content was sent."""
        self.sent = []
        self.draw_static()
        part = frame.part if frame.part is not None else frame
        det = frame.layers.get("3dod", frame)
        motion = frame.layers.get("motion", frame)
        self._draw_cameras(frame, part, view)
        self._draw_points(frame, part, view)
        self._draw_gt(frame, part, view)
        self._draw_pred(frame, det, view)
        self._draw_bev(frame, view)
        self._draw_motion(frame, motion, view)
        self.draw_count += 1
        return list(self.sent)

    def _draw_cameras(self, frame: StudioFrame, part: Any, view: ViewState) -> None:
        if not view.show_cameras:
            for cam in frame.cameras:
                self._visible(f"/cameras/{cam.name}", False)
            return
        if not self._stale("cameras", part):
            for cam in frame.cameras:
                self._visible(f"/cameras/{cam.name}", True)
            return
        for cam in frame.cameras:
            name = f"/cameras/{cam.name}"
            h, w = cam.image.shape[:2]
            fov = 2.0 * float(np.arctan2(h / 2.0, cam.intrinsic[1, 1]))
            wxyz = tuple(float(x) for x in matrix_to_wxyz(cam.cam_to_ego[:3, :3]))
            pos = tuple(float(x) for x in cam.cam_to_ego[:3, 3])
            handle = self._h.get(name)
            if handle is None:
                self._h[name] = self.scene.add_camera_frustum(
                    name, fov=fov, aspect=w / h, scale=CAMERA_FRUSTUM_SCALE, image=cam.image, format="jpeg",
                    jpeg_quality=85, wxyz=wxyz, position=pos, color=(40, 40, 40), visible=True, cast_shadow=False,
                    receive_shadow=False)
                continue
            handle.image = cam.image
            handle.fov, handle.aspect = fov, w / h
            handle.wxyz, handle.position = wxyz, pos
            handle.visible = True
        self._done("cameras", part)

    def _draw_points(self, frame: StudioFrame, part: Any, view: ViewState) -> None:
        key = (part, view.point_size)
        if view.show_points and self._stale("points", key):
            pts = frame.points
            self._cloud("/lss/points", pts.points, colormap(pts.probability, 0.0, 1.0), view.point_size, True)
            self._done("points", key)
        else:
            self._visible("/lss/points", view.show_points and len(frame.points.points) > 0)

    def _draw_gt(self, frame: StudioFrame, part: Any, view: ViewState) -> None:
        gt = frame.gt_boxes if frame.gt_boxes is not None else Boxes.empty()
        if view.show_gt and self._stale("gt", part):
            segs, owner = gt_box_dashes(gt)
            self._segments("/boxes/gt", segs, _segment_colors(lg.gt_class_colors(gt.labels[owner])), 1.5, True)
            self._done("gt", part)
        else:
            self._visible("/boxes/gt", view.show_gt and len(gt) > 0)

    def _draw_pred(self, frame: StudioFrame, det: Any, view: ViewState) -> None:
        key = (det, float(view.score_threshold), view.show_labels, int(view.max_labels))
        if not view.show_pred:
            for name in ("/boxes/pred", "/boxes/pred_velocity"):
                self._visible(name, False)
            for h in self._labels:
                h.visible = False
            return
        if not self._stale("pred", key):
            return
        pred = frame.pred_boxes.above(view.score_threshold)
        segs = box_wireframe_segments(pred.centers, pred.sizes, pred.yaw)
        cols = np.repeat(class_colors(pred.labels), WIREFRAME_SEGMENTS, axis=0)
        self._segments("/boxes/pred", segs, _segment_colors(cols), 2.5, True)
        vsegs, owner = velocity_segments(pred)
        self._segments("/boxes/pred_velocity", vsegs, _segment_colors(class_colors(pred.labels[owner])), 2.0, True)
        order = (lg.label_selection(pred.centers, pred.scores, view.max_labels, LABEL_MAX_DISTANCE_M,
                                    LABEL_MIN_SEPARATION_M) if view.show_labels else np.zeros(0, np.int64))
        for k, i in enumerate(order):
            top = pred.centers[i] + np.array([0, 0, pred.sizes[i, 2] / 2 + 0.3], np.float32)
            text, pos = lg.box_label(int(pred.labels[i]), float(pred.scores[i])), tuple(float(x) for x in top)
            if k < len(self._labels):
                h = self._labels[k]
                h.text, h.position, h.visible = text, pos, True
            else:
                self._labels.append(self.scene.add_label(f"/boxes/pred/labels/{k}", text, position=pos))
        for h in self._labels[len(order):]:
            h.visible = False
        self._done("pred", key)

    def _draw_bev(self, frame: StudioFrame, view: ViewState) -> None:
        visible = view.visible_layers()
        for layer in BevLayer:
            img = frame.bev.get(layer)
            name = f"/bev/{layer.value}"
            if img is None or layer not in visible:
                self._visible(name, False)
                continue
            if layer in TIME_LAYERS:
                t = int(np.clip(view.timestep, 0, len(img.images) - 1))
            elif layer in FRAME_LAYERS:
                t = len(img.images) - 1
            else:
                t = 0
            key = (img, t)
            h = self._h.get(name)
            if h is not None and not self._stale(name, key):
                h.visible = True
                continue
            x0, x1, y0, y1 = img.extent
            rgba = rgba_layer(layer, img.at(t))
            pos = ((x0 + x1) / 2, (y0 + y1) / 2, LAYER_HEIGHT[layer])
            if h is None:
                self._h[name] = self.scene.add_image(name, rgba, render_width=x1 - x0, render_height=y1 - y0,
                                                     format="png", cast_shadow=False, receive_shadow=False,
                                                     position=pos, visible=True)
            else:
                h.image = rgba
                h.render_width, h.render_height = float(x1 - x0), float(y1 - y0)
                h.position = pos
                h.visible = True
            self._done(name, key)

    def _draw_motion(self, frame: StudioFrame, motion: Any, view: ViewState) -> None:
        if not view.show_trajectories:
            self._visible("/motion/trajectories", False)
            self._visible("/motion/now", False)
            return
        if self._stale("trajectories", motion):
            segs, cols = [], []
            for tr in frame.trajectories:
                colour = instance_colors(np.array([tr.instance_id]))[0]
                for a, b in zip(tr.points[:-1], tr.points[1:]):
                    segs.append([a, b])
                    cols.append(colour)
            self._segments("/motion/trajectories", np.asarray(segs, np.float32).reshape(-1, 2, 3),
                           _segment_colors(np.asarray(cols, np.uint8)), 4.0, True)
            self._done("trajectories", motion)
        else:
            self._visible("/motion/trajectories", any(len(t.points) > 1 for t in frame.trajectories))
        key = (motion, int(view.timestep))
        if self._stale("now", key):
            now, now_cols = [], []
            for tr in frame.trajectories:
                if view.timestep in tr.steps:
                    now.append(tr.points[list(tr.steps).index(view.timestep)])
                    now_cols.append(instance_colors(np.array([tr.instance_id]))[0])
            self._cloud("/motion/now", np.asarray(now, np.float32), np.asarray(now_cols, np.uint8), 0.8, True)
            self._done("now", key)
        else:
            h = self._h.get("/motion/now")
            if h is not None:
                h.visible = len(h.points) > 0

    def draw_probe(self, probe: DepthProbe | None) -> bool:
        """The probed ray coloured by probability, the GT depth as a red sphere; True when something was sent."""
        if probe is None or not self._stale("probe", probe):
            return False
        cols = colormap(probe.probabilities / max(float(probe.probabilities.max()), 1e-6))
        self._cloud("/probe/ray", probe.ray, cols, 0.35, True)
        gt = self._h.get("/probe/gt")
        if probe.gt_depth is not None:
            pos = tuple(float(x) for x in ray_position(probe, probe.gt_depth))
            if gt is None:
                self._h["/probe/gt"] = self.scene.add_icosphere("/probe/gt", radius=0.35, color=(255, 0, 0),
                                                                position=pos)
            else:
                gt.position, gt.visible = pos, True
        elif gt is not None:
            gt.visible = False
        self._shown["probe"] = probe
        return True
