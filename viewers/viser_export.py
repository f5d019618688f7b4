""""Share": a self-contained offline HTML of one frame's scene, made with viser's scene serializer.

The serializer records ``server.scene`` (the broadcast scene), so a private, throw-away viser server on a
loopback ephemeral port draws the frame and is stopped again; the live clients never see it.
"""
from __future__ import annotations

import threading

import viser

from viewers.frame import StudioFrame
from viewers.viser_scene import CAMERA_PRESETS, INITIAL_PRESET, SceneDrawer, ViewState

_EXPORT_LOCK = threading.Lock()


def scene_html(frame: StudioFrame, view: ViewState) -> str:
    """Standalone HTML (opens from ``file://`` without a server) of ``frame`` drawn with ``view``."""
    with _EXPORT_LOCK:
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        try:
            pose = CAMERA_PRESETS[INITIAL_PRESET]
            server.initial_camera.position = pose.position
            server.initial_camera.look_at = pose.look_at
            server.initial_camera.up = pose.up
            SceneDrawer(server.scene).draw(frame, view)
            return server.scene.as_html()
        finally:
            server.stop()
