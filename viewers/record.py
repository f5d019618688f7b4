"""Write a rerun ``.rrd`` recording of keyframes atomically (temp file in the target folder, then rename)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable

import rerun as rr

from viewers.frame import StudioFrame
from viewers.rerun_log import blueprint, log_frame, log_static

APPLICATION_ID = "beverse_studio"


def write_recording(frames: Iterable[StudioFrame], path: str | os.PathLike, score_threshold: float = 0.3,
                    on_frame: Callable[[StudioFrame], None] | None = None) -> int:
    """Log every frame into a new recording at ``path`` (with the studio blueprint). Returns the frame count.

    The file appears only when complete: it is written as ``<name>.<random>.tmp`` beside ``path`` and renamed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    os.chmod(tmp, 0o644)
    count = 0
    rec = rr.RecordingStream(APPLICATION_ID)
    try:
        rec.save(tmp, default_blueprint=blueprint())
        log_static(rec)
        for frame in frames:
            log_frame(rec, frame, score_threshold)
            count += 1
            if on_frame is not None:
                on_frame(frame)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return count
