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

What a tab shows (GUI): camera presets (:class:`viewers.viser_scene.CameraPreset`; the first view is a chase view
centred on the ego); a **Legend** folder for every visible layer and box colour (:func:`viewers.legend.
legend_panel_html`, following the visible layers); grid ranges and cell sizes in metres beside their sliders and
the horizon in seconds; the stats as tables; and a standalone left panel (folded at start) with a **Depth
debugging** tab (one camera's expected depth, entropy, GT depth and absolute error at network-input size with
colour bars, per-camera AbsRel / RMSE / delta < 1.25 of the frame and of the scene, every camera's probe
distribution) and a **Worst frames** tab (metrics of every keyframe of the scene on request, with progress, cached,
sorted worst first by a chosen column, one button per row jumps to that keyframe). Clicking a camera image on its
frustum (or the ground) probes that pixel. Arrow keys on a focused GUI control do not move the 3D camera
(:data:`KEYBOARD_GUARD_HTML` says why this needs a page-side listener).
"""
from __future__ import annotations

import functools
import logging
import threading
import time
from dataclasses import dataclass, field
from collections import OrderedDict
from typing import Any, Callable, Hashable, TypeVar

import numpy as np
import viser
import viser.uplot

from beverse.config import CAMERA_NAMES, BEVGrid
from beverse.metrics.depth import DepthErrorSums
from viewers.backend import FrameRequest, SceneSummary, StudioBackend
from viewers.camera_panels import camera_panel, depth_strip, gt_image
from viewers.frame import DepthProbe, StudioFrame
from viewers.frame_builder import part_probe
from viewers.geometry3d import pick_camera_pixel, ray_ground_point
from viewers.legend import depth_debug_panels, horizon_label, legend_panel_html
from viewers.viser_export import scene_html
from viewers.viser_scene import (CAMERA_PRESETS, INITIAL_PRESET, CameraPreset, MapMode, Overlay, SceneDrawer,
                                 ViewState, frustum_pixel, legend_keys)
from viewers.worst_frames import (DEFAULT_TABLE_COLUMNS, FrameRow, MatchConfig, RowConfig, available_columns,
                                  depth_metrics_markdown, frame_depth_sums, frame_row, worst_first,
                                  worst_frames_markdown)

log = logging.getLogger("beverse.viser")
T = TypeVar("T")

PLAY_INTERVAL_S = 1.0
PREFETCH_DELAY_S = 0.3
"""How long a tab must stay without a change before its next keyframe is prefetched (a slider dragged right after a
step never waits behind background work; while playing, the prefetch starts at once)."""
GRID_SLIDER_STEP = 0.4
STEP_RANGE = (0.1, 3.2, 0.05)
MAX_LABEL_SLIDER = 30
DEBUG_PANEL_WIDTH = 440
"""Pixels: the depth-debugging images (352 px wide network input) are shown at least at their own size."""
DEPTH_PANELS: tuple[str, ...] = ("expected_depth", "depth_entropy", "gt_depth", "depth_abs_error")
"""The depth-debugging pictures of :func:`viewers.legend.depth_debug_panels`, in display order."""
PROBE_SERIES_COLORS: tuple[str, ...] = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")
WORST_JUMPS = 10
"""Buttons under the worst-frames table (one per worst keyframe)."""

KEYBOARD_GUARD_HTML = (
    '<img alt="" src="data:," style="display:none" onerror="if(!window.__beverseKeys){window.__beverseKeys=1;'
    "document.body.addEventListener('keydown',function(e){var t=e.target;"
    "if(t&&t.closest&&t.closest('[role=slider],[role=tab],[role=combobox],[role=option],button')"
    "&&/^(Arrow|Page|Home|End)/.test(e.key)){e.stopPropagation();}},false);}\">")
"""viser's camera controls (``client/src/CameraControls.tsx``) listen for arrow / WASD keys on ``document`` and skip
only ``INPUT`` / ``TEXTAREA`` / ``SELECT`` / contenteditable targets, so an arrow key on a focused slider thumb
(a ``div role=slider``) also orbits the camera, and viser has no Python switch for it. This HTML element (its
inline ``onerror`` runs once when viser inserts it) adds a ``keydown`` listener on ``<body>`` that stops arrow /
page / home / end keys from a focused GUI control before they reach ``document``: React (listening on its root,
inside ``<body>``) still moves the slider, the 3D camera does not move."""


def horizon_marks(n_future: int) -> tuple[tuple[int, str], ...]:
    """Slider marks of the prediction horizon: ``(0, "now"), (1, "+0.5 s") ...``."""
    return tuple((t, horizon_label(t)) for t in range(n_future + 1))


def timestep_markdown(step: int) -> str:
    return f"future timestep shown: **{horizon_label(step)}**" + (" (present frame)" if step == 0 else "")


def range_marks(bound: tuple[float, float, float]) -> tuple[tuple[float, str], ...]:
    """End and middle marks of a grid-range slider (metres)."""
    lo, hi = float(bound[0]), float(bound[1])
    return tuple((v, f"{v:g}") for v in (lo, (lo + hi) / 2, hi))


def grid_markdown(g: BEVGrid) -> str:
    """A task grid in words: ``x -30.0 … 30.0 m · y ... · cell 0.30 m → 200 × 100 cells``."""
    nx = int(round((g.xbound[1] - g.xbound[0]) / g.xbound[2]))
    ny = int(round((g.ybound[1] - g.ybound[0]) / g.ybound[2]))
    return (f"x **{g.xbound[0]:.1f} … {g.xbound[1]:.1f} m** · y **{g.ybound[0]:.1f} … {g.ybound[1]:.1f} m** · "
            f"cell **{g.xbound[2]:.2f} m** → {nx} × {ny} cells")


def _duplicates(f: StudioFrame) -> str:
    det = f.layers.get("3dod") if f.layers else None
    return "off" if det is None else str(det.duplicates_removed)


def stats_markdown(f: StudioFrame, score_threshold: float) -> str:
    """The frame's statistics as markdown tables (what is shown, map IoU per class, work and stage timings)."""
    work = f.counters.get("work", {}) if isinstance(f.counters, dict) else {}
    runs = work.get("decoder_runs", {})
    shown = len(f.pred_boxes.above(score_threshold))
    gt = "no GT" if f.gt_boxes is None else str(len(f.gt_boxes))
    lines = []
    if f.random_weights:
        lines.append("**⚠ random weights: predictions are meaningless**\n")
    lines += ["| | |", "|---|---|",
              f"| scene | {f.scene_name} |", f"| keyframe | {f.index_in_scene} |",
              f"| predicted boxes shown | {shown} (score ≥ {score_threshold:.2f}) |", f"| GT boxes | {gt} |",
              f"| duplicates merged (display only) | {_duplicates(f)} |",
              f"| images encoded (this update) | {work.get('images_encoded', 0)} |",
              f"| decoder runs (this update) | {', '.join(f'{t} {n}' for t, n in runs.items()) or 'none'} |"]
    if f.map_iou:
        lines += ["", "| map IoU (%) | " + " | ".join(k.replace("_", " ") for k in f.map_iou) + " |",
                  "|---|" + "---:|" * len(f.map_iou),
                  "| | " + " | ".join(f"{v:.1f}" for v in f.map_iou.values()) + " |"]
    if f.timings:
        lines += ["", "| stage | ms |", "|---|---:|"] + [f"| {k} | {v * 1000:.0f} |" for k, v in f.timings.items()]
    return "\n".join(lines)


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
    views: Any = None
    open_debug: Any = None
    timestep_text: Any = None
    max_labels: Any = None
    legend: Any = None
    grid_text: dict[str, Any] = field(default_factory=dict)
    debug_panel: Any = None
    depth_camera: Any = None
    depth_metrics: Any = None
    depth_images: dict[str, Any] = field(default_factory=dict)
    depth_all_plot: Any = None
    depth_all_text: Any = None
    worst_scan: Any = None
    worst_progress: Any = None
    worst_sort: Any = None
    worst_table: Any = None
    worst_jumps_folder: Any = None
    worst_jumps: list[Any] = field(default_factory=list)


def _sum_depth(frames: Any) -> dict[str, DepthErrorSums]:
    """Camera -> summed depth error sums over ``frames`` (each ``{camera: DepthErrorSums}``)."""
    out: dict[str, DepthErrorSums] = {}
    for f in frames:
        for cam, sm in f.items():
            out[cam] = out.get(cam, DepthErrorSums()) + sm
    return out


def _shown_boxes(frame: StudioFrame, threshold: float) -> Callable[[], Any]:
    """The predicted boxes above ``threshold``, computed on first call only (a panel that is memoised never needs
    them)."""
    return functools.cache(lambda: frame.pred_boxes.above(threshold))


class PictureMemo:
    """Pictures by the objects they are drawn from (identity: a camera view, a detection layer) and the display
    settings they depend on, the last ``capacity`` kept (the objects are held, so an id is not reused while kept).
    A tab fills it ahead for a prefetched keyframe (:meth:`ClientView.prepare`), so the step only sends."""

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._data: OrderedDict[tuple, tuple[tuple, Any]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0

    def get(self, objs: tuple, settings: Hashable, make: Callable[[], T]) -> T:
        key = (tuple(id(o) for o in objs), settings)
        with self._lock:
            hit = self._data.get(key)
            if hit is not None and all(a is b for a, b in zip(hit[0], objs)):
                self._data.move_to_end(key)
                self.hits += 1
                return hit[1]
        value = make()
        with self._lock:
            self._data[key] = (objs, value)
            while len(self._data) > self.capacity:
                self._data.popitem(last=False)
        return value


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
        self.pictures = PictureMemo()  # camera panels and depth-debugging pictures (filled ahead: prepare)
        self._to_prepare: StudioFrame | None = None
        self._prefetch_due: float | None = None  # monotonic time the next-keyframe hint is due (PREFETCH_DELAY_S)
        self._prefetch_hint: tuple | None = None  # (token, request) the last hint was given for
        self._stats_key: tuple | None = None
        self._published: tuple | None = None
        self.sent_at = 0.0  # perf_counter when the last update was flushed to the browser
        self.changed_at = 0.0  # perf_counter of the first GUI change the last update handled
        self._pending_since: float | None = None
        self.last_sent: list[str] = []  # node groups whose content the last update sent
        self.c = ClientControls()
        self._image_size = (0, 0)
        self._cam_uv: dict[str, tuple[float, float]] = {}  # camera -> its probe pixel (the depth-debugging plot)
        self._legend_key: tuple | None = None
        self._depth_key: tuple | None = None
        self._depth_all_key: tuple | None = None
        self._seen_depth: dict[str, dict[str, dict[str, DepthErrorSums]]] = {}  # scene -> token -> camera -> sums
        self._rows_cache: dict[tuple, list[FrameRow]] = {}  # (scene, request, threshold) -> rows of every keyframe
        self.worst_rows: list[FrameRow] | None = None
        self.scans = 0  # scene scans computed (a cached one does not count)
        self._scan_lock = threading.Lock()
        self._build_gui()
        self._thread = threading.Thread(target=self._loop, name=f"viser-client-{client.client_id}", daemon=True)
        self._thread.start()
        self._wake.set()

    # -- GUI --------------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        """The main panel (view presets; Sample, Legend, Display, Model open; its grid samplers, Depth probe,
        Cameras, Stats folded) and a standalone left panel with the "Depth debugging" and "Worst frames" tabs
        (folded until opened)."""
        gui, c = self.client.gui, self.c
        c.status = gui.add_markdown(f"**BEVerse Studio** · {self.backend.status_line()}")
        gui.add_html(KEYBOARD_GUARD_HTML)
        c.views = gui.add_button_group("view", [p.value for p in CameraPreset])
        c.open_debug = gui.add_button("depth debugging · worst frames", hint="opens the panel on the left")
        with gui.add_folder("Sample"):
            names = [s.name for s in self.scenes] or ["(no scenes)"]
            c.scene = gui.add_dropdown("scene", names, initial_value=names[0])
            n = len(self.scenes[0].sample_tokens) if self.scenes else 1
            c.sample = gui.add_slider("sample", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            c.play = gui.add_checkbox("play", False)
        with gui.add_folder("Legend"):
            c.legend = gui.add_html(legend_panel_html(legend_keys(None, self.view)))
        with gui.add_folder("Display"):
            n_future = 4
            c.timestep = gui.add_slider("future timestep", min=0, max=max(n_future, 1), step=1, initial_value=0,
                                        marks=horizon_marks(n_future))
            c.timestep_text = gui.add_markdown(timestep_markdown(0))
            c.score = gui.add_slider("score threshold", min=0.0, max=1.0, step=0.01,
                                     initial_value=self.view.score_threshold)
            for o in Overlay:
                c.overlays[o] = gui.add_checkbox(o.value, o in self.view.overlays)
            c.map_mode = gui.add_dropdown("map shows", [m.value for m in MapMode], initial_value=MapMode.PRED.value)
            for key, label, val in (("pred", "predicted boxes", True), ("gt", "GT boxes", True),
                                    ("points", "lifted points", True), ("cameras", "camera frustums", True),
                                    ("trajectories", "trajectories", True), ("labels", "box labels", True)):
                c.toggles[key] = gui.add_checkbox(label, val)
            c.max_labels = gui.add_slider("max labels", min=1, max=MAX_LABEL_SLIDER, step=1,
                                          initial_value=self.view.max_labels,
                                          hint="top-N predictions by score within 40 m, 4 m apart")
        with gui.add_folder("Model"):  # open: its grid-sampler folders are folded
            c.temporal = gui.add_checkbox("temporal fusion", True)
            c.align = gui.add_checkbox("ego-motion alignment", True)
            ex = self._extent
            for task, g in self._grids.items():
                with gui.add_folder(f"grid sampler: {task}", expand_by_default=False):
                    c.grid_text[task] = gui.add_markdown(grid_markdown(g))
                    c.grids[task] = TaskGridControls(
                        x=gui.add_multi_slider(f"{task} x range (m)", min=ex.xbound[0], max=ex.xbound[1],
                                               step=GRID_SLIDER_STEP, initial_value=(g.xbound[0], g.xbound[1]),
                                               min_range=GRID_SLIDER_STEP, marks=range_marks(ex.xbound)),
                        y=gui.add_multi_slider(f"{task} y range (m)", min=ex.ybound[0], max=ex.ybound[1],
                                               step=GRID_SLIDER_STEP, initial_value=(g.ybound[0], g.ybound[1]),
                                               min_range=GRID_SLIDER_STEP, marks=range_marks(ex.ybound)),
                        step=gui.add_slider(f"{task} cell size (m)", min=STEP_RANGE[0], max=STEP_RANGE[1],
                                            step=STEP_RANGE[2], initial_value=round(g.xbound[2], 2)))
            c.reset_grids = gui.add_button("reset grids")
        with gui.add_folder("Depth probe", expand_by_default=False):
            c.probe_camera = gui.add_dropdown("probe camera", list(CAMERA_NAMES), initial_value="CAM_FRONT")
            c.probe_u = gui.add_slider("probe u (px)", min=0, max=351, step=1, initial_value=176)
            c.probe_v = gui.add_slider("probe v (px)", min=0, max=127, step=1, initial_value=64)
            c.probe_plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64), np.zeros(2), np.zeros(2)),
                (viser.uplot.Series(label="depth (m)"),
                 viser.uplot.Series(label="p(depth)", stroke="#1f77b4", fill="rgba(31,119,180,0.3)", width=2),
                 viser.uplot.Series(label="GT depth", stroke="#d62728", width=2)),
                title="depth distribution", scales={"x": {"time": False}}, aspect=1.6)
            c.probe_text = gui.add_markdown("click a camera image on its frustum (or the ground) to probe a pixel")
        with gui.add_folder("Cameras (image | expected depth | entropy)", expand_by_default=False):
            blank = np.zeros((8, 24, 3), np.uint8)
            for cam in CAMERA_NAMES:
                c.camera_images[cam] = gui.add_image(blank, label=cam, format="jpeg")
        with gui.add_folder("Stats", expand_by_default=False):
            c.stats = gui.add_markdown("")
        c.share = gui.add_button("Share: download offline HTML")
        self._build_debug_panel()
        self._bind()

    def _build_debug_panel(self) -> None:
        """A standalone panel docked left, wide enough for network-input-size images (:data:`DEBUG_PANEL_WIDTH`),
        with the depth-debugging view of one camera and the worst-frames list; folded at start."""
        gui, c = self.client.gui, self.c
        c.debug_panel = gui.add_panel()
        blank = np.full((8, 24, 3), 255, np.uint8)
        with c.debug_panel.add_tab("Depth debugging"):
            c.depth_camera = gui.add_dropdown("depth camera", list(CAMERA_NAMES), initial_value="CAM_FRONT")
            c.depth_metrics = gui.add_markdown("")
            for key in DEPTH_PANELS:
                c.depth_images[key] = gui.add_image(blank, label=None, format="png")
            c.depth_all_plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64),) + tuple(np.zeros(2) for _ in CAMERA_NAMES),
                (viser.uplot.Series(label="depth (m)"),) + tuple(
                    viser.uplot.Series(label=cam.replace("CAM_", "").lower(), stroke=PROBE_SERIES_COLORS[i], width=2)
                    for i, cam in enumerate(CAMERA_NAMES)),
                title="p(depth) at each camera's probe pixel", scales={"x": {"time": False}}, aspect=1.8)
            c.depth_all_text = gui.add_markdown("")
        with c.debug_panel.add_tab("Worst frames"):
            c.worst_scan = gui.add_button("compute metrics of every keyframe of the scene")
            c.worst_progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            c.worst_sort = gui.add_dropdown("sort by (worst first)", list(DEFAULT_TABLE_COLUMNS),
                                            initial_value=DEFAULT_TABLE_COLUMNS[0])
            c.worst_table = gui.add_markdown("not computed yet: press the button (runs the model on every keyframe)")
            c.worst_jumps_folder = gui.add_folder("jump to", expand_by_default=True)
        c.debug_panel.dock_left()
        c.debug_panel.set_width(DEBUG_PANEL_WIDTH)
        c.debug_panel.minimize()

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
        c.max_labels.on_update(lambda _: self._mark())
        c.views.on_click(lambda e: self.apply_preset(CameraPreset(e.target.value)))
        c.open_debug.on_click(lambda _: c.debug_panel.expand())
        c.depth_camera.on_update(lambda _: self._mark())
        c.worst_scan.on_click(lambda _: threading.Thread(target=self._scan_in_background, daemon=True,
                                                         name=f"worst-frames-{self.client.client_id}").start())
        c.worst_sort.on_update(lambda _: self._show_worst())
        self.client.scene.on_click()(self._on_click)  # scene clicks without modifiers (SceneClickEvent)
        self.apply_preset(INITIAL_PRESET)

    def apply_preset(self, preset: CameraPreset) -> None:
        """Move this tab's 3D camera to a preset pose (:data:`viewers.viser_scene.CAMERA_PRESETS`)."""
        pose = CAMERA_PRESETS[preset]
        cam = self.client.camera
        with self.client.atomic():
            cam.up_direction = pose.up
            cam.position = pose.position
            cam.look_at = pose.look_at
            cam.fov = pose.fov

    def _on_click(self, event: Any) -> None:
        """Depth probe by clicking the scene: the clicked pixel of a camera image on its frustum, else the clicked
        ground point seen by the most central camera. The depth-debugging view follows the probed camera."""
        frame = self.frame
        if frame is None or event.ray_origin is None or event.ray_direction is None:
            return
        origin, direction = np.asarray(event.ray_origin), np.asarray(event.ray_direction)
        hit = frustum_pixel(origin, direction, frame.cameras) if self.c.toggles["cameras"].value else None
        if hit is not None:  # a pixel of a camera image drawn on its frustum
            name, u, v, _ = hit
        else:  # the ground point, seen by the most central camera
            point = ray_ground_point(origin, direction)
            if point is None:
                return
            picked = pick_camera_pixel(point, [(cam.name, cam.cam_to_ego, cam.intrinsic, cam.image.shape[:2])
                                               for cam in frame.cameras])
            if picked is None:
                self._notify("depth probe", "no camera sees that point")
                return
            name, u, v = picked
        h, w = frame.cameras[0].image.shape[:2]
        u, v = float(np.clip(u, 0, w - 1)), float(np.clip(v, 0, h - 1))
        with self.client.atomic():
            self.c.probe_camera.value = name
            self.c.probe_u.value = int(round(u))
            self.c.probe_v.value = int(round(v))
            self.c.depth_camera.value = name
        self._mark(probe=True)

    def _mark(self, predict: bool = False, probe: bool = False) -> None:
        with self._lock:
            if self._pending_since is None:
                self._pending_since = time.perf_counter()
            self._need_predict |= predict
            self._need_probe |= probe
            self._need_redraw = True
            self._idle.clear()
            self._prefetch_due = None  # a change: the next-keyframe hint waits for the next quiet moment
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
                self._update_grid_text()
                return
            with self._lock:
                self._grids.update(changed)
            self._update_grid_text()
        self._mark(predict=True)

    def _update_grid_text(self) -> None:
        """The accepted grid of each task in metres, beside its sliders."""
        with self._lock:
            grids = dict(self._grids)
        for task, handle in self.c.grid_text.items():
            text = grid_markdown(grids[task])
            if handle.content != text:
                handle.content = text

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
            self._update_grid_text()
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
                         show_trajectories=c.toggles["trajectories"].value, show_labels=c.toggles["labels"].value,
                         max_labels=int(c.max_labels.value))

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
            due = self._prefetch_due
            woken = self._wake.wait(None if due is None else max(due - time.monotonic(), 0.0))
            if self._stop:
                return
            if not woken:  # PREFETCH_DELAY_S without a change: hint the backend at the next keyframe
                self._prefetch_due = None
                self._prefetch_next()
                continue
            self._wake.clear()
            with self._lock:
                predict, probe, redraw = self._need_predict, self._need_probe, self._need_redraw
                self._need_predict = self._need_probe = self._need_redraw = False
                since, self._pending_since = self._pending_since, None
            if since is not None:
                self.changed_at = since
            if predict or probe or redraw or self.frame is None:
                try:
                    self._refresh(predict or self.frame is None, probe, redraw)
                    self.refreshes += 1
                except ValueError as exc:
                    self._notify("request refused", str(exc), "red")
                except Exception as exc:  # keep the tab alive whatever happens
                    log.exception("viser refresh failed")
                    self._notify("error", f"{type(exc).__name__}: {exc}", "red")
                if self._pending():
                    self._wake.set()
                    continue
                if self.c.play.value and not self._stop:
                    self._prefetch_next()  # computed in the background while play waits
                    time.sleep(PLAY_INTERVAL_S)
                    if self.c.play.value and not self._stop:
                        scene = self._scene()
                        self.c.sample.value = (int(self.c.sample.value) + 1) % len(scene.sample_tokens)
                        continue
            with self._lock:
                ahead, self._to_prepare = self._to_prepare, None
            if ahead is not None:  # the prefetched keyframe is ready: draw its pictures ahead
                try:
                    self._prepare_now(ahead)
                except Exception:  # drawing ahead is an optimisation: never disturbs the tab
                    log.exception("preparing a prefetched keyframe failed")
            if self._pending() or self._to_prepare is not None:
                self._wake.set()
                continue
            if self.frame is not None and self._prefetch_due is None and not self._prefetched_for_view():
                self._prefetch_due = time.monotonic() + PREFETCH_DELAY_S
            self._idle.set()

    def _prefetched_for_view(self) -> bool:
        """Whether the hint for the current keyframe and request was given already."""
        return self._prefetch_hint == (self.current_token(), self.current_request())

    def wait_prefetch_hint(self, timeout: float = 60.0) -> bool:
        """Block until this tab has hinted the backend at its next keyframe (benchmarks, tests)."""
        t0 = time.monotonic()
        while not self._prefetched_for_view():
            if time.monotonic() - t0 > timeout:
                return False
            time.sleep(0.01)
        return True

    def _pending(self) -> bool:
        with self._lock:
            return self._need_predict or self._need_probe or self._need_redraw

    def _prefetch_next(self) -> None:
        """Nothing pending: hint the backend at the keyframe this tab probably shows next (the next one of its
        scene, as "sample +1" and play step), with this tab's grids and switches."""
        if self._stop or self.frame is None:
            return
        tokens = self._scene().sample_tokens
        self._prefetch_hint = (self.current_token(), self.current_request())
        if len(tokens) > 1:
            try:
                self.backend.prefetch(tokens[(int(self.c.sample.value) + 1) % len(tokens)], self._prefetch_hint[1],
                                      self.prepare)
            except Exception:  # a hint: never disturbs the tab
                log.exception("prefetch hint failed")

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
                if self.probe is not None:
                    self._cam_uv[self.probe.camera] = (self.probe.u, self.probe.v)
            self._update_stats(view)
            self._update_legend(frame, view)
            self._update_depth_view(frame)
        self.client.flush()
        self.sent_at = time.perf_counter()

    def _sync_ranges(self, frame: StudioFrame) -> None:
        if int(self.c.timestep.max) != max(frame.n_future, 1):
            self.c.timestep.max = max(frame.n_future, 1)
        h, w = frame.cameras[0].image.shape[:2]
        if (h, w) != self._image_size:
            self._image_size = (h, w)
            self.c.probe_u.max, self.c.probe_v.max = w - 1, h - 1

    def _panel_uv(self, part: Any, cam_name: str) -> tuple[float, float] | None:
        """The probe ring of ``cam_name``'s panel: the probed pixel (as the probe of ``part`` reads it) when this
        tab probes that camera."""
        if self.probe is None or self.probe.camera != cam_name:
            return None
        if part is None or (self.frame is not None and part is self.frame.part):
            return (self.probe.u, self.probe.v)
        p = part_probe(part, cam_name, float(self.c.probe_u.value), float(self.c.probe_v.value))
        return (p.u, p.v)

    def _panel(self, cam: Any, det: Any, pred: Callable[[], Any], gt: Any, view: ViewState,
               uv: tuple[float, float] | None) -> np.ndarray:
        """The camera's GUI panel (image with GT and predicted boxes and the probe ring, depth strip), memoised."""
        def base() -> np.ndarray:
            return gt_image(cam, gt)
        strip = self.pictures.get((cam,), "strip", lambda: depth_strip(cam))
        return self.pictures.get((cam, det), ("panel", view.score_threshold, view.show_gt, uv), lambda: camera_panel(
            cam, pred(), gt, uv, strip=strip, base=self.pictures.get((cam,), ("gt", view.show_gt), base)))

    def _update_panels(self, view: ViewState) -> None:
        """Re-send a camera's GUI panel only when its image, boxes, threshold, GT toggle or probe ring changed."""
        assert self.frame is not None
        f = self.frame
        det = f.layers.get("3dod")
        pred = _shown_boxes(f, view.score_threshold)
        for cam in f.cameras:
            uv = self._panel_uv(f.part, cam.name)
            key = (f.part, det, view.score_threshold, view.show_gt, uv)
            old = self._panel_keys.get(cam.name)
            if old is not None and old[0] is key[0] and old[1] is key[1] and old[2:] == key[2:]:
                continue
            gt = f.gt_boxes if view.show_gt else None
            self.c.camera_images[cam.name].image = self._panel(cam, det, pred, gt, view, uv)
            self._panel_keys[cam.name] = key
            self.last_sent.append(f"panel/{cam.name}")

    def prepare(self, frame: StudioFrame) -> None:
        """Draw ahead what a step to ``frame`` (a prefetched keyframe) will send with the current settings: the
        camera panels and the depth-debugging pictures of the chosen camera (on this tab's thread, when idle)."""
        with self._lock:
            self._to_prepare = frame
            self._idle.clear()  # wait_idle includes drawing ahead
        self._wake.set()

    def _prepare_now(self, frame: StudioFrame) -> None:
        view = self._view_state()
        det = frame.layers.get("3dod")
        gt = frame.gt_boxes if view.show_gt else None
        pred = _shown_boxes(frame, view.score_threshold)
        for cam in frame.cameras:
            if self._pending() or self._stop:
                return  # the user is doing something: that comes first
            self._panel(cam, det, pred, gt, view, self._panel_uv(frame.part, cam.name))
        cam = self._depth_camera(frame)
        self.pictures.get((cam,), "depth", lambda: depth_debug_panels(cam))

    def _depth_camera(self, frame: StudioFrame) -> Any:
        """The camera the depth-debugging tab shows (its camera selector; the first camera if it is not in frame)."""
        name = str(self.c.depth_camera.value)
        return next((cm for cm in frame.cameras if cm.name == name), frame.cameras[0])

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
        self.c.stats.content = stats_markdown(f, view.score_threshold)

    def _update_legend(self, frame: StudioFrame, view: ViewState) -> None:
        """The legend panel follows what is visible; the timestep reads in seconds."""
        keys = tuple(legend_keys(frame, view))
        if keys != self._legend_key:
            self.c.legend.content = legend_panel_html(keys)
            self._legend_key = keys
            self.last_sent.append("legend")
        text = timestep_markdown(view.timestep)
        if self.c.timestep_text.content != text:
            self.c.timestep_text.content = text

    def _update_depth_view(self, frame: StudioFrame) -> None:
        """The depth-debugging tab: the chosen camera's four full-size pictures with colour bars, per-camera depth
        metrics of the frame and the scene, the depth distribution at every camera's probe pixel."""
        sums = frame_depth_sums(frame)
        seen = self._seen_depth.setdefault(frame.scene_name, {})
        seen[frame.sample_token] = sums
        cam = self._depth_camera(frame)
        if self._depth_key is None or self._depth_key[0] is not cam:
            panels = self.pictures.get((cam,), "depth", lambda: depth_debug_panels(cam))
            for key, handle in self.c.depth_images.items():
                img = panels.get(key)
                handle.visible = img is not None
                if img is not None:
                    handle.image = img
            self.last_sent.append("depth_panels")
        rows = self._rows_cache.get(self._rows_key(frame.scene_name))
        scene_sums = _sum_depth([r.depth for r in rows]) if rows else _sum_depth(seen.values())
        n_scene = len(self._scene().sample_tokens)
        where = (f"all {len(rows)} keyframes" if rows else f"{len(seen)} of {n_scene} keyframes seen so far")
        metrics_key = (cam, tuple(sorted(seen)), rows is not None)
        if self._depth_key is None or self._depth_key[0] is not cam or self._depth_key[1:] != metrics_key[1:]:
            self.c.depth_metrics.content = (
                f"**{cam.name}** · keyframe {frame.index_in_scene} · scene: {where}  \n"
                + (depth_metrics_markdown(sums, scene_sums) if sums else "no GT depth in this dataset"))
        self._depth_key = metrics_key
        part = frame.part
        if part is None:
            return
        all_key = (part, tuple(sorted(self._cam_uv.items())))
        old = self._depth_all_key
        if old is not None and old[0] is part and old[1:] == all_key[1:]:
            return
        h, w = frame.cameras[0].image.shape[:2]
        series, notes = [], []
        for name in CAMERA_NAMES:
            u, v = self._cam_uv.get(name, ((w - 1) / 2.0, (h - 1) / 2.0))
            p = part_probe(part, name, u, v)
            series.append(p.probabilities.astype(np.float64))
            gt = f", GT {p.gt_depth:.1f} m" if p.gt_depth is not None else ""
            notes.append(f"| {name} | ({p.u:.0f}, {p.v:.0f}) | {p.expected_depth:.1f} | {p.entropy:.2f}{gt} |")
        self.c.depth_all_plot.data = (np.asarray(part.bins, np.float64), *series)
        self.c.depth_all_text.content = "\n".join(
            ["| camera | pixel (u, v) | expected (m) | entropy (nats) |", "|---|---|---:|---:|"] + notes)
        self._depth_all_key = all_key
        self.last_sent.append("depth_probes")

    # -- worst frames -----------------------------------------------------------------------------------------
    def _rows_key(self, scene_name: str) -> tuple:
        return (scene_name, self.current_request(), round(float(self.c.score.value), 2))

    def scan_scene(self) -> list[FrameRow]:
        """Metrics of every keyframe of the current scene (model on the worker, one frame at a time, progress
        shown), cached per (scene, model switches, score threshold): a second request is instant."""
        with self._scan_lock:
            scene = self._scene()
            key = self._rows_key(scene.name)
            rows = self._rows_cache.get(key)
            c = self.c
            if rows is None:
                request = key[1]
                config = RowConfig(MatchConfig(score_threshold=key[2]))
                c.worst_progress.visible = True
                c.worst_scan.disabled = True
                rows = []
                try:
                    for i, token in enumerate(scene.sample_tokens):
                        c.worst_progress.value = 100.0 * i / len(scene.sample_tokens)
                        c.worst_table.content = f"computing keyframe {i + 1} of {len(scene.sample_tokens)} ..."
                        self.client.flush()  # this thread is not viser's: send the progress now
                        rows.append(frame_row(self.backend.frame(token, request), i, config))
                finally:
                    c.worst_scan.disabled = False
                c.worst_progress.value = 100.0
                c.worst_progress.visible = False
                self._rows_cache[key] = rows
                self.scans += 1
            self.worst_rows = rows
            cols = [col for col in available_columns(rows) if col not in ("sample", "time_s")]
            if cols and list(c.worst_sort.options) != cols:
                first = next((col for col in DEFAULT_TABLE_COLUMNS if col in cols), cols[0])
                with self.client.atomic():
                    c.worst_sort.options = cols
                    c.worst_sort.value = first
        self._show_worst()
        self._mark()  # the scene depth metrics now cover every keyframe
        return rows

    def _scan_in_background(self) -> None:
        try:
            self.scan_scene()
        except Exception as exc:  # keep the tab alive; say what failed
            log.exception("worst-frames scan failed")
            self._notify("worst frames", f"{type(exc).__name__}: {exc}", "red")
            self.client.flush()

    def _show_worst(self) -> None:
        """The table of the worst keyframes by the chosen column and one jump button per row."""
        rows = self.worst_rows
        if not rows:
            return
        column = str(self.c.worst_sort.value)
        if column not in available_columns(rows):
            return
        c = self.c
        with self.client.atomic():
            c.worst_table.content = worst_frames_markdown(rows, column, WORST_JUMPS)
            for b in c.worst_jumps:
                b.remove()
            c.worst_jumps = []
            with c.worst_jumps_folder:
                for r in worst_first(rows, column)[:WORST_JUMPS]:
                    v = r.columns().get(column, float("nan"))
                    b = self.client.gui.add_button(f"keyframe {r.index_in_scene} · {column} {v:.3g}")
                    b.on_click(lambda _, i=r.index_in_scene: self.jump_to(i))
                    c.worst_jumps.append(b)
        self.client.flush()

    def jump_to(self, index_in_scene: int) -> None:
        """Show keyframe ``index_in_scene`` of the current scene."""
        self.c.sample.value = int(index_in_scene)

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
        pose = CAMERA_PRESETS[INITIAL_PRESET]  # a high chase view centred on the ego
        self.server.initial_camera.position = pose.position
        self.server.initial_camera.look_at = pose.look_at
        self.server.initial_camera.up = pose.up
        self.server.initial_camera.fov = pose.fov
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="medium", show_logo=False)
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
