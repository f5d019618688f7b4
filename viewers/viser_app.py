"""The viser viewer of the studio: one GUI and one scene per browser tab (``client.gui`` / ``client.scene``), so two
browsers never fight over a slider.

Each client has a refresh thread. GUI callbacks only record what changed and wake it; it then coalesces bursts of
slider events into one frame request (through :class:`viewers.backend.StudioBackend`, which runs the frame pipeline
on the app's worker thread: only the pieces the change invalidated are computed) and one update of the scene, in
which only the nodes whose pieces changed are sent (:class:`viewers.viser_scene.SceneDrawer`). Display-only changes
(timestep, score threshold, layers) never reach the backend's model; the depth probe is read from the frame's
cached camera part and recomputed only when its camera, pixel or sample changes. Each tab has its own grids and
switches, starting from the backend's default grids, and its own rerun recording (``backend.publish`` with the
tab's client name ``viser-<id>``; the publisher logs on its own thread, never on the model worker).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.uplot

from beverse.config import CAMERA_NAMES, BEVGrid
from viewers.backend import FrameRequest, SceneSummary, StudioBackend
from viewers.camera_panels import camera_panel, depth_strip, draw_boxes
from viewers.colors import GT_BOX_COLOR
from viewers.frame import DepthProbe, StudioFrame
from viewers.frame_builder import part_probe
from viewers.geometry3d import pick_camera_pixel, ray_ground_point
from viewers.viser_export import scene_html
from viewers.viser_scene import MapMode, Overlay, SceneDrawer, ViewState

log = logging.getLogger("beverse.viser")

PLAY_INTERVAL_S = 1.0
GRID_SLIDER_STEP = 0.4
STEP_RANGE = (0.1, 3.2, 0.05)


@dataclass
class TaskGridControls:
    x: Any
    y: Any
    step: Any


@dataclass
class ClientControls:
    """GUI handles of one client (tests look them up by label)."""

    status: Any = None
    scene: Any = None
    sample: Any = None
    play: Any = None
    temporal: Any = None
    align: Any = None
    grids: dict[str, TaskGridControls] = field(default_factory=dict)
    reset_grids: Any = None
    timestep: Any = None
    score: Any = None
    overlays: dict[Overlay, Any] = field(default_factory=dict)
    map_mode: Any = None
    toggles: dict[str, Any] = field(default_factory=dict)
    probe_camera: Any = None
    probe_u: Any = None
    probe_v: Any = None
    probe_plot: Any = None
    probe_text: Any = None
    camera_images: dict[str, Any] = field(default_factory=dict)
    share: Any = None
    stats: Any = None


class ClientView:
    """State, GUI and scene of one connected browser tab."""

    def __init__(self, client: viser.ClientHandle, backend: StudioBackend) -> None:
        self.client = client
        self.backend = backend
        self.name = f"viser-{client.client_id}"
        self.scenes: list[SceneSummary] = backend.scenes()
        self.view = ViewState()
        self.drawer = SceneDrawer(client.scene)
        self.frame: StudioFrame | None = None
        self.probe: DepthProbe | None = None
        self.frames_received = 0
        self.refreshes = 0
        self.last_share: str | None = None
        self.errors: list[str] = []
        self._trained = backend.trained_grids()
        self._extent = backend.bev_extent()
        self._grids: dict[str, BEVGrid] = {**self._trained, **backend.default_grids()}  # the last accepted grids
        self._last_refused: dict[str, BEVGrid] = {}
        self._lock = threading.Lock()
        self._grid_lock = threading.RLock()
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._stop = False
        self._need_predict = True
        self._need_probe = True
        self._need_redraw = True
        self._quiet = 0  # > 0 while the view itself moves the grid sliders (revert / reset), under _grid_lock
        self._probe_key: tuple | None = None
        self._panel_keys: dict[str, tuple] = {}
        self._panel_parts: dict[str, tuple] = {}  # camera -> (CameraView, show_gt, depth strip, image with GT)
        self._stats_key: tuple | None = None
        self._published: tuple | None = None
        self.sent_at = 0.0  # perf_counter when the last update was flushed to the browser
        self.changed_at = 0.0  # perf_counter of the first GUI change the last update handled
        self._pending_since: float | None = None
        self.last_sent: list[str] = []  # node groups whose content the last update sent
        self.c = ClientControls()
        self._image_size = (0, 0)
        self._build_gui()
        self._thread = threading.Thread(target=self._loop, name=f"viser-client-{client.client_id}", daemon=True)
        self._thread.start()
        self._wake.set()

    # -- GUI --------------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui, c = self.client.gui, self.c
        c.status = gui.add_markdown(f"**BEVerse Studio** · {self.backend.status_line()}")
        with gui.add_folder("Sample"):
            names = [s.name for s in self.scenes] or ["(no scenes)"]
            c.scene = gui.add_dropdown("scene", names, initial_value=names[0])
            n = len(self.scenes[0].sample_tokens) if self.scenes else 1
            c.sample = gui.add_slider("sample", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            c.play = gui.add_checkbox("play", False)
        with gui.add_folder("Model"):
            c.temporal = gui.add_checkbox("temporal fusion", True)
            c.align = gui.add_checkbox("ego-motion alignment", True)
            ex = self._extent
            for task, g in self._grids.items():
                with gui.add_folder(f"grid sampler: {task}", expand_by_default=False):
                    c.grids[task] = TaskGridControls(
                        x=gui.add_multi_slider(f"{task} x range (m)", min=ex.xbound[0], max=ex.xbound[1],
                                               step=GRID_SLIDER_STEP, initial_value=(g.xbound[0], g.xbound[1]),
                                               min_range=GRID_SLIDER_STEP),
                        y=gui.add_multi_slider(f"{task} y range (m)", min=ex.ybound[0], max=ex.ybound[1],
                                               step=GRID_SLIDER_STEP, initial_value=(g.ybound[0], g.ybound[1]),
                                               min_range=GRID_SLIDER_STEP),
                        step=gui.add_slider(f"{task} cell size (m)", min=STEP_RANGE[0], max=STEP_RANGE[1],
                                            step=STEP_RANGE[2], initial_value=round(g.xbound[2], 2)))
            c.reset_grids = gui.add_button("reset grids")
        with gui.add_folder("Display"):
            n_future = 4
            c.timestep = gui.add_slider("future timestep", min=0, max=max(n_future, 1), step=1, initial_value=0)
            c.score = gui.add_slider("score threshold", min=0.0, max=1.0, step=0.01,
                                     initial_value=self.view.score_threshold)
            for o in Overlay:
                c.overlays[o] = gui.add_checkbox(o.value, o in self.view.overlays)
            c.map_mode = gui.add_dropdown("map shows", [m.value for m in MapMode], initial_value=MapMode.PRED.value)
            for key, label, val in (("pred", "predicted boxes", True), ("gt", "GT boxes", True),
                                    ("points", "lifted points", True), ("cameras", "camera frustums", True),
                                    ("trajectories", "trajectories", True)):
                c.toggles[key] = gui.add_checkbox(label, val)
        with gui.add_folder("Depth probe"):
            c.probe_camera = gui.add_dropdown("probe camera", list(CAMERA_NAMES), initial_value="CAM_FRONT")
            c.probe_u = gui.add_slider("probe u (px)", min=0, max=351, step=1, initial_value=176)
            c.probe_v = gui.add_slider("probe v (px)", min=0, max=127, step=1, initial_value=64)
            c.probe_plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64), np.zeros(2), np.zeros(2)),
                (viser.uplot.Series(label="depth (m)"),
                 viser.uplot.Series(label="p(depth)", stroke="#1f77b4", fill="rgba(31,119,180,0.3)", width=2),
                 viser.uplot.Series(label="GT depth", stroke="#d62728", width=2)),
                title="depth distribution", scales={"x": {"time": False}}, aspect=1.6)
            c.probe_text = gui.add_markdown("")
        with gui.add_folder("Cameras (image | expected depth | entropy)", expand_by_default=False):
            blank = np.zeros((8, 24, 3), np.uint8)
            for cam in CAMERA_NAMES:
                c.camera_images[cam] = gui.add_image(blank, label=cam, format="jpeg")
        c.share = gui.add_button("Share: download offline HTML")
        c.stats = gui.add_markdown("")
        self._bind()

    def _bind(self) -> None:
        c = self.c
        c.scene.on_update(self._on_scene)
        for h in (c.sample, c.temporal, c.align):
            h.on_update(lambda _: self._mark(predict=True, probe=True))
        for tc in c.grids.values():
            for h in (tc.x, tc.y, tc.step):
                h.on_update(lambda _: self._on_grid())
        c.reset_grids.on_click(lambda _: self._reset_grids())
        for h in [c.timestep, c.score, c.map_mode, *c.overlays.values(), *c.toggles.values()]:
            h.on_update(lambda _: self._mark())
        for h in (c.probe_camera, c.probe_u, c.probe_v):
            h.on_update(lambda _: self._mark(probe=True))
        c.play.on_update(lambda _: self._mark())
        c.share.on_click(lambda _: self._share())
        self.client.scene.on_pointer_event("click")(self._on_click)

    def _on_click(self, event: Any) -> None:
        """Depth probe by clicking the scene: the clicked ground point, seen by the most central camera."""
        frame = self.frame
        if frame is None or event.ray_origin is None or event.ray_direction is None:
            return
        point = ray_ground_point(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if point is None:
            return
        picked = pick_camera_pixel(point, [(cam.name, cam.cam_to_ego, cam.intrinsic, cam.image.shape[:2])
                                           for cam in frame.cameras])
        if picked is None:
            self._notify("depth probe", "no camera sees that point")
            return
        name, u, v = picked
        with self.client.atomic():
            self.c.probe_camera.value = name
            self.c.probe_u.value = int(round(u))
            self.c.probe_v.value = int(round(v))
        self._mark(probe=True)

    def _mark(self, predict: bool = False, probe: bool = False) -> None:
        with self._lock:
            if self._pending_since is None:
                self._pending_since = time.perf_counter()
            self._need_predict |= predict
            self._need_probe |= probe
            self._need_redraw = True
            self._idle.clear()
        self._wake.set()

    def _on_scene(self, _: Any) -> None:
        scene = self._scene()
        self.c.sample.max = max(len(scene.sample_tokens) - 1, 1)
        self.c.sample.value = 0
        self._mark(predict=True, probe=True)

    def _on_grid(self) -> None:
        """A grid slider moved: validate the new task grids; accept (re-decode) or refuse (notify, revert)."""
        with self._grid_lock:  # re-entrant: reverting the sliders may fire this again, in or out of this thread
            if self._quiet:
                return
            grids = {}
            for task, tc in self.c.grids.items():
                step = float(tc.step.value)
                x0, x1 = (float(v) for v in tc.x.value)
                y0, y1 = (float(v) for v in tc.y.value)
                grids[task] = BEVGrid((x0, x1, step), (y0, y1, step), self._trained[task].zbound)
            changed = {t: g for t, g in grids.items() if g != self._grids.get(t)}
            if not changed:
                return
            try:
                self.backend.validate_grids(changed)
            except ValueError as exc:
                if changed != self._last_refused:
                    self._notify("grid refused", str(exc), "red")
                self._last_refused = changed
                self._set_grid_sliders(self._grids)
                return
            with self._lock:
                self._grids.update(changed)
        self._mark(predict=True)

    def _set_grid_sliders(self, grids: dict[str, BEVGrid]) -> None:
        with self._grid_lock:
            self._quiet += 1
            try:
                for task, g in grids.items():
                    tc = self.c.grids[task]
                    tc.x.value = (g.xbound[0], g.xbound[1])
                    tc.y.value = (g.ybound[0], g.ybound[1])
                    tc.step.value = round(g.xbound[2], 2)
            finally:
                self._quiet -= 1

    def _reset_grids(self) -> None:
        with self._grid_lock:
            self._set_grid_sliders(self._trained)
            with self._lock:
                self._grids = dict(self._trained)
        self._mark(predict=True)

    def _notify(self, title: str, body: str, color: str = "blue") -> None:
        if color == "red":
            self.errors.append(body)
        try:
            self.client.add_notification(title, body, auto_close_seconds=6.0, color=color)
        except Exception:  # a closing tab
            log.debug("notification failed", exc_info=True)

    def _share(self) -> None:
        if self.frame is None:
            return
        html = scene_html(self.frame, self._view_state())
        name = f"beverse_{self.frame.scene_name}_{self.frame.index_in_scene:03d}.html"
        self.client.send_file_download(name, html.encode("utf-8"))
        self.last_share = html

    # -- state ------------------------------------------------------------------------------------------------
    def _scene(self) -> SceneSummary:
        name = self.c.scene.value
        return next((s for s in self.scenes if s.name == name), self.scenes[0])

    def current_token(self) -> str:
        scene = self._scene()
        i = int(np.clip(int(self.c.sample.value), 0, len(scene.sample_tokens) - 1))
        return scene.sample_tokens[i]

    def current_request(self) -> FrameRequest:
        with self._lock:
            grids = dict(self._grids)
        changed = {t: g for t, g in grids.items() if g != self._trained[t]}
        return FrameRequest.with_grids(changed, bool(self.c.align.value), bool(self.c.temporal.value))

    def _view_state(self) -> ViewState:
        c = self.c
        return ViewState(score_threshold=float(c.score.value), timestep=int(c.timestep.value),
                         overlays={o for o, h in c.overlays.items() if h.value}, map_mode=MapMode(c.map_mode.value),
                         show_pred=c.toggles["pred"].value, show_gt=c.toggles["gt"].value,
                         show_points=c.toggles["points"].value, show_cameras=c.toggles["cameras"].value,
                         show_trajectories=c.toggles["trajectories"].value)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until the refresh thread has handled every pending change (tests)."""
        return self._idle.wait(timeout)

    def wait_refresh(self, after: int, timeout: float = 60.0) -> bool:
        """Block until more than ``after`` refreshes happened and nothing is pending (tests)."""
        t0 = time.monotonic()
        while self.refreshes <= after:
            if time.monotonic() - t0 > timeout:
                return False
            time.sleep(0.02)
        return self._idle.wait(max(timeout - (time.monotonic() - t0), 0.0))

    # -- refresh thread ---------------------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._stop:
                return
            with self._lock:
                predict, probe, redraw = self._need_predict, self._need_probe, self._need_redraw
                self._need_predict = self._need_probe = self._need_redraw = False
                since, self._pending_since = self._pending_since, None
            if since is not None:
                self.changed_at = since
            try:
                self._refresh(predict or self.frame is None, probe, redraw)
                self.refreshes += 1
            except ValueError as exc:
                self._notify("request refused", str(exc), "red")
            except Exception as exc:  # keep the tab alive whatever happens
                log.exception("viser refresh failed")
                self._notify("error", f"{type(exc).__name__}: {exc}", "red")
            with self._lock:
                pending = self._need_predict or self._need_probe or self._need_redraw
            if pending:
                self._wake.set()
                continue
            if self.c.play.value and not self._stop:
                time.sleep(PLAY_INTERVAL_S)
                if self.c.play.value and not self._stop:
                    scene = self._scene()
                    self.c.sample.value = (int(self.c.sample.value) + 1) % len(scene.sample_tokens)
                    continue
            self._idle.set()

    def _refresh(self, predict: bool, probe: bool, redraw: bool) -> None:
        token = self.current_token()
        if predict or self.frame is None or self.frame.sample_token != token:
            self.frame = self.backend.frame(token, self.current_request())
            self.frames_received += 1
            self._sync_ranges(self.frame)
        frame = self.frame
        view = self._view_state()
        key = (frame.part, tuple(frame.layers.values()), view.score_threshold)
        if self._published is None or not all(a is b for a, b in zip(self._published, key[:2])) \
                or self._published[2] != key[2]:
            self.backend.publish(self.name, frame, view.score_threshold)  # queued: logged on the publisher's thread
            self._published = key
        probe_key = (frame.part, self.c.probe_camera.value, float(self.c.probe_u.value), float(self.c.probe_v.value))
        new_probe = self._probe_key is None or probe_key[0] is not self._probe_key[0] or probe_key[1:] != \
            self._probe_key[1:]
        if new_probe and frame.part is not None:
            self.probe = part_probe(frame.part, *probe_key[1:])
            self._probe_key = probe_key
        elif new_probe:
            self.probe = self.backend.depth_probe(token, *probe_key[1:])
            self._probe_key = probe_key
        with self.client.atomic():
            self.last_sent = self.drawer.draw(frame, view)
            if self.drawer.draw_probe(self.probe):
                self.last_sent.append("probe")
            self._update_panels(view)
            if new_probe:
                self._update_probe_plot()
            self._update_stats(view)
        self.client.flush()
        self.sent_at = time.perf_counter()

    def _sync_ranges(self, frame: StudioFrame) -> None:
        if int(self.c.timestep.max) != max(frame.n_future, 1):
            self.c.timestep.max = max(frame.n_future, 1)
        h, w = frame.cameras[0].image.shape[:2]
        if (h, w) != self._image_size:
            self._image_size = (h, w)
            self.c.probe_u.max, self.c.probe_v.max = w - 1, h - 1

    def _update_panels(self, view: ViewState) -> None:
        """Re-render a camera's GUI panel only when its image, boxes, threshold, GT toggle or probe ring changed."""
        assert self.frame is not None
        f = self.frame
        pred = None
        for cam in f.cameras:
            uv = (self.probe.u, self.probe.v) if self.probe is not None and self.probe.camera == cam.name else None
            key = (f.part, f.layers.get("3dod"), view.score_threshold, view.show_gt, uv)
            old = self._panel_keys.get(cam.name)
            if old is not None and old[0] is key[0] and old[1] is key[1] and old[2:] == key[2:]:
                continue
            if pred is None:
                pred = f.pred_boxes.above(view.score_threshold)
            gt = f.gt_boxes if view.show_gt else None
            parts = self._panel_parts.get(cam.name)
            if parts is None or parts[0] is not cam or parts[1] != view.show_gt:
                base = draw_boxes(cam.image, cam, gt, GT_BOX_COLOR) if gt is not None else cam.image
                parts = (cam, view.show_gt, depth_strip(cam), base)
                self._panel_parts[cam.name] = parts
            self.c.camera_images[cam.name].image = camera_panel(cam, pred, gt, uv, strip=parts[2], base=parts[3])
            self._panel_keys[cam.name] = key
            self.last_sent.append(f"panel/{cam.name}")

    def _update_probe_plot(self) -> None:
        p = self.probe
        if p is None:
            return
        gt = np.zeros_like(p.bins, dtype=np.float64)
        if p.gt_depth is not None:
            gt[int(np.argmin(np.abs(p.bins - p.gt_depth)))] = float(p.probabilities.max())
        self.c.probe_plot.data = (p.bins.astype(np.float64), p.probabilities.astype(np.float64), gt)
        gt_txt = f"{p.gt_depth:.2f} m" if p.gt_depth is not None else "n/a"
        self.c.probe_text.content = (f"`{p.camera}` pixel ({p.u:.0f}, {p.v:.0f}) → cell {p.cell}: expected "
                                     f"**{p.expected_depth:.2f} m**, entropy {p.entropy:.2f} nats, GT {gt_txt}")

    def _update_stats(self, view: ViewState) -> None:
        f = self.frame
        assert f is not None
        key = (f.part, tuple(f.layers.values()), view.score_threshold)
        if self._stats_key is not None and all(a is b for a, b in zip(self._stats_key[:2], key[:2])) \
                and self._stats_key[2] == key[2]:
            return
        self._stats_key = key
        work = f.counters.get("work", {}) if isinstance(f.counters, dict) else {}
        timings = " · ".join(f"{k} {v * 1000:.0f} ms" for k, v in f.timings.items())
        iou = (" · ".join(f"{k} {v:.1f}" for k, v in f.map_iou.items()) if f.map_iou else "no GT")
        warn = "**⚠ random weights: predictions are meaningless**  \n" if f.random_weights else ""
        runs = work.get("decoder_runs", {})
        self.c.stats.content = (
            f"{warn}**{f.scene_name}** sample {f.index_in_scene} · {len(f.pred_boxes.above(view.score_threshold))} "
            f"boxes  \nmap IoU: {iou}  \nthis update: images encoded {work.get('images_encoded', 0)}, decoder runs "
            f"{', '.join(f'{t} {n}' for t, n in runs.items()) or 'none'}  \n{timings}")

    def view_score(self) -> float:
        return float(self.c.score.value)

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        try:
            self.backend.forget(self.name)
        except Exception:  # the studio may already be closing
            log.debug("forget failed", exc_info=True)


class StudioViser:
    """The viser server of the studio (loopback by default)."""

    def __init__(self, backend: StudioBackend, host: str = "127.0.0.1", port: int = 8080) -> None:
        self.backend = backend
        self.server = viser.ViserServer(host=host, port=port, label="BEVerse Studio", verbose=False)
        self.server.initial_camera.position = (-28.0, -22.0, 32.0)
        self.server.initial_camera.look_at = (6.0, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.scene.set_up_direction("+z")
        self.clients: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _connect(self, client: viser.ClientHandle) -> None:
        view = ClientView(client, self.backend)
        with self._lock:
            self.clients[client.client_id] = view

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            view = self.clients.pop(client.client_id, None)
        if view is not None:
            view.close()

    def stop(self) -> None:
        with self._lock:
            views = list(self.clients.values())
            self.clients.clear()
        for v in views:
            v.close()
        self.server.stop()
