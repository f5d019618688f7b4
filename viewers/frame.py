"""Viewer-neutral records of one predicted keyframe (numpy only), consumed by the viser and rerun viewers.

Frames: everything 3D is in the ego frame of the present keyframe (x forward, y left, z up, metres). BEV images are
in tensor layout ``[H = y cells, W = x cells]`` (row 0 = most negative y, col 0 = most negative x).
Box yaw follows the clockwise convention of docs/PAPER_TO_CODE.md §2: the ``x_size`` edge points along
``(cos yaw, -sin yaw)``.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from beverse.config import BEVGrid


class BevLayer(str, enum.Enum):
    """The BEV layers a frame can carry (value = URL / entity name)."""

    DET_HEATMAP = "det_heatmap"
    MAP_PRED = "map_pred"
    MAP_GT = "map_gt"
    MAP_DIFF = "map_diff"
    MOTION_SEGMENTATION = "motion_segmentation"
    MOTION_INSTANCES = "motion_instances"
    MOTION_CENTERNESS = "motion_centerness"
    MOTION_FLOW = "motion_flow"
    BEV_FEATURE_NORM = "bev_feature_norm"


TIME_LAYERS: frozenset[BevLayer] = frozenset({
    BevLayer.MOTION_SEGMENTATION, BevLayer.MOTION_INSTANCES, BevLayer.MOTION_CENTERNESS, BevLayer.MOTION_FLOW})
"""Layers with one image per prediction horizon step (present + n_future)."""
FRAME_LAYERS: frozenset[BevLayer] = frozenset({BevLayer.BEV_FEATURE_NORM})
"""Layers with one image per input frame (t-S+1 .. t, each in its own ego frame)."""


@dataclass
class Boxes:
    """``n`` 3D boxes in the ego frame. centers: gravity centres ``[n, 3]``; sizes ``[n, 3]`` (x_size, y_size,
    z_size); yaw ``[n]`` (clockwise convention); velocity ``[n, 2]`` m/s; labels ``[n]`` global class ids;
    scores ``[n]`` (1 for ground truth)."""

    centers: np.ndarray
    sizes: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    labels: np.ndarray
    scores: np.ndarray

    @staticmethod
    def empty() -> "Boxes":
        z = np.zeros((0, 3), np.float32)
        return Boxes(z, z.copy(), np.zeros(0, np.float32), np.zeros((0, 2), np.float32),
                     np.zeros(0, np.int64), np.zeros(0, np.float32))

    @staticmethod
    def from_bottom_boxes(boxes9: np.ndarray, labels: np.ndarray, scores: np.ndarray | None = None) -> "Boxes":
        """From ``[n, 9]`` (x, y, z_bottom, x_size, y_size, z_size, yaw, vx, vy) boxes (dataset / decoder format)."""
        b = np.asarray(boxes9, dtype=np.float32).reshape(-1, 9)
        centers = b[:, :3].copy()
        centers[:, 2] += b[:, 5] / 2.0
        sc = np.ones(len(b), np.float32) if scores is None else np.asarray(scores, np.float32).reshape(-1)
        return Boxes(centers, b[:, 3:6].copy(), b[:, 6].copy(), b[:, 7:9].copy(),
                     np.asarray(labels, np.int64).reshape(-1), sc)

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def select(self, keep: np.ndarray) -> "Boxes":
        return Boxes(self.centers[keep], self.sizes[keep], self.yaw[keep], self.velocity[keep], self.labels[keep],
                     self.scores[keep])

    def above(self, score_threshold: float) -> "Boxes":
        return self.select(self.scores >= score_threshold)


@dataclass
class CameraView:
    """One camera of the present keyframe.

    image: network-input RGB ``[H, W, 3]`` uint8 (de-normalised); intrinsic: pinhole K of that image (post-
    augmentation applied); cam_to_ego: ``[4, 4]`` (OpenCV camera axes: x right, y down, z forward);
    expected_depth / entropy: ``[fH, fW]`` maps of the depth distribution (metres / nats);
    gt_depth: ``[H, W]`` metres at network-input pixels (0 = unknown) when the dataset ships depth PNGs.
    """

    name: str
    image: np.ndarray
    intrinsic: np.ndarray
    cam_to_ego: np.ndarray
    expected_depth: np.ndarray
    entropy: np.ndarray
    gt_depth: np.ndarray | None = None


@dataclass
class BevImage:
    """A BEV layer as RGB images ``[T, H, W, 3]`` (T = 1 for single-time layers) on a metric grid."""

    layer: BevLayer
    images: np.ndarray
    grid: BEVGrid

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) metres."""
        return (self.grid.xbound[0], self.grid.xbound[1], self.grid.ybound[0], self.grid.ybound[1])

    def at(self, t: int) -> np.ndarray:
        """Image of step ``t`` (clamped), ``[H, W, 3]``."""
        return self.images[int(np.clip(t, 0, len(self.images) - 1))]


@dataclass
class Trajectory:
    """Future centre trajectory of one predicted instance: ``points [T, 3]`` ego metres at the present-frame steps
    where the instance exists (``steps [T]``, 0 = present)."""

    instance_id: int
    points: np.ndarray
    steps: np.ndarray


@dataclass
class LiftedPoints:
    """Lifted frustum points of the present frame kept after thresholding / decimation: ``points [M, 3]`` ego,
    ``probability [M]`` depth-bin probability, ``camera [M]`` camera index."""

    points: np.ndarray
    probability: np.ndarray
    camera: np.ndarray


@dataclass
class DepthProbe:
    """The depth distribution at one network-input pixel of one camera.

    bins ``[D]`` metres; probabilities ``[D]``; ray ``[D, 3]`` ego points of the bins; cell = (row, col) of the
    feature map used; gt_depth metres or None.
    """

    camera: str
    u: float
    v: float
    cell: tuple[int, int]
    bins: np.ndarray
    probabilities: np.ndarray
    expected_depth: float
    entropy: float
    ray: np.ndarray
    gt_depth: float | None = None


@dataclass
class CameraPart:
    """The per-sample part of a frame: everything that depends on the sample only (not on grids, switches or
    display settings), built once per sample by the frame pipeline.

    cameras: the present frame's 6 cameras (images, depth summaries, GT depth); depth ``[N, D, fH, fW]`` depth-bin
    probabilities of the present frame; geometry ``[N, D, fH, fW, 3]`` ego points of its frustum; bins ``[D]``
    metres; image_size (H, W) of the network input; points: lifted frustum points; gt_boxes (None without labels);
    feature_norm: the per-frame BEV feature norm layer (``[S, H, W, 3]``, each frame in its own ego frame);
    centre_probe: the depth distribution at the centre of CAM_FRONT.
    """

    sample_token: str
    scene_token: str
    scene_name: str
    index_in_scene: int
    timestamp: float
    cameras: list[CameraView]
    depth: np.ndarray
    geometry: np.ndarray
    bins: np.ndarray
    image_size: tuple[int, int]
    points: LiftedPoints
    gt_boxes: Boxes | None
    feature_norm: BevImage | None
    centre_probe: DepthProbe | None
    n_future: int
    random_weights: bool = False

    def camera_index(self, camera: str) -> int:
        names = [c.name for c in self.cameras]
        if camera not in names:
            raise KeyError(f"unknown camera {camera!r}; cameras are {', '.join(names)}")
        return names.index(camera)


@dataclass
class TaskLayer:
    """One task's part of a frame on one grid, post-processed: what its grid sampler, decoder and post-processing
    give for (sample, task, grid, alignment, temporal switch). ``bev`` holds the task's BEV layers; ``boxes`` the
    decoded detections (all of them: a score threshold is a display setting; with the studio's display
    de-duplication, :class:`beverse.postprocess.display.DisplayDedupConfig`, without the duplicates it removed,
    counted in ``duplicates_removed``); ``trajectories`` the motion instances' centre tracks; ``map_iou`` per-class
    IoU against the GT (percent) when there is GT."""

    task: str
    grid: BEVGrid
    bev: dict[BevLayer, BevImage] = field(default_factory=dict)
    boxes: Boxes | None = None
    duplicates_removed: int = 0
    trajectories: list[Trajectory] = field(default_factory=list)
    map_iou: dict[str, float] | None = None
    build_s: float = 0.0


@dataclass
class StudioFrame:
    """Everything the viewers draw for one keyframe: a :class:`CameraPart` plus one :class:`TaskLayer` per task
    (``part`` and ``layers``; viewers redraw only the pieces whose object changed), flattened into the fields
    below for simple consumers (API, share, recordings)."""

    sample_token: str
    scene_token: str
    scene_name: str
    index_in_scene: int
    timestamp: float
    cameras: list[CameraView]
    pred_boxes: Boxes
    gt_boxes: Boxes | None
    points: LiftedPoints
    bev: dict[BevLayer, BevImage]
    trajectories: list[Trajectory]
    map_iou: dict[str, float] | None
    n_future: int
    grids: dict[str, BEVGrid]
    probe: DepthProbe | None = None
    """The depth distribution at the centre of CAM_FRONT (what the rerun bar chart shows)."""
    timings: dict[str, float] = field(default_factory=dict)
    counters: dict[str, object] = field(default_factory=dict)
    random_weights: bool = False
    part: CameraPart | None = None
    layers: dict[str, TaskLayer] = field(default_factory=dict)
