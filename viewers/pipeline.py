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

Used by the studio session (``app.session``), ``beverse record`` and ``beverse bench studio``. One thread at a time
(the studio's model worker). ``cancelled`` is checked at every stage boundary (:class:`Cancelled` is raised).
"""
from __future__ import annotations

import contextlib
import enum
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Mapping, Protocol

import torch

from beverse.cache import DEFAULT_CACHE_BYTES, ByteLRU
from beverse.config import BEVGrid
from beverse.model.beverse import BEVerse
from beverse.streaming import StageClock, StreamingForward, TemporalInputs, frame_keys_of, item_frames
from viewers.backend import FrameRequest, SceneSummary
from viewers.frame import CameraPart, DepthProbe, StudioFrame, TaskLayer
from viewers.frame_builder import FrameOptions, SampleContext, camera_part, compose_frame, part_probe, task_layer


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
                 autocast: Callable[[], contextlib.AbstractContextManager] | None = None) -> None:
        self.model = model.eval()
        self.source = source
        self.cache = cache if cache is not None else ByteLRU(cache_bytes)
        self.options = options
        self.random_weights = random_weights
        self.stream = StreamingForward(model, self.cache, autocast=autocast)
        self.counters = PipelineCounters(layers_built={t: 0 for t in self.stream.tasks})
        self.cancelled: Callable[[], bool] = lambda: False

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
        def build() -> CameraPart:
            item, frames = self._inputs(token, timings)
            self.boundary("image encoder")
            depth, _ = self.stream.lift(frames[-1], timings)
            bev_frames = torch.stack([self.stream.bev_frame(f, timings) for f in frames])[None]
            self.boundary("camera part")
            scene, index = self.source.locate(token)
            with StageClock(timings, "postprocess"):
                part = camera_part(self.model, item, depth, bev_frames, SampleContext(scene.name, index),
                                   self.options, self.random_weights)
            self.counters.camera_parts_built += 1
            return part
        return self.cache.cached((Kind.CAMERA_PART, token), build)

    def layer(self, token: str, task: str, grid: BEVGrid, align: bool = True, temporal: bool = True,
              timings: dict[str, float] | None = None) -> TaskLayer:
        """One task's layer of ``token`` on ``grid`` (grid sampler, decoder, post-processing), cached."""
        key: Hashable = (Kind.LAYER, token, task, grid, bool(align), bool(temporal))

        def build() -> TaskLayer:
            item, frames = self._inputs(token, timings)
            self.boundary("temporal model")
            present = self.stream.present(token, frames, TemporalInputs.of_item(item), align, temporal, timings)
            self.boundary(f"{task} decoder")
            output = self.stream.head(token, present, task, grid, align, temporal, timings, cache_outputs=False)
            self.boundary(f"{task} post-processing")
            with StageClock(timings, "postprocess"):
                layer = task_layer(self.model, task, output, grid, item)
            self.counters.layers_built[task] = self.counters.layers_built.get(task, 0) + 1
            return layer
        return self.cache.cached(key, build)

    def layers(self, token: str, request: FrameRequest, timings: dict[str, float] | None = None
               ) -> dict[str, TaskLayer]:
        grids = self.grids(request)
        return {task: self.layer(token, task, grids[task], request.align, request.temporal, timings)
                for task in self.tasks}

    def frame(self, token: str, request: FrameRequest = FrameRequest(), timings: dict[str, float] | None = None,
              counters: Mapping[str, object] | None = None) -> StudioFrame:
        """The whole frame of ``token`` for ``request`` (pieces from the cache where possible)."""
        self.boundary("sample")
        part = self.camera_part(token, timings)
        layers = self.layers(token, request, timings)
        return compose_frame(part, layers, timings, counters)

    def probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        """Depth distribution at network-input pixel (u, v) of ``camera`` in the present frame of ``token``."""
        return part_probe(self.camera_part(token), camera, u, v)
