"""The studio: model session on its worker thread, server-wide grid settings, live rerun stream, recordings.

Implements :class:`viewers.backend.StudioBackend` for the viser viewer (blocking calls) and offers ``async``
twins for the HTTP API.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from beverse.config import BEVGrid
from app.grids import validate_grid
from app.recordings import RecordingStore
from app.session import ModelSession, PredictResult
from app.worker import ModelWorker
from viewers.backend import FrameRequest, SceneSummary
from viewers.frame import DepthProbe, StudioFrame
from viewers.record import write_recording
from viewers.rerun_live import RerunLive


@dataclass
class ViewerLinks:
    """Where the browser viewers are (None when not started)."""

    viser: str | None = None
    rerun: str | None = None


class Studio:
    def __init__(self, session: ModelSession, recordings: RecordingStore, live: RerunLive | None = None,
                 links: ViewerLinks | None = None, dataset_label: str = "") -> None:
        self.session = session
        self.worker = ModelWorker()
        self.recordings = recordings
        self.live = live
        self.links = links or ViewerLinks()
        self.dataset_label = dataset_label
        self._grids: dict[str, BEVGrid] = {}
        self._grids_lock = threading.Lock()
        self._record_lock = threading.Lock()

    # -- grids (server default for API predictions) -----------------------------------------------------------
    def grids(self) -> dict[str, BEVGrid]:
        with self._grids_lock:
            return {**self.session.trained_grids(), **self._grids}

    def set_grids(self, grids: dict[str, BEVGrid], reset: bool = False) -> dict[str, BEVGrid]:
        """Validate all, then apply (all or nothing); raises :class:`app.grids.GridError`."""
        for task, g in grids.items():
            validate_grid(task, g, self.session.bev_grid, self.session.tasks)
        with self._grids_lock:
            if reset:
                self._grids.clear()
            self._grids.update(grids)
        return self.grids()

    def default_request(self, align: bool = True, temporal: bool = True) -> FrameRequest:
        return FrameRequest.with_grids(self.grids(), align, temporal)

    # -- model calls ------------------------------------------------------------------------------------------
    def _predict(self, token: str, request: FrameRequest) -> PredictResult:
        result = self.session.predict(token, request)
        if self.live is not None:
            self.live.log(result.frame)
        return result

    async def predict(self, token: str, request: FrameRequest) -> PredictResult:
        return await self.worker.run(self._predict, token, request)

    async def depth(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        return await self.worker.run(self.session.depth_probe, token, camera, u, v)

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await self.worker.run(fn, *args)

    def record(self, tokens: list[str], scene_name: str, start: int, stop: int, request: FrameRequest) -> Path:
        """Write a ``.rrd`` of the given keyframes (predicted on the worker) atomically; returns its path."""
        with self._record_lock:  # the name is picked under the lock: two requests never get the same file
            path = self.recordings.new_path(scene_name, start, stop)
            frames = (self.worker.call(self.session.predict, t, request).frame for t in tokens)
            write_recording(frames, path)
        return path

    # -- StudioBackend (blocking; used by the viser viewer) ---------------------------------------------------
    def scenes(self) -> list[SceneSummary]:
        return self.session.data.scenes()

    def frame(self, token: str, request: FrameRequest) -> StudioFrame:
        return self.worker.call(self._predict, token, request).frame

    def depth_probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        return self.worker.call(self.session.depth_probe, token, camera, u, v)

    def validate_grids(self, grids: dict[str, BEVGrid]) -> None:
        for task, g in grids.items():
            validate_grid(task, g, self.session.bev_grid, self.session.tasks)

    def trained_grids(self) -> dict[str, BEVGrid]:
        return self.session.trained_grids()

    def bev_extent(self) -> BEVGrid:
        return self.session.bev_grid

    def status_line(self) -> str:
        weights = ("RANDOM WEIGHTS (no checkpoint loaded)" if self.session.random_weights
                   else f"checkpoint {self.session.checkpoint}")
        return f"{self.session.model.cfg.name} · {weights} · {self.dataset_label}"

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
        self.worker.shutdown()
