"""The model session: the studio's :class:`viewers.pipeline.FramePipeline` (camera parts and task layers cached by
what they depend on, over the streamed forward of :mod:`beverse.streaming`) plus counters and timings per call.

Streaming (docs/PAPER_TO_CODE.md §7.2): the S input frames of sample i are samples i-S+1 .. i of the same scene. Each frame's BEV is
computed from that frame's own 6 cameras and cached per frame token, so predicting the next keyframe encodes 6
images, not 6 S. A grid-sampler change re-runs only that task's sampler, decoder and post-processing.

Every method here runs on the studio's single model worker thread (see :mod:`app.worker`); nothing is locked.
"""
from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch

from beverse.cache import DEFAULT_CACHE_BYTES
from beverse.config import CAMERA_NAMES, BEVGrid
from beverse.model.beverse import BEVerse, StageOutputs
from viewers.backend import FrameRequest
from viewers.dataset_view import DatasetView
from viewers.frame import CameraPart, DepthProbe, StudioFrame, TaskLayer
from viewers.frame_builder import FrameOptions
from viewers.pipeline import Cancelled, FramePipeline

__all__ = ["DEFAULT_CACHE_BYTES", "Cancelled", "ModelSession", "PredictResult", "UnknownCamera"]


class UnknownCamera(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class PredictResult:
    """One predict call: the frame, this call's stage timings (seconds) and work, and the session totals."""

    frame: StudioFrame
    timings: dict[str, float]
    work: dict[str, Any]
    totals: dict[str, Any]
    cache: dict[str, Any]


def counter_delta(after: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
    """``after - before`` of two counter snapshots (per-task dicts subtracted per task)."""
    out: dict[str, Any] = {}
    for k, v in after.items():
        if isinstance(v, dict):
            out[k] = {t: v.get(t, 0) - before.get(k, {}).get(t, 0) for t in v}
        else:
            out[k] = v - before.get(k, 0)
    return out


class SessionCounters:
    """Work since the session started, read live: the streamed forward's (``images_encoded``,
    ``bev_frames_computed``, ``temporal_runs``, ``shared_encoder_runs``, ``decoder_runs`` per task), the
    pipeline's (``items_loaded``, ``camera_parts_built``, ``layers_built`` per task), ``predictions`` and
    ``prefetches`` (background frames finished: :meth:`ModelSession.prefetch`)."""

    def __init__(self, pipeline: FramePipeline) -> None:
        self._pipeline = pipeline
        self.predictions = 0
        self.prefetches = 0

    def snapshot(self) -> dict[str, Any]:
        p = self._pipeline.counters
        return {**self._pipeline.stream.counters.snapshot(), "items_loaded": p.items_loaded,
                "camera_parts_built": p.camera_parts_built, "layers_built": dict(p.layers_built),
                "predictions": self.predictions, "prefetches": self.prefetches}

    def __getattr__(self, name: str) -> Any:
        snap = self.snapshot()
        if name in snap:
            return snap[name]
        raise AttributeError(name)

    @staticmethod
    def delta(after: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
        return counter_delta(after, before)


class ModelSession:
    """BEVerse + dataset + frame pipeline. Call only from one thread."""

    def __init__(self, model: BEVerse, data: DatasetView, cache_bytes: int = DEFAULT_CACHE_BYTES,
                 frame_options: FrameOptions = FrameOptions(), random_weights: bool = False,
                 checkpoint: str | None = None,
                 autocast: Callable[[], contextlib.AbstractContextManager] | None = None) -> None:
        self.model = model.eval()
        self.data = data
        self.pipeline = FramePipeline(model, data, cache_bytes=cache_bytes, options=frame_options,
                                      random_weights=random_weights, autocast=autocast)
        self.cache = self.pipeline.cache
        self.random_weights = random_weights
        self.checkpoint = checkpoint
        self.counters = SessionCounters(self.pipeline)
        self.last_timings: dict[str, float] = {}

    # -- configuration ----------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        return self.pipeline.tasks

    def trained_grids(self) -> dict[str, BEVGrid]:
        return self.pipeline.trained_grids()

    @property
    def bev_grid(self) -> BEVGrid:
        return self.model.cfg.view_transformer.grid

    @property
    def n_frames(self) -> int:
        return self.model.cfg.receptive_field

    @property
    def cancelled(self) -> Callable[[], bool]:
        """Checked at every stage boundary of the pipeline (raises :class:`Cancelled`)."""
        return self.pipeline.cancelled

    @cancelled.setter
    def cancelled(self, fn: Callable[[], bool]) -> None:
        self.pipeline.cancelled = fn

    # -- pieces (what the viewers redraw independently) -------------------------------------------------------
    def camera_part(self, token: str, timings: dict[str, float] | None = None) -> CameraPart:
        return self.pipeline.camera_part(token, timings)

    def layer(self, token: str, task: str, grid: BEVGrid, align: bool = True, temporal: bool = True,
              timings: dict[str, float] | None = None) -> TaskLayer:
        return self.pipeline.layer(token, task, grid, align, temporal, timings)

    def stage_outputs(self, token: str, request: FrameRequest, timings: dict[str, float]) -> StageOutputs:
        """All model stages of one keyframe through the streamed forward (``depth``: the present frame only)."""
        item = self.pipeline.item(token, timings)
        return self.pipeline.stream.forward_item(item, grids=request.grid_dict(), align=request.align,
                                                 temporal=request.temporal, timings=timings)

    # -- public calls -----------------------------------------------------------------------------------------
    def predict(self, token: str, request: FrameRequest = FrameRequest()) -> PredictResult:
        """The frame of a keyframe (camera part + every task layer, from the cache where possible)."""
        before = self.counters.snapshot()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        self.data.locate(token)
        frame = self.pipeline.frame(token, request, timings)
        self.counters.predictions += 1
        timings["total"] = time.perf_counter() - t0
        self.last_timings = dict(timings)
        totals = self.counters.snapshot()
        work = counter_delta(totals, before)
        cache = dataclasses.asdict(self.cache.stats())
        frame = dataclasses.replace(frame, timings=dict(timings), counters={"work": work, "totals": totals,
                                                                              "cache": cache})
        return PredictResult(frame, timings, work, totals, cache)

    def prefetch(self, token: str, request: FrameRequest = FrameRequest()) -> StudioFrame:
        """Fill the stage cache with the frame of ``token`` for ``request`` and return it (background work: raises
        :class:`Cancelled` at a stage boundary when preempted; what was finished stays cached)."""
        self.data.locate(token)
        frame = self.pipeline.frame(token, request)
        self.counters.prefetches += 1
        return frame

    def depth_probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        """Depth distribution at network-input pixel (u, v) of ``camera`` in the present frame of ``token`` (read
        from the cached camera part).

        Raises :class:`UnknownCamera`, :class:`viewers.depth.PixelOutsideImage`, :class:`UnknownToken`.
        """
        if camera not in CAMERA_NAMES:
            raise UnknownCamera(f"unknown camera {camera!r}; cameras are {', '.join(CAMERA_NAMES)}")
        self.data.locate(token)
        return self.pipeline.probe(token, camera, u, v)

    def stats(self) -> dict[str, Any]:
        return {"totals": self.counters.snapshot(), "cache": dataclasses.asdict(self.cache.stats()),
                "last_timings": dict(self.last_timings)}

    def close(self) -> None:
        """Stop the frame pipeline's helper thread (it is made again if the session is used afterwards)."""
        self.pipeline.close()
