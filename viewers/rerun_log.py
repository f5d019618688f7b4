"""StudioFrame -> rerun: entity layout, timelines and the blueprint (shared by the live stream and ``.rrd`` files).

Entities (ego frame of the present keyframe, ``world`` is right-handed z-up):

* ``world/ego/car`` (GLB), ``world/ego/cameras/<CAM>`` (Transform3D + Pinhole + JPEG image) with
  ``.../pred_boxes`` and ``.../gt_boxes`` (projected wireframes, LineStrips2D);
* ``world/ego/pred_boxes``, ``world/ego/gt_boxes`` (Boxes3D), ``world/ego/pred_velocity`` (Arrows3D),
  ``world/ego/lifted_points`` (Points3D coloured by depth probability), ``world/ego/trajectories`` (LineStrips3D),
  ``world/ego/motion_now`` (Points3D of the instance centres at the current horizon step), ``world/ego/depth_ray``;
* ``bev/<task>/<layer>`` BEV images (forward up), motion layers per ``horizon`` step;
* ``depth/<CAM>/expected``, ``depth/<CAM>/entropy`` (images), ``depth/probe`` (BarChart of the CAM_FRONT centre);
* ``metrics/...`` and ``timings/...`` scalars.

Timelines: ``scene_time`` (keyframe timestamp), ``sample`` (index in the scene), ``horizon`` (0 = present ..
n_future) for the motion predictions.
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
from viewers.frame import TIME_LAYERS, BevLayer, Boxes, StudioFrame
from viewers.geometry3d import projected_box_segments, yaw_quaternion_xyzw

SCENE_TIME = "scene_time"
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
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), rrb.TimePanel(state="expanded"),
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


def set_frame_time(rec: rr.RecordingStream, frame: StudioFrame) -> None:
    rec.set_time(SCENE_TIME, timestamp=frame.timestamp)
    rec.set_time(SAMPLE, sequence=frame.index_in_scene)
    rec.set_time(HORIZON, sequence=0)


def log_frame(rec: rr.RecordingStream, frame: StudioFrame, score_threshold: float = 0.3) -> None:
    """Log one keyframe at its scene time (and the motion layers along the horizon timeline)."""
    set_frame_time(rec, frame)
    pred = frame.pred_boxes.above(score_threshold)
    gt = frame.gt_boxes if frame.gt_boxes is not None else Boxes.empty()
    for cam in frame.cameras:
        ent = camera_entity(cam.name)
        h, w = cam.image.shape[:2]
        rot, tran = cam.cam_to_ego[:3, :3], cam.cam_to_ego[:3, 3]
        rec.log(ent, rr.Transform3D(translation=tran, mat3x3=rot))
        rec.log(ent, rr.Pinhole(image_from_camera=cam.intrinsic, width=w, height=h,
                                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.5))
        rec.log(ent, rr.EncodedImage(contents=_jpeg(cam.image), media_type="image/jpeg"))
        for name, boxes, color in (("pred_boxes", pred, None), ("gt_boxes", gt, GT_BOX_COLOR)):
            segs, owner = projected_box_segments(boxes.centers, boxes.sizes, boxes.yaw, cam.cam_to_ego,
                                                 cam.intrinsic, (h, w))
            cols = class_colors(boxes.labels[owner]) if color is None else np.tile(color, (len(segs), 1))
            rec.log(f"{ent}/{name}", rr.LineStrips2D(segs, colors=cols, radii=0.8))
        rec.log(f"depth/{cam.name}/expected", rr.Image(colormap(cam.expected_depth, 0.0, 60.0)))
        rec.log(f"depth/{cam.name}/entropy", rr.Image(colormap(cam.entropy, 0.0, float(np.log(59.0)))))

    rec.log("world/ego/pred_boxes", _boxes3d(pred, class_colors(pred.labels), _box_labels(pred)))
    rec.log("world/ego/gt_boxes", _boxes3d(gt, np.tile(GT_BOX_COLOR, (len(gt), 1)), None))
    moving = np.linalg.norm(pred.velocity, axis=1) > 0.2
    origins = pred.centers[moving]
    vectors = np.concatenate([pred.velocity[moving], np.zeros((int(moving.sum()), 1), np.float32)], 1)
    rec.log("world/ego/pred_velocity", rr.Arrows3D(origins=origins, vectors=vectors,
                                                   colors=class_colors(pred.labels[moving])))
    pts = frame.points
    rec.log("world/ego/lifted_points", rr.Points3D(pts.points, colors=colormap(pts.probability, 0.0, 1.0),
                                                   radii=POINT_RADIUS))
    if frame.probe is not None:
        rec.log("depth/probe", rr.BarChart(frame.probe.probabilities, abscissa=frame.probe.bins))
        rec.log("world/ego/depth_ray", rr.Points3D(frame.probe.ray, colors=colormap(frame.probe.probabilities,
                                                                                     0.0, 1.0), radii=0.15))
    trajs = [t for t in frame.trajectories if len(t.points) > 1]
    rec.log("world/ego/trajectories", rr.LineStrips3D([t.points for t in trajs],
                                                      colors=instance_colors(np.array([t.instance_id for t in trajs],
                                                                                      np.int64)).reshape(-1, 3),
                                                      radii=0.12, labels=[f"id {t.instance_id}" for t in trajs]))
    for layer, img in frame.bev.items():
        if layer in TIME_LAYERS:
            continue
        rec.log(bev_entity(layer), rr.Image(forward_up(img.at(0))))
    if frame.map_iou:
        for cls, v in frame.map_iou.items():
            rec.log(f"metrics/map_iou/{cls}", rr.Scalars(v))
    rec.log("metrics/pred_boxes", rr.Scalars(float(len(pred))))
    for stage, sec in frame.timings.items():
        rec.log(f"timings/{stage}", rr.Scalars(sec * 1000.0))

    for t in range(frame.n_future + 1):
        rec.set_time(HORIZON, sequence=t)
        for layer, img in frame.bev.items():
            if layer in TIME_LAYERS:
                rec.log(bev_entity(layer), rr.Image(forward_up(img.at(t))))
        now = [(tr.instance_id, tr.points[list(tr.steps).index(t)]) for tr in frame.trajectories if t in tr.steps]
        rec.log("world/ego/motion_now", rr.Points3D(np.array([p for _, p in now], np.float32).reshape(-1, 3),
                                                    colors=instance_colors(np.array([i for i, _ in now], np.int64)),
                                                    radii=0.4))
    rec.set_time(HORIZON, sequence=0)
