"""Per-client rerun output: each client (a viser tab, an API client) has its own recording per scene, logged on a
publisher thread (never on the model worker), and each recording receives only the pieces that changed.

A recording is opened by ``open_recording(client, scene)`` (live: a stream connected to the studio's rerun gRPC
proxy, :func:`grpc_recordings`; tests and benchmarks: an in-memory stream, :func:`memory_recordings`), has the
recording id ``<client>/<scene>``, the name ``<client> · <scene>`` and the studio blueprint, and uses the
``sample`` timeline (keyframe index in its scene, so no gaps) plus ``horizon`` for the motion layers.

For every sample index a recording remembers which camera part, task layers and (layer, score threshold) of boxes
it holds; publishing a frame logs the camera part only for a new sample, a task layer only when that layer changed
(a grid change of that task), and the predicted boxes when the detection layer or the client's score threshold
changed; when any of those was logged, the frame's metrics (per-camera depth error, detection matches) and the
scene's worst-frames list over the keyframes this recording holds (:class:`viewers.rerun_log.SceneMetrics`).
Publishing is coalesced per client: while the thread is busy, only the newest frame of a client waits.

Preparation. Building the archetypes of a camera part or a task layer is most of the cost of logging it, and it
does not depend on the recording: :meth:`RerunPublisher.prepare` (the studio calls it when it has prefetched a
keyframe) has the publisher thread build them ahead, when nothing is waiting to be published, into
:class:`viewers.rerun_log.PreparedLog` objects kept for the last few pieces; publishing a piece replays its prepared
log (or prepares it then, the same code path).
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable

import rerun as rr

from viewers.frame import StudioFrame
from viewers.record import APPLICATION_ID
from viewers.rerun_log import (PreparedLog, SceneMetrics, blueprint, log_camera_part, log_pred_boxes,
                               log_scene_metrics, log_static, log_task_layer, log_timings, set_sample_time)

log = logging.getLogger("beverse.rerun")
MAX_RECORDINGS = 32
"""Open recordings kept (least recently used closed first); each holds one client's view of one scene."""
MAX_PREPARED = 12
"""Prepared pieces kept (camera parts and task layers; three keyframes' worth)."""

OpenRecording = Callable[[str, str], rr.RecordingStream]


def recording_id(client: str, scene: str) -> str:
    return f"{client}/{scene}"


def _new_stream(client: str, scene: str) -> rr.RecordingStream:
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id(client, scene))


def grpc_recordings(grpc_url: str) -> OpenRecording:
    """Recordings streamed to a rerun gRPC proxy (``rerun+http://host:port/proxy``) with the studio blueprint."""
    def open_recording(client: str, scene: str) -> rr.RecordingStream:
        rec = _new_stream(client, scene)
        rec.connect_grpc(grpc_url, default_blueprint=blueprint())
        return rec
    return open_recording


def memory_recordings(store: dict[tuple[str, str], Any] | None = None) -> OpenRecording:
    """In-memory recordings (benchmark, tests); ``store`` receives each one's ``MemoryRecording`` by (client,
    scene). The sinks are kept alive (a dropped ``MemoryRecording`` makes rerun drop the data instead of storing
    it, which would skip part of the work being measured)."""
    sinks: dict[tuple[str, str], Any] = store if store is not None else {}

    def open_recording(client: str, scene: str) -> rr.RecordingStream:
        rec = _new_stream(client, scene)
        sinks[(client, scene)] = rec.memory_recording()
        return rec
    return open_recording


@dataclass
class _Logged:
    """What one recording holds for one sample index."""

    part: Any = None
    layers: dict[str, Any] = field(default_factory=dict)
    boxes: tuple | None = None
    timings: Any = None


@dataclass
class PublishStats:
    frames: int = 0
    parts: int = 0
    layers: int = 0
    boxes: int = 0
    recordings_opened: int = 0
    prepared: int = 0
    """Pieces prepared ahead (:meth:`RerunPublisher.prepare`)."""
    prepared_hits: int = 0
    """Pieces logged from a prepared log (built ahead, or for another client's recording)."""


class _Recording:
    def __init__(self, rec: rr.RecordingStream, client: str, scene: str) -> None:
        self.rec = rec
        self.samples: dict[int, _Logged] = {}
        self.metrics = SceneMetrics()
        self.fixed: dict[str, bytes] = {}  # what was logged static (camera calibration, probe pixel)
        rec.send_recording_name(f"{client} · {scene}")
        log_static(rec)


class RerunPublisher:
    """Recordings per (client, scene), fed from one background thread; see the module docstring."""

    def __init__(self, open_recording: OpenRecording, max_recordings: int = MAX_RECORDINGS) -> None:
        self._open = open_recording
        self.max_recordings = max_recordings
        self._recs: OrderedDict[tuple[str, str], _Recording] = OrderedDict()
        self._pending: OrderedDict[str, tuple[StudioFrame, float]] = OrderedDict()
        self._forget: set[str] = set()
        self._to_prepare: OrderedDict[int, tuple[Any, Callable[[PreparedLog], None]]] = OrderedDict()
        self._prepared: OrderedDict[int, tuple[Any, PreparedLog]] = OrderedDict()
        self._cv = threading.Condition()
        self._busy = False
        self._stop = False
        self.stats = PublishStats()
        self.done_at = 0.0
        """``time.perf_counter()`` when the last publish was logged and flushed."""
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._loop, name="rerun-publisher", daemon=True)
        self._thread.start()

    # -- producer side (any thread) ---------------------------------------------------------------------------
    def publish(self, client: str, frame: StudioFrame, score_threshold: float = 0.3) -> None:
        """Queue ``frame`` for ``client`` (replaces an older frame of that client still waiting)."""
        with self._cv:
            if self._stop:
                return
            self._pending.pop(client, None)
            self._pending[client] = (frame, float(score_threshold))
            self._cv.notify_all()

    def prepare(self, frame: StudioFrame) -> None:
        """Have the archetypes of ``frame``'s camera part and task layers built ahead (see the module docstring);
        non-blocking, done when nothing is waiting to be published."""
        if frame.part is None:
            return
        pieces: list[tuple[Any, Callable[[PreparedLog], None]]] = [
            (frame.part, lambda p, part=frame.part: log_camera_part(p, part))]
        pieces += [(layer, lambda p, layer=layer: log_task_layer(p, layer, frame.n_future))
                   for layer in frame.layers.values()]
        with self._cv:
            if self._stop:
                return
            for obj, build in pieces:
                if id(obj) not in self._prepared:
                    self._to_prepare[id(obj)] = (obj, build)
            while len(self._to_prepare) > MAX_PREPARED:
                self._to_prepare.popitem(last=False)
            self._cv.notify_all()

    def wait_prepared(self, timeout: float = 60.0) -> bool:
        """Until nothing is waiting to be prepared or published; False on timeout (benchmarks, tests)."""
        t0 = time.monotonic()
        with self._cv:
            while self._to_prepare or self._pending or self._busy or self._forget:
                left = timeout - (time.monotonic() - t0)
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def _prepared_log(self, obj: Any, build: Callable[[PreparedLog], None]) -> PreparedLog:
        """The prepared log of ``obj`` (a camera part or task layer), built now if it was not prepared ahead."""
        with self._cv:
            hit = self._prepared.get(id(obj))
            self._to_prepare.pop(id(obj), None)
        if hit is not None and hit[0] is obj:
            self.stats.prepared_hits += 1
            return hit[1]
        prepared = PreparedLog()
        build(prepared)
        with self._cv:
            self._prepared[id(obj)] = (obj, prepared)  # holds obj: its id is not reused while kept
            while len(self._prepared) > MAX_PREPARED:
                self._prepared.popitem(last=False)
        return prepared

    def forget(self, client: str) -> None:
        """Close every recording of ``client`` (on the publisher thread)."""
        with self._cv:
            self._pending.pop(client, None)
            self._forget.add(client)
            self._cv.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Until nothing is queued or being logged; False on timeout."""
        t0 = time.monotonic()
        with self._cv:
            while self._pending or self._busy or self._forget:
                left = timeout - (time.monotonic() - t0)
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def recordings(self) -> list[tuple[str, str]]:
        with self._cv:
            return list(self._recs)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=30)
        for r in list(self._recs.values()):
            self._close(r)
        self._recs.clear()

    # -- publisher thread -------------------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._cv:
                while not (self._pending or self._forget or self._to_prepare or self._stop):
                    self._cv.wait()
                if self._stop:
                    return
                forget, self._forget = self._forget, set()
                job = self._pending.popitem(last=False) if self._pending else None
                piece = self._to_prepare.popitem(last=False)[1] if job is None and not forget and \
                    self._to_prepare else None  # preparing only when nothing else waits, one piece at a time
                self._busy = True
            try:
                for client in forget:
                    for key in [k for k in self._recs if k[0] == client]:
                        self._close(self._recs.pop(key))
                if job is not None:
                    client, (frame, threshold) = job
                    self._log(client, frame, threshold)
                if piece is not None:
                    self._prepared_log(*piece)
                    self.stats.prepared += 1
            except Exception as exc:  # a broken viewer connection must not stop the other clients' streams
                log.exception("rerun publish failed")
                self.errors.append(f"{type(exc).__name__}: {exc}")
            finally:
                with self._cv:
                    self._busy = False
                    self.done_at = time.perf_counter()
                    self._cv.notify_all()

    @staticmethod
    def _close(r: _Recording) -> None:
        try:
            r.rec.flush()
            r.rec.disconnect()
        except Exception:
            log.debug("closing a recording failed", exc_info=True)

    def _recording(self, client: str, scene: str) -> _Recording:
        key = (client, scene)
        r = self._recs.get(key)
        if r is None:
            r = _Recording(self._open(client, scene), client, scene)
            self._recs[key] = r
            self.stats.recordings_opened += 1
            while len(self._recs) > self.max_recordings:
                self._close(self._recs.popitem(last=False)[1])
        self._recs.move_to_end(key)
        return r

    def _log(self, client: str, frame: StudioFrame, threshold: float) -> None:
        r = self._recording(client, frame.scene_name)
        logged = r.samples.setdefault(frame.index_in_scene, _Logged())
        rec = r.rec
        part = frame.part
        set_sample_time(rec, frame.index_in_scene)
        changed = False
        if part is not None and logged.part is not part:
            self._prepared_log(part, lambda p: log_camera_part(p, part)).replay(rec, r.fixed)
            logged.part, logged.boxes = part, None
            self.stats.parts += 1
            changed = True
        for task, layer in frame.layers.items():
            if logged.layers.get(task) is not layer:
                set_sample_time(rec, frame.index_in_scene)
                self._prepared_log(layer, lambda p, layer=layer: log_task_layer(p, layer, frame.n_future)).replay(rec)
                logged.layers[task] = layer
                self.stats.layers += 1
                changed = True
        det = frame.layers.get("3dod")
        boxes_key = (det, threshold)
        if logged.boxes is None or logged.boxes[0] is not det or logged.boxes[1] != threshold:
            set_sample_time(rec, frame.index_in_scene)
            log_pred_boxes(rec, frame.pred_boxes.above(threshold))
            logged.boxes = boxes_key
            self.stats.boxes += 1
            changed = True
        if changed:
            set_sample_time(rec, frame.index_in_scene)
            log_scene_metrics(rec, frame, r.metrics, r.metrics.update(frame, threshold))
        if frame.timings and logged.timings is not frame.timings:
            log_timings(rec, frame.timings)
            logged.timings = frame.timings
        rec.flush()
        self.stats.frames += 1
