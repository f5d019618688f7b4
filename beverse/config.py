"""Typed configuration of BEVerse: plain dataclasses and preset functions (no registry).

Presets (docs/PAPER_TO_CODE.md §1): ``tiny``, ``small`` (paper), ``tiny-1f`` / ``small-1f`` (single frame),
``tiny-det`` / ``tiny-map`` / ``tiny-motion`` (single task, multi-frame), and ``nano``, a CPU demo preset that keeps
every stage of the paper and the task grids' extents at a size that trains and streams on 2 CPU cores.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

CLASS_NAMES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
"""Global detection class order (docs/PAPER_TO_CODE.md §1.4)."""

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT",
)
"""Camera order of the model input (docs/PAPER_TO_CODE.md §1.2)."""

MAP_CLASSES: tuple[str, ...] = ("background", "divider", "ped_crossing", "boundary")

TASKS: tuple[str, ...] = ("map", "3dod", "motion")
"""Order in which the multi-task head builds its tasks (docs/PAPER_TO_CODE.md §4.5)."""


@dataclass(frozen=True)
class BEVGrid:
    """A metric BEV grid: bounds are (lower, upper, step) in metres, ego frame.

    Tensor layout ``[H = ny (y), W = nx (x)]``. ``bx`` = first cell centre, ``nx`` = (cells along x, cells along y).
    """

    xbound: tuple[float, float, float]
    ybound: tuple[float, float, float]
    zbound: tuple[float, float, float] = (-10.0, 10.0, 20.0)

    @property
    def dx(self) -> tuple[float, float, float]:
        return (self.xbound[2], self.ybound[2], self.zbound[2])

    @property
    def bx(self) -> tuple[float, float, float]:
        return tuple(b[0] + b[2] / 2.0 for b in (self.xbound, self.ybound, self.zbound))  # type: ignore[return-value]

    @property
    def nx(self) -> tuple[int, int, int]:
        return tuple(int(round((b[1] - b[0]) / b[2])) for b in (self.xbound, self.ybound, self.zbound))  # type: ignore

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (cells along y, cells along x)."""
        return (self.nx[1], self.nx[0])

    def with_resolution(self, step_x: float, step_y: float | None = None) -> "BEVGrid":
        sy = step_x if step_y is None else step_y
        return replace(self, xbound=(self.xbound[0], self.xbound[1], step_x), ybound=(self.ybound[0], self.ybound[1], sy))


DET_GRID = BEVGrid((-51.2, 51.2, 0.8), (-51.2, 51.2, 0.8))
MAP_GRID = BEVGrid((-30.0, 30.0, 0.15), (-15.0, 15.0, 0.15))
MOTION_GRID = BEVGrid((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5))


@dataclass(frozen=True)
class SwinConfig:
    """Swin Transformer image backbone (mmcv flavour, docs/PAPER_TO_CODE.md §4.1)."""

    embed_dims: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = 7
    mlp_ratio: float = 4.0
    out_indices: tuple[int, ...] = (2, 3)
    with_cp: bool = False

    @property
    def out_channels(self) -> tuple[int, ...]:
        return tuple(self.embed_dims * 2 ** i for i in self.out_indices)


@dataclass(frozen=True)
class ResNetConfig:
    """ResNet image backbone (BasicBlock, mmdet names), a light alternative for CPU presets."""

    depth: Literal[18, 34] = 18
    base_channels: int = 64
    out_indices: tuple[int, ...] = (2, 3)  # stride 16 and 32

    @property
    def out_channels(self) -> tuple[int, ...]:
        return tuple(self.base_channels * 2 ** i for i in self.out_indices)


@dataclass(frozen=True)
class ImageEncoderConfig:
    """Image-view encoder: backbone + FPN_LSS neck (stride 16)."""

    backbone: SwinConfig | ResNetConfig = field(default_factory=SwinConfig)
    neck_channels: int = 512
    image_size: tuple[int, int] = (256, 704)  # network input (H, W)


@dataclass(frozen=True)
class ViewTransformerConfig:
    """LSS view transformer (docs/PAPER_TO_CODE.md §4.3)."""

    dbound: tuple[float, float, float] = (1.0, 60.0, 1.0)
    context_channels: int = 64
    downsample: int = 16
    grid: BEVGrid = DET_GRID

    @property
    def depth_bins(self) -> int:
        return int(round((self.dbound[1] - self.dbound[0]) / self.dbound[2]))


@dataclass(frozen=True)
class TemporalConfig:
    """Spatio-temporal BEV encoder (docs/PAPER_TO_CODE.md §4.4). ``receptive_field == 1`` means the identity (single frame)."""

    receptive_field: int = 3
    input_egopose: bool = True
    skip_connection: bool = True


@dataclass(frozen=True)
class TaskEncoderConfig:
    """BevEncode task encoder (docs/PAPER_TO_CODE.md §4.5): 3 stages of Basic blocks, lssfpn-style upsampling."""

    stage_channels: tuple[int, int, int] = (128, 256, 512)
    blocks: tuple[int, int, int] = (2, 2, 2)
    out_channels: int = 256


@dataclass(frozen=True)
class DetHeadConfig:
    """CenterPoint head (docs/PAPER_TO_CODE.md §1.4, §4.6, §8.1)."""

    grid: BEVGrid = DET_GRID
    share_conv_channels: int = 64
    head_conv: int = 64
    tasks: tuple[tuple[str, ...], ...] = (
        ("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
        ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"),
    )
    code_weights: tuple[float, ...] = (1.0,) * 10
    out_size_factor: int = 8
    voxel_size: tuple[float, float] = (0.1, 0.1)
    loss_weight: float = 1.0


@dataclass(frozen=True)
class MapHeadConfig:
    """Semantic map head (docs/PAPER_TO_CODE.md §1.5, §4.7)."""

    grid: BEVGrid = MAP_GRID
    num_classes: int = 4
    class_weights: tuple[float, ...] = (1.0, 2.0, 2.0, 2.0)
    loss_weight: float = 10.0


@dataclass(frozen=True)
class MotionHeadConfig:
    """Future instance motion head (docs/PAPER_TO_CODE.md §1.6, §4.8).

    ``future_predictor``: ``"iterative_flow"`` (BEVerse) or ``"fiery"`` (FIERY's ConvGRU future prediction, for the
    ablation). ``n_future == 0`` gives the single-frame MotionHead (segmentation, centre, offset only).
    """

    grid: BEVGrid = MOTION_GRID
    n_future: int = 4
    future_discount: float = 0.95
    latent_dim: int = 32
    future_predictor: Literal["iterative_flow", "fiery"] = "iterative_flow"
    n_gru_blocks: int = 1
    class_weights: tuple[float, float] = (1.0, 2.0)
    top_k_ratio: float = 0.25
    loss_weight: float = 1.0
    seg_weight: float = 5.0
    prob_weight: float = 10.0


@dataclass(frozen=True)
class HeadConfig:
    """Multi-task head: per-task grid sampler -> task encoder -> decoder.

    ``shared_feature``: the official alternative where one encoder runs on the full BEV before the samplers.
    """

    in_channels: int = 64
    task_encoder: TaskEncoderConfig = field(default_factory=TaskEncoderConfig)
    det: DetHeadConfig | None = field(default_factory=DetHeadConfig)
    map: MapHeadConfig | None = field(default_factory=MapHeadConfig)
    motion: MotionHeadConfig | None = field(default_factory=MotionHeadConfig)
    shared_feature: bool = False

    @property
    def tasks(self) -> tuple[str, ...]:
        present = {"map": self.map, "3dod": self.det, "motion": self.motion}
        return tuple(t for t in TASKS if present[t] is not None)


@dataclass(frozen=True)
class BEVerseConfig:
    """The whole model."""

    name: str
    image_encoder: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    view_transformer: ViewTransformerConfig = field(default_factory=ViewTransformerConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    train_resize_lim: tuple[float, float] = (0.38, 0.55)

    @property
    def receptive_field(self) -> int:
        return self.temporal.receptive_field

    @property
    def n_future(self) -> int:
        return self.head.motion.n_future if self.head.motion is not None else 0


def _tiny() -> BEVerseConfig:
    return BEVerseConfig(name="tiny")


def _small() -> BEVerseConfig:
    return BEVerseConfig(
        name="small",
        image_encoder=ImageEncoderConfig(backbone=SwinConfig(depths=(2, 2, 18, 2)), image_size=(512, 1408)),
        train_resize_lim=(0.82, 0.99),
    )


def _single_frame(cfg: BEVerseConfig, name: str) -> BEVerseConfig:
    motion = replace(cfg.head.motion, n_future=0, n_gru_blocks=3, seg_weight=1.0, prob_weight=100.0)
    det = replace(cfg.head.det, code_weights=(1.0,) * 8 + (0.2, 0.2))
    return replace(cfg, name=name, temporal=replace(cfg.temporal, receptive_field=1),
                   head=replace(cfg.head, motion=motion, det=det))


def _single_task(cfg: BEVerseConfig, name: str, task: str) -> BEVerseConfig:
    head = replace(cfg.head, det=cfg.head.det if task == "3dod" else None,
                   map=cfg.head.map if task == "map" else None,
                   motion=cfg.head.motion if task == "motion" else None)
    return replace(cfg, name=name, head=head)


def _nano() -> BEVerseConfig:
    """CPU demo preset: every stage of the paper, task grid extents kept, sizes cut for 2 cores.

    ResNet-18 layout at 3/4 width (base 48 channels; the committed demo checkpoint stays under 25 MB in fp16) at
    128x352, neck 128, 59 depth bins, 32-ch BEV over the paper's +-51.2 m at 1.6 m (64x64), temporal 3 frames, one
    shared task encoder before the per-task grid samplers, detection grid 1.6 m, map grid 0.3 m, motion grid
    2.0 m with 4 future frames. The coarse BEV keeps the temporal model and the decoders cheap next to the image
    encoder (streaming, and a training step about 1.6x faster than at 0.8 m).
    """
    bev = DET_GRID.with_resolution(1.6)
    return BEVerseConfig(
        name="nano",
        image_encoder=ImageEncoderConfig(backbone=ResNetConfig(depth=18, base_channels=48), neck_channels=128,
                                         image_size=(128, 352)),
        view_transformer=ViewTransformerConfig(context_channels=32, grid=bev),
        head=HeadConfig(
            in_channels=32,
            task_encoder=TaskEncoderConfig(stage_channels=(32, 64, 128), blocks=(1, 1, 1), out_channels=32),
            det=DetHeadConfig(grid=bev, share_conv_channels=32, head_conv=16),
            map=MapHeadConfig(grid=MAP_GRID.with_resolution(0.3)),
            motion=MotionHeadConfig(grid=MOTION_GRID.with_resolution(2.0), latent_dim=8),
            shared_feature=True,
        ),
        train_resize_lim=(0.45, 0.62),
    )


PRESETS = {
    "tiny": _tiny,
    "small": _small,
    "tiny-1f": lambda: _single_frame(_tiny(), "tiny-1f"),
    "small-1f": lambda: _single_frame(_small(), "small-1f"),
    "tiny-det": lambda: _single_task(_tiny(), "tiny-det", "3dod"),
    "tiny-map": lambda: _single_task(_tiny(), "tiny-map", "map"),
    "tiny-motion": lambda: _single_task(_tiny(), "tiny-motion", "motion"),
    "nano": _nano,
    "nano-1f": lambda: _single_frame(_nano(), "nano-1f"),
}


def get_config(name: str) -> BEVerseConfig:
    """Return a preset by name; raises ``KeyError`` listing the valid names."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise KeyError(f"unknown config {name!r}; choose one of {', '.join(PRESETS)}") from None
