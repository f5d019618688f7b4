"""Legends say what the viewers draw: every legend colour is the colour the drawing function produces for that class
or value, GT and predictions differ for every class, the rendered pictures show those colours, and the rerun
annotation contexts survive a round trip through an ``.rrd`` file."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from beverse.config import CLASS_NAMES, MAP_CLASSES, BEVGrid
from viewers import bev_layers
from viewers.camera_panels import MAX_DEPTH, MAX_ENTROPY, camera_panel, draw_boxes
from viewers.colors import CLASS_COLORS, DIFF_COLORS, MAP_COLORS, class_color
from viewers.frame import BevLayer, Boxes, CameraView
from viewers import legend as L


def _lab(c) -> np.ndarray:
    lab = cv2.cvtColor(np.asarray(c, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(float)
    return lab * [100 / 255, 1, 1] - [0, 128, 128]


def _camera(image_hw=(128, 352)) -> CameraView:
    h, w = image_hw
    k = np.array([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]], np.float32)
    c2e = np.eye(4, dtype=np.float32)
    c2e[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)  # camera z forward = ego x
    return CameraView("CAM_FRONT", np.zeros((h, w, 3), np.uint8), k, c2e, np.zeros((8, 22), np.float32),
                      np.zeros((8, 22), np.float32))


def _dominant(img: np.ndarray) -> tuple[int, int, int]:
    """The full-strength line colour on a black image (anti-aliased edge pixels are darker blends)."""
    px = img.reshape(-1, 3).astype(int)
    return tuple(int(v) for v in px[np.argmax(px.sum(1))])


def test_pred_box_swatches_are_the_colours_the_camera_panel_draws():
    legend = L.legend_for("pred_boxes")
    assert [s.label for s in legend.swatches] == list(CLASS_NAMES)
    cam = _camera()
    for sw in legend.swatches:
        assert sw.color == CLASS_COLORS[sw.label] == class_color(sw.class_id)
        box = Boxes(np.array([[10.0, 0.0, 0.0]], np.float32), np.array([[4.0, 2.0, 1.5]], np.float32),
                    np.zeros(1, np.float32), np.zeros((1, 2), np.float32), np.array([sw.class_id]),
                    np.ones(1, np.float32))
        drawn = draw_boxes(cam.image, box, cam.cam_to_ego, cam.intrinsic)
        assert drawn.any(), "box not visible in the test camera"
        # anti-aliased 1 px lines between integer end points: the strongest pixel is the colour within a few levels
        assert np.abs(np.subtract(_dominant(drawn), sw.color)).max() <= 6, sw.label


def test_gt_colours_differ_from_predictions_for_every_class():
    pred = L.legend_for("pred_boxes").swatches
    gt = L.legend_for("gt_boxes").swatches
    assert len(pred) == len(gt) == len(CLASS_NAMES)
    p = _lab([s.color for s in pred])
    g = _lab([s.color for s in gt])
    same_class = np.linalg.norm(p - g, axis=1)
    assert same_class.min() >= L.MIN_GT_PRED_DELTA_E, dict(zip(CLASS_NAMES, same_class.round(1)))
    # the GT of one class is not the prediction colour of another either
    cross = np.linalg.norm(g[:, None] - p[None], axis=2)
    assert cross.min() >= 15.0
    assert all(s.style == "solid" for s in pred) and all(s.style == "dashed" for s in gt)
    # same hue family: GT is the prediction blended towards white
    for s_p, s_g in zip(pred, gt):
        assert all(cg >= cp for cp, cg in zip(s_p.color, s_g.color))
    np.testing.assert_array_equal(L.gt_class_colors(np.arange(10)), np.array([s.color for s in gt], np.uint8))
    assert L.gt_class_color(0) == gt[0].color


def test_map_and_diff_swatches_match_the_bev_layer_functions():
    sw = L.legend_for(BevLayer.MAP_PRED).swatches
    assert [s.class_id for s in sw] == [0, 1, 2, 3, 255]
    for s in sw[:4]:
        assert s.color == MAP_COLORS[s.class_id]
    for s in sw:
        assert tuple(bev_layers.map_rgb(np.array([[s.class_id]]))[0, 0]) == s.color
    diff = {s.class_id: s for s in L.legend_for(BevLayer.MAP_DIFF).swatches}
    for key, _, cid, p, g in L.MAP_DIFF_CASES:
        drawn = tuple(int(v) for v in bev_layers.map_diff_rgb(np.array([[p]]), np.array([[g]]))[0, 0])
        assert diff[cid].color == drawn
        if key in DIFF_COLORS:
            assert drawn == DIFF_COLORS[key]
    # every DIFF_COLORS outcome is in the legend
    assert set(DIFF_COLORS) <= {c[0] for c in L.MAP_DIFF_CASES}


def test_segmentation_class_ids_reproduce_the_rgb_layers():
    rng = np.random.default_rng(0)
    values = np.array([0, 1, 2, 3, 255])
    pred = rng.choice(values[:4], size=(40, 30))
    gt = rng.choice(values, size=(40, 30))
    lut = L.swatch_lut(L.map_diff_swatches())
    np.testing.assert_array_equal(lut[L.map_diff_class_ids(pred, gt)], bev_layers.map_diff_rgb(pred, gt))
    np.testing.assert_array_equal(L.swatch_lut(L.map_swatches())[L.map_class_ids(gt)], bev_layers.map_rgb(gt))
    with pytest.raises(ValueError, match="shape"):
        L.map_diff_class_ids(pred, gt[:3])


@pytest.mark.parametrize("key, draw", [
    (BevLayer.DET_HEATMAP.value, bev_layers.heatmap_rgb),
    (BevLayer.MOTION_CENTERNESS.value, bev_layers.centerness_rgb),
])
def test_probability_bars_match_the_layer_colours_at_their_ticks(key, draw):
    bar = L.legend_for(key).bar
    ticks = np.asarray(bar.ticks, np.float32)
    assert (bar.vmin, bar.vmax, bar.unit) == (0.0, 1.0, "probability")
    np.testing.assert_array_equal(bar.tick_colors(), draw(ticks[None])[0])


def test_depth_and_entropy_bars_match_the_camera_panel():
    exp_bar, ent_bar = L.legend_for("expected_depth").bar, L.legend_for("depth_entropy").bar
    assert (exp_bar.vmax, exp_bar.unit) == (MAX_DEPTH, "m")
    assert (ent_bar.vmax, ent_bar.unit) == (MAX_ENTROPY, "nats")
    cam = _camera((8, 22))
    n, m = len(exp_bar.ticks), len(ent_bar.ticks)
    cam.expected_depth = np.zeros((8, 22), np.float32)
    cam.entropy = np.zeros((8, 22), np.float32)
    cam.expected_depth[0, :n] = exp_bar.ticks
    cam.entropy[0, :m] = ent_bar.ticks
    panel = camera_panel(cam, Boxes.empty(), None)  # image | sep | expected depth | sep | entropy, same size
    w = 22
    exp_img = panel[:, w + 4: 2 * w + 4]
    ent_img = panel[:, 2 * w + 8: 3 * w + 8]
    np.testing.assert_array_equal(exp_img[0, :n], exp_bar.tick_colors())
    np.testing.assert_array_equal(ent_img[0, :m], ent_bar.tick_colors())
    # GT depth uses the same scale as the expected depth (comparable side by side); no GT is black
    gt = np.array([[0.0] + list(exp_bar.ticks[1:])], np.float32)
    gt_rgb = L.gt_depth_rgb(gt)
    np.testing.assert_array_equal(gt_rgb[0, 1:], exp_bar.tick_colors()[1:])
    assert tuple(gt_rgb[0, 0]) == L.NO_DEPTH_COLOR
    err_bar = L.legend_for("depth_abs_error").bar
    err = np.array([[np.nan] + list(err_bar.ticks)], np.float32)
    np.testing.assert_array_equal(L.depth_error_rgb(err)[0, 1:], err_bar.tick_colors())
    assert tuple(L.depth_error_rgb(err)[0, 0]) == L.NO_DEPTH_COLOR


def test_feature_norm_bar_is_relative_to_the_percentile():
    bar = L.legend_for(BevLayer.BEV_FEATURE_NORM).bar
    assert bar.relative
    ticks = np.asarray(bar.ticks, np.float32)
    values = np.concatenate([ticks * 5.0, np.full(2000, 5.0, np.float32)])  # 99.5th percentile = 5
    feats = values.reshape(1, 1, 1, -1)  # [S, C, H, W]: norm = value
    drawn = bev_layers.feature_norm_rgb(feats)[0, 0, : len(ticks)]
    np.testing.assert_array_equal(drawn, bar.tick_colors())


def test_flow_wheel_matches_the_displayed_flow_layer():
    wheel = L.legend_for(BevLayer.MOTION_FLOW).wheel
    grid = BEVGrid((-5.0, 5.0, 1.0), (-5.0, 5.0, 1.0))
    h, w = grid.shape
    size = 65
    img = wheel.image(size)
    c = size // 2
    for name, ((d_row, d_col), (pr, pc)) in {
        "forward (+x)": ((0.0, 1.0), (0, c)),        # tensor col +1 -> picture up
        "left (+y)": ((1.0, 0.0), (c, 0)),           # tensor row +1 -> picture left
        "back-right": ((-1.0, -1.0), (c + 22, c + 22)),
    }.items():
        flow = np.zeros((1, 2, h, w), np.float32)
        flow[0, 0, 4, 6], flow[0, 1, 4, 6] = d_row, d_col
        picture = bev_layers.forward_up(bev_layers.flows_rgb(flow)[0])
        rows, cols = np.nonzero((picture != 255).any(-1))
        shown = picture[rows[0], cols[0]].astype(int)
        # the wheel at that picture direction, near its rim (full saturation)
        assert np.abs(img[pr, pc].astype(int) - shown).max() <= 12, name
    assert wheel.color_of(0.0, 0.0) == (255, 255, 255)
    assert wheel.color_of(1.0, 0.0) == tuple(int(v) for v in bev_layers.flows_rgb(
        np.array([[[[0.0]], [[1.0]]]], np.float32))[0, 0, 0])


def test_instance_and_segmentation_swatches():
    inst = L.legend_for(BevLayer.MOTION_INSTANCES).swatches
    ids = np.array([s.class_id for s in inst])
    np.testing.assert_array_equal(bev_layers.instances_rgb(ids[None])[0], np.array([s.color for s in inst]))
    seg = L.legend_for(BevLayer.MOTION_SEGMENTATION).swatches[0]
    assert seg.color == bev_layers.MOTION_FOREGROUND_COLOR


def test_every_layer_has_a_legend_and_unknown_keys_are_named():
    legends = L.all_legends()
    for layer in BevLayer:
        assert layer.value in legends
    for key in L.OTHER_KEYS:
        if key != "boxes":
            assert key in legends
    with pytest.raises(KeyError, match="legends: pred_boxes"):
        L.legend_for("nope")
    assert [lg.key for lg in L.legends_for_layers([BevLayer.MAP_DIFF, BevLayer.DET_HEATMAP])] == [
        "det_heatmap", "map_diff"]


def test_rendered_legend_shows_the_swatch_and_bar_colours():
    lg = L.legend_for(BevLayer.MAP_DIFF)
    img = L.render_legend(lg, 240)
    assert img.dtype == np.uint8 and img.shape[1] == 240
    found = {tuple(int(v) for v in p) for p in img.reshape(-1, 3)}
    for s in lg.swatches:
        assert s.color in found, s.label
    bar_lg = L.legend_for("expected_depth")
    pic = L.render_legend(bar_lg, 240)
    x0, x1 = L.bar_geometry(240)
    ramp = bar_lg.bar.ramp(x1 - x0)
    rows = [y for y in range(pic.shape[0]) if np.array_equal(pic[y, x0:x1], ramp)]
    assert rows, "the colour bar ramp is not in the picture"
    wheel_pic = L.render_legend(L.legend_for(BevLayer.MOTION_FLOW), 240)
    assert len({tuple(p) for p in wheel_pic.reshape(-1, 3)}) > 200  # a colour wheel, not flat


def test_legend_sheet_places_every_legend_and_html_names_the_colours():
    legends = list(L.all_legends().values())
    sheet, layout = L.legend_sheet(legends, 980)
    assert set(layout.boxes) == {lg.key for lg in legends}
    for key, (x, y, w, h) in layout.boxes.items():
        assert x + w <= sheet.shape[1] and y + h <= sheet.shape[0]
        np.testing.assert_array_equal(sheet[y:y + h, x:x + w], L.render_legend(L.legend_for(key), w))
    small, lay2 = L.legend_sheet(legends, 500, max_height=150)
    assert small.shape[0] == 150 and 0 < len(lay2.boxes) < len(legends)
    html = L.legend_html(L.legend_for("gt_boxes"))
    for s in L.legend_for("gt_boxes").swatches:
        assert "#{:02x}{:02x}{:02x}".format(*s.color) in html
    assert "dashed" in html
    assert "data:image/png;base64," in L.legend_html(L.legend_for(BevLayer.MOTION_FLOW))


def test_dashed_segments_hand_computed():
    segs = np.array([[[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [0.0, 2.0]]])
    dashes, owner = L.dashed_segments(segs, 3.0, 2.0, owner=np.array([7, 9]))
    np.testing.assert_allclose(dashes, [[[0, 0], [3, 0]], [[5, 0], [8, 0]], [[0, 0], [0, 2]]])
    np.testing.assert_array_equal(owner, [7, 7, 9])
    d3, o3 = L.dashed_segments(np.zeros((0, 2, 3)), 1.0, 1.0)
    assert d3.shape == (0, 2, 3) and o3.shape == (0,)
    with pytest.raises(ValueError):
        L.dashed_segments(segs, 0.0, 1.0)


def test_horizon_labels_are_seconds():
    assert [L.horizon_label(t) for t in range(5)] == ["now", "+0.5 s", "+1.0 s", "+1.5 s", "+2.0 s"]


def _rgba(c) -> int:
    r, g, b = c
    return (r << 24) | (g << 16) | (b << 8) | 255


def test_annotation_contexts_round_trip_through_an_rrd(tmp_path):
    rec = rr.RecordingStream("legend_test")
    memory = rec.memory_recording()
    L.log_annotation_contexts(rec)
    pred_idx = np.array([[0, 1], [2, 3]])
    gt_idx = np.array([[0, 1], [3, 255]])
    rec.log("bev/map/map_diff", rr.SegmentationImage(L.map_diff_class_ids(pred_idx, gt_idx)))
    rec.flush(timeout_sec=30)
    path = tmp_path / "ctx.rrd"
    path.write_bytes(memory.drain_as_bytes())
    rec.disconnect()

    contexts: dict[str, dict[int, tuple[str, int]]] = {}
    seg = None
    for ch in RrdReader(str(path)).store().stream():
        rb = ch.to_record_batch()
        if "AnnotationContext:context" in rb.schema.names:
            for row in rb.column("AnnotationContext:context").to_pylist():
                for ctx in row or []:  # a row holds a list of contexts; a context, a list of class entries
                    contexts[ch.entity_path] = {e["class_id"]: (e["class_description"]["info"]["label"],
                                                                e["class_description"]["info"]["color"])
                                                for e in ctx}
        if ch.entity_path == "/bev/map/map_diff" and "SegmentationImage:buffer" in rb.schema.names:
            seg = [v for v in rb.column("SegmentationImage:buffer").to_pylist() if v is not None]
    pred = contexts["/world/ego/pred_boxes"]
    assert {i: n for i, (n, _) in pred.items()} == dict(enumerate(CLASS_NAMES))
    assert all(col == _rgba(class_color(i)) for i, (_, col) in pred.items())
    gt = contexts["/world/ego/gt_boxes"]
    assert gt[0][0] == "GT car" and gt[0][1] == _rgba(L.gt_class_color(0))
    for cam_path in ("/world/ego/cameras/CAM_FRONT/pred_boxes", "/world/ego/cameras/CAM_BACK_LEFT/gt_boxes"):
        assert cam_path in contexts
    maps = contexts["/bev/map/map_pred"]
    assert {i: n for i, (n, _) in maps.items()} == {0: "background", 1: "divider", 2: "ped crossing",
                                                     3: "boundary", 255: "no label"}
    assert maps[2][1] == _rgba(MAP_COLORS[MAP_CLASSES.index("ped_crossing")])
    diff = contexts["/bev/map/map_diff"]
    assert diff[1][0] == "correct class (TP)" and diff[1][1] == _rgba(DIFF_COLORS["true_positive"])
    assert len(contexts["/bev/motion/motion_instances"]) == 256
    assert seg and list(seg[0][0]) == [0, 1, 4, 255]  # (0,0) agree, (1,1) TP, (2,3) wrong class, no label


def test_depth_debug_panels_are_full_size_with_their_scales():
    from beverse.data.depth import feature_cell_pixels

    h, w = 128, 352
    cam = _camera((h, w))
    cam.expected_depth = np.full((8, 22), 20.0, np.float32)
    cam.entropy = np.full((8, 22), 1.0, np.float32)
    panels = L.depth_debug_panels(cam)
    assert set(panels) == {"expected_depth", "depth_entropy"}  # no GT depth: no GT / error panels
    gt = np.zeros((h, w), np.float32)
    rows, cols = feature_cell_pixels((h, w), 16)
    gt[np.ix_(rows, cols)] = 25.0  # error 5 m at every cell
    cam.gt_depth = gt
    panels = L.depth_debug_panels(cam)
    assert set(panels) == {"expected_depth", "depth_entropy", "gt_depth", "depth_abs_error"}
    title_h = L.ROW_H + 2
    for key, pic in panels.items():
        assert pic.shape[1] == w and pic.shape[0] > h + title_h, key
        x0, x1 = L.bar_geometry(w)
        bar = L.legend_for(key).bar
        assert any(np.array_equal(pic[y, x0:x1], bar.ramp(x1 - x0)) for y in range(h, pic.shape[0])), key
    body = panels["expected_depth"][title_h:title_h + h]
    assert (body == L.legend_for("expected_depth").bar.colors(np.array([20.0]))[0]).all()
    err = panels["depth_abs_error"][title_h:title_h + h]
    assert (err == L.depth_error_rgb(np.array([[5.0]], np.float32))[0, 0]).all()


def test_label_text_and_selection_never_stack():
    assert L.box_label(9, 0.4567) == "traffic cone 0.46" and L.box_label(0) == "car"
    # a crowded frame: 30 boxes in a 2.5 m square (diagonal < 4 m), plus two far-apart ones and one beyond 40 m
    rng = np.random.default_rng(1)
    cluster = np.concatenate([rng.uniform(9, 11.5, (30, 2)), np.zeros((30, 1))], 1)
    others = np.array([[0.0, 20.0, 0.0], [-15.0, -5.0, 0.0], [60.0, 0.0, 0.0]])
    centers = np.concatenate([cluster, others])
    scores = np.concatenate([rng.uniform(0.3, 0.9, 30), [0.2, 0.1, 0.99]])
    chosen = L.label_selection(centers, scores, max_labels=8, max_distance_m=40.0, min_separation_m=4.0)
    assert chosen[0] == int(np.argmax(scores[:30]))  # the best of the cluster first (the 0.99 one is too far)
    assert len(chosen) == 3 and set(chosen[1:]) == {30, 31}
    d = np.hypot(*(centers[chosen][:, None, :2] - centers[chosen][None, :, :2]).transpose(2, 0, 1))
    assert d[~np.eye(len(chosen), dtype=bool)].min() >= 4.0
    assert len(L.label_selection(centers, scores, max_labels=2)) == 2
    with pytest.raises(ValueError):
        L.label_selection(centers, scores[:3])


def test_placed_labels_do_not_overlap():
    anchors = np.array([[50, 50], [52, 51], [120, 50], [5, 5], [300, 300]])
    sizes = np.array([[40, 12]] * 5)
    placed = L.place_labels(anchors, sizes, np.array([0.9, 0.8, 0.7, 0.6, 0.5]), (200, 200), max_labels=8)
    idx = [i for i, _ in placed]
    assert idx == [0, 2]  # 1 overlaps 0; 3 would start above the picture; 4 is outside
    (x0, y0, w0, h0), (x1, y1, w1, h1) = placed[0][1], placed[1][1]
    assert x0 + w0 < x1 or x1 + w1 < x0 or y0 + h0 < y1 or y1 + h1 < y0
    assert placed[0][1] == (56, 32, 40, 12)


def test_legend_panel_html_in_order():
    html = L.legend_panel_html(["map_diff", BevLayer.DET_HEATMAP])
    assert html.index('data-key="map_diff"') < html.index('data-key="det_heatmap"')


def test_gt_boxes_in_camera_panels_are_dashed_in_the_gt_class_colour():
    cam = _camera()
    box = Boxes(np.array([[10.0, 0.0, 0.0]], np.float32), np.array([[4.0, 2.0, 1.6]], np.float32),
                np.zeros(1, np.float32), np.zeros((1, 2), np.float32), np.array([0]), np.ones(1, np.float32))
    solid = draw_boxes(cam.image, box, cam.cam_to_ego, cam.intrinsic)
    dashed = draw_boxes(cam.image, box, cam.cam_to_ego, cam.intrinsic, gt=True)
    close = lambda a, b: np.abs(np.subtract(a, b)).max() <= 6  # anti-aliased lines: within a few levels
    assert close(_dominant(solid), class_color(0))
    assert close(_dominant(dashed), L.gt_class_color(0)) and not close(_dominant(dashed), class_color(0))
    lit_solid, lit_dashed = (solid.sum(-1) > 0).sum(), (dashed.sum(-1) > 0).sum()
    assert 0.3 * lit_solid < lit_dashed < 0.85 * lit_solid, "dashes leave gaps (6 px on, 4 px off)"
    # camera_panel draws GT that way too
    panel = camera_panel(cam, Boxes.empty(), box)
    np.testing.assert_array_equal(panel[:, :cam.image.shape[1]], dashed)


def test_viser_gt_wireframes_are_dashes_of_the_box_edges_and_front_mark():
    from viewers.viser_scene import gt_box_dashes

    box = Boxes(np.array([[0.0, 0.0, 1.0]], np.float32), np.array([[4.0, 2.0, 2.0]], np.float32),
                np.zeros(1, np.float32), np.zeros((1, 2), np.float32), np.array([3]), np.ones(1, np.float32))
    dashes, owner = gt_box_dashes(box)
    dash, gap = L.GT_DASH_M
    lengths = np.linalg.norm(dashes[:, 1] - dashes[:, 0], axis=1)
    assert (owner == 0).all() and lengths.max() <= dash + 1e-5
    # 4 edges of 4 m, 8 of 2 m and the 1 m front mark (half the y_size): a 4 m edge holds 4 whole dashes (period
    # 1 m), a 2 m edge 2, the mark 1
    assert len(dashes) == 4 * 4 + 8 * 2 + 1
    assert abs(lengths.sum() - (4 * 4 + 8 * 2 + 1) * dash) < 1e-4


def test_frustum_click_finds_the_clicked_pixel():
    from viewers.viser_scene import CAMERA_FRUSTUM_SCALE, frustum_pixel

    cam = _camera()
    back = _camera()
    back.name = "CAM_BACK"
    back.cam_to_ego = back.cam_to_ego.copy()
    back.cam_to_ego[:3, :3] = np.diag([-1.0, -1.0, 1.0]).astype(np.float32) @ back.cam_to_ego[:3, :3]
    h, w = cam.image.shape[:2]
    t = np.tan(np.arctan2(h / 2.0, cam.intrinsic[1, 1]))
    z = CAMERA_FRUSTUM_SCALE / np.cbrt(t * t * (w / h) / 3.0)
    for u, v in ((50.0, 30.0), (300.0, 100.0)):
        on_plane = np.array([((u + 0.5) / w * 2 - 1) * t * (w / h) * z, ((v + 0.5) / h * 2 - 1) * t * z, z])
        target = cam.cam_to_ego[:3, :3] @ on_plane + cam.cam_to_ego[:3, 3]
        origin = np.array([-3.0, 0.4, 2.0])
        name, pu, pv, dist = frustum_pixel(origin, target - origin, [back, cam])
        assert name == "CAM_FRONT" and abs(pu - u) < 1e-3 and abs(pv - v) < 1e-3
        assert abs(dist - 1.0) < 1e-6  # the direction ends on the plane
    assert frustum_pixel(np.array([-3.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0]), [back, cam]) is None
    # the back camera's image, seen from in front of the ego looking backwards
    name, _, _, _ = frustum_pixel(np.array([5.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), [cam, back])
    assert name == "CAM_FRONT"  # the first image plane on the ray (the front one, from its back side)
    name, _, _, _ = frustum_pixel(np.array([-0.5, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), [cam, back])
    assert name == "CAM_BACK"


def test_slider_value_texts():
    from viewers.viser_app import grid_markdown, horizon_marks, timestep_markdown

    g = BEVGrid((-30.0, 30.0, 0.3), (-15.0, 15.0, 0.3), (-10.0, 10.0, 20.0))
    assert grid_markdown(g) == ("x **-30.0 … 30.0 m** · y **-15.0 … 15.0 m** · cell **0.30 m** → 200 × 100 cells")
    assert horizon_marks(4) == ((0, "now"), (1, "+0.5 s"), (2, "+1.0 s"), (3, "+1.5 s"), (4, "+2.0 s"))
    assert "+1.5 s" in timestep_markdown(3) and "now" in timestep_markdown(0)


def test_legend_keys_follow_the_view():
    from viewers.viser_scene import MapMode, Overlay, ViewState, legend_keys

    view = ViewState(overlays={Overlay.MAP, Overlay.MOTION_FLOW}, map_mode=MapMode.DIFF, show_points=False)
    assert legend_keys(None, view) == ["pred_boxes", "pred_velocity", "gt_boxes", "map_diff", "motion_flow", "probe_ray"]
    view = ViewState(overlays=set(), show_pred=False, show_gt=False)
    assert legend_keys(None, view) == ["lifted_points", "probe_ray"]
    for k in legend_keys(None, ViewState(overlays=set(Overlay))):
        L.legend_for(k)  # every key has a legend
