"""Write a rerun ``.rrd`` recording of keyframes atomically (temp file in the target folder, then rename).

The recording is logged into an in-memory sink and written to disk by Python (``os.write`` of the drained bytes,
``fsync``, ``os.replace``). rerun's own file sink writes on a background thread: when the disk fills, its
``flush()`` blocks forever (default timeout) or times out, and a following ``disconnect()`` hangs, so a full disk
would wedge the recording request. Written here, a full disk is an ordinary ``OSError`` (``ENOSPC``) raised at
once, the temp file is removed and no file ever appears under the final name.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable

import rerun as rr

from viewers.frame import StudioFrame
from viewers.rerun_log import SceneMetrics, blueprint, log_frame, log_static

APPLICATION_ID = "beverse_studio"
FLUSH_TIMEOUT_S = 120.0
WRITE_BLOCK = 1 << 20


def _write_all(fd: int, data: bytes | memoryview) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view[:WRITE_BLOCK])
        view = view[n:]


def write_recording(frames: Iterable[StudioFrame], path: str | os.PathLike, score_threshold: float = 0.3,
                    on_frame: Callable[[StudioFrame], None] | None = None) -> int:
    """Log every frame into a new recording at ``path`` (with the studio blueprint, active when the file opens).
    Returns the frame count. The frames are one scene's keyframes: the recording ends with the scene's per-camera
    depth table and its worst-frames list over all of them (:class:`viewers.rerun_log.SceneMetrics`; only the
    per-frame metric rows are kept, not the frames).

    The file appears only when complete: it is written as ``<name>.<random>.tmp`` beside ``path`` and renamed.
    Any error (a frame that fails, a full disk: ``OSError``) removes the temp file and propagates.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    rec = rr.RecordingStream(APPLICATION_ID)
    memory = rec.memory_recording()
    try:
        log_static(rec)
        metrics, fixed, scene = SceneMetrics(), {}, None
        for frame in frames:
            if scene is not None and frame.scene_name != scene:
                raise ValueError(f"a recording holds one scene: {frame.sample_token} is of {frame.scene_name}, the "
                                 f"recording of {scene} (write one recording per scene)")
            scene = frame.scene_name
            log_frame(rec, frame, score_threshold, metrics, fixed)  # calibration static: one scene per file
            count += 1
            if on_frame is not None:
                on_frame(frame)
        # the studio layout, active when the file opens; written after the data: rerun 0.46.1's web viewer, fed a
        # file whose blueprint comes first (``?url=http://.../FILE.rrd``), stalled after the first chunk in
        # headless Chromium, and loaded the data when the blueprint came last
        rec.send_blueprint(blueprint(), make_active=True, make_default=True)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        data = memory.drain_as_bytes()
    finally:
        rec.disconnect()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        try:
            os.fchmod(fd, 0o644)
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return count
