"""Request / response models of the JSON API (all geometry in the present keyframe's ego frame, metres)."""
from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from beverse.config import CLASS_NAMES
from app.grids import TaskGrid
from viewers.frame import Boxes, DepthProbe, StudioFrame


class ErrorOut(BaseModel):
    """An error reply: a message, or (request validation) a list of field errors."""

    detail: str | list[dict[str, Any]]


class Health(BaseModel):
    status: str
    model: str
    tasks: list[str]
    random_weights: bool
    checkpoint: str | None
    dataset: str
    viewers: dict[str, str | None]
    viewer_problems: dict[str, str] = Field(default_factory=dict,
                                            description="why a viewer is not running (its own error output)")
    queue: dict[str, int] = Field(default_factory=dict, description="model queue: pending, limit, rejected, ...")


class SceneOut(BaseModel):
    name: str
    token: str
    sample_count: int


class SampleOut(BaseModel):
    token: str
    index: int
    scene_token: str


class PredictRequest(BaseModel):
    """Switches of one prediction; ``grids`` override the server's grid settings for this call only."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types exactly: 0 is not false
    align: bool = Field(True, description="ego-motion alignment of past BEV frames")
    temporal: bool = Field(True, description="temporal fusion (False: the present frame repeated)")
    score_threshold: float = Field(0.3, ge=0.0, le=1.0, allow_inf_nan=False,
                                   description="minimum box score returned")
    grids: dict[str, TaskGrid] | None = None


class BoxOut(BaseModel):
    """A 3D box: ``center`` is the gravity centre; ``yaw`` uses the clockwise convention (the x_size edge points
    along (cos yaw, -sin yaw)); ``velocity`` (vx, vy) m/s."""

    center: list[float]
    size: list[float]
    yaw: float
    velocity: list[float]
    label: int
    class_name: str = Field(alias="class")
    score: float

    model_config = ConfigDict(populate_by_name=True)


class MotionInstanceOut(BaseModel):
    """A predicted instance: centre positions (x, y, z) at the horizon ``steps`` (0 = present) where it exists."""

    id: int
    steps: list[int]
    trajectory: list[list[float]]


class PredictResponse(BaseModel):
    sample_token: str
    scene_token: str
    scene_name: str
    index_in_scene: int
    random_weights: bool
    boxes: list[BoxOut]
    gt_box_count: int | None
    map_iou: dict[str, float] | None
    motion_instances: list[MotionInstanceOut]
    n_future: int
    grids: dict[str, TaskGrid]
    timings: dict[str, float] = Field(description="seconds per stage for this call (absent = served from cache)")
    work: dict[str, Any] = Field(description="what this call computed: images encoded, decoder runs per task, ...")
    totals: dict[str, Any]
    cache: dict[str, Any]


class DepthOut(BaseModel):
    camera: str
    u: float
    v: float
    feature_cell: list[int] = Field(description="(row, col) of the depth-net cell used")
    bins: list[float] = Field(description="depth bin centres, metres")
    probabilities: list[float]
    expected_depth: float
    entropy: float = Field(description="nats")
    gt_depth: float | None = Field(description="metres from the depth PNG, None without one / no depth there")
    ray: list[list[float]] = Field(description="ego-frame points of the bins along the pixel's ray")


class GridOut(BaseModel):
    grid: TaskGrid
    trained: TaskGrid
    shape: list[int] = Field(description="(H = y cells, W = x cells)")


class GridsOut(BaseModel):
    tasks: dict[str, GridOut]
    bev_extent: TaskGrid = Field(description="the trained BEV; task grids must stay inside it")
    max_cells: int
    min_cells_per_axis: int


class RecordingRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types exactly: 0 is not false
    scene: str = Field(description="scene name or token")
    start: int = Field(0, ge=0, description="first keyframe index in the scene")
    stop: int | None = Field(None, ge=1, description="one past the last keyframe index (default: end of scene)")
    align: bool = True
    temporal: bool = True


class RecordingOut(BaseModel):
    name: str
    url: str
    frames: int
    bytes: int


def boxes_out(boxes: Boxes) -> list[BoxOut]:
    out = []
    for i in range(len(boxes)):
        label = int(boxes.labels[i])
        out.append(BoxOut(center=[float(v) for v in boxes.centers[i]], size=[float(v) for v in boxes.sizes[i]],
                          yaw=float(boxes.yaw[i]), velocity=[float(v) for v in boxes.velocity[i]], label=label,
                          class_name=CLASS_NAMES[label] if 0 <= label < len(CLASS_NAMES) else str(label),
                          score=float(boxes.scores[i])))
    return out


def predict_out(frame: StudioFrame, score_threshold: float, timings: dict[str, float], work: dict[str, Any],
                totals: dict[str, Any], cache: dict[str, Any]) -> PredictResponse:
    return PredictResponse(
        sample_token=frame.sample_token, scene_token=frame.scene_token, scene_name=frame.scene_name,
        index_in_scene=frame.index_in_scene, random_weights=frame.random_weights,
        boxes=boxes_out(frame.pred_boxes.above(score_threshold)),
        gt_box_count=None if frame.gt_boxes is None else len(frame.gt_boxes), map_iou=frame.map_iou,
        motion_instances=[MotionInstanceOut(id=t.instance_id, steps=[int(s) for s in t.steps],
                                            trajectory=[[float(v) for v in p] for p in t.points])
                          for t in frame.trajectories],
        n_future=frame.n_future, grids={k: TaskGrid.of(g) for k, g in frame.grids.items()},
        timings=timings, work=work, totals=totals, cache=cache)


def depth_out(p: DepthProbe) -> DepthOut:
    return DepthOut(camera=p.camera, u=p.u, v=p.v, feature_cell=list(p.cell), bins=p.bins.tolist(),
                    probabilities=p.probabilities.tolist(), expected_depth=p.expected_depth, entropy=p.entropy,
                    gt_depth=p.gt_depth, ray=p.ray.tolist())
