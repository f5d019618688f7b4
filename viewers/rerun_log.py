"""StudioFrame -> rerun: entity layout, timelines and the blueprint (shared by the live stream and ``.rrd`` files).

A frame is logged piece by piece, as the frame pipeline makes it: :func:`log_camera_part` (per sample),
:func:`log_task_layer` (per task and grid), :func:`log_pred_boxes` (per detection layer and score threshold),
:func:`log_scene_metrics` (per-frame metrics and the scene's worst frames), :func:`log_timings`; :func:`log_frame`
logs all of them (recordings), the live publisher (:mod:`viewers.rerun_stream`) only the pieces that changed.
:func:`log_static` logs once per recording what makes the file self-describing: coordinates, the ego car, the
annotation contexts (class id -> name and colour, :mod:`viewers.legend`) and the legend pictures.

Entities (ego frame of the present keyframe, ``world`` is right-handed z-up, metres):

* ``world/ego/car`` (GLB); ``world/ego/cameras/<CAM>`` (Transform3D camera -> ego + Pinhole + JPEG image: the
  image sits in its frustum in the 3D view; each camera's 2D view projects the 3D boxes itself, as rerun's
  nuScenes example does) with ``.../probe`` (the probed pixel);
* ``world/ego/pred_boxes`` (Boxes3D, ``class_ids`` -> class colour and name, labels "car 0.62" shown on hover /
  selection only), ``world/ego/pred_fronts`` (LineStrips3D: the front mark of each, on its top face, from the centre
  to the front edge), ``world/ego/pred_labels`` (Points3D: the labels of the top :data:`MAX_LABELS` boxes by score
  near the ego, never closer than 4 m to each other: :func:`viewers.legend.label_selection`),
  ``world/ego/gt_boxes`` (LineStrips3D: **dashed** wireframes in the **lighter** GT colour of the class, thinner;
  rerun draws no dashed lines, so the dashes are separate segments, :func:`viewers.legend.dashed_segments`),
  ``world/ego/pred_velocity`` (Arrows3D), ``world/ego/lifted_points`` (Points3D coloured by depth probability),
  ``world/ego/trajectories`` (LineStrips3D), ``world/ego/motion_now`` (instance centres at the horizon step);
* ``world/ego/ground/<layer>`` textured ground quads (z = 0) of the BEV layers (map prediction shown by default);
* ``bev/<task>/<layer>`` BEV pictures (forward up, ego-left on the left) as RGB; the class maps (map pred / GT /
  diff, motion instances) also as SegmentationImage with class ids (hover names the class; the map-class
  annotation context sits on ``bev/map``, the parent of map pred and GT); motion
  layers per ``horizon`` step; ``bev/<task>/overlay/{grid,ticks,ego}``: metric grid every
  :data:`GRID_STEP_M` m with labelled lines and the ego footprint, in the pixels of that task's pictures;
* ``depth/<CAM>/{expected,gt,abs_error}`` (DepthImage, metres, network-input size: hover reads metres),
  ``depth/<CAM>/entropy`` (RGB, nats), ``depth/<CAM>/probe`` (BarChart: the depth distribution at the probed
  pixel of that camera, its centre), ``depth/metrics`` (markdown: per-camera AbsRel / RMSE / delta<1.25 of the
  frame and of the scene so far);
* ``metrics/depth/<metric>/<CAM>``, ``metrics/map_iou/<class>``, ``metrics/pred_boxes``, ``metrics/det/*`` and
  ``timings/<stage>`` scalars; ``scene/worst_frames`` (markdown, static: the worst keyframes by map IoU, missed
  boxes and depth error); ``legend/studio`` and ``legend/depth`` (legend pictures, static).

Timelines: ``sample`` (keyframe index in its scene; one recording holds one scene, so the timeline has no gaps)
and ``horizon`` (a duration: now, +0.5 s .. +n_future * 0.5 s) for the motion predictions.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from beverse.config import CAMERA_NAMES, MAP_CLASSES, BEVGrid
from beverse.metrics.depth import DepthErrorSums
from viewers import legend
from viewers.bev_layers import forward_up
from viewers.camera_panels import MAX_DEPTH, MAX_ENTROPY
from viewers.colors import class_colors, colormap, instance_colors
from viewers.ego_car import LENGTH as EGO_LENGTH, REAR_OVERHANG as EGO_REAR_OVERHANG, WIDTH as EGO_WIDTH, ego_car_glb
from viewers.frame import TIME_LAYERS, BevImage, BevLayer, Boxes, CameraPart, StudioFrame, TaskLayer
from viewers.geometry3d import WIREFRAME_SEGMENTS, box_front_segments, box_wireframe_segments, yaw_quaternion_xyzw
from viewers.worst_frames import (FrameRow, MatchConfig, RowConfig, available_columns, camera_depth_error,
                                  depth_metrics_markdown, frame_row, worst_frames_markdown)

SAMPLE = "sample"
HORIZON = "horizon"

TASK_OF_LAYER: dict[BevLayer, str] = {
    BevLayer.DET_HEATMAP: "det", BevLayer.MAP_PRED: "map", BevLayer.MAP_GT: "map", BevLayer.MAP_DIFF: "map",
    BevLayer.MOTION_SEGMENTATION: "motion", BevLayer.MOTION_INSTANCES: "motion",
    BevLayer.MOTION_CENTERNESS: "motion", BevLayer.MOTION_FLOW: "motion", BevLayer.BEV_FEATURE_NORM: "features",
}
LAYER_TITLES: dict[BevLayer, str] = {
    BevLayer.DET_HEATMAP: "detection heatmap", BevLayer.MAP_PRED: "map prediction", BevLayer.MAP_GT: "map GT",
    BevLayer.MAP_DIFF: "map pred vs GT", BevLayer.MOTION_INSTANCES: "motion instances",
    BevLayer.MOTION_SEGMENTATION: "motion segmentation", BevLayer.MOTION_CENTERNESS: "motion centerness",
    BevLayer.MOTION_FLOW: "motion flow", BevLayer.BEV_FEATURE_NORM: "BEV feature norm",
}
"""View names of the BEV layers (unique, readable)."""
SEGMENTATION_LAYERS: frozenset[BevLayer] = frozenset({BevLayer.MAP_PRED, BevLayer.MAP_GT, BevLayer.MAP_DIFF,
                                                      BevLayer.MOTION_INSTANCES})
"""Class maps, logged as SegmentationImage under the annotation contexts of :mod:`viewers.legend`."""
GROUND_LAYERS: tuple[BevLayer, ...] = (BevLayer.MAP_PRED, BevLayer.MAP_GT, BevLayer.DET_HEATMAP)
"""BEV layers laid on the ground of the 3D view (only the first is visible when the recording opens)."""
JPEG_QUALITY = 85
POINT_RADIUS = 0.08
PRED_LINE_RADIUS = 0.05
"""Predicted box wireframes (metres): solid, class colour."""
GT_LINE_RADIUS = 0.025
"""GT box wireframes (metres): thinner, dashed, the lighter GT colour of the class."""
MAX_LABELS = 8
"""3D labels shown at once (top by score near the ego); every box's label is on hover / selection."""
GRID_STEP_M = 10.0
"""Metric grid of the BEV pictures (metres)."""
GRID_COLOR = (120, 120, 120)
EGO_COLOR = (255, 0, 255)
DEPTH_METRICS: tuple[tuple[str, str], ...] = (("abs_rel", "AbsRel"), ("rmse", "RMSE (m)"), ("delta1", "δ<1.25"))
"""(DepthMetrics field, title) of the per-camera depth series."""
EYE_POSITION = (-22.0, 0.0, 16.0)
EYE_TARGET = (6.0, 0.0, 0.0)
"""First view of the 3D view: behind and above the ego (ego frame metres), looking ahead of it."""
WORST_FRAMES_BY: tuple[tuple[str, str], ...] = (("map_iou/mean", "lowest mean map IoU (%)"),
                                                ("det/fn", "most missed GT boxes"),
                                                ("depth/abs_rel", "highest depth AbsRel (all cameras)"))
WORST_FRAMES_N = 10


MAP_CONTEXT_ENTITY = "bev/map"
"""Where the map-class annotation context is logged: the parent of ``map_pred`` and ``map_gt`` (``map_diff`` has
its own outcome context, closer to it)."""


def bev_entity(layer: BevLayer) -> str:
    return f"bev/{TASK_OF_LAYER[layer]}/{layer.value}"


def overlay_entity(task: str) -> str:
    return f"bev/{task}/overlay"


def ground_entity(layer: BevLayer) -> str:
    return f"world/ego/ground/{layer.value}"


def camera_entity(camera: str) -> str:
    return f"world/ego/cameras/{camera}"


def depth_entity(camera: str, panel: str) -> str:
    """``panel``: ``expected``, ``entropy``, ``gt``, ``abs_error``, ``probe``."""
    return f"depth/{camera}/{panel}"


def camera_title(camera: str) -> str:
    """``CAM_FRONT_LEFT`` -> ``front left`` (view names that are short, unique and readable)."""
    return camera.removeprefix("CAM_").lower().replace("_", " ")


def horizon_seconds(step: int) -> float:
    return float(step) * legend.FUTURE_STEP_S


# ----------------------------------------------------------------------------------------------------------------
# blueprint


def _camera_view(cam: str) -> rrb.Spatial2DView:
    # the 3D boxes (pred solid, GT dashed) are projected into the camera by rerun itself
    return rrb.Spatial2DView(name=camera_title(cam), origin=camera_entity(cam),
                             contents=["$origin/**", "/world/ego/pred_boxes", "/world/ego/pred_fronts",
                                       "/world/ego/gt_boxes", "/world/ego/pred_labels"])


def _bev_view(layer: BevLayer) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(name=LAYER_TITLES[layer], origin=bev_entity(layer),
                             contents=["$origin/**", f"/{overlay_entity(TASK_OF_LAYER[layer])}/**"])


def _view3d() -> rrb.Spatial3DView:
    hidden = {f"/{ground_entity(l)}": rrb.EntityBehavior(visible=False) for l in GROUND_LAYERS[1:]}
    return rrb.Spatial3DView(
        name="3D (ego frame)", origin="world",
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=EYE_POSITION, look_target=EYE_TARGET,
                                       eye_up=(0.0, 0.0, 1.0)),
        line_grid=rrb.LineGrid3D(visible=True, spacing=GRID_STEP_M, color=(150, 150, 150, 90)),
        overrides=hidden)


def _depth_series(metric: str, title: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=f"depth {title} per camera", origin=f"metrics/depth/{metric}",
                              plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=True))


def _depth_camera_tab(cam: str) -> rrb.Vertical:
    t = camera_title(cam)
    panels = rrb.Grid(
        rrb.Spatial2DView(name=f"{t}: expected depth (m)", origin=depth_entity(cam, "expected")),
        rrb.Spatial2DView(name=f"{t}: depth entropy (nats)", origin=depth_entity(cam, "entropy")),
        rrb.Spatial2DView(name=f"{t}: GT depth (m)", origin=depth_entity(cam, "gt")),
        rrb.Spatial2DView(name=f"{t}: |expected - GT| (m)", origin=depth_entity(cam, "abs_error")),
        grid_columns=2)
    probe = rrb.BarChartView(name=f"{t}: depth distribution at the probe (centre pixel)",
                             origin=depth_entity(cam, "probe"))
    return rrb.Vertical(panels, probe, row_shares=[3, 1], name=t)


def blueprint() -> rrb.Blueprint:
    """Three tabs. ``studio``: the 6 cameras (named "front left" ...; boxes projected by rerun), the 3D view (first
    view behind and above the ego, 10 m grid, map on the ground, images in their frustums), the BEV layers (metric
    grid, ego footprint; class maps hover-named), the legend and the timings (legend hidden: hover a line for its
    stage). ``depth``: per camera full-size expected depth, entropy, GT depth and |error| with the depth
    distribution at its probe; per-camera AbsRel / RMSE / delta<1.25 over the scene, the frame's and scene's table
    and the colour scales. ``scene``: the worst keyframes, map IoU and box counts per keyframe."""
    cams = rrb.Grid(*[_camera_view(c) for c in CAMERA_NAMES], grid_columns=3)
    bev = rrb.Tabs(*[_bev_view(l) for l in LAYER_TITLES])
    legend_view = rrb.Spatial2DView(name="legend", origin="legend/studio")
    timings = rrb.TimeSeriesView(name="timings per stage (ms)", origin="timings",
                                 plot_legend=rrb.PlotLegend(visible=False))
    studio = rrb.Horizontal(
        rrb.Vertical(cams, _view3d(), row_shares=[2, 3]),
        rrb.Vertical(bev, legend_view, timings, row_shares=[4, 2, 1]),
        column_shares=[3, 2], name="studio")
    depth = rrb.Horizontal(
        rrb.Tabs(*[_depth_camera_tab(c) for c in CAMERA_NAMES]),
        rrb.Vertical(*[_depth_series(m, t) for m, t in DEPTH_METRICS],
                     rrb.TextDocumentView(name="depth metrics (frame and scene)", origin="depth/metrics"),
                     rrb.Spatial2DView(name="depth colour scales", origin="legend/depth"),
                     row_shares=[1, 1, 1, 1.4, 1]),
        column_shares=[3, 2], name="depth")
    scene = rrb.Horizontal(
        rrb.TextDocumentView(name="worst keyframes", origin="scene/worst_frames"),
        rrb.Vertical(rrb.TimeSeriesView(name="map IoU per class (%)", origin="metrics/map_iou"),
                     rrb.TimeSeriesView(name="detections per keyframe", origin="metrics/det"),
                     rrb.TimeSeriesView(name="predicted boxes shown", origin="metrics/pred_boxes")),
        column_shares=[1, 1], name="scene")
    return rrb.Blueprint(rrb.Tabs(studio, depth, scene, active_tab=0),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="expanded", timeline=SAMPLE))


# ----------------------------------------------------------------------------------------------------------------
# static


STUDIO_LEGENDS: tuple[str, ...] = ("pred_boxes", "pred_velocity", "gt_boxes", BevLayer.MAP_PRED.value, BevLayer.MAP_DIFF.value,
                                   BevLayer.DET_HEATMAP.value, BevLayer.MOTION_FLOW.value, "lifted_points")
DEPTH_LEGENDS: tuple[str, ...] = ("expected_depth", "gt_depth", "depth_entropy", "depth_abs_error")


def legend_picture(keys: tuple[str, ...], width: int) -> np.ndarray:
    """The legends of ``keys`` packed into one RGB picture ``[h, width, 3]`` (:func:`viewers.legend.legend_sheet`)."""
    return legend.legend_sheet([legend.legend_for(k) for k in keys], width)[0]


def log_static(rec: rr.RecordingStream) -> None:
    """Once per recording: coordinates, the ego car, the annotation contexts (boxes, map, map diff, instances),
    the legend pictures and the names of the per-camera depth series."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/ego/car", rr.Asset3D(contents=ego_car_glb(), media_type="model/gltf-binary"), static=True)
    shared_map = {bev_entity(BevLayer.MAP_PRED), bev_entity(BevLayer.MAP_GT)}
    contexts: dict[str, object] = {}
    for path, ctx in legend.annotation_contexts().items():
        if path.startswith("world/ego/cameras/"):  # the cameras show the 3D boxes (contexts of world/ego/*_boxes)
            continue
        # map pred and GT (the same classes): one context on their parent (rerun looks contexts up the tree)
        contexts[MAP_CONTEXT_ENTITY if path in shared_map else path] = ctx
    for path, ctx in contexts.items():
        rec.log(path, ctx, static=True)
    rec.log("legend/studio", rr.Image(legend_picture(STUDIO_LEGENDS, 980)), static=True)
    rec.log("legend/depth", rr.Image(legend_picture(DEPTH_LEGENDS, 500)), static=True)
    cam_cols = class_colors(np.arange(len(CAMERA_NAMES)) * 2)  # six distinct hues
    for metric, _ in DEPTH_METRICS:
        for cam, col in zip(CAMERA_NAMES, cam_cols):
            rec.log(f"metrics/depth/{metric}/{cam}", rr.SeriesLines(names=camera_title(cam), colors=col, widths=2.0),
                    static=True)
    for name, title, col in (("matched", "matched", (40, 170, 40)), ("false_positives", "false positives",
                                                                     (230, 60, 40)),
                             ("missed_gt", "missed GT", (40, 90, 230))):
        rec.log(f"metrics/det/{name}", rr.SeriesLines(names=title, colors=col, widths=2.0), static=True)


# ----------------------------------------------------------------------------------------------------------------
# time


def set_sample_time(rec: rr.RecordingStream, index: int) -> None:
    """The keyframe's place on the ``sample`` timeline (horizon: now)."""
    rec.set_time(SAMPLE, sequence=int(index))
    rec.set_time(HORIZON, duration=0.0)


def set_frame_time(rec: rr.RecordingStream, frame: StudioFrame) -> None:
    set_sample_time(rec, frame.index_in_scene)


# ----------------------------------------------------------------------------------------------------------------
# cameras, depth


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return buf.tobytes()


def _full_size(cells: np.ndarray, h: int, w: int) -> np.ndarray:
    """A feature-grid map ``[fH, fW]`` -> ``[h, w]`` float32, each cell the block of pixels it covers."""
    return cv2.resize(np.asarray(cells, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)


def _depth_image(depth_m: np.ndarray, vmax: float, cmap: str = "Turbo") -> rr.DepthImage:
    """Metres ``[H, W]`` (0 = none) as a DepthImage: hovering reads metres; colours over ``[0, vmax]``."""
    return rr.DepthImage(np.nan_to_num(np.asarray(depth_m, np.float32), nan=0.0), meter=1.0, colormap=cmap,
                         depth_range=(0.0, float(vmax)))


def probe_pixel(part: CameraPart) -> tuple[float, float]:
    """The pixel (u, v) each camera's depth distribution is shown for: the image centre."""
    h, w = part.image_size
    return (w - 1) / 2.0, (h - 1) / 2.0


class PreparedLog:
    """Log calls recorded, their archetypes built, to be replayed into any recording later (:meth:`replay`).

    Building the archetypes (converting the arrays into rerun's arrow components) is most of the cost of logging a
    camera part or a task layer (measured: ~80 of ~95 ms for a nano camera part); the studio's rerun publisher
    prepares the pieces of a prefetched keyframe ahead (:meth:`viewers.rerun_stream.RerunPublisher.prepare`), so the
    step itself only replays them. The ``log_*`` functions of this module accept it in place of a recording."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        self.calls.append(("log", entity, archetypes, static))

    def set_time(self, timeline: str, **when: Any) -> None:
        self.calls.append(("time", timeline, when))

    def fixed(self, entity: str, key: bytes, archetypes: tuple) -> None:
        self.calls.append(("fixed", entity, key, archetypes))

    def replay(self, rec: rr.RecordingStream, fixed: dict[str, bytes] | None = None) -> None:
        """Log every recorded call into ``rec`` in order (the static ones through :func:`_log_fixed`)."""
        for call in self.calls:
            if call[0] == "log":
                rec.log(call[1], *call[2], static=call[3])
            elif call[0] == "time":
                rec.set_time(call[1], **call[2])
            else:
                _log_fixed(rec, fixed, call[1], call[2], *call[3])


def _log_fixed(rec: rr.RecordingStream | PreparedLog, fixed: dict[str, bytes] | None, entity: str, key: bytes,
               *archetypes: Any) -> None:
    """What stays the same over a scene (a camera's calibration, the probe pixel): logged ``static`` once per
    recording, again only if it changes (``fixed`` remembers what each entity got; a static value holds at every
    time, so scrubbing back to a keyframe before the first one logged still shows it); logged at the current time
    when ``fixed`` is None. A :class:`PreparedLog` records the call (the decision is made when it is replayed)."""
    if isinstance(rec, PreparedLog):
        rec.fixed(entity, key, archetypes)
    elif fixed is None:
        rec.log(entity, *archetypes)
    elif fixed.get(entity) != key:
        rec.log(entity, *archetypes, static=True)
        fixed[entity] = key


def log_camera_part(rec: rr.RecordingStream, part: CameraPart, fixed: dict[str, bytes] | None = None) -> None:
    """The per-sample part at the current time: cameras (pose and pinhole, static per recording when ``fixed``
    is given: :func:`_log_fixed`; JPEG; probe pixel), the depth-debugging images and each camera's probe
    distribution, lifted points, GT boxes and the BEV feature norm."""
    from viewers.frame_builder import part_probe

    u, v = probe_pixel(part)
    for cam in part.cameras:
        ent = camera_entity(cam.name)
        h, w = cam.image.shape[:2]
        rot, tran = cam.cam_to_ego[:3, :3], cam.cam_to_ego[:3, 3]
        calib = np.concatenate([np.asarray(cam.cam_to_ego, np.float64).ravel(),
                                np.asarray(cam.intrinsic, np.float64).ravel(), [w, h]]).tobytes()
        _log_fixed(rec, fixed, ent, calib, rr.Transform3D(translation=tran, mat3x3=rot),
                   rr.Pinhole(image_from_camera=cam.intrinsic, width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF,
                              image_plane_distance=1.5))
        rec.log(ent, rr.EncodedImage(contents=_jpeg(cam.image), media_type="image/jpeg"))
        _log_fixed(rec, fixed, f"{ent}/probe", np.asarray([u, v], np.float64).tobytes(),
                   rr.Points2D([[u, v]], colors=EGO_COLOR, radii=3.0))
        rec.log(depth_entity(cam.name, "expected"), _depth_image(_full_size(cam.expected_depth, h, w), MAX_DEPTH))
        rec.log(depth_entity(cam.name, "entropy"),
                rr.Image(cv2.resize(colormap(cam.entropy, 0.0, MAX_ENTROPY), (w, h),  # = colormap of _full_size
                                    interpolation=cv2.INTER_NEAREST)))
        cells = camera_depth_error(cam)
        if cells is not None:
            rec.log(depth_entity(cam.name, "gt"), _depth_image(cam.gt_depth, MAX_DEPTH))
            rec.log(depth_entity(cam.name, "abs_error"),
                    _depth_image(_full_size(cells[1], h, w), legend.MAX_DEPTH_ERROR, "Inferno"))
        p = part_probe(part, cam.name, u, v)
        rec.log(depth_entity(cam.name, "probe"), rr.BarChart(p.probabilities, abscissa=p.bins))
    log_gt_boxes(rec, part.gt_boxes if part.gt_boxes is not None else Boxes.empty())
    pts = part.points
    rec.log("world/ego/lifted_points", rr.Points3D(pts.points, colors=colormap(pts.probability, 0.0, 1.0),
                                                   radii=POINT_RADIUS))
    if part.feature_norm is not None:
        log_bev_image(rec, part.feature_norm, part.feature_norm.at(-1))
        log_bev_overlay(rec, "features", part.feature_norm.grid)


# ----------------------------------------------------------------------------------------------------------------
# boxes


def log_gt_boxes(rec: rr.RecordingStream, gt: Boxes) -> None:
    """GT boxes: dashed wireframe segments with the front mark, class ids (the GT annotation context: lighter
    colour, "GT car")."""
    segs = box_wireframe_segments(gt.centers, gt.sizes, gt.yaw)
    dashes, owner = legend.dashed_segments(segs, *legend.GT_DASH_M,
                                           owner=np.repeat(np.arange(len(gt)), WIREFRAME_SEGMENTS))
    rec.log("world/ego/gt_boxes", rr.LineStrips3D(dashes, class_ids=gt.labels[owner].astype(np.uint16),
                                                  radii=GT_LINE_RADIUS, show_labels=False))


def log_pred_boxes(rec: rr.RecordingStream, pred: Boxes) -> None:
    """Predicted boxes (already thresholded) at the current time: 3D wireframes (class ids, labels on hover), their
    front marks, the labels of the top boxes, velocity arrows, and their count."""
    labels = [legend.box_label(int(l), float(s)) for l, s in zip(pred.labels, pred.scores)]
    rec.log("world/ego/pred_boxes", rr.Boxes3D(
        centers=pred.centers, half_sizes=pred.sizes / 2.0,
        quaternions=[rr.Quaternion(xyzw=q) for q in yaw_quaternion_xyzw(pred.yaw)],
        class_ids=pred.labels.astype(np.uint16), labels=labels, show_labels=False, radii=PRED_LINE_RADIUS,
        fill_mode="MajorWireframe"))
    rec.log("world/ego/pred_fronts", rr.LineStrips3D(box_front_segments(pred.centers, pred.sizes, pred.yaw),
                                                     class_ids=pred.labels.astype(np.uint16), radii=PRED_LINE_RADIUS,
                                                     show_labels=False))
    keep = legend.label_selection(pred.centers, pred.scores, MAX_LABELS)
    tops = pred.centers[keep] + np.stack([np.zeros(len(keep)), np.zeros(len(keep)), pred.sizes[keep, 2] / 2], 1)
    rec.log("world/ego/pred_labels", rr.Points3D(tops.reshape(-1, 3), labels=[labels[i] for i in keep],
                                                 colors=class_colors(pred.labels[keep]), radii=0.12,
                                                 show_labels=True))
    moving = np.linalg.norm(pred.velocity, axis=1) >= legend.VELOCITY_ARROW_MIN_SPEED
    vectors = np.concatenate([pred.velocity[moving], np.zeros((int(moving.sum()), 1), np.float32)], 1)
    rec.log("world/ego/pred_velocity", rr.Arrows3D(origins=pred.centers[moving], vectors=vectors,
                                                   colors=class_colors(pred.labels[moving])))
    rec.log("metrics/pred_boxes", rr.Scalars(float(len(pred))))


# ----------------------------------------------------------------------------------------------------------------
# BEV layers


def class_ids_from_rgb(rgb: np.ndarray, swatches) -> np.ndarray:
    """A class map drawn in RGB ``[H, W, 3]`` -> uint8 class ids ``[H, W]`` of the swatch whose colour each pixel
    has (the drawing colours are distinct per class: :mod:`viewers.legend` computes them from the drawing code);
    pixels of no swatch colour get 0."""
    img = np.asarray(rgb, np.uint8)
    key = (img[..., 0].astype(np.int64) << 16) | (img[..., 1].astype(np.int64) << 8) | img[..., 2]
    ids: dict[int, int] = {}
    for s in reversed(list(swatches)):  # the first swatch of a colour wins
        if s.class_id is not None:
            c = s.color
            ids[(int(c[0]) << 16) | (int(c[1]) << 8) | int(c[2])] = int(s.class_id)
    if not ids:
        return np.zeros(img.shape[:2], np.uint8)
    colours = np.fromiter(sorted(ids), np.int64)
    values = np.array([ids[k] for k in colours.tolist()], np.uint8)
    pos = np.minimum(np.searchsorted(colours, key), len(colours) - 1)
    return np.where(colours[pos] == key, values[pos], 0).astype(np.uint8)


def _instance_swatches(ids) -> list:
    ids = np.asarray(sorted({0, *(int(i) for i in ids if 0 <= int(i) < 256)}), np.int64)
    return [legend.Swatch(str(i), tuple(int(v) for v in c), "fill", int(i)) for i, c in zip(ids, instance_colors(ids))]


def class_id_picture(layer: BevLayer, picture: np.ndarray, instance_ids=()) -> np.ndarray | None:
    """The class ids ``[H, W]`` uint8 of a forward-up class-map picture (map pred / GT / diff, motion instances:
    the ids of the entity's annotation context); None for the other layers."""
    if layer in (BevLayer.MAP_PRED, BevLayer.MAP_GT):
        return class_ids_from_rgb(picture, legend.map_swatches())
    if layer == BevLayer.MAP_DIFF:
        return class_ids_from_rgb(picture, legend.map_diff_swatches())
    if layer == BevLayer.MOTION_INSTANCES:
        return class_ids_from_rgb(picture, _instance_swatches(instance_ids))
    return None


def log_bev_image(rec: rr.RecordingStream, bev: BevImage, tensor_rgb: np.ndarray, instance_ids=()) -> None:
    """A BEV picture (forward up) as an RGB Image; a class map also as a SegmentationImage of the same pixels on the
    same entity (hovering names the class from the annotation context; the colours are the same)."""
    picture = forward_up(tensor_rgb)
    ids = class_id_picture(bev.layer, picture, instance_ids)
    if ids is None:
        rec.log(bev_entity(bev.layer), rr.Image(picture))
    else:
        rec.log(bev_entity(bev.layer), rr.Image(picture), rr.SegmentationImage(ids, opacity=1.0, draw_order=1.0))


def _picture_uv(grid: BEVGrid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Ego metres -> pixel coordinates (u, v) of a forward-up picture of ``grid`` (row = x descending, column =
    y descending; (0, 0) = the top-left corner of the first pixel)."""
    u = (grid.ybound[1] - np.asarray(y, np.float64)) / grid.ybound[2]
    v = (grid.xbound[1] - np.asarray(x, np.float64)) / grid.xbound[2]
    return np.stack([u, v], -1).astype(np.float32)


def log_bev_overlay(rec: rr.RecordingStream, task: str, grid: BEVGrid) -> None:
    """The metric grid (every :data:`GRID_STEP_M` m; lines labelled "x +20 m" / "y -10 m" at the picture's edge,
    every other line on grids wider than 60 m)
    and the ego footprint (rectangle + nose triangle) in the pixels of ``task``'s BEV pictures."""
    (x0, x1, _), (y0, y1, _) = grid.xbound[:3], grid.ybound[:3]
    xs = np.arange(np.ceil(x0 / GRID_STEP_M), np.floor(x1 / GRID_STEP_M) + 1) * GRID_STEP_M
    ys = np.arange(np.ceil(y0 / GRID_STEP_M), np.floor(y1 / GRID_STEP_M) + 1) * GRID_STEP_M
    lines = [_picture_uv(grid, np.array([x, x]), np.array([y0, y1])) for x in xs]
    lines += [_picture_uv(grid, np.array([x0, x1]), np.array([y, y])) for y in ys]
    widths = [0.6 if abs(v) > 1e-6 else 1.2 for v in list(xs) + list(ys)]
    rec.log(f"{overlay_entity(task)}/grid", rr.LineStrips2D(lines, colors=GRID_COLOR, radii=np.asarray(widths) / 2,
                                                           draw_order=20.0))
    def labelled(vals: np.ndarray, span: float) -> list[float]:  # every line, or every other one on wide grids
        step = GRID_STEP_M if span <= 6 * GRID_STEP_M else 2 * GRID_STEP_M
        return [float(v) for v in vals if abs(v) > 1e-6 and abs(v / step - round(v / step)) < 1e-6]

    lx, ly = labelled(xs, x1 - x0), labelled(ys, y1 - y0)
    tick_pos = [_picture_uv(grid, np.array(x), np.array(y1 - 0.02 * (y1 - y0))) for x in lx]
    tick_lab = [f"x {x:+.0f} m" for x in lx]
    tick_pos += [_picture_uv(grid, np.array(x0 + 0.02 * (x1 - x0)), np.array(y)) for y in ly]
    tick_lab += [f"y {y:+.0f} m" for y in ly]
    rec.log(f"{overlay_entity(task)}/ticks", rr.Points2D(np.asarray(tick_pos, np.float32).reshape(-1, 2),
                                                        labels=tick_lab, colors=GRID_COLOR, radii=0.5,
                                                        show_labels=True, draw_order=21.0))
    rear, front, half = -EGO_REAR_OVERHANG, EGO_LENGTH - EGO_REAR_OVERHANG, EGO_WIDTH / 2
    body = _picture_uv(grid, np.array([rear, front, front, rear, rear]), np.array([half, half, -half, -half, half]))
    nose = _picture_uv(grid, np.array([front - 1.2, front, front - 1.2]), np.array([half, 0.0, -half]))
    rec.log(f"{overlay_entity(task)}/ego", rr.LineStrips2D([body, nose], colors=EGO_COLOR, radii=1.0,
                                                          labels=["ego", ""], show_labels=False, draw_order=22.0))


def log_ground(rec: rr.RecordingStream, bev: BevImage) -> None:
    """A BEV layer (present step, tensor layout) as a textured quad on the ground (z = 0) of the 3D view."""
    (x0, x1, _), (y0, y1, _) = bev.grid.xbound[:3], bev.grid.ybound[:3]
    rec.log(ground_entity(bev.layer), rr.Mesh3D(
        vertex_positions=[[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]],
        triangle_indices=[[0, 1, 2], [0, 2, 3]], vertex_normals=[[0.0, 0.0, 1.0]] * 4,
        vertex_texcoords=[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],  # u along x (columns), v along y (rows)
        albedo_texture=np.ascontiguousarray(bev.at(0))))


def log_task_layer(rec: rr.RecordingStream, layer: TaskLayer, n_future: int) -> None:
    """One task's layer at the current sample: its BEV pictures (motion ones along ``horizon``, logged from the
    last step back to now, so the ``sample`` timeline shows "now"), its ground quads, metric overlay, map IoU,
    trajectories and the instance centres per horizon step. Leaves the horizon at now."""
    for task, grid in {TASK_OF_LAYER[k]: img.grid for k, img in layer.bev.items()}.items():
        log_bev_overlay(rec, task, grid)
    ids = [t.instance_id for t in layer.trajectories]
    for kind, img in layer.bev.items():
        if kind not in TIME_LAYERS:
            log_bev_image(rec, img, img.at(0))
        if kind in GROUND_LAYERS:
            log_ground(rec, img)
    if layer.map_iou:
        for cls, v in layer.map_iou.items():
            rec.log(f"metrics/map_iou/{cls}", rr.Scalars(v))
    if layer.task != "motion":
        return
    trajs = [t for t in layer.trajectories if len(t.points) > 1]
    rec.log("world/ego/trajectories", rr.LineStrips3D([t.points for t in trajs],
                                                      colors=instance_colors(np.array([t.instance_id for t in trajs],
                                                                                      np.int64)).reshape(-1, 3),
                                                      radii=0.12))
    for t in range(n_future, -1, -1):
        rec.set_time(HORIZON, duration=horizon_seconds(t))
        for kind, img in layer.bev.items():
            if kind in TIME_LAYERS:
                log_bev_image(rec, img, img.at(t), ids)
        now = [(tr.instance_id, tr.points[list(tr.steps).index(t)]) for tr in layer.trajectories if t in tr.steps]
        rec.log("world/ego/motion_now", rr.Points3D(np.array([p for _, p in now], np.float32).reshape(-1, 3),
                                                    colors=instance_colors(np.array([i for i, _ in now], np.int64)),
                                                    radii=0.4))
    rec.set_time(HORIZON, duration=0.0)


# ----------------------------------------------------------------------------------------------------------------
# metrics


@dataclass
class SceneMetrics:
    """The per-keyframe metrics (:class:`viewers.worst_frames.FrameRow`) of the scene one recording holds, by
    keyframe index (a keyframe logged again replaces its row), for the per-camera depth series, the scene's depth
    table and the worst-frames list."""

    rows: dict[int, FrameRow] = field(default_factory=dict)

    def update(self, frame: StudioFrame, score_threshold: float) -> FrameRow:
        row = frame_row(frame, frame.index_in_scene, RowConfig(match=MatchConfig(score_threshold=score_threshold)))
        self.rows[frame.index_in_scene] = row
        return row

    def ordered(self) -> list[FrameRow]:
        return [self.rows[k] for k in sorted(self.rows)]

    def scene_depth(self) -> dict[str, DepthErrorSums]:
        """Camera -> depth error sums over every keyframe held (exact metrics of the union of pixels)."""
        out: dict[str, DepthErrorSums] = {}
        for r in self.rows.values():
            for cam, s in r.depth.items():
                out[cam] = out.get(cam, DepthErrorSums()) + s
        return out


def worst_frames_text(rows: list[FrameRow], scene: str) -> str:
    """Markdown: the worst :data:`WORST_FRAMES_N` keyframes by each :data:`WORST_FRAMES_BY` column the rows have."""
    cols = set(available_columns(rows))
    parts = [f"# Worst keyframes of {scene} ({len(rows)} keyframes)",
             "Keyframe = the index on the `sample` timeline: type it into the time panel to jump there."]
    for column, title in WORST_FRAMES_BY:
        if column in cols:
            parts += [f"## {title}", worst_frames_markdown(rows, column, WORST_FRAMES_N)]
    return "\n\n".join(parts)


def log_scene_metrics(rec: rr.RecordingStream, frame: StudioFrame, metrics: SceneMetrics, row: FrameRow) -> None:
    """At the current sample: per-camera depth AbsRel / RMSE / delta<1.25 scalars, detection matches, the
    depth table of the frame and the scene so far; static: the scene's worst keyframes."""
    for cam, sums in row.depth.items():
        m = sums.metrics()
        for metric, _ in DEPTH_METRICS:
            rec.log(f"metrics/depth/{metric}/{cam}", rr.Scalars(float(getattr(m, metric))))
    if row.has_gt_boxes:
        t = row.det_total()
        for name, v in (("matched", t.tp), ("false_positives", t.fp), ("missed_gt", t.fn)):
            rec.log(f"metrics/det/{name}", rr.Scalars(float(v)))
    if row.depth:
        rec.log("depth/metrics", rr.TextDocument(
            f"### Depth vs GT, keyframe {row.index_in_scene} and the scene so far ({len(metrics.rows)} keyframes)"
            "\n\n" + depth_metrics_markdown(row.depth, metrics.scene_depth()), media_type=rr.MediaType.MARKDOWN))
    rec.log("scene/worst_frames", rr.TextDocument(worst_frames_text(metrics.ordered(), frame.scene_name),
                                                  media_type=rr.MediaType.MARKDOWN), static=True)


def log_timings(rec: rr.RecordingStream, timings: dict[str, float]) -> None:
    for stage, sec in timings.items():
        rec.log(f"timings/{stage}", rr.Scalars(sec * 1000.0))


def log_frame(rec: rr.RecordingStream, frame: StudioFrame, score_threshold: float = 0.3,
              metrics: SceneMetrics | None = None, fixed: dict[str, bytes] | None = None) -> None:
    """Log one whole keyframe at its ``sample`` index (the motion layers along the horizon timeline): the camera
    part, every task layer, the boxes above ``score_threshold``, the metrics (into ``metrics`` when given: the
    scene's keyframes so far; else a scene of this keyframe), the timings."""
    set_frame_time(rec, frame)
    if frame.part is None:
        raise ValueError("log_frame needs a frame of the frame pipeline (viewers.frame_builder.compose_frame)")
    log_camera_part(rec, frame.part, fixed)
    for layer in frame.layers.values():
        log_task_layer(rec, layer, frame.n_future)
    log_pred_boxes(rec, frame.pred_boxes.above(score_threshold))
    metrics = metrics if metrics is not None else SceneMetrics()
    log_scene_metrics(rec, frame, metrics, metrics.update(frame, score_threshold))
    log_timings(rec, frame.timings)
