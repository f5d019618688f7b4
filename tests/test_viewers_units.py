"""Viewer helpers: box geometry in the clockwise-yaw convention, projection through the network-input intrinsics,
BEV picture orientation, label resampling, depth-probe cells, colours, the ego-car mesh."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from beverse.config import BEVGrid
from beverse.testing import nuscenes_like_rig
from viewers.bev_layers import IGNORE, forward_up, map_diff_rgb, resample_labels
from viewers.colors import DIFF_COLORS, colormap, flow_to_rgb, instance_colors
from beverse.data.depth import depth_to_network_input
from viewers.depth import PixelOutsideImage, entropy, expected_depth, pixel_cell
from viewers.ego_car import ego_car_glb
from viewers.frame import Boxes
from viewers.frame_builder import cam_to_ego_matrix, network_intrinsic
from viewers.geometry3d import (WIREFRAME_SEGMENTS, box_corners, box_front_segments, box_wireframe_segments,
                                front_centers, front_direction, matrix_to_wxyz, project_to_image,
                                projected_box_segments, yaw_quaternion_wxyz)
from viewers.viser_scene import rgba_layer, velocity_segments
from viewers.frame import BevLayer


def test_box_corners_clockwise_yaw():
    """x_size edge along (cos yaw, -sin yaw) (docs/PAPER_TO_CODE.md §2)."""
    c = box_corners(np.zeros((1, 3)), np.array([[4.0, 2.0, 1.0]]), np.array([math.pi / 2]))[0]
    edge = c[1] - c[0]  # bottom face, along the box x axis
    assert np.allclose(edge, [0.0, -4.0, 0.0], atol=1e-5)
    assert np.allclose(c[:, 2].min(), -0.5) and np.allclose(c[:, 2].max(), 0.5)
    q = yaw_quaternion_wxyz(np.array([math.pi / 2]))[0]  # rotation by -90 deg about z
    assert np.allclose(q, [math.cos(-math.pi / 4), 0, 0, math.sin(-math.pi / 4)], atol=1e-6)


def test_front_direction_is_the_minus_y_size_face():
    """Clockwise yaw a faces (-sin a, -cos a): yaw -pi/2 faces +x (nuScenes yaw 0), yaw 0 faces -y."""
    d = front_direction(np.array([-math.pi / 2, 0.0, math.pi / 2]))
    assert np.allclose(d, [[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]], atol=1e-12)
    f = front_centers(np.array([[1.0, 2.0, 0.5]]), np.array([[2.0, 4.6, 1.5]]), np.array([-math.pi / 2]))
    assert np.allclose(f, [[1.0 + 2.3, 2.0]])
    c = box_corners(np.array([[1.0, 2.0, 0.5]]), np.array([[2.0, 4.6, 1.5]]), np.array([-math.pi / 2]))[0, :4, :2]
    assert np.allclose(f[0], (c[0] + c[1]) / 2, atol=1e-5)  # the middle of the box frame's -y bottom edge


def test_front_mark_runs_on_the_top_face_from_the_centre_to_the_front_edge():
    c, sz = np.array([[1.0, 2.0, 0.5], [0.0, 0.0, 1.0]]), np.array([[2.0, 4.6, 1.5], [1.0, 1.0, 2.0]])
    seg = box_front_segments(c, sz, np.array([-math.pi / 2, 0.0]))
    assert np.allclose(seg[0], [[1.0, 2.0, 1.25], [3.3, 2.0, 1.25]], atol=1e-6)  # faces +x, 2.3 m ahead
    assert np.allclose(seg[1], [[0.0, 0.0, 2.0], [0.0, -0.5, 2.0]], atol=1e-6)   # faces -y
    wire = box_wireframe_segments(c, sz, np.array([-math.pi / 2, 0.0]))
    assert wire.shape == (2 * WIREFRAME_SEGMENTS, 2, 3)
    assert np.allclose(wire[WIREFRAME_SEGMENTS - 1], seg[0]) and np.allclose(wire[-1], seg[1])


def test_moving_gt_objects_move_towards_their_front():
    """On the embedded sample scenes the GT vehicles faster than 1 m/s move where :func:`front_direction` points,
    without and with the training BEV augmentation (rotation, scale, flips). (Pedestrians are left out: the synthetic
    world turns them on the spot, so their heading and centred-difference velocity can differ.)"""
    from beverse.config import CLASS_NAMES, get_config
    from beverse.data.dataset import BEVerseDataset
    from beverse.data.versions import resolve_version

    root = Path(__file__).resolve().parents[1] / "sample_data"
    cosines = []
    for train in (False, True):
        ds = BEVerseDataset(root, resolve_version(root), get_config("nano"), split=None, train=train, seed=3)
        for i in range(0, len(ds), 16):
            item = ds[i]
            b = item["gt_boxes"].numpy().astype(np.float64)
            v = b[:, 7:9]
            vehicle = np.isin(item["gt_labels"].numpy(), [CLASS_NAMES.index(n) for n in ("car", "truck", "bus")])
            moving = (np.linalg.norm(v, axis=1) > 1.0) & vehicle
            u = v[moving] / np.linalg.norm(v[moving], axis=1, keepdims=True)
            cosines += list((front_direction(b[moving, 6]) * u).sum(1))
    assert len(cosines) > 20
    assert np.median(cosines) > 0.99 and np.quantile(cosines, 0.1) > 0.7


def test_bottom_boxes_to_gravity_centres():
    b = Boxes.from_bottom_boxes(np.array([[1, 2, -1.0, 2, 4, 1.6, 0.1, 3, 0]]), np.array([0]))
    assert np.allclose(b.centers[0], [1, 2, -0.2]) and b.scores[0] == 1.0 and len(b.above(0.5)) == 1


def test_network_intrinsic_matches_the_image_augmentation():
    rig = nuscenes_like_rig((128, 352))
    k, pr, pt = (rig[n][1].numpy() for n in ("intrins", "post_rots", "post_trans"))
    kn = network_intrinsic(k, pr, pt)
    p_cam = np.array([1.0, 0.5, 10.0])
    uv_orig = (k @ p_cam)[:2] / p_cam[2]
    uv_aug = pr[:2, :2] @ uv_orig + pt[:2]
    assert np.allclose((kn @ p_cam)[:2] / p_cam[2], uv_aug, atol=1e-3)


def test_front_box_projects_into_the_front_camera():
    rig = nuscenes_like_rig((128, 352))
    i = 1  # CAM_FRONT
    cam_to_ego = cam_to_ego_matrix(rig["rots"][i].numpy(), rig["trans"][i].numpy())
    k = network_intrinsic(rig["intrins"][i].numpy(), rig["post_rots"][i].numpy(), rig["post_trans"][i].numpy())
    uv, z = project_to_image(np.array([[20.0, 0.0, 1.5]]), cam_to_ego, k)
    assert z[0] == pytest.approx(19.0, abs=1e-3) and abs(uv[0, 0] - 176) < 2
    segs, owner = projected_box_segments(np.array([[15.0, 0, 0.8], [-15.0, 0, 0.8]]), np.array([[4, 2, 1.6]] * 2),
                                         np.zeros(2), cam_to_ego, k, (128, 352))
    assert len(segs) == WIREFRAME_SEGMENTS and set(owner) == {0}, "only the box ahead, all its edges and its mark"


def test_forward_up_orientation():
    bev = np.zeros((10, 20), np.uint8)  # [H = y, W = x]
    bev[0, 19] = 1  # most negative y (right), most positive x (front)
    bev[9, 0] = 2  # left, behind
    pic = forward_up(bev)
    assert pic.shape == (20, 10)
    assert pic[0, 9] == 1 and pic[19, 0] == 2  # front-right at the top right, rear-left at the bottom left


def test_resample_labels():
    src = BEVGrid((-30.0, 30.0, 0.3), (-15.0, 15.0, 0.3))
    labels = np.zeros((100, 200), np.int64)
    labels[:, 100:] = 2  # x >= 0
    assert np.array_equal(resample_labels(labels, src, src), labels)
    tgt = BEVGrid((-40.0, 40.0, 1.0), (-10.0, 10.0, 1.0))
    out = resample_labels(labels, src, tgt)
    assert out.shape == (20, 80)
    assert (out[:, :10] == IGNORE).all() and (out[:, 70:] == IGNORE).all()  # |x| > 30 m: no label there
    assert (out[:, 10:40] == 0).all() and (out[:, 40:70] == 2).all()


def test_map_diff_colours():
    pred = np.array([[0, 1, 1, 0, 2]])
    gt = np.array([[0, 1, 0, 3, 3]])
    out = map_diff_rgb(pred, gt)
    assert tuple(out[0, 0]) == DIFF_COLORS["agree_background"]
    assert tuple(out[0, 1]) == DIFF_COLORS["true_positive"]
    assert tuple(out[0, 2]) == DIFF_COLORS["false_positive"]
    assert tuple(out[0, 3]) == DIFF_COLORS["false_negative"]
    assert tuple(out[0, 4]) == DIFF_COLORS["wrong_class"]


def test_depth_summaries_and_cells():
    bins = np.arange(1.0, 60.0)
    depth = np.zeros((59, 2, 3))
    depth[9] = 1.0  # certain at 10 m
    assert np.allclose(expected_depth(depth, bins), 10.0) and np.allclose(entropy(depth), 0.0, atol=1e-6)
    uniform = np.full((59, 1, 1), 1 / 59)
    assert entropy(uniform)[0, 0] == pytest.approx(math.log(59), rel=1e-6)
    assert pixel_cell(0, 0, (128, 352), (8, 22)) == (0, 0)
    assert pixel_cell(351, 127, (128, 352), (8, 22)) == (7, 21)
    assert pixel_cell(176, 64, (128, 352), (8, 22)) == (4, 11)
    for u, v in ((352, 0), (-0.1, 0), (0, 128), (float("nan"), 3)):
        with pytest.raises(PixelOutsideImage):
            pixel_cell(u, v, (128, 352), (8, 22))


def test_depth_to_network_input_follows_the_crop():
    rig = nuscenes_like_rig((128, 352), stored_size=(396, 704))
    stored = np.zeros((396, 704), np.float32)
    stored[300, 352] = 7.0
    pr, pt = rig["post_rots"][1].numpy(), rig["post_trans"][1].numpy()
    net = depth_to_network_input(stored, pr, pt, (128, 352))
    u, v = pr[:2, :2] @ np.array([352.0, 300.0]) + pt[:2]
    ys, xs = np.nonzero(net)
    assert len(ys) >= 1 and abs(xs.mean() - u) <= 1 and abs(ys.mean() - v) <= 1 and net.max() == 7.0


def test_colours():
    assert colormap(np.array([]), 0, 1).shape == (0, 3)
    ids = instance_colors(np.array([[0, 1, 2]]))
    assert ids.shape == (1, 3, 3) and tuple(ids[0, 0]) == (255, 255, 255) and tuple(ids[0, 1]) != tuple(ids[0, 2])
    wheel = flow_to_rgb(np.zeros((2, 4, 4)))
    assert (wheel == 255).all()


def test_rgba_layers_and_velocity_arrows():
    rgb = np.full((2, 2, 3), 255, np.uint8)
    rgb[0, 0] = (10, 20, 30)
    alpha = rgba_layer(BevLayer.MAP_PRED, rgb)[..., 3]
    assert alpha[0, 0] > 0 and alpha[1, 1] == 0
    assert (rgba_layer(BevLayer.DET_HEATMAP, rgb)[..., 3] > 0).all()
    boxes = Boxes(np.array([[0, 0, 1.0], [5, 5, 1.0]], np.float32), np.ones((2, 3), np.float32), np.zeros(2, np.float32),
                  np.array([[3.0, 0.0], [0.0, 0.0]], np.float32), np.zeros(2, np.int64), np.ones(2, np.float32))
    segs, owner = velocity_segments(boxes)
    assert segs.shape == (3, 2, 3) and set(owner) == {0}
    assert np.allclose(segs[0, 1] - segs[0, 0], [3.0, 0.0, 0.0])


def test_matrix_to_wxyz():
    rot = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).numpy()  # camera looking along +x
    q = matrix_to_wxyz(rot)
    w, x, y, z = q
    back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(back, rot, atol=1e-6)


def test_ego_car_glb_round_trip():
    mesh = trimesh.load(io.BytesIO(ego_car_glb()), file_type="glb", force="mesh")
    lo, hi = mesh.bounds
    assert hi[0] - lo[0] == pytest.approx(4.6, abs=0.05) and lo[2] >= -1e-6 and hi[2] == pytest.approx(1.5, abs=0.05)


def test_velocity_arrows_start_at_the_legends_threshold():
    from viewers import legend as lg

    note = lg.legend_for("pred_velocity").note
    assert f"< {lg.VELOCITY_ARROW_MIN_SPEED:g} m/s" in note and "1 s" in note
    lo, hi = lg.VELOCITY_ARROW_MIN_SPEED * 0.95, lg.VELOCITY_ARROW_MIN_SPEED * 1.05
    boxes = Boxes(np.array([[0, 0, 1.0], [5, 5, 1.0]], np.float32), np.ones((2, 3), np.float32), np.zeros(2, np.float32),
                  np.array([[0.0, lo], [0.0, -hi]], np.float32), np.zeros(2, np.int64), np.ones(2, np.float32))
    segs, owner = velocity_segments(boxes)
    assert set(owner) == {1}  # only the box at or above the threshold
    assert np.allclose(segs[0, 1] - segs[0, 0], [0.0, -hi, 0.0])  # 1 s of travel
