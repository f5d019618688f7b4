"""Tests of the synthetic nuScenes generator (beverse.synth).

A 1-scene x 8-sample dataroot at 352x198 is generated once into a temporary directory. Geometry checks re-derive
every projection from the written tables only (quaternions, calibrations, ego poses), independently of the renderer.
"""
from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely import STRtree
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from beverse.cli import main as cli_main
from beverse.config import CLASS_NAMES
from beverse.synth.agents import simulate_scene
from beverse.synth.geometry import box_corners
from beverse.synth.maps import map_expansion
from beverse.synth.world import build_world
from beverse.synth.writer import GenerateOptions, OutputExistsError, generate_dataset

VERSION = "v1.0-mini"
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
FIELDS = {
    "category": ("token", "name", "description", "index"),
    "attribute": ("token", "name", "description"),
    "visibility": ("token", "level", "description"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "log": ("token", "logfile", "vehicle", "date_captured", "location"),
    "map": ("token", "log_tokens", "category", "filename"),
    "scene": ("token", "name", "description", "log_token", "nbr_samples", "first_sample_token", "last_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "filename", "fileformat",
                    "width", "height", "timestamp", "is_key_frame", "prev", "next"),
    "sample_annotation": ("token", "sample_token", "instance_token", "attribute_tokens", "visibility_token",
                          "translation", "size", "rotation", "num_lidar_pts", "num_radar_pts", "prev", "next"),
    "instance": ("token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"),
}
MAP_LIST_KEYS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                 "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                 "lane_connector")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NAME_TO_CLASS = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
    "vehicle.bus.rigid": "bus", "vehicle.bus.bendy": "bus", "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
}


# ------------------------------------------------------------------------------------------------ helpers


def quat_to_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose(rec: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(rec["rotation"])
    m[:3, 3] = rec["translation"]
    return m


def corners_global(ann: dict) -> np.ndarray:
    """(8, 3) box corners, nuScenes order (front face first), from the annotation record only."""
    w, l, h = ann["size"]
    x = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    return (quat_to_matrix(ann["rotation"]) @ np.stack([x, y, z])).T + ann["translation"]


# faces of the nuScenes corner order: (corner indices, outward axis sign in the box frame)
BOX_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 3, 7, 4), (1, 2, 6, 5), (0, 1, 5, 4), (2, 3, 7, 6))


class Dataset:
    def __init__(self, root: Path):
        self.root = root
        self.t = {name: json.loads((root / VERSION / f"{name}.json").read_text()) for name in TABLES}
        self.by = {name: {r["token"]: r for r in rows} for name, rows in self.t.items()}
        self.sensor_channel = {r["token"]: r["channel"] for r in self.t["sensor"]}

    def channel(self, sd: dict) -> str:
        return self.sensor_channel[self.by["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]]

    def keyframes(self, sample_token: str) -> dict[str, dict]:
        return {self.channel(sd): sd for sd in self.t["sample_data"]
                if sd["sample_token"] == sample_token and sd["is_key_frame"]}

    def global_to_camera(self, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        cs = self.by["calibrated_sensor"][sd["calibrated_sensor_token"]]
        ego = pose(self.by["ego_pose"][sd["ego_pose_token"]])
        return np.linalg.inv(ego @ pose(cs)), np.array(cs["camera_intrinsic"])


def generate(root: Path, samples: int, size: tuple[int, int], seed: int = 7) -> Path:
    generate_dataset(GenerateOptions(out=root, n_scenes=1, samples_per_scene=samples, seed=seed, image_size=size))
    return root


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return Dataset(generate(tmp_path_factory.mktemp("synth"), 8, (352, 198)))


# ------------------------------------------------------------------------------------------------ tables


def test_tables_have_the_devkit_fields(ds: Dataset) -> None:
    for name, fields in FIELDS.items():
        assert ds.t[name], f"{name} is empty"
        for rec in ds.t[name]:
            missing = [f for f in fields if f not in rec]
            assert not missing, f"{name} record lacks {missing}"
    assert [v["token"] for v in ds.t["visibility"]] == ["1", "2", "3", "4"]
    assert len(ds.t["category"]) == 23 and {NAME_TO_CLASS.get(c["name"]) for c in ds.t["category"]} >= set(CLASS_NAMES)
    assert {a["name"] for a in ds.t["attribute"]} == {
        "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
        "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving"}
    assert {s["channel"] for s in ds.t["sensor"]} == set(CAMERAS) | {"LIDAR_TOP"}
    for cs in ds.t["calibrated_sensor"]:
        cam = ds.sensor_channel[cs["sensor_token"]] != "LIDAR_TOP"
        assert (np.array(cs["camera_intrinsic"]).shape == (3, 3)) if cam else cs["camera_intrinsic"] == []
    for ann in ds.t["sample_annotation"]:
        assert len(ann["attribute_tokens"]) <= 1 and ann["num_radar_pts"] == 0
    assert all(log["location"] == "boston-seaport" for log in ds.t["log"])
    assert (ds.root / ds.t["map"][0]["filename"]).is_file()
    splits = json.loads((ds.root / VERSION / "splits.json").read_text())
    assert sorted(splits["synth_train"] + splits["synth_val"]) == sorted(s["name"] for s in ds.t["scene"])
    assert ds.t["scene"][0]["name"] == "scene-0061" and ds.t["scene"][0]["description"].startswith("SYNTHETIC")
    for loc in ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown"):
        m = json.loads((ds.root / "maps" / "expansion" / f"{loc}.json").read_text())
        assert m["version"] == "1.3" and all(k in m for k in MAP_LIST_KEYS + ("canvas_edge", "arcline_path_3",
                                                                               "connectivity"))
    m = json.loads((ds.root / "maps" / "expansion" / "boston-seaport.json").read_text())
    for layer in ("lane", "lane_divider", "road_divider", "ped_crossing", "road_segment", "drivable_area",
                  "walkway", "lane_connector"):
        assert m[layer], f"map layer {layer} is empty"


def test_tokens_are_referentially_consistent(ds: Dataset) -> None:
    by = ds.by
    for sd in ds.t["sample_data"]:
        assert sd["sample_token"] in by["sample"] and sd["ego_pose_token"] in by["ego_pose"]
        assert by["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"] in by["sensor"]
        for key in ("prev", "next"):
            if sd[key]:
                other = by["sample_data"][sd[key]]
                assert ds.channel(other) == ds.channel(sd)
                assert other["prev" if key == "next" else "next"] == sd["token"]
        f = ds.root / sd["filename"]
        assert f.is_file()
        if sd["fileformat"] == "jpg":
            img = cv2.imread(str(f))
            assert img.shape[:2] == (sd["height"], sd["width"])
            depth = ds.root / "depth" / ds.channel(sd) / (Path(sd["filename"]).stem + ".png")
            d = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
            assert d.dtype == np.uint16 and d.shape == img.shape[:2]
        else:
            assert f.name.endswith(".pcd.bin") and f.stat().st_size % 20 == 0 and f.stat().st_size > 0
    for s in ds.t["sample"]:
        assert s["scene_token"] in by["scene"]
        assert sorted(ds.keyframes(s["token"])) == sorted(CAMERAS + ("LIDAR_TOP",))
    scene = ds.t["scene"][0]
    chain, tok = [], scene["first_sample_token"]
    while tok:
        chain.append(tok)
        tok = by["sample"][tok]["next"]
    assert len(chain) == scene["nbr_samples"] == len(ds.t["sample"]) and chain[-1] == scene["last_sample_token"]
    assert scene["log_token"] in by["log"] and all(lt in ds.t["map"][0]["log_tokens"] for lt in by["log"])
    for ann in ds.t["sample_annotation"]:
        assert ann["sample_token"] in by["sample"] and ann["instance_token"] in by["instance"]
        assert ann["visibility_token"] in by["visibility"]
        assert all(a in by["attribute"] for a in ann["attribute_tokens"])
    for inst in ds.t["instance"]:
        assert inst["category_token"] in by["category"]
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            a = by["sample_annotation"][tok]
            assert a["instance_token"] == inst["token"]
            if chain:
                prev = by["sample_annotation"][chain[-1]]
                assert a["prev"] == prev["token"]
                # consecutive keyframes: no gaps in an instance chain
                assert by["sample"][prev["sample_token"]]["next"] == a["sample_token"]
            chain.append(tok)
            tok = a["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]


def test_keyframes_at_2hz(ds: Dataset) -> None:
    ts = [s["timestamp"] for s in ds.t["sample"]]
    assert np.all(np.diff(ts) == 500_000)
    for sd in ds.t["sample_data"]:
        assert sd["timestamp"] == ds.by["sample"][sd["sample_token"]]["timestamp"]
        assert ds.by["ego_pose"][sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]


def test_annotations_are_plausible(ds: Dataset) -> None:
    attr = {a["token"]: a["name"] for a in ds.t["attribute"]}
    cat = {c["token"]: c["name"] for c in ds.t["category"]}
    names = set()
    for ann in ds.t["sample_annotation"]:
        name = cat[ds.by["instance"][ann["instance_token"]]["category_token"]]
        names.add(name)
        a = attr[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else None
        prefix = {"vehicle.bicycle": "cycle.", "vehicle.motorcycle": "cycle."}.get(name, name.split(".")[0] + ".")
        if name.startswith("movable_object"):
            assert a is None
        else:
            assert a is not None and a.startswith(prefix.replace("human.", "pedestrian.")), (name, a)
        assert abs(ann["translation"][2] - ann["size"][2] / 2) < 1e-3  # standing on the ground
    assert {"vehicle.car", "human.pedestrian.adult"} <= names
    pts = np.array([a["num_lidar_pts"] for a in ds.t["sample_annotation"]])
    vis = np.array([int(a["visibility_token"]) for a in ds.t["sample_annotation"]])
    assert (pts > 0).mean() > 0.5 and (vis == 4).any()
    assert pts[vis == 4].mean() > pts[vis == 1].mean()  # well visible boxes get more LiDAR hits


# ------------------------------------------------------------------------------------------------ geometry


def _corner_agreement(ds: Dataset, shift: float = 0.0) -> tuple[float, int, float, float]:
    """Over the camera-facing top corners of all GT boxes (1-50 m, inside the image): the fraction at which the
    rendered depth image shows a surface at the corner's depth (3x3 neighbourhood), their count, the fraction
    "seen through" (every pixel around the corner farther than the corner), and the agreement fraction for
    visibility-4 boxes. Top corners are used because bottom corners touch the ground, whose depth is the same.
    ``shift`` moves every box sideways by that many metres (negative control)."""
    agree = total = through = 0
    agree4 = total4 = 0
    for s in ds.t["sample"]:
        anns = [a for a in ds.t["sample_annotation"] if a["sample_token"] == s["token"]]
        for ch, sd in ds.keyframes(s["token"]).items():
            if ch == "LIDAR_TOP":
                continue
            g2c, k = ds.global_to_camera(sd)
            depth = cv2.imread(str(ds.root / "depth" / ch / (Path(sd["filename"]).stem + ".png")),
                               cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
            depth[depth == 0] = np.inf
            h, w = depth.shape
            for ann in anns:
                c = corners_global(ann)
                if shift:
                    rot = quat_to_matrix(ann["rotation"])
                    c = c + rot[:, 1] * shift
                cc = c @ g2c[:3, :3].T + g2c[:3, 3]
                facing = np.zeros(8, bool)
                centre = cc.mean(axis=0)
                for face in BOX_FACES:
                    fc = cc[list(face)].mean(axis=0)
                    normal = fc - centre
                    if normal @ fc < 0:  # outward normal points at the camera
                        facing[list(face)] = True
                top = np.array([1, 1, 0, 0, 1, 1, 0, 0], bool)
                for i in np.nonzero(top & facing & (cc[:, 2] > 1.0) & (cc[:, 2] < 50.0))[0]:
                    u, v, _ = k @ (cc[i] / cc[i, 2])
                    ui, vi = int(round(u)), int(round(v))
                    if not (1 <= ui < w - 1 and 1 <= vi < h - 1):
                        continue
                    patch = depth[vi - 1:vi + 2, ui - 1:ui + 2]
                    tol = 0.05 * cc[i, 2] + 0.15
                    hit = bool((np.abs(patch - cc[i, 2]) < tol).any())
                    agree += hit
                    total += 1
                    through += bool(patch.min() > cc[i, 2] + tol)
                    if ann["visibility_token"] == "4":
                        agree4 += hit
                        total4 += 1
    return agree / max(total, 1), total, through / max(total, 1), (agree4 / max(total4, 1) if total4 else -1.0)


def test_box_corners_project_onto_rendered_boxes(ds: Dataset) -> None:
    frac, n, through, frac4 = _corner_agreement(ds)
    assert n > 200
    # occluded corners legitimately show a nearer surface; none may show a farther one
    assert frac > 0.65, f"only {frac:.2f} of {n} facing top corners have a surface at their depth"
    assert through < 0.02, f"{through:.3f} of the corners are seen through"
    assert frac4 > 0.95, f"boxes with visibility 4 agree only at {frac4:.2f} of their corners"
    shifted, _, shifted_through, _ = _corner_agreement(ds, shift=1.5)
    assert shifted < 0.5 and shifted_through > 0.2, "a 1.5 m sideways shift must break the agreement"


def test_map_dividers_project_onto_painted_markings(ds: Dataset) -> None:
    m = json.loads((ds.root / "maps" / "expansion" / "boston-seaport.json").read_text())
    nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    lines = {ln["token"]: np.array([nodes[t] for t in ln["node_tokens"]]) for ln in m["line"]}

    def dense(layer: str) -> np.ndarray:
        pts = []
        for rec in m[layer]:
            p = lines[rec["line_token"]]
            for a, b in zip(p[:-1], p[1:]):
                t = np.linspace(0, 1, max(int(np.hypot(*(b - a)) / 0.1), 1), endpoint=False)[:, None]
                pts.append(a * (1 - t) + b * t)
        return np.concatenate(pts)

    results = {}
    for layer in ("lane_divider", "road_divider"):
        pts = dense(layer)
        on, off = [], []
        for s in ds.t["sample"]:
            sd = ds.keyframes(s["token"])["CAM_FRONT"]
            g2c, k = ds.global_to_camera(sd)
            img = cv2.imread(str(ds.root / sd["filename"]))[:, :, ::-1].astype(np.float64)
            depth = cv2.imread(str(ds.root / "depth" / "CAM_FRONT" / (Path(sd["filename"]).stem + ".png")),
                               cv2.IMREAD_UNCHANGED) / 1000.0
            ego = pose(ds.by["ego_pose"][sd["ego_pose_token"]])
            local = (pts - ego[:2, 3]) @ ego[:2, :2]  # ego frame (x forward, y left)
            sel = (local[:, 0] > 5) & (local[:, 0] < 20) & (np.abs(local[:, 1]) < 8)
            for p, lat_dir in zip(pts[sel], [ego[:2, 1]] * int(sel.sum())):
                for dst, q in ((on, p), (off, p + lat_dir * 0.9)):
                    c = g2c[:3, :3] @ np.array([q[0], q[1], 0.0]) + g2c[:3, 3]
                    u, v, _ = k @ (c / c[2])
                    ui, vi = int(round(u)), int(round(v))
                    if not (1 <= ui < img.shape[1] - 1 and 1 <= vi < img.shape[0] - 1):
                        continue
                    if abs(depth[vi, ui] - c[2]) > 0.1 * c[2]:
                        continue  # occluded by an object: not the ground
                    patch = img[vi - 1:vi + 2, ui - 1:ui + 2].reshape(-1, 3)
                    white = patch.min(axis=1).max()  # bright in all channels
                    yellow = ((patch[:, 0] + patch[:, 1]) / 2 - patch[:, 2]).max()
                    dst.append((white, yellow))
        results[layer] = (np.array(on).reshape(-1, 2), np.array(off).reshape(-1, 2))
    tested = 0
    on, off = results["lane_divider"]
    if len(on) >= 20 and len(off) >= 20:  # dashed white: 3 m painted every 8 m
        assert (on[:, 0] > 150).mean() > 0.25 and (off[:, 0] > 150).mean() < 0.05
        tested += 1
    on, off = results["road_divider"]
    if len(on) >= 20 and len(off) >= 20:  # solid double yellow
        assert (on[:, 1] > 50).mean() > 0.8 and (off[:, 1] > 50).mean() < 0.05
        tested += 1
    assert tested >= 1, "no divider in front of the camera"


# ------------------------------------------------------------------------------------------------ determinism, world


def test_same_seed_gives_identical_tables(tmp_path: Path) -> None:
    a = generate(tmp_path / "a", 3, (176, 99))
    b = generate(tmp_path / "b", 3, (176, 99))
    files = sorted(p.relative_to(a) for p in a.rglob("*.json"))
    assert len(files) == len(TABLES) + 1 + 4
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    jpg = sorted(a.glob("samples/CAM_FRONT/*.jpg"))[0].relative_to(a)
    assert (a / jpg).read_bytes() == (b / jpg).read_bytes()
    assert map_expansion(build_world(7)) != map_expansion(build_world(8))
    with pytest.raises(OutputExistsError):  # never writes over an existing dataset silently
        generate(a, 3, (176, 99))


def test_generate_command(tmp_path: Path) -> None:
    out = tmp_path / "root"
    args = ["generate", "--out", str(out), "--scenes", "1", "--samples-per-scene", "2", "--seed", "5",
            "--image-size", "96x54", "--lidar-beams", "8", "--lidar-azimuths", "90"]
    assert cli_main(args) == 0
    sd = json.loads((out / VERSION / "sample_data.json").read_text())
    assert len(sd) == 2 * 7 and {r["width"] for r in sd if r["fileformat"] == "jpg"} == {96}
    assert cli_main(args) == 1  # exists
    stale = out / "samples" / "CAM_FRONT" / "stale.jpg"
    stale.write_bytes(b"x")
    assert cli_main(args[:-4] + ["--seed", "6", "--overwrite"]) == 0
    assert stale.exists()  # files that are not ours are kept
    names = {r["filename"] for r in json.loads((out / VERSION / "sample_data.json").read_text())}
    on_disk = {str(p.relative_to(out)) for p in (out / "samples").rglob("*") if p.is_file()}
    assert on_disk == names | {"samples/CAM_FRONT/stale.jpg"}  # the seed-5 files were removed
    assert cli_main(["generate", "--out", str(out), "--image-size", "wide"]) == 2  # argparse's usage error


def test_scene_has_all_classes_and_agents_stay_on_their_surfaces() -> None:
    world = build_world(3)
    sim = simulate_scene(world, 0, 40, 3)
    near_ego = [a for a in sim.agents if np.hypot(*(a.states[:, :2] - sim.ego[:, :2]).T).min() < 50.0]
    assert {NAME_TO_CLASS[a.category] for a in near_ego} == set(CLASS_NAMES)
    road = Polygon(world.network_rect, [b for b in world.blocks]).buffer(0.05)
    moving_cars = [a for a in sim.agents if a.mode == "moving" and a.category == "vehicle.car"]
    assert moving_cars
    for a in moving_cars:
        assert all(road.contains(Point(*xy)) for xy in a.states[:, :2])
        assert np.all(np.abs(np.diff(a.states[:, :2], axis=0)).sum(axis=1) <= 14.0 * 0.5)  # <= 14 m/s (L1 bound)
    people = [a for a in sim.agents if a.category.startswith("human")]
    assert people
    allowed = unary_union([Polygon(w.exterior, list(w.holes)) for w in world.walkways]
                          + [Polygon(c.polygon) for c in world.crossings]).buffer(0.3)
    for a in people:  # on sidewalks and zebra crossings; construction workers inside their zone on the road
        area = road if a.category.endswith("construction_worker") else allowed
        assert all(area.contains(Point(*xy)) for xy in a.states[:, :2]), a.key
    # vehicles (moving or parked) do not drive into anything; pedestrians may brush past each other
    overlaps = 0
    for k in range(0, 40, 2):
        polys = [Polygon(box_corners(np.array([[*a.states[k, :2], 0.0]]), a.size[None], a.states[k, 2:3])[0][
            [2, 3, 7, 6], :2]) for a in sim.agents]
        tree = STRtree(polys)
        for i, p in enumerate(polys):
            for j in tree.query(p):
                if j > i and (sim.agents[i].category.startswith("vehicle") or
                              sim.agents[j].category.startswith("vehicle")):
                    overlaps += p.intersection(polys[j]).area > 0.05
    assert overlaps <= 3, f"{overlaps} vehicle overlaps"
    ego_step = np.hypot(*np.diff(sim.ego[:, :2], axis=0).T)
    assert ego_step.max() < 7.0 and ego_step.sum() > 20.0  # the ego drives at a plausible speed
    assert all(road.contains(Point(*xy)) for xy in sim.ego[:, :2])


# ------------------------------------------------------------------------------------------------ devkit cross-check


def _import_devkit():
    try:
        import sklearn.metrics  # noqa: F401
    except ImportError:  # the devkit imports sklearn at module top only for one renderer: stub it
        names = ("sklearn", "sklearn.metrics", "sklearn.metrics.pairwise")
        sk, metrics, pairwise = (types.ModuleType(n) for n in names)
        pairwise.euclidean_distances = lambda *a, **k: (_ for _ in ()).throw(NotImplementedError("sklearn stub"))
        sk.metrics, metrics.pairwise = metrics, pairwise
        sys.modules.update({"sklearn": sk, "sklearn.metrics": metrics, "sklearn.metrics.pairwise": pairwise})
    try:
        from nuscenes.map_expansion.map_api import NuScenesMap
        from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        pytest.skip(f"nuscenes-devkit not importable ({exc}); install with "
                    "`pip install --no-deps nuscenes-devkit==1.2.0` plus pyquaternion cachetools matplotlib "
                    "descartes shapely")
    return NuScenes, NuScenesMap


def test_official_devkit_reads_the_dataroot(ds: Dataset) -> None:
    NuScenes, NuScenesMap = _import_devkit()
    nusc = NuScenes(version=VERSION, dataroot=str(ds.root), verbose=False)
    assert len(nusc.sample) == len(ds.t["sample"]) and len(nusc.sample_annotation) == len(ds.t["sample_annotation"])
    for s in ds.t["sample"]:
        rec = nusc.get("sample", s["token"])
        assert rec["anns"] == [a["token"] for a in ds.t["sample_annotation"] if a["sample_token"] == s["token"]]
        kf = ds.keyframes(s["token"])
        assert {ch: sd["token"] for ch, sd in kf.items()} == rec["data"]
        sd = kf["CAM_FRONT"]
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        assert np.allclose(ep["translation"], ds.by["ego_pose"][sd["ego_pose_token"]]["translation"])
        _, boxes, k = nusc.get_sample_data(sd["token"])
        g2c, k_ours = ds.global_to_camera(sd)
        assert np.allclose(k, k_ours)
        for box in boxes:
            ours = corners_global(ds.by["sample_annotation"][box.token]) @ g2c[:3, :3].T + g2c[:3, 3]
            assert np.allclose(box.corners().T, ours, atol=1e-6)
    ann = next(a for a in ds.t["sample_annotation"] if a["prev"] and a["next"])
    prev, nxt = ds.by["sample_annotation"][ann["prev"]], ds.by["sample_annotation"][ann["next"]]
    dt = (ds.by["sample"][nxt["sample_token"]]["timestamp"] - ds.by["sample"][prev["sample_token"]]["timestamp"]) / 1e6
    expected = (np.array(nxt["translation"]) - prev["translation"]) / dt
    assert np.allclose(nusc.box_velocity(ann["token"]), expected)

    nmap = NuScenesMap(dataroot=str(ds.root), map_name="boston-seaport")
    ours = json.loads((ds.root / "maps" / "expansion" / "boston-seaport.json").read_text())
    for layer in MAP_LIST_KEYS:
        assert len(getattr(nmap, layer)) == len(ours[layer]), layer
    ego = ds.by["ego_pose"][ds.keyframes(ds.t["sample"][0]["token"])["LIDAR_TOP"]["ego_pose_token"]]
    x, y = ego["translation"][:2]
    assert nmap.layers_on_point(x, y)["drivable_area"] != ""
    mask = nmap.get_map_mask((x, y, 30, 60), 0.0, ["drivable_area", "walkway"], (200, 400))
    assert mask.shape == (2, 200, 400) and mask[0, 100, 200] == 1 and mask[1, 100, 200] == 0
    lane = nmap.get_closest_lane(x, y, radius=5)
    assert lane in {rec["token"] for rec in ours["lane"] + ours["lane_connector"]}
    poses = np.array(nmap.discretize_lanes([lane], 0.5)[lane])
    assert np.min(np.hypot(poses[:, 0] - x, poses[:, 1] - y)) < 1.0  # the ego drives on a lane centre line
    nodes = {n["token"]: (n["x"], n["y"]) for n in ours["node"]}
    patch = (x - 40, y - 40, x + 40, y + 40)
    found = nmap.get_records_in_patch(patch, ["lane_divider", "road_divider"], mode="intersect")
    for layer in ("lane_divider", "road_divider"):
        expect = {rec["token"] for rec in ours[layer]
                  if any(patch[0] <= nodes[t][0] <= patch[2] and patch[1] <= nodes[t][1] <= patch[3]
                         for t in next(ln for ln in ours["line"] if ln["token"] == rec["line_token"])["node_tokens"])}
        assert set(found[layer]) == expect, layer
