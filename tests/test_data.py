"""Data layer: nuScenes tables, map vectors, augmentation, labels and the dataset, on hand-made schema fixtures.

The fixture writes a genuine nuScenes v1.0 table set (13 tables, key frames, 6 cameras + LIDAR_TOP, map expansion)
for two scenes. Scene A (8 samples): the ego drives at 4 m/s with heading 0.3 rad; a car drives in front of it at
5 m/s; a parked truck, a pedestrian without lidar points, a poorly visible car and a far car complete it. Scene B
(3 samples) has a token that sorts first although it was recorded later. Everything is placed from ego-relative
coordinates at known times, so the expected ego-frame answers are exact.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from shapely.geometry import LineString

from beverse.config import CAMERA_NAMES, MAP_GRID, MOTION_GRID, BEVGrid, get_config
from beverse.data.augmentation import (ImageAug, apply_image_aug, augment_boxes, augment_extrinsics,
                                       augment_points, bev_aug_matrix, box_bottom_corners, image_aug_matrices,
                                       eval_image_aug, sample_bev_aug, sample_image_aug)
from beverse.data.dataset import BEVerseDataset, collate
from beverse.data.labels import (align_motion_labels, drawn_width, map_line_thickness, motion_labels,
                                 rasterize_map)
from beverse.data.map_vectors import MapExpansion, MapVector, extract_map_vectors, sample_line
from beverse.data.nuscenes import DataError, NuScenesTables, matrix_to_quaternion, quaternion_to_matrix

VERSION = "v1.0-mini"
LOCATION = "boston-seaport"
IMG_W, IMG_H = 64, 36
EGO_YAW = 0.3
EGO_SPEED = 4.0
CAR_SPEED = 5.0
DT = 0.5
PRESENT = 2  # sample index of scene A used as "present" in the tests
CAM_YAWS = {"CAM_FRONT": 0.0, "CAM_FRONT_LEFT": 55.0, "CAM_FRONT_RIGHT": -55.0, "CAM_BACK_LEFT": 110.0,
            "CAM_BACK": 180.0, "CAM_BACK_RIGHT": -110.0}
LIDAR_T = (0.986, 0.0, 1.84)


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(a: float) -> list[float]:
    return [math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]


def ego_pose_a(i: int) -> tuple[np.ndarray, float]:
    """Global position and yaw of the ego at sample i of scene A."""
    start = np.array([300.0, 400.0, 0.0])
    return start + EGO_SPEED * DT * i * np.array([math.cos(EGO_YAW), math.sin(EGO_YAW), 0.0]), EGO_YAW


def to_global(i: int, rel: tuple[float, float, float]) -> np.ndarray:
    pos, yaw = ego_pose_a(i)
    return pos + rz(yaw) @ np.asarray(rel, dtype=np.float64)


# agent -> (category, size (w, l, h), visibility, lidar pts, relative position at sample i, relative heading, moving)
def agents_a(i: int) -> dict[str, dict]:
    rel_car_x = 10.1 + (CAR_SPEED - EGO_SPEED) * DT * (i - PRESENT)
    truck_global = to_global(PRESENT, (-15.3, -9.7, 0.9))
    car2_rel = (20.3, 10.3, 0.8)
    return {
        "car": dict(cat="vehicle.car", size=(2.0, 4.0, 1.6), vis="4", pts=30,
                    pos=to_global(i, (rel_car_x, 0.3, 0.8)), yaw=EGO_YAW),
        "truck": dict(cat="vehicle.truck", size=(2.5, 7.0, 3.0), vis="3", pts=50, pos=truck_global,
                      yaw=EGO_YAW + math.radians(15.0)),
        "ped": dict(cat="human.pedestrian.adult", size=(0.6, 0.7, 1.8), vis="4", pts=0,
                    pos=to_global(i, (5.0, -3.0, 0.9)), yaw=EGO_YAW),
        "hidden": dict(cat="vehicle.car", size=(2.0, 4.5, 1.6), vis="1", pts=5, pos=to_global(i, car2_rel),
                       yaw=EGO_YAW),
        "far": dict(cat="vehicle.car", size=(2.0, 4.5, 1.6), vis="4", pts=3, pos=to_global(i, (60.0, 0.0, 0.8)),
                    yaw=EGO_YAW),
    }


def write_map(path: Path) -> None:
    """Map around scene A's present ego: road y in [-7.03, 7.03], lane divider y = 3.52, crossing x in
    [10.04, 14.04] (all ego-relative; off the 0.15 m pixel edges), as a genuine map-expansion v1.3 file."""
    nodes, lines, polygons = [], [], []

    def node(rel_xy):
        g = to_global(PRESENT, (rel_xy[0], rel_xy[1], 0.0))
        tok = f"n{len(nodes)}"
        nodes.append({"token": tok, "x": float(g[0]), "y": float(g[1])})
        return tok

    def polygon(rel_pts):
        tok = f"p{len(polygons)}"
        polygons.append({"token": tok, "exterior_node_tokens": [node(p) for p in rel_pts], "holes": []})
        return tok

    line_tok = "l0"
    lines.append({"token": line_tok, "node_tokens": [node((x, 3.52)) for x in np.arange(-120.0, 121.0, 2.0)]})
    road = polygon([(-120.0, -7.03), (120.0, -7.03), (120.0, 7.03), (-120.0, 7.03)])
    cross = polygon([(10.04, -7.03), (14.04, -7.03), (14.04, 6.93), (10.04, 6.93)])
    data = {k: [] for k in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                            "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                            "traffic_light", "lane_connector")}
    data.update(version="1.3", canvas_edge=[2000.0, 2000.0], arcline_path_3={}, connectivity={})
    data["node"], data["line"], data["polygon"] = nodes, lines, polygons
    data["road_segment"] = [{"token": "rs0", "polygon_token": road, "is_intersection": False,
                             "drivable_area_token": ""}]
    data["ped_crossing"] = [{"token": "pc0", "polygon_token": cross, "road_segment_token": "rs0"}]
    data["lane_divider"] = [{"token": "ld0", "line_token": line_tok, "lane_divider_segments": []}]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def build_dataroot(root: Path, n_a: int = 8, n_b: int = 3) -> Path:
    t = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                               "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    for name in ("vehicle.car", "vehicle.truck", "human.pedestrian.adult"):
        t["category"].append({"token": "cat-" + name, "name": name, "description": ""})
    t["attribute"].append({"token": "att-moving", "name": "vehicle.moving", "description": ""})
    for v in "1234":
        t["visibility"].append({"token": v, "level": v, "description": ""})
    k = np.array([[40.0, 0.0, IMG_W / 2], [0.0, 40.0, IMG_H / 2], [0.0, 0.0, 1.0]])
    front = quaternion_to_matrix([0.5, -0.5, 0.5, -0.5])
    for ch in CAMERA_NAMES + ("LIDAR_TOP",):
        t["sensor"].append({"token": "sen-" + ch, "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        if ch == "LIDAR_TOP":
            cs = {"translation": list(LIDAR_T), "rotation": yaw_quat(-math.pi / 2), "camera_intrinsic": []}
        else:
            a = math.radians(CAM_YAWS[ch])
            cs = {"translation": [1.5 * math.cos(a), 1.5 * math.sin(a), 1.5],
                  "rotation": matrix_to_quaternion(rz(a) @ front).tolist(), "camera_intrinsic": k.tolist()}
        t["calibrated_sensor"].append({"token": "cs-" + ch, "sensor_token": "sen-" + ch, **cs})
    t["log"].append({"token": "log0", "logfile": "", "vehicle": "", "date_captured": "", "location": LOCATION})
    t["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                     "filename": "maps/36092f0b03a857c6a3403e25b4b7aab3.png"})

    def add_scene(scene_tok: str, name: str, n: int, t0: int, pose_fn, agent_fn) -> None:
        tokens = [f"{scene_tok}-s{i}" for i in range(n)]
        t["scene"].append({"token": scene_tok, "name": name, "description": "", "log_token": "log0",
                           "nbr_samples": n, "first_sample_token": tokens[0], "last_sample_token": tokens[-1]})
        ann_tok: dict[tuple[str, int], str] = {}
        for i, st in enumerate(tokens):
            ts = t0 + i * 500000
            t["sample"].append({"token": st, "timestamp": ts, "scene_token": scene_tok,
                                "prev": tokens[i - 1] if i else "", "next": tokens[i + 1] if i + 1 < n else ""})
            pos, yaw = pose_fn(i)
            for ch in CAMERA_NAMES + ("LIDAR_TOP",):
                sd = f"{st}-{ch}"
                fname = (f"samples/{ch}/{name}__{ch}__{ts}.pcd.bin" if ch == "LIDAR_TOP"
                         else f"samples/{ch}/{name}__{ch}__{ts}.jpg")
                t["ego_pose"].append({"token": sd, "translation": pos.tolist(), "rotation": yaw_quat(yaw),
                                      "timestamp": ts})
                t["sample_data"].append({"token": sd, "sample_token": st, "ego_pose_token": sd,
                                         "calibrated_sensor_token": "cs-" + ch, "filename": fname,
                                         "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg",
                                         "width": 0 if ch == "LIDAR_TOP" else IMG_W,
                                         "height": 0 if ch == "LIDAR_TOP" else IMG_H, "timestamp": ts,
                                         "is_key_frame": True, "prev": "", "next": ""})
                f = root / fname
                f.parent.mkdir(parents=True, exist_ok=True)
                if ch == "LIDAR_TOP":
                    f.write_bytes(b"")
                else:
                    shade = (37 * i + 11 * CAMERA_NAMES.index(ch) + len(name)) % 200
                    Image.new("RGB", (IMG_W, IMG_H), (shade, 255 - shade, 90)).save(f, quality=95)
            for key, ag in agent_fn(i).items():
                ann_tok[(key, i)] = f"{scene_tok}-{key}-{i}"
        for (key, i), tok in ann_tok.items():
            ag = agent_fn(i)[key]
            inst = f"{scene_tok}-inst-{key}"
            t["sample_annotation"].append({
                "token": tok, "sample_token": tokens[i], "instance_token": inst, "attribute_tokens": ["att-moving"],
                "visibility_token": ag["vis"], "translation": np.asarray(ag["pos"]).tolist(),
                "size": list(ag["size"]), "rotation": yaw_quat(ag["yaw"]), "num_lidar_pts": ag["pts"],
                "num_radar_pts": 0, "prev": ann_tok.get((key, i - 1), ""), "next": ann_tok.get((key, i + 1), "")})
        for key in agent_fn(0):
            inst = f"{scene_tok}-inst-{key}"
            if all(i["token"] != inst for i in t["instance"]):
                t["instance"].append({"token": inst, "category_token": "cat-" + agent_fn(0)[key]["cat"],
                                      "nbr_annotations": n, "first_annotation_token": ann_tok[(key, 0)],
                                      "last_annotation_token": ann_tok[(key, n - 1)]})

    add_scene("bbbb-scene-a", "scene-0061", n_a, 1_000_000_000, ego_pose_a, agents_a)
    add_scene("aaaa-scene-b", "scene-0103", n_b, 2_000_000_000,
              lambda i: (np.array([50.0 + 3.0 * i, 60.0, 0.0]), 0.0), lambda i: {})
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    for name, recs in t.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(recs))
    (root / VERSION / "splits.json").write_text(json.dumps({"synth_a": ["scene-0061"]}))
    write_map(root / "maps" / "expansion" / f"{LOCATION}.json")
    # one depth PNG (uint16 mm) next to the present CAM_FRONT image
    d = root / "depth" / "CAM_FRONT" / f"scene-0061__CAM_FRONT__{1_000_000_000 + PRESENT * 500000}.png"
    d.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((IMG_H, IMG_W), 10000, np.uint16)).save(d)
    return root


def small_config(name: str = "tiny"):
    cfg = get_config(name)
    return replace(cfg, image_encoder=replace(cfg.image_encoder, image_size=(32, 64)))


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return build_dataroot(tmp_path_factory.mktemp("nusc"))


@pytest.fixture(scope="module")
def dataset(dataroot) -> BEVerseDataset:
    return BEVerseDataset(dataroot, VERSION, small_config(), split=None, train=False)


@pytest.fixture(scope="module")
def present_item(dataset) -> dict:
    return dataset.load_sample(f"bbbb-scene-a-s{PRESENT}")


# ------------------------------------------------------------------------------------------------------------------
# Tables and boxes
# ------------------------------------------------------------------------------------------------------------------

def test_order_scenes_and_splits(dataroot, dataset):
    # official order: (scene_token, timestamp) -> scene B (token 'aaaa') first although recorded later
    assert dataset.sample_tokens[:3] == [f"aaaa-scene-b-s{i}" for i in range(3)]
    assert dataset.sample_tokens[3:] == [f"bbbb-scene-a-s{i}" for i in range(8)]
    assert [s[1] for s in dataset.scenes] == ["scene-0103", "scene-0061"]
    assert dataset.index_of("bbbb-scene-a-s0") == 3
    only_a = BEVerseDataset(dataroot, VERSION, small_config(), split="synth_a")
    assert len(only_a) == 8
    assert len(BEVerseDataset(dataroot, VERSION, small_config(), split="mini_val")) == 3
    with pytest.raises(DataError, match="splits.json"):
        BEVerseDataset(dataroot, VERSION, small_config(), split="nope")


def test_box_velocity_devkit_semantics(dataroot):
    tables = NuScenesTables(dataroot, VERSION)
    v_mid = tables.box_velocity("bbbb-scene-a-car-3")
    v_end = tables.box_velocity("bbbb-scene-a-car-7")  # one-sided at the end of the track
    expected = CAR_SPEED * np.array([math.cos(EGO_YAW), math.sin(EGO_YAW), 0.0])
    np.testing.assert_allclose(v_mid, expected, atol=1e-9)
    np.testing.assert_allclose(v_end, expected, atol=1e-9)
    np.testing.assert_allclose(tables.box_velocity("bbbb-scene-a-truck-3"), 0.0, atol=1e-9)
    # a single annotation gives NaN; a gap above 1.5 s (3 s centred) too
    rec = tables.get("sample_annotation", "bbbb-scene-a-car-0")
    nxt = tables.get("sample_annotation", rec["next"])
    rec["next"], nxt["prev"] = "", ""
    assert np.isnan(tables.box_velocity("bbbb-scene-a-car-0")).all()
    tables.get("sample", "bbbb-scene-a-s2")["timestamp"] += 2_000_000  # 2.5 s after s1
    assert np.isnan(tables.box_velocity("bbbb-scene-a-car-1")).all()  # one-sided 2.5 s > 1.5 s


def test_box_in_ego_frame(present_item):
    boxes, labels = present_item["gt_boxes"], present_item["gt_labels"]
    # car (class 0) and truck (class 1); pedestrian dropped (0 lidar points), far car dropped (x = 60 > 51.2),
    # the poorly visible car kept for detection
    assert boxes.shape == (3, 9) and boxes.dtype == torch.float32
    assert labels.tolist() == [0, 1, 0]
    car, truck, hidden = boxes.double().numpy()
    # centre (10.1, 0.3), bottom z = 0.8 - 1.6 / 2 = 0; (x_size, y_size, z_size) = nuScenes (w, l, h);
    # yaw = -yaw_nus - pi/2 with yaw_nus = 0 relative to the ego; velocity (5, 0) in the ego frame
    np.testing.assert_allclose(car, [10.1, 0.3, 0.0, 2.0, 4.0, 1.6, -math.pi / 2, CAR_SPEED, 0.0], atol=1e-5)
    truck_rel = rz(-EGO_YAW) @ (to_global(PRESENT, (-15.3, -9.7, 0.9)) - ego_pose_a(PRESENT)[0])
    np.testing.assert_allclose(truck[:3], [truck_rel[0], truck_rel[1], 0.9 - 1.5], atol=1e-5)
    np.testing.assert_allclose(truck[3:6], [2.5, 7.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(truck[6], -math.radians(15.0) - math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(truck[7:], [0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(hidden[:2], [20.3, 10.3], atol=1e-5)
    # the y_size edge (nuScenes length) lies along (sin yaw, cos yaw) = (-1, 0): the car's heading axis
    corners = box_bottom_corners(car[None])[0]
    np.testing.assert_allclose(corners[1] - corners[0], [-4.0, 0.0], atol=1e-5)  # x0y0 -> x0y1 along y_size


def test_meta_and_depth(present_item, dataroot):
    meta = present_item["meta"]
    assert meta["scene_name"] == "scene-0061" and meta["location"] == LOCATION
    np.testing.assert_allclose(meta["lidar2ego_translation"], LIDAR_T)
    np.testing.assert_allclose(meta["ego2global"][:3, 3], ego_pose_a(PRESENT)[0])
    assert meta["image_paths"][2]["CAM_FRONT"].endswith(f"__{1_000_000_000 + PRESENT * 500000}.jpg")
    assert meta["depth_paths"][2]["CAM_FRONT"].startswith(str(dataroot / "depth" / "CAM_FRONT"))
    assert meta["depth_paths"][2]["CAM_BACK"] is None


def test_extrinsics_project_box_into_camera(present_item):
    """The car 10 m ahead projects near the CAM_FRONT principal point through rots/trans/intrins/post_*."""
    car = present_item["gt_boxes"][0].double()
    p = car[:3] + torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64)
    cam = CAMERA_NAMES.index("CAM_FRONT")
    rot, tran = present_item["rots"][2, cam].double(), present_item["trans"][2, cam].double()
    k = present_item["intrins"][2, cam].double()
    pc = rot.T @ (p - tran)
    uv = k @ pc
    uv = uv[:2] / uv[2]
    expected = np.array([IMG_W / 2 - 40 * (0.3 - 0.0) / (10.1 - 1.5), IMG_H / 2 - 40 * (0.8 - 1.5) / (10.1 - 1.5)])
    np.testing.assert_allclose(uv.numpy(), expected, atol=1e-4)
    pr, pt = present_item["post_rots"][2, cam].double(), present_item["post_trans"][2, cam].double()
    aug = eval_image_aug((IMG_W, IMG_H), (32, 64))
    np.testing.assert_allclose((pr[:2, :2] @ uv + pt[:2]).numpy(),
                               aug.resize * expected - np.array(aug.crop[:2]), atol=1e-4)


# ------------------------------------------------------------------------------------------------------------------
# Image augmentation
# ------------------------------------------------------------------------------------------------------------------

def test_test_time_transform_spec_14_5():
    aug = eval_image_aug((1600, 900), (256, 704))
    assert aug.resize_dims == (768, 432) and aug.crop == (32, 176, 736, 432)
    assert not aug.flip and aug.rotate_deg == 0.0
    post_rot, post_tran = image_aug_matrices(aug)
    torch.testing.assert_close(post_rot, torch.diag(torch.tensor([0.48, 0.48, 1.0])))
    torch.testing.assert_close(post_tran, torch.tensor([-32.0, -176.0, 0.0]))
    small = eval_image_aug((1600, 900), (512, 1408))
    assert small.resize_dims == (1472, 828) and small.crop == (32, 316, 1440, 828)
    # from the actual stored size: 704 x 396 -> r = max(256/396, 704/704) + 0.04
    stored = eval_image_aug((704, 396), (256, 704))
    assert stored.resize == pytest.approx(1.04) and stored.resize_dims == (732, 411)
    assert stored.crop == (14, 155, 718, 411)


def _blob(w: int, h: int, u: float, v: float, sigma: float = 2.5) -> Image.Image:
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    g = np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * sigma ** 2))
    return Image.fromarray(np.repeat((g * 255).round().astype(np.uint8)[..., None], 3, -1))


def _centroid(img: Image.Image) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)[..., 0]
    a = np.where(a > 20, a, 0.0)
    rows, cols = np.nonzero(a)
    wts = a[rows, cols]
    return np.array([(cols + 0.5) @ wts, (rows + 0.5) @ wts]) / wts.sum()


def _project_paint_augment(aug: ImageAug, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Project a 3D point with K, paint it on a 320 x 180 image, augment: (painted centroid, post_rot/tran pixel)."""
    rng = np.random.default_rng(seed)
    k = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 90.0], [0.0, 0.0, 1.0]])
    p_cam = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.6), 8.0])
    uv = (k @ p_cam)[:2] / p_cam[2]
    out = apply_image_aug(_blob(320, 180, *uv), aug)
    assert out.size == (aug.crop[2] - aug.crop[0], aug.crop[3] - aug.crop[1])
    post_rot, post_tran = image_aug_matrices(aug)
    pred = post_rot[:2, :2].double().numpy() @ uv + post_tran[:2].double().numpy()
    return _centroid(out), pred


@pytest.mark.parametrize("resize,crop_w,flip,rot", [(0.8, 0, True, 5.0), (1.05, 40, False, -5.4),
                                                    (1.1, 96, True, -2.0), (0.9, 16, False, 0.0)])
def test_image_aug_keeps_projected_point_on_its_pixel(resize, crop_w, flip, rot):
    """Resize factors with integral resized sizes: the painted point lands on the predicted pixel (continuous
    pixel coordinates, pixel i covers [i, i + 1)) up to the nearest-neighbour rotation."""
    new_w, new_h = int(320 * resize), int(180 * resize)
    assert (new_w, new_h) == (pytest.approx(320 * resize), pytest.approx(180 * resize))
    crop_h = max(0, new_h - 128)
    aug = ImageAug(resize, (new_w, new_h), (crop_w, crop_h, crop_w + 256, crop_h + 128), flip, rot)
    for seed in range(3):
        got, pred = _project_paint_augment(aug, seed)
        np.testing.assert_allclose(got, pred, atol=0.35)


@pytest.mark.parametrize("seed", range(6))
def test_random_image_aug_within_resize_truncation(seed):
    """Random training draws: the official P = r I ignores the int() truncation of the resized size, so the paint
    may sit up to (r - int(r w) / w) * u px off; everything else matches."""
    aug = sample_image_aug((320, 180), (128, 256), (0.7, 1.1), np.random.default_rng(100 + seed), train=True)
    got, pred = _project_paint_augment(aug, seed)
    np.testing.assert_allclose(got, pred, atol=1.0)


def test_train_image_aug_ranges():
    rng = np.random.default_rng(0)
    augs = [sample_image_aug((1600, 900), (256, 704), (0.38, 0.55), rng, True) for _ in range(200)]
    assert all(0.38 <= a.resize <= 0.55 for a in augs)
    assert all(a.crop[3] == max(a.resize_dims[1], 256) and a.crop[2] - a.crop[0] == 704 for a in augs)
    assert all(-5.4 <= a.rotate_deg <= 5.4 for a in augs)
    assert 60 < sum(a.flip for a in augs) < 140


# ------------------------------------------------------------------------------------------------------------------
# BEV augmentation
# ------------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_bev_aug_consistency(seed):
    rng = np.random.default_rng(seed)
    bev = sample_bev_aug(rng)
    if seed == 0:
        bev = replace(bev, flip_horizontal=True, flip_vertical=False)
    if seed == 1:
        bev = replace(bev, flip_horizontal=False, flip_vertical=True)
    a = bev_aug_matrix(bev)
    boxes = np.array([[12.0, -3.0, -1.0, 2.0, 4.5, 1.6, 0.7, 3.0, -1.0],
                      [-20.0, 8.0, -0.5, 0.6, 0.8, 1.7, -2.5, 0.0, 1.2]])
    out = augment_boxes(boxes, bev)
    # centres and points follow A
    np.testing.assert_allclose(out[:, :3], boxes[:, :3] @ a[:3, :3].T + a[:3, 3], atol=1e-9)
    np.testing.assert_allclose(augment_points(boxes[:, :3], bev), out[:, :3], atol=1e-9)
    # velocities follow the linear part, sizes the scale
    np.testing.assert_allclose(out[:, 7:9], boxes[:, 7:9] @ a[:2, :2].T, atol=1e-9)
    np.testing.assert_allclose(out[:, 3:6], boxes[:, 3:6] * bev.scale, atol=1e-9)
    # the yaw rule matches the geometry: the augmented box's corners are A of the original corners
    c0 = box_bottom_corners(boxes)
    c1 = box_bottom_corners(out)
    mapped = c0 @ a[:2, :2].T + a[:2, 3]
    for i in range(2):
        np.testing.assert_allclose(np.sort(c1[i], 0), np.sort(mapped[i], 0), atol=1e-9)
    # and the y_size edge direction (the object's heading axis) follows the linear part too
    head0 = c0[:, 1] - c0[:, 0]
    head1 = c1[:, 1] - c1[:, 0]
    np.testing.assert_allclose(head1, head0 @ a[:2, :2].T, atol=1e-9)
    # box centres projected with the augmented extrinsics land on the same camera pixel
    rot = torch.from_numpy(rz(0.4) @ quaternion_to_matrix([0.5, -0.5, 0.5, -0.5]))
    tran = torch.tensor([1.2, 0.3, 1.5], dtype=torch.float64)
    rot2, tran2 = augment_extrinsics(rot, tran, torch.from_numpy(a))
    for b0, b1 in zip(boxes, out):
        pc0 = rot.T @ (torch.from_numpy(b0[:3]) - tran)
        pc1 = rot2.T @ (torch.from_numpy(b1[:3]) - tran2)
        np.testing.assert_allclose((pc1[:2] / pc1[2]).numpy(), (pc0[:2] / pc0[2]).numpy(), atol=1e-9)


def test_train_replaces_items_without_boxes(dataroot):
    """mmdet3d filter_empty_gt: scene B has no annotation, so training never returns one of its samples."""
    ds = BEVerseDataset(dataroot, VERSION, small_config("tiny-1f"), train=True, seed=0, train_resize_lim=(0.9, 1.2))
    b0 = ds.index_of("aaaa-scene-b-s0")
    for _ in range(3):
        it = ds[b0]
        assert it["meta"]["scene_name"] == "scene-0061" and len(it["gt_labels"]) > 0
    keep = BEVerseDataset(dataroot, VERSION, small_config("tiny-1f"), train=True, seed=0,
                          train_resize_lim=(0.9, 1.2), filter_empty_gt=False)
    assert keep[b0]["meta"]["sample_token"] == "aaaa-scene-b-s0"


def test_bev_aug_in_dataset_rotates_boxes_with_extrinsics(dataroot):
    ds = BEVerseDataset(dataroot, VERSION, small_config(), split="synth_a", train=True, seed=3,
                        train_resize_lim=(0.9, 1.2))
    it = ds[PRESENT]
    a = it["aug_transform"].double()
    assert not torch.allclose(a, torch.eye(4, dtype=torch.float64))
    car = it["gt_boxes"][0].double()
    expected = a[:3, :3] @ torch.tensor([10.1, 0.3, 0.0], dtype=torch.float64) + a[:3, 3]
    torch.testing.assert_close(car[:3], expected, atol=1e-4, rtol=0)
    # the CAM_FRONT ray through the car: same direction in camera coordinates as without augmentation
    cam = CAMERA_NAMES.index("CAM_FRONT")
    rot, tran = it["rots"][2, cam].double(), it["trans"][2, cam].double()
    pc = rot.T @ (car[:3] + a[:3, :3] @ torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64) - tran)
    np.testing.assert_allclose((pc[:2] / pc[2]).numpy(), [-0.3 / 8.6, 0.7 / 8.6], atol=1e-4)


# ------------------------------------------------------------------------------------------------------------------
# Map
# ------------------------------------------------------------------------------------------------------------------

def test_sample_line_drops_end_point():
    pts = sample_line(LineString([(0.0, 0.0), (3.5, 0.0)]))
    np.testing.assert_allclose(pts, [[0, 0], [1, 0], [2, 0], [3, 0]])
    assert len(sample_line(LineString([(0.0, 0.0), (3.0, 0.0)]))) == 3  # 0, 1, 2: the end point is dropped


def test_map_vectors_and_raster(dataroot):
    m = MapExpansion(dataroot / "maps" / "expansion" / f"{LOCATION}.json")
    pos, yaw = ego_pose_a(PRESENT)
    vectors = extract_map_vectors(m, pos, yaw, (102.4, 102.4))
    labels = sorted({v.label for v in vectors})
    assert labels == [0, 1, 2]
    divider = [v for v in vectors if v.label == 0]
    assert len(divider) == 1 and np.allclose(divider[0].points[:, 1], 3.52, atol=1e-6)
    assert divider[0].points[0, 0] == pytest.approx(-51.2, abs=1e-6)  # clipped to the 102.4 m patch
    assert (divider[0].points[:, 2] == 0).all()
    crossing = [v for v in vectors if v.label == 1]
    assert len(crossing) == 2  # the two long edges, x = 10.04 and x = 14.04
    assert sorted(round(float(v.points[0, 0]), 6) for v in crossing) == [10.04, 14.04]
    assert all(len(v.points) == 14 for v in crossing)  # 13.96 m edges at 1 m: 0 .. 13, end point dropped
    boundary = [v for v in vectors if v.label == 2]
    ys = np.concatenate([v.points[:, 1] for v in boundary])
    assert set(np.round(np.abs(ys), 6)) == {7.03}  # the road's long edges; its ends lie outside the 51 m clip box
    sem = rasterize_map(vectors, MAP_GRID)
    assert sem.shape == (200, 400) and sem.dtype == np.int64
    assert set(np.unique(sem).tolist()) == {0, 1, 2, 3}
    # OpenCV thickness 5 (official) is 7 px across: divider y = 3.52 -> row int(18.52 / 0.15) = 123 -> 120..126
    col_far = int((-20.0 + 30.0) / 0.15)
    assert np.nonzero(sem[:, col_far] == 1)[0].tolist() == list(range(120, 127))
    assert np.nonzero(sem[:, col_far] == 3)[0].tolist() == list(range(50, 57)) + list(range(143, 150))
    assert sem[100, col_far] == 0
    # ped crossing x = 10.04 -> col 266, drawn 263..269; its filter (11 px, 261..271) removes the divider
    assert np.nonzero(sem[100, 250:290] == 2)[0].tolist() == list(range(13, 20))
    assert sem[123, 266] == 2 and sem[123, 261] == 0 and sem[123, 262] == 0 and sem[123, 260] == 1
    # boundary beats crossing where they meet: the x = 14.04 edge (col 293) starts on the y = -7.03 road edge
    # (row 53); the boundary's filter (rows 48..58) removes the crossing around it
    assert sem[53, 293] == 3 and sem[57, 293] == 0 and sem[62, 293] == 2


def test_map_thickness_scales_with_resolution():
    assert map_line_thickness(MAP_GRID) == (5, 9)  # official
    assert [drawn_width(t) for t in map_line_thickness(MAP_GRID)] == [7, 11]
    assert map_line_thickness(MAP_GRID.with_resolution(0.3)) == (2, 3)
    assert map_line_thickness(MAP_GRID.with_resolution(0.6)) == (1, 2)
    coarse = MAP_GRID.with_resolution(0.3)
    sem = rasterize_map([MapVector(np.array([[-20.0, 3.52, 0], [20.0, 3.52, 0]]), 0)], coarse)
    assert sem.shape == (100, 200)
    assert np.nonzero(sem[:, 50] == 1)[0].tolist() == [60, 61, 62]  # row int(18.52 / 0.3) = 61, 3 px (0.9 m)
    assert rasterize_map([MapVector(np.zeros((1, 3)), 0)], coarse).sum() == 0  # a 1-point vector is dropped


def test_dataset_map_labels(present_item, dataroot):
    m = MapExpansion(dataroot / "maps" / "expansion" / f"{LOCATION}.json")
    pos, yaw = ego_pose_a(PRESENT)
    expected = rasterize_map(extract_map_vectors(m, pos, yaw), MAP_GRID)
    np.testing.assert_array_equal(present_item["semantic_indices"].numpy(), expected)


# ------------------------------------------------------------------------------------------------------------------
# Motion labels
# ------------------------------------------------------------------------------------------------------------------

def test_motion_labels_moving_car(present_item):
    seg, inst = present_item["motion_segmentation"], present_item["motion_instance"]
    cen, off, flow = present_item["instance_centerness"], present_item["instance_offset"], present_item["instance_flow"]
    assert seg.shape == inst.shape == (5, 200, 200) and cen.shape == (5, 1, 200, 200)
    assert off.shape == flow.shape == (5, 2, 200, 200)
    for f in range(5):
        # the car: x = 10.1 + 0.5 f, y = 0.3, 4 m long (x), 2 m wide (y): cols round(2x + 100 -+ 4), rows 99..103
        c0 = round(2 * (10.1 + 0.5 * f) + 96)
        rows, cols = np.nonzero(inst[f].numpy() == 1)
        assert rows.min() == 99 and rows.max() == 103 and cols.min() == c0 and cols.max() == c0 + 8
        assert len(rows) == 5 * 9
        # the truck is instance 2; the poorly visible car (visibility 1) and the pedestrian are not labelled
        assert set(np.unique(inst[f].numpy()).tolist()) == {0, 1, 2}
        assert (seg[f] == 1).sum() == (inst[f] > 0).sum()
        # centre at the rounded mean pixel: (101, c0 + 4); centerness exp(-d^2 / 9)
        assert cen[f, 0, 101, c0 + 4] == pytest.approx(1.0)
        assert cen[f, 0, 101, c0 + 7] == pytest.approx(math.exp(-9 / 9), rel=1e-5)
        assert off[f, :, 99, c0].tolist() == [2.0, 4.0]
        assert off[f, 0, 0, 0] == 255
        # flow: 5 px per frame along +x (the car's 2.5 m in 0.5 s; the ego's 2 m removed); last frame ignored
        car_px = inst[f] == 1
        if f < 4:
            assert flow[f, 0][car_px].unique().tolist() == [0.0]
            assert flow[f, 1][car_px].unique().tolist() == [5.0]
            # the parked truck moves by the ego motion only: flow 0
            assert flow[f, :, inst[f] == 2].unique().tolist() == [0.0]
        else:
            assert (flow[f] == 255).all()
    np.testing.assert_allclose(present_item["future_egomotions"][PRESENT].numpy(), [-2.0, 0, 0, 0, 0, 0], atol=1e-5)


def test_align_motion_labels_moves_future_into_present(present_item):
    batch = collate([present_item])
    keys = ("motion_segmentation", "motion_instance", "instance_centerness", "instance_offset", "instance_flow")
    aligned = align_motion_labels({k: batch[k] for k in keys}, batch["future_egomotions"], None, MOTION_GRID)
    assert all(aligned[k].shape == batch[k].shape and aligned[k].dtype == batch[k].dtype for k in keys)
    torch.testing.assert_close(aligned["motion_instance"][:, 0], batch["motion_instance"][:, 0])
    for f in range(5):
        rows, cols = np.nonzero(aligned["motion_instance"][0, f].numpy() == 1)
        # in the present frame the car is at x = 10.1 + 2.5 f: 5 px per frame
        assert cols.mean() == pytest.approx(120 + 5 * f, abs=0.01)
        assert rows.min() == 99 and rows.max() == 103
    # [docs/QUIRKS.md #14] out-of-view becomes 0 (frame 4 is shifted by ~16 px: its first columns come from outside), while
    # in-view background keeps the ignore value 255
    assert (aligned["instance_offset"][0, 4, :, :, :10] == 0).all()
    assert (aligned["instance_offset"][0, 4, :, 100, 100] == 255).all()
    # with an augmentation A the same labels drawn in the augmented frames align onto the augmented present
    rng = np.random.default_rng(7)
    bev = replace(sample_bev_aug(rng), scale=1.0)
    a = torch.from_numpy(bev_aug_matrix(bev)).float()
    frames = [dict(boxes=augment_boxes(np.array([[10.1 + 0.5 * f, 0.3, 0.0, 2.0, 4.0, 1.6, -math.pi / 2, 5.0, 0.0]]),
                                       bev), labels=np.array([0]), instance_tokens=("car",), visibility=np.array([4]))
              for f in range(5)]
    raw = motion_labels(frames, batch["future_egomotions"][0], a, MOTION_GRID)
    al = align_motion_labels({k: raw[k][None] for k in keys}, batch["future_egomotions"], a[None], MOTION_GRID)
    centre_present = np.argwhere(al["motion_instance"][0, 0].numpy() == 1).mean(0)
    for f in range(1, 5):
        expected = a[:2, :2].double().numpy() @ np.array([2.5 * f, 0.0])  # metres along augmented axes
        got = np.argwhere(al["motion_instance"][0, f].numpy() == 1).mean(0) - centre_present
        np.testing.assert_allclose(got[::-1] * 0.5, expected, atol=0.6)  # (row, col) -> (x, y) metres


def test_motion_labels_invalid_frames_are_ignore():
    fe = torch.zeros(7, 6)
    frames = [dict(boxes=np.array([[0.1, 0.1, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]]), labels=np.array([3]),
                   instance_tokens=("bus",), visibility=np.array([2]))] * 3 + [None, None]
    out = motion_labels(frames, fe, None, MOTION_GRID)
    assert (out["motion_segmentation"][3:] == 255).all() and (out["motion_instance"][3:] == 255).all()
    assert (out["instance_centerness"][3:] == 255).all() and (out["instance_offset"][3:] == 255).all()
    assert (out["instance_flow"][2:] == 255).all()  # no frame after the last valid one
    assert out["motion_segmentation"][0].sum() > 0
    grid = BEVGrid((-20.0, 20.0, 1.0), (-10.0, 10.0, 1.0))  # any grid: [20, 40]
    assert motion_labels(frames, fe, None, grid)["motion_segmentation"].shape == (5, 20, 40)


# ------------------------------------------------------------------------------------------------------------------
# Windows, single frame, collate
# ------------------------------------------------------------------------------------------------------------------

def test_window_at_scene_start_substitutes_present(dataset):
    idx = dataset.index_of("bbbb-scene-a-s0")
    it = dataset[idx]
    assert it["img_is_valid"].tolist() == [False, False, True, True, True, True, True]
    assert it["has_invalid_frame"]
    assert (it["future_egomotions"][:2] == 0).all() and it["future_egomotions"][2, 0] == pytest.approx(-2.0)
    for s in (0, 1):
        assert it["meta"]["image_paths"][s] == it["meta"]["image_paths"][2]
        torch.testing.assert_close(it["imgs"][s], it["imgs"][2])
        torch.testing.assert_close(it["rots"][s], it["rots"][2])
        torch.testing.assert_close(it["trans"][s], it["trans"][2])
    # mid-scene, past frames carry their own images and the camera -> that frame's ego extrinsics
    mid = dataset[idx + 2]
    assert not mid["has_invalid_frame"]
    assert mid["meta"]["image_paths"][0] != mid["meta"]["image_paths"][2]
    assert not torch.allclose(mid["imgs"][0], mid["imgs"][2])
    torch.testing.assert_close(mid["rots"][0], mid["rots"][2])  # same rig, same ego-relative mounting


def test_window_at_scene_end_and_short_scene(dataset):
    it = dataset[dataset.index_of("aaaa-scene-b-s1")]  # scene B has 3 samples
    assert it["img_is_valid"].tolist() == [False, True, True, True, False, False, False]
    assert (it["future_egomotions"][3:] == 0).all()  # s2 is the scene's last sample: no motion after it
    assert it["future_egomotions"][1, 0] == pytest.approx(-3.0)
    assert (it["motion_segmentation"][2:] == 255).all() and (it["motion_segmentation"][:2] == 0).all()
    assert it["gt_boxes"].shape == (0, 9)


def test_single_frame_config_and_collate(dataroot):
    ds = BEVerseDataset(dataroot, VERSION, small_config("tiny-1f"), split="synth_a")
    it = ds[0]
    assert it["imgs"].shape == (1, 6, 3, 32, 64) and it["future_egomotions"].shape == (1, 6)
    assert it["img_is_valid"].tolist() == [True] and not it["has_invalid_frame"]
    assert it["motion_segmentation"].shape == (1, 200, 200)
    batch = collate([ds[0], ds[1]])
    assert batch["imgs"].shape == (2, 1, 6, 3, 32, 64) and batch["imgs"].dtype == torch.float32
    assert batch["rots"].shape == (2, 1, 6, 3, 3) and batch["post_trans"].shape == (2, 1, 6, 3)
    assert batch["aug_transform"].shape == (2, 4, 4) and batch["has_invalid_frame"].shape == (2,)
    assert batch["semantic_indices"].shape == (2, 200, 400) and batch["semantic_indices"].dtype == torch.long
    assert isinstance(batch["gt_boxes"], list) and batch["gt_boxes"][0].shape[1] == 9
    assert [m["sample_token"] for m in batch["meta"]] == ["bbbb-scene-a-s0", "bbbb-scene-a-s1"]
    # normalised: the fixture images are flat colours -> one value per channel
    img = ds[0]["imgs"][0, 0]
    assert img.std(dim=(1, 2)).max() < 0.05


def test_nano_grids(dataroot):
    ds = BEVerseDataset(dataroot, VERSION, small_config("nano"), split="synth_a")
    it = ds[PRESENT]
    assert it["semantic_indices"].shape == (100, 200) and it["motion_segmentation"].shape == (5, 50, 50)
    assert it["imgs"].shape == (3, 6, 3, 32, 64)


# ------------------------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------------------------

def test_corrupt_or_missing_table_names_the_file(tmp_path):
    root = build_dataroot(tmp_path / "a", n_a=2, n_b=1)
    (root / VERSION / "sample.json").write_text("{not json")
    with pytest.raises(DataError, match=r"sample\.json"):
        NuScenesTables(root, VERSION)
    root = build_dataroot(tmp_path / "b", n_a=2, n_b=1)
    (root / VERSION / "ego_pose.json").unlink()
    with pytest.raises(DataError, match=r"ego_pose\.json"):
        NuScenesTables(root, VERSION)
    root = build_dataroot(tmp_path / "c", n_a=2, n_b=1)
    recs = json.loads((root / VERSION / "calibrated_sensor.json").read_text())
    recs[0]["camera_intrinsic"] = [[1.0, 0.0]]
    (root / VERSION / "calibrated_sensor.json").write_text(json.dumps(recs))
    with pytest.raises(DataError, match=r"calibrated_sensor\.json"):
        BEVerseDataset(root, VERSION, small_config())[0]
    with pytest.raises(DataError, match="missing table directory"):
        NuScenesTables(root, "v9.9")


def test_missing_image_and_map_name_the_file(tmp_path):
    root = build_dataroot(tmp_path / "a", n_a=2, n_b=1)
    ds = BEVerseDataset(root, VERSION, small_config(), split="synth_a")
    img = Path(ds[0]["meta"]["image_paths"][2]["CAM_BACK"])
    img.unlink()
    with pytest.raises(DataError, match=img.name):
        ds[0]
    img.write_bytes(b"not a jpeg")
    with pytest.raises(DataError, match=img.name):
        ds[0]
    root = build_dataroot(tmp_path / "b", n_a=2, n_b=1)
    (root / "maps" / "expansion" / f"{LOCATION}.json").unlink()
    with pytest.raises(DataError, match=f"{LOCATION}.json"):
        BEVerseDataset(root, VERSION, small_config(), split="synth_a")[0]
    root = build_dataroot(tmp_path / "c", n_a=2, n_b=1)
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    data = json.loads(path.read_text())
    data["version"] = "1.2"
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match="outdated map"):
        MapExpansion(path)


def test_map_vectors_through_the_spatial_index_equal_clipping_every_record(tmp_path):
    """A 3 x 3 tiling of a generated map: the STRtree path gives exactly the vectors of clipping every record."""
    from beverse.synth.maps import map_expansion, tile_expansion
    from beverse.synth.world import build_world

    world = build_world(3)
    tiled = tile_expansion(map_expansion(world), 3, 3)
    assert len(tiled["node"]) == 9 * len(map_expansion(world)["node"])
    path = tmp_path / f"{LOCATION}.json"
    path.write_text(json.dumps(tiled))
    m = MapExpansion(path)
    rng = np.random.default_rng(0)
    w, h = tiled["canvas_edge"]
    poses = [(rng.uniform(0.0, w), rng.uniform(0.0, h), rng.uniform(-math.pi, math.pi)) for _ in range(25)]
    poses += [(w / 3, h / 3, 0.3), (2 * w / 3, h / 2, -2.0)]  # on tile borders
    n_vectors = 0
    for x, y, yaw in poses:
        fast = extract_map_vectors(m, np.array([x, y]), yaw)
        ref = extract_map_vectors(m, np.array([x, y]), yaw, spatial_index=False)
        assert [v.label for v in fast] == [v.label for v in ref]
        for a, b in zip(fast, ref):
            np.testing.assert_array_equal(a.points, b.points)
        n_vectors += len(fast)
    assert n_vectors > 100  # the poses see dividers, crossings and boundaries, not empty patches


def test_eval_items_reuse_decoded_past_images(dataroot, monkeypatch):
    """Evaluation mode: the next keyframe decodes only its 6 new images (the past frames' come from the decoded-image
    cache), the item equals a fresh dataset's, and an image edited on disk is decoded again."""
    import beverse.data.dataset as dataset_module

    calls: list[Path] = []
    real = dataset_module.load_image

    def counting(path):
        calls.append(Path(path))
        return real(path)

    monkeypatch.setattr(dataset_module, "load_image", counting)
    ds = BEVerseDataset(dataroot, VERSION, small_config(), split=None, train=False)
    idx = ds.index_of("bbbb-scene-a-s0") + 2  # mid-scene: 3 distinct frames
    ds[idx]
    assert len(calls) == 18
    calls.clear()
    nxt = ds[idx + 1]
    assert len(calls) == 6 and set(calls) == {Path(p) for p in nxt["meta"]["image_paths"][-1].values()}
    fresh = BEVerseDataset(dataroot, VERSION, small_config(), split=None, train=False)[idx + 1]
    for key in ("imgs", "post_rots", "post_trans", "rots", "trans", "intrins"):
        torch.testing.assert_close(nxt[key], fresh[key], rtol=0, atol=0)
    edited = Path(nxt["meta"]["image_paths"][0]["CAM_FRONT"])
    st = edited.stat()
    os.utime(edited, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    calls.clear()
    ds[idx + 1]
    assert calls == [edited]
    train_ds = BEVerseDataset(dataroot, VERSION, small_config(), split=None, train=True)
    calls.clear()
    train_ds.load_sample("bbbb-scene-a-s3")  # training augments afresh every time: nothing is cached
    n_first = len(calls)
    train_ds.load_sample("bbbb-scene-a-s3")
    assert n_first >= 18 and len(calls) - n_first >= 18


def test_load_image_gives_rgb_pixels_that_outlive_the_file(tmp_path):
    from beverse.data.dataset import load_image
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (24, 40, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (24, 40), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    Image.fromarray(gray).save(tmp_path / "gray.png")
    Image.fromarray(rgb).save(tmp_path / "rgb.jpg", quality=90)
    a, g, j = (load_image(tmp_path / n) for n in ("rgb.png", "gray.png", "rgb.jpg"))
    with Image.open(tmp_path / "rgb.jpg") as im:
        jpeg_pixels = np.asarray(im.convert("RGB"))
    for n in ("rgb.png", "gray.png", "rgb.jpg"):
        (tmp_path / n).unlink()  # decoded already: nothing reads the file later
    assert a.mode == g.mode == j.mode == "RGB"
    assert np.array_equal(np.asarray(a), rgb)
    assert np.array_equal(np.asarray(g), np.repeat(gray[..., None], 3, axis=2))
    assert np.array_equal(np.asarray(j), jpeg_pixels)  # a JPEG, decoded whole


def test_sample_info_cache_is_a_bounded_lru(dataroot):
    cfg = get_config("nano")
    ds = BEVerseDataset(dataroot, VERSION, cfg, None, train=False, info_cache=3)
    infos = [ds.info(i) for i in range(len(ds))]
    assert len(ds._infos) == 3 and list(ds._infos) == [ds.sample_tokens[i] for i in range(len(ds) - 3, len(ds))]
    assert ds.info(len(ds) - 1) is infos[-1]  # a hit returns the kept object
    big = BEVerseDataset(dataroot, VERSION, cfg, None, train=False, info_cache=100)
    for i in range(len(big)):
        big.info(i)
    assert len(big._infos) == len(big)


def test_eval_bev_aug_mirrors_the_whole_item(dataroot, present_item):
    """A fixed evaluation mirror (y -> -y): boxes, velocities, extrinsics and the BEV map mirrored together, the
    images untouched, and ``aug_transform`` says so."""
    from beverse.data.augmentation import BevAug

    mirrored = BEVerseDataset(dataroot, VERSION, small_config(), split=None, train=False,
                              eval_bev_aug=BevAug(flip_horizontal=True))
    item = mirrored.load_sample(present_item["meta"]["sample_token"])
    torch.testing.assert_close(item["aug_transform"], torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0])))
    torch.testing.assert_close(item["imgs"], present_item["imgs"], rtol=0, atol=0)
    flip = torch.tensor([1.0, -1.0, 1.0])
    torch.testing.assert_close(item["trans"], present_item["trans"] * flip)
    a, b = present_item["gt_boxes"], item["gt_boxes"]
    assert len(a) == len(b) > 0
    torch.testing.assert_close(b[:, 1], -a[:, 1])
    torch.testing.assert_close(b[:, 8], -a[:, 8])
    torch.testing.assert_close(b[:, [0, 2, 3, 4, 5, 7]], a[:, [0, 2, 3, 4, 5, 7]])
    torch.testing.assert_close(item["semantic_indices"], present_item["semantic_indices"].flip(-2))
