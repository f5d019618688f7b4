"""Draw a :class:`viewers.frame.StudioFrame` into a viser scene (a client's ``client.scene`` or ``server.scene``).

Scene tree (ego frame, +z up): ``/ego/car``, ``/grid``, ``/cameras/<CAM>`` (frustum + image), ``/boxes/pred``
(wireframes, ``/boxes/pred/labels/<i>``, ``/boxes/pred_velocity``), ``/boxes/gt``, ``/lss/points``,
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

from beverse.config import CLASS_NAMES
from viewers.colors import GT_BOX_COLOR, class_colors, colormap, instance_colors
from viewers.ego_car import ego_car_glb
from viewers.frame import FRAME_LAYERS, TIME_LAYERS, BevLayer, Boxes, DepthProbe, StudioFrame
from viewers.geometry3d import box_edge_segments, matrix_to_wxyz

CATEGORICAL_LAYERS = frozenset({BevLayer.MAP_PRED, BevLayer.MAP_GT, BevLayer.MAP_DIFF, BevLayer.MOTION_SEGMENTATION,
                                BevLayer.MOTION_INSTANCES, BevLayer.MOTION_FLOW})
"""Layers whose white background is drawn transparent, so that several can be stacked."""
LAYER_HEIGHT: dict[BevLayer, float] = {l: 0.02 + 0.02 * i for i, l in enumerate(BevLayer)}
CONTINUOUS_ALPHA = 170
CAMERA_FRUSTUM_SCALE = 1.2
MIN_SPEED = 0.2  # m/s: slower boxes get no velocity arrow
MAX_LABELS = 60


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
        if speed < MIN_SPEED:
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


class SceneDrawer:
    """Keeps the handles of one scene API and redraws a frame into it."""

    def __init__(self, scene: Any) -> None:
        self.scene = scene
        self._labels: list[Any] = []
        self._static_done = False
        self.draw_count = 0

    def draw_static(self) -> None:
        """Ground grid and ego car (once)."""
        if self._static_done:
            return
        self.scene.set_up_direction("+z")
        self.scene.add_grid("/grid", width=110.0, height=110.0, plane="xy", cell_size=5.0, section_size=10.0,
                            position=(0.0, 0.0, -0.01))
        self.scene.add_glb("/ego/car", ego_car_glb())
        self._static_done = True

    def _clear_labels(self) -> None:
        for h in self._labels:
            h.remove()
        self._labels = []

    def draw(self, frame: StudioFrame, view: ViewState) -> None:
        """Draw everything of ``frame`` that ``view`` asks for."""
        self.draw_static()
        self._draw_cameras(frame, view)
        self._draw_boxes(frame, view)
        pts = frame.points
        self.scene.add_point_cloud("/lss/points", points=pts.points.astype(np.float32),
                                   colors=colormap(pts.probability, 0.0, 1.0), point_size=view.point_size,
                                   point_shape="circle", precision="float32", visible=view.show_points)
        self._draw_bev(frame, view)
        self._draw_motion(frame, view)
        self.draw_count += 1

    def _draw_cameras(self, frame: StudioFrame, view: ViewState) -> None:
        for cam in frame.cameras:
            h, w = cam.image.shape[:2]
            fov = 2.0 * float(np.arctan2(h / 2.0, cam.intrinsic[1, 1]))
            self.scene.add_camera_frustum(f"/cameras/{cam.name}", fov=fov, aspect=w / h, scale=CAMERA_FRUSTUM_SCALE,
                                          image=cam.image, format="jpeg", jpeg_quality=85,
                                          wxyz=tuple(matrix_to_wxyz(cam.cam_to_ego[:3, :3])),
                                          position=tuple(cam.cam_to_ego[:3, 3].astype(float)),
                                          color=(40, 40, 40), visible=view.show_cameras, cast_shadow=False,
                                          receive_shadow=False)

    def _draw_boxes(self, frame: StudioFrame, view: ViewState) -> None:
        self._clear_labels()
        pred = frame.pred_boxes.above(view.score_threshold)
        segs = box_edge_segments(pred.centers, pred.sizes, pred.yaw)
        cols = np.repeat(class_colors(pred.labels), 12, axis=0)
        self.scene.add_line_segments("/boxes/pred", points=segs.reshape(-1, 2, 3) if len(segs) else
                                     np.zeros((1, 2, 3), np.float32),
                                     colors=np.repeat(cols[:, None], 2, 1) if len(segs) else (0, 0, 0),
                                     thickness=2.5, thickness_units="screen", visible=view.show_pred and len(pred) > 0)
        vsegs, owner = velocity_segments(pred)
        self.scene.add_line_segments("/boxes/pred_velocity", points=vsegs if len(vsegs) else
                                     np.zeros((1, 2, 3), np.float32),
                                     colors=np.repeat(class_colors(pred.labels[owner])[:, None], 2, 1)
                                     if len(vsegs) else (0, 0, 0),
                                     thickness=2.0, thickness_units="screen", visible=view.show_pred and len(vsegs) > 0)
        if view.show_pred:
            for i in np.argsort(-pred.scores)[:MAX_LABELS]:
                top = pred.centers[i] + np.array([0, 0, pred.sizes[i, 2] / 2 + 0.3], np.float32)
                name = CLASS_NAMES[int(pred.labels[i])] if 0 <= int(pred.labels[i]) < len(CLASS_NAMES) else "?"
                self._labels.append(self.scene.add_label(f"/boxes/pred/labels/{i}", f"{name} {pred.scores[i]:.2f}",
                                                         position=tuple(top.astype(float))))
        gt = frame.gt_boxes if frame.gt_boxes is not None else Boxes.empty()
        gsegs = box_edge_segments(gt.centers, gt.sizes, gt.yaw)
        self.scene.add_line_segments("/boxes/gt", points=gsegs if len(gsegs) else np.zeros((1, 2, 3), np.float32),
                                     colors=GT_BOX_COLOR, thickness=1.5, thickness_units="screen", visible=view.show_gt and len(gt) > 0)

    def _draw_bev(self, frame: StudioFrame, view: ViewState) -> None:
        visible = view.visible_layers()
        for layer in BevLayer:
            img = frame.bev.get(layer)
            if img is None:
                continue
            if layer in TIME_LAYERS:
                rgb = img.at(view.timestep)
            elif layer in FRAME_LAYERS:
                rgb = img.at(len(img.images) - 1)
            else:
                rgb = img.at(0)
            x0, x1, y0, y1 = img.extent
            self.scene.add_image(f"/bev/{layer.value}", rgba_layer(layer, rgb), render_width=x1 - x0,
                                 render_height=y1 - y0, format="png", cast_shadow=False, receive_shadow=False,
                                 position=((x0 + x1) / 2, (y0 + y1) / 2, LAYER_HEIGHT[layer]),
                                 visible=layer in visible)

    def _draw_motion(self, frame: StudioFrame, view: ViewState) -> None:
        segs, cols, now, now_cols = [], [], [], []
        for tr in frame.trajectories:
            colour = instance_colors(np.array([tr.instance_id]))[0]
            for a, b in zip(tr.points[:-1], tr.points[1:]):
                segs.append([a, b])
                cols.append(colour)
            if view.timestep in tr.steps:
                now.append(tr.points[list(tr.steps).index(view.timestep)])
                now_cols.append(colour)
        has = bool(segs)
        self.scene.add_line_segments("/motion/trajectories",
                                     points=np.asarray(segs, np.float32) if has else np.zeros((1, 2, 3), np.float32),
                                     colors=np.repeat(np.asarray(cols, np.uint8)[:, None], 2, 1) if has else (0, 0, 0),
                                     thickness=4.0, thickness_units="screen", visible=view.show_trajectories and has)
        self.scene.add_point_cloud("/motion/now", points=np.asarray(now, np.float32).reshape(-1, 3),
                                   colors=np.asarray(now_cols, np.uint8).reshape(-1, 3), point_size=0.8,
                                   point_shape="circle", precision="float32",
                                   visible=view.show_trajectories and bool(now))

    def draw_probe(self, probe: DepthProbe | None) -> None:
        """The probed ray coloured (and sized) by probability, the GT depth as a red sphere."""
        if probe is None:
            return
        self.scene.add_point_cloud("/probe/ray", points=probe.ray.astype(np.float32),
                                   colors=colormap(probe.probabilities / max(float(probe.probabilities.max()), 1e-6)),
                                   point_size=0.35, point_shape="circle", precision="float32")
        if probe.gt_depth is not None:
            self.scene.add_icosphere("/probe/gt", radius=0.35, color=(255, 0, 0),
                                     position=tuple(ray_position(probe, probe.gt_depth).astype(float)))
        else:
            self.scene.remove_by_name("/probe/gt")
