"""The frame pipeline: every consumer's one way from a sample token to the pieces the viewers draw.

A frame is a per-sample :class:`viewers.frame.CameraPart` plus one :class:`viewers.frame.TaskLayer` per task.
Each piece is cached (byte-bounded LRU shared with the streamed forward) by exactly what it depends on:

==============  ======================================================================================
piece           depends on (cache key)
==============  ======================================================================================
item            sample token
camera part     sample token (images, depth distributions of the present frame, lifted points, GT depth
                maps, GT boxes, per-frame BEV feature norm)
task layer      sample token, task, that task's grid, ego-motion alignment, temporal fusion (the task's grid
                sampler + decoder + post-processing + layer colouring)
==============  ======================================================================================

So a grid change re-runs one task's sampler, decoder and post-processing; a new keyframe runs its own 6 images and
then each task once; display settings (score threshold, layers, timestep) never reach the pipeline. The depth probe
is read from the cached camera part (no model call). The model side is :class:`beverse.streaming.StreamingForward`.

Overlap (``overlap=True``, the default). The post-processing of a new frame is numpy and small-tensor Python work
that leaves the second core idle while it runs, and the model's convolutions release the GIL. So :meth:`frame`
hands the pure builders (:func:`viewers.frame_builder.camera_inputs`, :func:`viewers.frame_builder.camera_part`,
:func:`viewers.frame_builder.task_layer`) to one helper thread as soon as their inputs exist: the item-only half of
the camera part (frustum geometry, GT depth maps read from their PNGs, de-normalised images) while the image encoder
runs, the rest of it (depth summaries, lifted points, feature norm) while the temporal model runs, and each task's
post-processing (detection NMS, map colouring, motion instances) while the next task's decoder runs. The builders
are the same functions on the same inputs, so the pieces are identical to a sequential run (tested); the cache is
touched by the calling thread only. Timings of the helper's work are still reported under ``postprocess`` (they
overlap the model stages, so the stage times may add up to more than the total).

Used by the studio session (``app.session``), ``beverse record`` and ``beverse bench studio``. One thread at a time
(the studio's model worker). ``cancelled`` is checked at every stage boundary (:class:`Cancelled` is raised).
"""
from __future__ import annotations

import contextlib
import enum
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Mapping, Protocol, TypeVar

import torch

from beverse.cache import DEFAULT_CACHE_BYTES, ByteLRU
from beverse.config import BEVGrid
from beverse.model.beverse import BEVerse
from beverse.streaming import StageClock, StreamingForward, TemporalInputs, frame_keys_of, item_frames
from viewers.backend import FrameRequest, SceneSummary
from viewers.frame import CameraPart, DepthProbe, StudioFrame, TaskLayer
from viewers.frame_builder import (CameraInputs, FrameOptions, SampleContext, camera_inputs, camera_part,
                                   compose_frame, part_probe, task_layer)


T = TypeVar("T")
HELPER_THREAD = "beverse-frame"
POSTPROCESS_FIRST: frozenset[str] = frozenset({"3dod"})
"""Tasks decoded first in a new frame, so that their long post-processing overlaps the other tasks' decoders."""


class Kind(enum.Enum):
    """What a pipeline cache entry holds (first element of its key; the streamed forward adds its own kinds)."""

    ITEM = "item"
    CAMERA_PART = "camera_part"
    LAYER = "layer"


class Cancelled(RuntimeError):
    """The pipeline's ``cancelled()`` hook said stop (checked between stages)."""


class Source(Protocol):
    """What the pipeline reads: items by token and where a sample sits (:class:`viewers.dataset_view.DatasetView`)."""

    def load(self, token: str) -> dict[str, Any]: ...

    def locate(self, token: str) -> tuple[SceneSummary, int]: ...


@dataclass
class PipelineCounters:
    """Work of the pipeline itself (the streamed forward counts its own: images encoded, decoder runs, ...)."""

    items_loaded: int = 0
    camera_parts_built: int = 0
    layers_built: dict[str, int] = field(default_factory=dict)


class FramePipeline:
    """Camera parts and task layers of samples of ``source``, cached; see the module docstring."""

    def __init__(self, model: BEVerse, source: Source, cache: ByteLRU | None = None,
                 cache_bytes: int = DEFAULT_CACHE_BYTES, options: FrameOptions = FrameOptions(),
                 random_weights: bool = False,
                 autocast: Callable[[], contextlib.AbstractContextManager] | None = None,
                 overlap: bool = True) -> None:
        self.model = model.eval()
        self.source = source
        self.cache = cache if cache is not None else ByteLRU(cache_bytes)
        self.options = options
        self.random_weights = random_weights
        self.stream = StreamingForward(model, self.cache, autocast=autocast)
        self.counters = PipelineCounters(layers_built={t: 0 for t in self.stream.tasks})
        self.cancelled: Callable[[], bool] = lambda: False
        self.overlap = overlap
        self._helper: ThreadPoolExecutor | None = None
        self._helper_lock = threading.Lock()

    # -- the helper thread (see "Overlap" in the module docstring) --------------------------------------------
    def _submit(self, fn: Callable[..., T], *args: Any) -> "Future[T]":
        """``fn(*args)`` on the helper thread (inline, as a finished future, when ``overlap`` is off)."""
        if not self.overlap:
            done: Future = Future()
            try:
                done.set_result(fn(*args))
            except BaseException as exc:  # re-raised by result(), as the helper's would be
                done.set_exception(exc)
            return done
        with self._helper_lock:
            if self._helper is None:
                self._helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix=HELPER_THREAD)
            return self._helper.submit(fn, *args)

    def close(self) -> None:
        """Stop the helper thread (after its queued work); the pipeline makes a new one if used again."""
        with self._helper_lock:
            helper, self._helper = self._helper, None
        if helper is not None:
            helper.shutdown(wait=True)

    @staticmethod
    def _timed(fn: Callable[..., T], timings: dict[str, float] | None, name: str) -> Callable[..., T]:
        """``fn`` timed into its own dict (the helper never writes the caller's), merged by :meth:`_merge`."""
        own: dict[str, float] = {}

        def run(*args: Any) -> T:
            with StageClock(own if timings is not None else None, name):
                return fn(*args)
        run.timings = own  # type: ignore[attr-defined]
        return run

    @staticmethod
    def _merge(timings: dict[str, float] | None, job: Callable[..., Any]) -> None:
        if timings is not None:
            for k, v in getattr(job, "timings", {}).items():
                timings[k] = timings.get(k, 0.0) + v

    # -- configuration ----------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        return self.stream.tasks

    def trained_grids(self) -> dict[str, BEVGrid]:
        return self.stream.default_grids()

    def grids(self, request: FrameRequest) -> dict[str, BEVGrid]:
        """The grid of every task for ``request`` (its overrides on top of the trained grids)."""
        return {**self.trained_grids(), **request.grid_dict()}

    def boundary(self, stage: str) -> None:
        """A stage boundary: raise :class:`Cancelled` if the ``cancelled`` hook says so."""
        if self.cancelled():
            raise Cancelled(f"cancelled before {stage}")

    # -- pieces -----------------------------------------------------------------------------------------------
    def item(self, token: str, timings: dict[str, float] | None = None) -> dict[str, Any]:
        def load() -> dict[str, Any]:
            with StageClock(timings, "load_sample"):
                it = self.source.load(token)
            self.counters.items_loaded += 1
            return it
        return self.cache.cached((Kind.ITEM, token), load)

    def _inputs(self, token: str, timings: dict[str, float] | None) -> tuple[dict[str, Any], list]:
        item = self.item(token, timings)
        return item, item_frames(item, frame_keys_of(item["meta"], self.stream.n_frames))

    def camera_part(self, token: str, timings: dict[str, float] | None = None) -> CameraPart:
        """The per-sample part of ``token`` (its frames' BEVs are computed on the way and stay cached)."""
        return self._finish_part(token, self._start_part(token, timings), timings)

    def _start_part(self, token: str, timings: dict[str, float] | None
                    ) -> CameraPart | tuple[Future, list[Callable]]:
        """The cached camera part, or: its item-only half (:func:`viewers.frame_builder.camera_inputs`) handed to
        the helper, the present frame's depth and the frames' BEVs computed here, then the rest of its build
        handed to the helper."""
        hit = self.cache.get((Kind.CAMERA_PART, token))
        if hit is not None:
            return hit
        item, frames = self._inputs(token, timings)
        inputs_job = self._timed(camera_inputs, timings, "postprocess")  # item only: overlaps the image encoder
        inputs = self._submit(inputs_job, self.model, item)
        self.boundary("image encoder")
        depth, _ = self.stream.lift(frames[-1], timings)
        bev_frames = torch.stack([self.stream.bev_frame(f, timings) for f in frames])[None]
        self.boundary("camera part")
        scene, index = self.source.locate(token)
        job = self._timed(self._build_part, timings, "postprocess")
        return self._submit(job, item, depth, bev_frames, SampleContext(scene.name, index), inputs), \
            [inputs_job, job]

    def _build_part(self, item: dict[str, Any], depth: torch.Tensor, bev_frames: torch.Tensor,
                    context: SampleContext, inputs: "Future[CameraInputs]") -> CameraPart:
        # on the helper (FIFO, one thread): ``inputs`` was submitted before this job, so it is done
        return camera_part(self.model, item, depth, bev_frames, context, self.options, self.random_weights,
                           inputs.result())

    def _finish_part(self, token: str, started: CameraPart | tuple[Future, list[Callable]],
                     timings: dict[str, float] | None) -> CameraPart:
        if isinstance(started, CameraPart):
            return started
        future, jobs = started
        part = future.result()
        for job in jobs:
            self._merge(timings, job)
        self.counters.camera_parts_built += 1
        self.cache.put((Kind.CAMERA_PART, token), part)
        return part

    @staticmethod
    def _layer_key(token: str, task: str, grid: BEVGrid, align: bool, temporal: bool) -> Hashable:
        return (Kind.LAYER, token, task, grid, bool(align), bool(temporal))

    def _start_layer(self, token: str, task: str, grid: BEVGrid, align: bool, temporal: bool,
                     timings: dict[str, float] | None) -> TaskLayer | tuple[Future, Callable]:
        """The cached layer, or the task's decoder run here and its post-processing handed to the helper."""
        hit = self.cache.get(self._layer_key(token, task, grid, align, temporal))
        if hit is not None:
            return hit
        item, frames = self._inputs(token, timings)
        self.boundary("temporal model")
        present = self.stream.present(token, frames, TemporalInputs.of_item(item), align, temporal, timings)
        self.boundary(f"{task} decoder")
        output = self.stream.head(token, present, task, grid, align, temporal, timings, cache_outputs=False)
        self.boundary(f"{task} post-processing")
        job = self._timed(task_layer, timings, "postprocess")
        return self._submit(job, self.model, task, output, grid, item, self.options.display_dedup), job

    def _finish_layer(self, token: str, task: str, grid: BEVGrid, align: bool, temporal: bool,
                      started: TaskLayer | tuple[Future, Callable], timings: dict[str, float] | None) -> TaskLayer:
        if isinstance(started, TaskLayer):
            return started
        future, job = started
        layer = future.result()
        self._merge(timings, job)
        self.counters.layers_built[task] = self.counters.layers_built.get(task, 0) + 1
        self.cache.put(self._layer_key(token, task, grid, align, temporal), layer)
        return layer

    def layer(self, token: str, task: str, grid: BEVGrid, align: bool = True, temporal: bool = True,
              timings: dict[str, float] | None = None) -> TaskLayer:
        """One task's layer of ``token`` on ``grid`` (grid sampler, decoder, post-processing), cached."""
        started = self._start_layer(token, task, grid, align, temporal, timings)
        return self._finish_layer(token, task, grid, align, temporal, started, timings)

    def layers(self, token: str, request: FrameRequest, timings: dict[str, float] | None = None
               ) -> dict[str, TaskLayer]:
        """Every task's layer (in :attr:`tasks` order); each task's post-processing overlaps the next task's decoder,
        the detection task's first (its NMS is the longest post-processing, the other decoders run meanwhile)."""
        grids = self.grids(request)
        order = sorted(self.tasks, key=lambda t: t not in POSTPROCESS_FIRST)
        started = {task: self._start_layer(token, task, grids[task], request.align, request.temporal, timings)
                   for task in order}
        return {task: self._finish_layer(token, task, grids[task], request.align, request.temporal, started[task],
                                         timings) for task in self.tasks}

    def frame(self, token: str, request: FrameRequest = FrameRequest(), timings: dict[str, float] | None = None,
              counters: Mapping[str, object] | None = None) -> StudioFrame:
        """The whole frame of ``token`` for ``request`` (pieces from the cache where possible)."""
        self.boundary("sample")
        started = self._start_part(token, timings)  # its build overlaps the temporal model and the decoders
        try:
            layers = self.layers(token, request, timings)
        except BaseException:
            if not isinstance(started, CameraPart):  # cancelled: keep the part already being built
                with contextlib.suppress(Exception):
                    self._finish_part(token, started, timings)
            raise
        part = self._finish_part(token, started, timings)
        return compose_frame(part, layers, timings, counters)

    def probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        """Depth distribution at network-input pixel (u, v) of ``camera`` in the present frame of ``token``."""
        return part_probe(self.camera_part(token), camera, u, v)
