"""The studio: model session on its worker thread, per-client state, per-client rerun recordings, recordings.

Implements :class:`viewers.backend.StudioBackend` for the viser viewer (blocking calls) and offers ``async``
twins for the HTTP API.

Clients. Every viser tab (``viser-<id>``) and every API client (named by the ``client`` query parameter, default
``api``) has its own grids and switches and its own rerun recording per scene (recording id ``<client>/<scene>``),
so no one sees another's experiment. The **studio default grids** (``PUT /api/grids`` without ``client``) are what
a new viser tab and an API client that never set its own grids start from; ``PUT /api/grids?client=NAME`` sets
only NAME's grids. Grids are checked in one place, :func:`app.grids.check_grids`.

Prefetch (``prefetch=True``, what ``beverse serve`` runs). When a viser tab has drawn its frame and has nothing
pending, it asks for the next keyframe of its scene (:meth:`Studio.prefetch`): the frame pipeline computes that
keyframe's camera part and task layers for the tab's request as background work on the model worker, so the next
"sample +1" (or a play step) finds them in the stage cache; then the rerun publisher builds that keyframe's
archetypes ahead (:meth:`viewers.rerun_stream.RerunPublisher.prepare`). Any user call preempts the model work at its
next stage boundary (:meth:`app.worker.ModelWorker.background`).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from beverse.config import BEVGrid
from app.grids import TaskGrid, check_grids
from app.recordings import RecordingStore
from app.session import ModelSession, PredictResult
from app.worker import DEFAULT_MAX_PENDING, ModelWorker, ResultMemo, job_cancelled, replayed
from viewers.backend import FrameRequest, SceneSummary
from viewers.frame import DepthProbe, StudioFrame
from viewers.record import write_recording
from viewers.rerun_live import RerunLive
from viewers.rerun_stream import RerunPublisher, grpc_recordings


@dataclass
class ViewerLinks:
    """Where the browser viewers are (None when not started)."""

    viser: str | None = None
    rerun: str | None = None
    problems: dict[str, str] = field(default_factory=dict)
    """Why a viewer is not running (viewer name -> reason: rerun's own stderr, the port that clashed)."""


DEFAULT_CLIENT = "api"
"""The API client of a request without ``client``."""
MAX_API_CLIENTS = 64
"""API clients whose grids are kept (least recently used forgotten first: they fall back to the default)."""


class Studio:
    def __init__(self, session: ModelSession, recordings: RecordingStore, live: RerunLive | None = None,
                 links: ViewerLinks | None = None, dataset_label: str = "",
                 max_pending: int = DEFAULT_MAX_PENDING, prefetch: bool = False) -> None:
        self.session = session
        self.prefetch_enabled = prefetch
        self._prefetching: tuple[tuple[str, FrameRequest], Any] | None = None  # (key, its CancelToken)
        self.worker = ModelWorker(max_pending)
        session.cancelled = job_cancelled  # stage boundaries stop work whose HTTP client went away
        self.memo = ResultMemo()
        self.recordings = recordings
        self.live = live
        self.links = links or ViewerLinks()
        self.dataset_label = dataset_label
        self._grids: dict[str, BEVGrid] = {}  # studio default overrides (on top of the trained grids)
        self._client_grids: OrderedDict[str, dict[str, BEVGrid]] = OrderedDict()  # API clients' own overrides
        self._grids_lock = threading.Lock()
        self._record_lock = threading.Lock()
        self.publisher: RerunPublisher | None = (RerunPublisher(grpc_recordings(live.grpc_url))
                                                 if live is not None else None)

    # -- grids: the studio default and each API client's own ---------------------------------------------------
    def check_grids(self, grids: dict[str, BEVGrid | TaskGrid]) -> dict[str, BEVGrid]:
        """Validated ``{task: BEVGrid}`` (all or nothing); raises :class:`app.grids.GridError`."""
        return check_grids(grids, self.session.trained_grids(), self.session.bev_grid)

    def grids(self, client: str | None = None) -> dict[str, BEVGrid]:
        """Every task's grid: the studio default (``client`` None), or that API client's own grids (the default
        for the tasks it did not set, all of it for a client that never set any)."""
        with self._grids_lock:
            own = self._client_grids.get(client, {}) if client is not None else {}
            return {**self.session.trained_grids(), **self._grids, **own}

    def set_grids(self, grids: dict[str, BEVGrid | TaskGrid], reset: bool = False,
                  client: str | None = None) -> dict[str, BEVGrid]:
        """Validate all, then apply (all or nothing) to the studio default or to ``client``'s grids; ``reset``
        first drops the previous overrides (the default returns to the trained grids, a client to the default).
        Raises :class:`app.grids.GridError`."""
        checked = self.check_grids(grids)
        with self._grids_lock:
            if client is None:
                target = self._grids
            else:
                target = self._client_grids.setdefault(client, {})
                self._client_grids.move_to_end(client)
                while len(self._client_grids) > MAX_API_CLIENTS:
                    self._client_grids.popitem(last=False)
            if reset:
                target.clear()
            target.update(checked)
        return self.grids(client)

    def default_request(self, align: bool = True, temporal: bool = True, client: str | None = None) -> FrameRequest:
        return FrameRequest.with_grids(self.grids(client), align, temporal)

    def publish(self, client: str, frame: StudioFrame, score_threshold: float = 0.3) -> None:
        """Queue ``frame`` for ``client``'s own rerun recording (non-blocking; logged on the publisher thread)."""
        if self.publisher is not None:
            self.publisher.publish(client, frame, score_threshold)

    def forget(self, client: str) -> None:
        if self.publisher is not None:
            self.publisher.forget(client)

    # -- model calls ------------------------------------------------------------------------------------------
    def _predict(self, token: str, request: FrameRequest) -> PredictResult:
        result = self.session.predict(token, request)
        self.memo.put((token, request), result)
        return result

    async def predict(self, token: str, request: FrameRequest, client: str = DEFAULT_CLIENT,
                      score_threshold: float = 0.3) -> PredictResult:
        """The frame of ``token`` for ``request`` (on the worker), then queued for ``client``'s rerun recording."""
        cached = self.memo.get((token, request))
        if cached is not None:  # a finished answer: served at once, never queued behind model work
            result = replayed(cached, self.session)
        else:
            result = await self.worker.run(self._predict, token, request)
        self.publish(client, result.frame, score_threshold)
        return result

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
        """The frame (the viewer publishes it to its own recording itself)."""
        return self.worker.call(self._predict, token, request).frame

    def depth_probe(self, token: str, camera: str, u: float, v: float) -> DepthProbe:
        return self.worker.call(self.session.depth_probe, token, camera, u, v)

    def prefetch(self, token: str, request: FrameRequest,
                 on_ready: Callable[[StudioFrame], None] | None = None) -> None:
        """Compute ``token``'s frame for ``request`` as background work, then hand it to ``on_ready`` (the tab draws
        its pictures ahead) and to the rerun publisher (archetypes built ahead). Nothing if prefetch is off, the
        answer is memoised, or the same prefetch is still queued or running."""
        if not self.prefetch_enabled or self.memo.peek((token, request)) is not None:
            return
        key = (token, request)
        last = self._prefetching
        if last is not None and last[0] == key and not last[1].cancelled and not last[1].finished:
            return
        self._prefetching = (key, self.worker.background(self._prefetch, token, request, on_ready))

    def _prefetch(self, token: str, request: FrameRequest, on_ready: Callable[[StudioFrame], None] | None) -> None:
        frame = self.session.prefetch(token, request)
        if self.publisher is not None:  # its rerun archetypes built ahead too, on the publisher thread
            self.publisher.prepare(frame)
        if on_ready is not None:
            on_ready(frame)

    def validate_grids(self, grids: dict[str, BEVGrid]) -> None:
        self.check_grids(grids)

    def default_grids(self) -> dict[str, BEVGrid]:
        return self.grids()

    def trained_grids(self) -> dict[str, BEVGrid]:
        return self.session.trained_grids()

    def bev_extent(self) -> BEVGrid:
        return self.session.bev_grid

    def status_line(self) -> str:
        weights = ("RANDOM WEIGHTS (no checkpoint loaded)" if self.session.random_weights
                   else f"checkpoint {self.session.checkpoint}")
        return f"{self.session.model.cfg.name} · {weights} · {self.dataset_label}"

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.close()
        if self.live is not None:
            self.live.stop()
        self.worker.shutdown()
        self.session.close()  # the frame pipeline's helper thread
