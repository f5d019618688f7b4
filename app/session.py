"""The model session: BEVerse stages run per keyframe with a byte-bounded cache of every stage.

Streaming (spec 7.2): the S input frames of sample i are samples i-S+1 .. i of the same scene. Each frame's BEV is
computed from that frame's own 6 cameras (image-view encoder -> lift -> splat, in its own ego frame) and cached per
frame token, so predicting the next keyframe encodes 6 images, not 6 S. The temporal model then fuses the stacked
frames into the present BEV; a grid-sampler change re-runs only that task's sampler + decoder from the cached
present BEV (``model.decode(out, grids, tasks=(task,))``).

Every method here runs on the studio's single model worker thread (see :mod:`app.worker`); nothing is locked.
"""
from __future__ import annotations

import dataclasses
import enum
import time
from dataclasses import dataclass, field
from typing import Any, Hashable

import torch

from beverse.config import CAMERA_NAMES, BEVGrid
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.model.view_transformer import CameraGeometry
from app.dataset_view import DatasetView
from app.stage_cache import ByteLRU, nbytes
from viewers.backend import FrameRequest
from beverse.data.depth import depth_to_network_input, read_depth_png
from viewers.depth import probe
from viewers.frame import DepthProbe, StudioFrame
from viewers.frame_builder import FrameOptions, SampleContext, build_frame, depth_paths, present_geometry

DEFAULT_CACHE_BYTES = 1 << 30


class Kind(enum.Enum):
    """What a cache entry holds."""

    ITEM = "item"  # dataset item of a sample
    IMAGE_FEATURES = "image_features"  # [N, C_neck, fH, fW] of one frame
    DEPTH = "depth"  # (depth [N, D, fH, fW], context [N, C, fH, fW]) of one frame
    BEV_FRAME = "bev_frame"  # [C, H, W] of one frame, its own ego frame
    PRESENT_BEV = "present_bev"  # [1, C, H, W]
    SHARED_FEATURE = "shared_feature"  # [1, C', H, W] (shared-feature heads) or None
    HEAD = "head"  # decoder output of one task on one grid
    FRAME = "frame"  # the post-processed StudioFrame


class UnknownCamera(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class Counters:
    """Work done since the session started."""

    predictions: int = 0
    items_loaded: int = 0
    images_encoded: int = 0
    bev_frames_computed: int = 0
    temporal_runs: int = 0
    shared_encoder_runs: int = 0
    decoder_runs: dict[str, int] = field(default_factory=dict)
    frames_built: int = 0

    def snapshot(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["decoder_runs"] = dict(self.decoder_runs)
        return d

    @staticmethod
    def delta(after: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in after.items():
            if isinstance(v, dict):
                out[k] = {t: v.get(t, 0) - before.get(k, {}).get(t, 0) for t in v}
            else:
                out[k] = v - before.get(k, 0)
        return out


@dataclass
class PredictResult:
    """One predict call: the frame, this call's stage timings (seconds) and work, and the session totals."""

    frame: StudioFrame
    timings: dict[str, float]
    work: dict[str, Any]
    totals: dict[str, Any]
    cache: dict[str, Any]


class _Clock:
    def __init__(self, timings: dict[str, float], name: str) -> None:
        self.timings, self.name = timings, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.t0


def _frame_slice(item: dict[str, Any], s: int) -> tuple[torch.Tensor, CameraGeometry]:
    """Images ``[1, N, 3, H, W]`` and calibration ``[1, 1, N, ...]`` of input frame ``s`` of an item."""
    cams = CameraGeometry(*(torch.as_tensor(item[k])[s][None, None].float()
                            for k in ("rots", "trans", "intrins", "post_rots", "post_trans")))
    return torch.as_tensor(item["imgs"])[s][None].float(), cams


class ModelSession:
    """BEVerse + dataset + stage cache. Call only from one thread."""

    def __init__(self, model: BEVerse, data: DatasetView, cache_bytes: int = DEFAULT_CACHE_BYTES,
                 frame_options: FrameOptions = FrameOptions(), random_weights: bool = False,
                 checkpoint: str | None = None) -> None:
        self.model = model.eval()
        self.data = data
        self.cache = ByteLRU(cache_bytes)
        self.frame_options = frame_options
        self.random_weights = random_weights
        self.checkpoint = checkpoint
        self.counters = Counters(decoder_runs={t: 0 for t in model.pts_bbox_head.tasks})
        self.last_timings: dict[str, float] = {}

    # -- configuration ----------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.model.pts_bbox_head.tasks)

    def trained_grids(self) -> dict[str, BEVGrid]:
        return dict(self.model.pts_bbox_head.default_grids())

    @property
    def bev_grid(self) -> BEVGrid:
        return self.model.cfg.view_transformer.grid

    @property
    def n_frames(self) -> int:
        return self.model.cfg.receptive_field

    # -- cached stages ----------------------------------------------------------------------------------------
    def _cached(self, key: Hashable, compute: Any) -> Any:
        value = self.cache.get(key)
        if value is None and key not in self.cache:
            value = compute()
            self.cache.put(key, value, nbytes(value))
        return value

    def item(self, token: str, timings: dict[str, float] | None = None) -> dict[str, Any]:
        def load() -> dict[str, Any]:
            with _Clock(timings if timings is not None else {}, "load_sample"):
                it = self.data.load(token)
            self.counters.items_loaded += 1
            return it
        return self._cached((Kind.ITEM, token), load)

    def _image_features(self, frame_token: str, item: dict[str, Any], s: int, t: dict[str, float]) -> torch.Tensor:
        def compute() -> torch.Tensor:
            imgs, _ = _frame_slice(item, s)
            with _Clock(t, "image_encoder"):
                feats = self.model.image_view_encoder(imgs)[0]
            self.counters.images_encoded += imgs.shape[1]
            return feats
        return self._cached((Kind.IMAGE_FEATURES, frame_token), compute)

    def _depth(self, frame_token: str, item: dict[str, Any], s: int, t: dict[str, float]
               ) -> tuple[torch.Tensor, torch.Tensor]:
        def compute() -> tuple[torch.Tensor, torch.Tensor]:
            feats = self._image_features(frame_token, item, s, t)
            with _Clock(t, "view_transformer"):
                return self.model.lift(feats)
        return self._cached((Kind.DEPTH, frame_token), compute)

    def _bev_frame(self, frame_token: str, item: dict[str, Any], s: int, t: dict[str, float]) -> torch.Tensor:
        def compute() -> torch.Tensor:
            depth, context = self._depth(frame_token, item, s, t)
            _, cams = _frame_slice(item, s)
            with _Clock(t, "view_transformer"):
                bev = self.model.splat(depth[None, None], context[None, None], cams)[0, 0]
            self.counters.bev_frames_computed += 1
            return bev
        return self._cached((Kind.BEV_FRAME, frame_token), compute)

    def stage_outputs(self, token: str, request: FrameRequest, timings: dict[str, float]) -> StageOutputs:
        """All stages of one keyframe (from the cache where possible); ``depth`` holds the present frame only."""
        item = self.item(token, timings)
        frame_tokens = self.data.frame_tokens(token, self.n_frames)
        bev_frames = torch.stack([self._bev_frame(ft, item, s, timings) for s, ft in enumerate(frame_tokens)])[None]
        depth, context = self._depth(token, item, self.n_frames - 1, timings)
        out = StageOutputs(depth=depth[None, None], context=context[None, None], bev_frames=bev_frames)
        key = (token, request.align, request.temporal)

        def present() -> torch.Tensor:
            with _Clock(timings, "temporal"):
                bev = self.model.spatio_temporal(
                    bev_frames, torch.as_tensor(item["future_egomotions"])[None].float(),
                    torch.as_tensor(item["img_is_valid"])[None] if "img_is_valid" in item else None,
                    torch.as_tensor(item["aug_transform"])[None].float() if "aug_transform" in item else None,
                    align=request.align, temporal=request.temporal)
            self.counters.temporal_runs += 1
            return bev
        out.present_bev = self._cached((Kind.PRESENT_BEV,) + key, present)

        def shared() -> torch.Tensor | None:
            head = self.model.pts_bbox_head
            if not head.cfg.shared_feature:
                return None
            with _Clock(timings, "task_encoder"):
                feat = head.encode_shared(out.present_bev)
            self.counters.shared_encoder_runs += 1
            return feat
        out.shared_feature = self._cached((Kind.SHARED_FEATURE,) + key, shared)

        grids = {**self.trained_grids(), **request.grid_dict()}
        out.grids = dict(grids)
        for task in self.tasks:
            def decode(task: str = task) -> Any:
                scratch = StageOutputs(present_bev=out.present_bev, shared_feature=out.shared_feature)
                scratch.grids = dict(grids)
                self.model.decode(scratch, {task: grids[task]}, tasks=(task,))
                for name, sec in scratch.timings.items():
                    timings[name] = timings.get(name, 0.0) + sec
                self.counters.decoder_runs[task] = self.counters.decoder_runs.get(task, 0) + 1
                return scratch.outputs[task]
            out.outputs[task] = self._cached((Kind.HEAD,) + key + (task, grids[task]), decode)
        return out

    # -- public calls -----------------------------------------------------------------------------------------
    def predict(self, token: str, request: FrameRequest = FrameRequest()) -> PredictResult:
        """Run (or reuse) every stage of a keyframe and post-process it into a :class:`StudioFrame`."""
        before = self.counters.snapshot()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        scene, index = self.data.locate(token)
        grids = {**self.trained_grids(), **request.grid_dict()}
        key = (Kind.FRAME, token, request.align, request.temporal, tuple(sorted(grids.items())))

        def build() -> StudioFrame:
            with torch.inference_mode():
                out = self.stage_outputs(token, request, timings)
                with _Clock(timings, "postprocess"):
                    frame = build_frame(self.model, self.item(token), out, SampleContext(scene.name, index),
                                        self.frame_options, self.random_weights)
            self.counters.frames_built += 1
            return frame
        frame = self._cached(key, build)
        self.counters.predictions += 1
        timings["total"] = time.perf_counter() - t0
        self.last_timings = dict(timings)
        totals = self.counters.snapshot()
        work = Counters.delta(totals, before)
        cache = dataclasses.asdict(self.cache.stats())
        frame = dataclasses.replace(frame, timings=dict(timings), counters={"work": work, "totals": totals,
                                                                              "cache": cache})
        return PredictResult(frame, timings, work, totals, cache)

    def depth_probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        """Depth distribution at network-input pixel (u, v) of ``camera`` in the present frame of ``token``.

        Raises :class:`UnknownCamera`, :class:`viewers.depth.PixelOutsideImage`, :class:`UnknownToken`.
        """
        if camera not in CAMERA_NAMES:
            raise UnknownCamera(f"unknown camera {camera!r}; cameras are {', '.join(CAMERA_NAMES)}")
        self.data.locate(token)
        ci = CAMERA_NAMES.index(camera)
        timings: dict[str, float] = {}
        with torch.inference_mode():
            item = self.item(token, timings)
            depth, _ = self._depth(token, item, self.n_frames - 1, timings)
            ray = self.model.transformer.geometry(present_geometry(item))[0, ci].cpu().numpy()
        bins = self.model.transformer.depth_values.detach().cpu().numpy()
        image_size = tuple(self.model.cfg.image_encoder.image_size)
        gt = None
        path = depth_paths(item.get("meta", {}))[ci]
        raw = read_depth_png(path) if path else None
        if raw is not None:
            gt = depth_to_network_input(raw, torch.as_tensor(item["post_rots"])[-1, ci].numpy(),
                                        torch.as_tensor(item["post_trans"])[-1, ci].numpy(), image_size)
        return probe(camera, depth[ci].cpu().numpy(), ray, bins, u, v, image_size, gt)

    def stats(self) -> dict[str, Any]:
        return {"totals": self.counters.snapshot(), "cache": dataclasses.asdict(self.cache.stats()),
                "last_timings": dict(self.last_timings)}
