"""StudioFrame -> rerun: entity layout, timelines and the blueprint (shared by the live stream and ``.rrd`` files).

A frame is logged piece by piece, as the frame pipeline makes it: :func:`log_camera_part` (per sample),
:func:`log_task_layer` (per task and grid), :func:`log_pred_boxes` (per detection layer and score threshold),
:func:`log_timings`; :func:`log_frame` logs all of them (recordings), the live publisher
(:mod:`viewers.rerun_stream`) only the pieces that changed.

Entities (ego frame of the present keyframe, ``world`` is right-handed z-up):

* ``world/ego/car`` (GLB), ``world/ego/cameras/<CAM>`` (Transform3D + Pinhole + JPEG image) with
  ``.../pred_boxes`` and ``.../gt_boxes`` (projected wireframes, LineStrips2D);
* ``world/ego/pred_boxes``, ``world/ego/gt_boxes`` (Boxes3D), ``world/ego/pred_velocity`` (Arrows3D),
  ``world/ego/lifted_points`` (Points3D coloured by depth probability), ``world/ego/trajectories`` (LineStrips3D),
  ``world/ego/motion_now`` (Points3D of the instance centres at the current horizon step), ``world/ego/depth_ray``;
* ``bev/<task>/<layer>`` BEV images (forward up), motion layers per ``horizon`` step;
* ``depth/<CAM>/expected``, ``depth/<CAM>/entropy`` (images), ``depth/probe`` (BarChart of the CAM_FRONT centre);
* ``metrics/...`` and ``timings/...`` scalars.

Timelines: ``sample`` (keyframe index in its scene; one recording holds one scene, so the timeline has no gaps)
and ``horizon`` (0 = present .. n_future) for the motion predictions.
"""
from __future__ import annotations

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from beverse.config import CAMERA_NAMES, CLASS_NAMES
from viewers.bev_layers import forward_up
from viewers.colors import GT_BOX_COLOR, class_colors, colormap, instance_colors
from viewers.ego_car import ego_car_glb
from viewers.frame import TIME_LAYERS, BevLayer, Boxes, CameraPart, StudioFrame, TaskLayer
from viewers.geometry3d import projected_box_segments, yaw_quaternion_xyzw

SAMPLE = "sample"
HORIZON = "horizon"

TASK_OF_LAYER: dict[BevLayer, str] = {
    BevLayer.DET_HEATMAP: "det", BevLayer.MAP_PRED: "map", BevLayer.MAP_GT: "map", BevLayer.MAP_DIFF: "map",
    BevLayer.MOTION_SEGMENTATION: "motion", BevLayer.MOTION_INSTANCES: "motion",
    BevLayer.MOTION_CENTERNESS: "motion", BevLayer.MOTION_FLOW: "motion", BevLayer.BEV_FEATURE_NORM: "features",
}
JPEG_QUALITY = 85
POINT_RADIUS = 0.08


def bev_entity(layer: BevLayer) -> str:
    return f"bev/{TASK_OF_LAYER[layer]}/{layer.value}"


def camera_entity(camera: str) -> str:
    return f"world/ego/cameras/{camera}"


def blueprint() -> rrb.Blueprint:
    """6 camera views (with projected boxes), the 3D view, BEV views per task and the depth bar chart."""
    cams = rrb.Grid(*[rrb.Spatial2DView(name=c, origin=camera_entity(c)) for c in CAMERA_NAMES], grid_columns=3)
    bev = rrb.Tabs(
        rrb.Spatial2DView(name="det heatmap", origin=bev_entity(BevLayer.DET_HEATMAP)),
        rrb.Spatial2DView(name="map pred", origin=bev_entity(BevLayer.MAP_PRED)),
        rrb.Spatial2DView(name="map GT", origin=bev_entity(BevLayer.MAP_GT)),
        rrb.Spatial2DView(name="map diff", origin=bev_entity(BevLayer.MAP_DIFF)),
        rrb.Spatial2DView(name="motion instances", origin=bev_entity(BevLayer.MOTION_INSTANCES)),
        rrb.Spatial2DView(name="motion segmentation", origin=bev_entity(BevLayer.MOTION_SEGMENTATION)),
        rrb.Spatial2DView(name="motion centerness", origin=bev_entity(BevLayer.MOTION_CENTERNESS)),
        rrb.Spatial2DView(name="motion flow", origin=bev_entity(BevLayer.MOTION_FLOW)),
        rrb.Spatial2DView(name="BEV feature norm", origin=bev_entity(BevLayer.BEV_FEATURE_NORM)),
    )
    right = rrb.Vertical(bev, rrb.BarChartView(name="depth distribution (CAM_FRONT centre)", origin="depth/probe"),
                         rrb.TimeSeriesView(name="timings", origin="timings"), row_shares=[3, 2, 1])
    left = rrb.Vertical(cams, rrb.Spatial3DView(name="3D", origin="world"), row_shares=[2, 3])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]),
                         rrb.TimePanel(state="expanded", timeline=SAMPLE),
                         collapse_panels=False)


def log_static(rec: rr.RecordingStream) -> None:
    """Coordinates and the ego car (once per recording)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/ego/car", rr.Asset3D(contents=ego_car_glb(), media_type="model/gltf-binary"), static=True)


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return buf.tobytes()


def _box_labels(boxes: Boxes) -> list[str]:
    return [f"{CLASS_NAMES[int(l)] if 0 <= int(l) < len(CLASS_NAMES) else l} {s:.2f}"
            for l, s in zip(boxes.labels, boxes.scores)]


def _boxes3d(boxes: Boxes, colors: np.ndarray, labels: list[str] | None) -> rr.Boxes3D:
    return rr.Boxes3D(centers=boxes.centers, half_sizes=boxes.sizes / 2.0,
                      quaternions=[rr.Quaternion(xyzw=q) for q in yaw_quaternion_xyzw(boxes.yaw)],
                      colors=colors, labels=labels, class_ids=boxes.labels.astype(np.uint16),
                      fill_mode="MajorWireframe")


def set_sample_time(rec: rr.RecordingStream, index: int) -> None:
    """The keyframe's place on the ``sample`` timeline (horizon step 0)."""
    rec.set_time(SAMPLE, sequence=int(index))
    rec.set_time(HORIZON, sequence=0)


def set_frame_time(rec: rr.RecordingStream, frame: StudioFrame) -> None:
    set_sample_time(rec, frame.index_in_scene)


def _projected(rec: rr.RecordingStream, cams: list, name: str, boxes: Boxes, color: tuple | None) -> None:
    for cam in cams:
        h, w = cam.image.shape[:2]
        segs, owner = projected_box_segments(boxes.centers, boxes.sizes, boxes.yaw, cam.cam_to_ego, cam.intrinsic,
                                             (h, w))
        cols = class_colors(boxes.labels[owner]) if color is None else np.tile(color, (len(segs), 1))
        rec.log(f"{camera_entity(cam.name)}/{name}", rr.LineStrips2D(segs, colors=cols, radii=0.8))


def log_camera_part(rec: rr.RecordingStream, part: CameraPart) -> None:
    """The per-sample part at the current time: cameras (pose, pinhole, JPEG, projected GT boxes), depth images,
    lifted points, GT boxes, the BEV feature norm and the CAM_FRONT-centre depth distribution."""
    gt = part.gt_boxes if part.gt_boxes is not None else Boxes.empty()
    for cam in part.cameras:
        ent = camera_entity(cam.name)
        h, w = cam.image.shape[:2]
        rot, tran = cam.cam_to_ego[:3, :3], cam.cam_to_ego[:3, 3]
        rec.log(ent, rr.Transform3D(translation=tran, mat3x3=rot))
        rec.log(ent, rr.Pinhole(image_from_camera=cam.intrinsic, width=w, height=h,
                                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.5))
        rec.log(ent, rr.EncodedImage(contents=_jpeg(cam.image), media_type="image/jpeg"))
        rec.log(f"depth/{cam.name}/expected", rr.Image(colormap(cam.expected_depth, 0.0, 60.0)))
        rec.log(f"depth/{cam.name}/entropy", rr.Image(colormap(cam.entropy, 0.0, float(np.log(59.0)))))
    _projected(rec, part.cameras, "gt_boxes", gt, GT_BOX_COLOR)
    rec.log("world/ego/gt_boxes", _boxes3d(gt, np.tile(GT_BOX_COLOR, (len(gt), 1)), None))
    pts = part.points
    rec.log("world/ego/lifted_points", rr.Points3D(pts.points, colors=colormap(pts.probability, 0.0, 1.0),
                                                   radii=POINT_RADIUS))
    if part.centre_probe is not None:
        p = part.centre_probe
        rec.log("depth/probe", rr.BarChart(p.probabilities, abscissa=p.bins))
        rec.log("world/ego/depth_ray", rr.Points3D(p.ray, colors=colormap(p.probabilities, 0.0, 1.0), radii=0.15))
    if part.feature_norm is not None:
        rec.log(bev_entity(BevLayer.BEV_FEATURE_NORM), rr.Image(forward_up(part.feature_norm.at(-1))))


def log_pred_boxes(rec: rr.RecordingStream, frame: StudioFrame, pred: Boxes) -> None:
    """Predicted boxes (already thresholded) at the current time: 3D, velocity arrows, projected into every camera,
    and their count."""
    _projected(rec, frame.cameras, "pred_boxes", pred, None)
    rec.log("world/ego/pred_boxes", _boxes3d(pred, class_colors(pred.labels), _box_labels(pred)))
    moving = np.linalg.norm(pred.velocity, axis=1) > 0.2
    vectors = np.concatenate([pred.velocity[moving], np.zeros((int(moving.sum()), 1), np.float32)], 1)
    rec.log("world/ego/pred_velocity", rr.Arrows3D(origins=pred.centers[moving], vectors=vectors,
                                                   colors=class_colors(pred.labels[moving])))
    rec.log("metrics/pred_boxes", rr.Scalars(float(len(pred))))


def log_task_layer(rec: rr.RecordingStream, layer: TaskLayer, n_future: int) -> None:
    """One task's layer at the current sample: its BEV images (motion ones along ``horizon``), map IoU,
    trajectories and the instance centres per horizon step. Leaves the horizon at 0."""
    for kind, img in layer.bev.items():
        if kind not in TIME_LAYERS:
            rec.log(bev_entity(kind), rr.Image(forward_up(img.at(0))))
    if layer.map_iou:
        for cls, v in layer.map_iou.items():
            rec.log(f"metrics/map_iou/{cls}", rr.Scalars(v))
    if layer.task != "motion":
        return
    trajs = [t for t in layer.trajectories if len(t.points) > 1]
    rec.log("world/ego/trajectories", rr.LineStrips3D([t.points for t in trajs],
                                                      colors=instance_colors(np.array([t.instance_id for t in trajs],
                                                                                      np.int64)).reshape(-1, 3),
                                                      radii=0.12, labels=[f"id {t.instance_id}" for t in trajs]))
    for t in range(n_future + 1):
        rec.set_time(HORIZON, sequence=t)
        for kind, img in layer.bev.items():
            if kind in TIME_LAYERS:
                rec.log(bev_entity(kind), rr.Image(forward_up(img.at(t))))
        now = [(tr.instance_id, tr.points[list(tr.steps).index(t)]) for tr in layer.trajectories if t in tr.steps]
        rec.log("world/ego/motion_now", rr.Points3D(np.array([p for _, p in now], np.float32).reshape(-1, 3),
                                                    colors=instance_colors(np.array([i for i, _ in now], np.int64)),
                                                    radii=0.4))
    rec.set_time(HORIZON, sequence=0)


def log_timings(rec: rr.RecordingStream, timings: dict[str, float]) -> None:
    for stage, sec in timings.items():
        rec.log(f"timings/{stage}", rr.Scalars(sec * 1000.0))


def log_frame(rec: rr.RecordingStream, frame: StudioFrame, score_threshold: float = 0.3) -> None:
    """Log one whole keyframe at its ``sample`` index (the motion layers along the horizon timeline): the camera
    part, every task layer, the boxes above ``score_threshold``, the timings."""
    set_frame_time(rec, frame)
    if frame.part is None:
        raise ValueError("log_frame needs a frame of the frame pipeline (viewers.frame_builder.compose_frame)")
    log_camera_part(rec, frame.part)
    for layer in frame.layers.values():
        log_task_layer(rec, layer, frame.n_future)
    log_pred_boxes(rec, frame, frame.pred_boxes.above(score_threshold))
    log_timings(rec, frame.timings)
