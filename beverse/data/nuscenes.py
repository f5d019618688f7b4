"""A thin nuScenes v1.0 table reader with the devkit's semantics (no devkit dependency).

What it reproduces from ``nuscenes-devkit`` 1.2:

* the 13 JSON tables under ``<dataroot>/<version>/``, indexed by token;
* ``sample['data'][channel]``: built from the ``is_key_frame`` sample_data records only (file order, the last one
  wins), and ``sample['anns']`` (sample_annotation file order);
* ``box_velocity``: centred difference over prev/next annotations (one-sided at the ends of a track), NaN when the
  track has a single annotation or the time gap exceeds 1.5 s (3 s when centred); global frame, m/s;
* scenes as the sample linked list from ``first_sample_token``; split membership by scene name from the mini split
  lists built in here and from ``<dataroot>/<version>/splits.json``.

On top of the tables, :func:`build_sample_info` produces the mmdet3d/BEVerse "info" of one keyframe (docs/PAPER_TO_CODE.md §7.1): the
LIDAR_TOP keyframe's ego pose and calibration, per camera the camera -> LiDAR transform (through the camera's own
ego pose), and the annotations as 7-dim LiDAR-frame boxes ``(x, y, z_centre, w, l, h, -yaw_nus - pi/2)`` exactly as
the devkit's ``get_sample_data`` + mmdet3d's converter compute them.

Conventions: quaternions are (w, x, y, z); rotation matrices act on column vectors (``p_dst = R p_src + t``);
metres, seconds (timestamps in the tables are microseconds).

Every missing or corrupt table, record field, calibration or file raises :class:`DataError` naming the file.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from beverse.config import CAMERA_NAMES, CLASS_NAMES

__all__ = [
    "DataError",
    "TABLE_NAMES",
    "LIDAR_CHANNEL",
    "CATEGORY_TO_CLASS",
    "MINI_SPLITS",
    "TableReader",
    "NuScenesTables",
    "check_records",
    "REQUIRED_FIELDS",
    "CameraInfo",
    "SampleInfo",
    "build_sample_info",
    "quaternion_to_matrix",
    "quaternion_yaw",
    "pose_matrix",
    "category_to_label",
    "load_json",
    "depth_path_for",
]

TABLE_NAMES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
"""The 13 tables the devkit opens (all must exist; ``map`` must be non-empty)."""

LIDAR_CHANNEL = "LIDAR_TOP"

# Fields read by this reader, per table (a record missing one of these is reported as corrupt).
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "category": ("token", "name"),
    "attribute": ("token", "name"),
    "visibility": ("token",),
    "instance": ("token", "category_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "log": ("token", "location"),
    "scene": ("token", "name", "log_token", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "filename",
                    "timestamp", "is_key_frame"),
    "sample_annotation": ("token", "sample_token", "instance_token", "visibility_token", "attribute_tokens",
                          "translation", "size", "rotation", "prev", "next"),
    "map": ("token", "log_tokens"),
}

CATEGORY_TO_CLASS: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
"""nuScenes category name -> detection class name (mmdet3d ``NameMapping``); other categories are ignored (-1)."""

MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077",
                   "scene-1094", "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}
"""The devkit's predefined mini splits (scene names). Other splits come from ``splits.json``."""

SPLITS_FILE = "splits.json"


class DataError(RuntimeError):
    """A dataset file (table, image, calibration, map) is missing or corrupt; the message names the file."""


def category_to_label(category_name: str, class_names: Sequence[str] = CLASS_NAMES) -> int:
    """Global class index of a nuScenes category name (``CATEGORY_TO_CLASS``), or -1 if not a detection class."""
    cls = CATEGORY_TO_CLASS.get(category_name)
    return class_names.index(cls) if cls in class_names else -1


# ----------------------------------------------------------------------------------------------------------------
# Quaternions and poses
# ----------------------------------------------------------------------------------------------------------------

def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix [3, 3] (column-vector convention). Normalises first."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=np.float64)


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z) with w >= 0."""
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    return qa if qa[0] >= 0 else -qa


def quaternion_yaw_pitch_roll_yaw(q: Sequence[float]) -> float:
    """The yaw of pyquaternion's ``yaw_pitch_roll`` (z-y'-x'' intrinsic Tait-Bryan), radians.

    This is what the devkit's ``Box.orientation.yaw_pitch_roll[0]`` returns and what mmdet3d's converter stores;
    for a yaw-only quaternion it equals :func:`quaternion_yaw`.
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))


def quaternion_yaw(q: Sequence[float]) -> float:
    """Devkit ``quaternion_yaw``: heading of the rotated x axis projected on the xy plane, radians."""
    r = quaternion_to_matrix(q)
    return math.atan2(r[1, 0], r[0, 0])


def pose_matrix(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """Homogeneous [4, 4] of (translation [3] m, quaternion (w, x, y, z)): maps child -> parent coordinates."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


# ----------------------------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------------------------

def load_json(path: Path) -> Any:
    if not path.is_file():
        raise DataError(f"missing file: {path}")
    try:
        with path.open("r", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"corrupt JSON file {path}: {exc}") from exc


class TableReader:
    """What the readers of a version directory share: devkit semantics on top of a few primitives.

    A subclass provides :meth:`get` (record by token), :meth:`table` (records in file order), the key-frame map
    ``sample['data']`` (:meth:`_keyframes`) and ``sample['anns']`` (:meth:`_annotations`). Everything else (scene
    lists, splits, ``box_velocity``, calibration and pose look-ups) is implemented once, here, on those primitives.
    :class:`NuScenesTables` reads the JSON tables into memory; :class:`beverse.data.index.IndexedTables` serves the
    same records from a memory-mapped columnar index.
    """

    dataroot: Path
    version: str
    table_root: Path

    # -- primitives (subclasses) -------------------------------------------------------------------------------

    def get(self, table: str, token: str, referrer: str | None = None) -> dict[str, Any]:
        """Record of ``table`` with ``token``; raises DataError naming the table file if absent."""
        raise NotImplementedError

    def table(self, name: str) -> list[dict[str, Any]]:
        """All records of a table, in file order."""
        raise NotImplementedError

    def _keyframes(self, sample_token: str) -> dict[str, str]:
        """``sample['data']`` of a known sample: channel -> key-frame sample_data token."""
        raise NotImplementedError

    def _annotations(self, sample_token: str) -> list[str]:
        """``sample['anns']`` of a known sample (annotation file order)."""
        raise NotImplementedError

    # -- shared ------------------------------------------------------------------------------------------------

    def table_path(self, name: str) -> Path:
        return self.table_root / f"{name}.json"

    def _missing(self, table: str, token: str, referrer: str | None) -> DataError:
        via = f" (referenced from {self.table_path(referrer).name})" if referrer else ""
        return DataError(f"corrupt table {self.table_path(table)}: no record with token {token!r}{via}")

    def sample_data_token(self, sample_token: str, channel: str) -> str:
        """Token of the key-frame sample_data of ``channel`` for a sample (devkit ``sample['data'][channel]``)."""
        try:
            return self._keyframes(sample_token)[channel]
        except KeyError:
            raise DataError(f"corrupt table {self.table_path('sample_data')}: sample {sample_token} has no "
                            f"key frame for channel {channel}") from None

    def channels_of(self, sample_token: str) -> dict[str, str]:
        """``sample['data']``: channel -> key-frame sample_data token."""
        self.get("sample", sample_token)
        return dict(self._keyframes(sample_token))

    def annotation_tokens(self, sample_token: str) -> list[str]:
        """``sample['anns']`` (file order)."""
        self.get("sample", sample_token)
        return list(self._annotations(sample_token))

    def ego_pose_of(self, sd_token: str) -> dict[str, Any]:
        sd = self.get("sample_data", sd_token)
        return self.get("ego_pose", sd["ego_pose_token"], referrer="sample_data")

    def calibration_of(self, sd_token: str) -> dict[str, Any]:
        sd = self.get("sample_data", sd_token)
        return self.get("calibrated_sensor", sd["calibrated_sensor_token"], referrer="sample_data")

    def category_name(self, ann: dict[str, Any]) -> str:
        inst = self.get("instance", ann["instance_token"], referrer="sample_annotation")
        return self.get("category", inst["category_token"], referrer="instance")["name"]

    def attribute_names(self, ann: dict[str, Any]) -> list[str]:
        return [self.get("attribute", t, referrer="sample_annotation")["name"] for t in ann["attribute_tokens"]]

    def scene_location(self, scene_token: str) -> str:
        """Map location (``log.location``) of a scene."""
        scene = self.get("scene", scene_token)
        return self.get("log", scene["log_token"], referrer="scene")["location"]

    def scene_sample_tokens(self, scene_token: str) -> list[str]:
        """Sample tokens of a scene in linked-list order from ``first_sample_token``."""
        scene = self.get("scene", scene_token)
        tokens: list[str] = []
        token = scene["first_sample_token"]
        seen: set[str] = set()
        while token:
            if token in seen:
                raise DataError(f"corrupt table {self.table_path('sample')}: cycle in the sample list of scene "
                                f"{scene['name']}")
            seen.add(token)
            rec = self.get("sample", token, referrer="scene")
            if rec["scene_token"] != scene_token:
                raise DataError(f"corrupt table {self.table_path('sample')}: sample {token} is linked from scene "
                                f"{scene['name']} but belongs to scene {rec['scene_token']}")
            tokens.append(token)
            token = rec["next"]
        return tokens

    def box_velocity(self, ann_token: str, max_time_diff: float = 1.5) -> np.ndarray:
        """Devkit ``box_velocity``: global-frame velocity [3] m/s of an annotation, NaN if not estimable."""
        cur = self.get("sample_annotation", ann_token)
        has_prev, has_next = cur["prev"] != "", cur["next"] != ""
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = self.get("sample_annotation", cur["prev"], "sample_annotation") if has_prev else cur
        last = self.get("sample_annotation", cur["next"], "sample_annotation") if has_next else cur
        pos_diff = np.asarray(last["translation"], dtype=np.float64) - np.asarray(first["translation"], np.float64)
        t_last = 1e-6 * self.get("sample", last["sample_token"], "sample_annotation")["timestamp"]
        t_first = 1e-6 * self.get("sample", first["sample_token"], "sample_annotation")["timestamp"]
        time_diff = t_last - t_first
        if has_next and has_prev:
            max_time_diff *= 2
        if time_diff > max_time_diff:
            return np.full(3, np.nan)
        return pos_diff / time_diff

    def splits(self) -> dict[str, tuple[str, ...]]:
        """Split name -> scene names: the predefined mini splits plus ``<version>/splits.json`` if present."""
        out: dict[str, tuple[str, ...]] = dict(MINI_SPLITS)
        path = self.table_root / SPLITS_FILE
        if path.exists():
            data = load_json(path)
            if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
                raise DataError(f"corrupt splits file {path}: expected {{split name: [scene names]}}")
            out.update({k: tuple(v) for k, v in data.items()})
        return out

    def scenes_of_split(self, split: str | None) -> list[str]:
        """Scene tokens (table order) belonging to ``split`` (all scenes if None)."""
        scenes = self.table("scene")
        if split is None:
            return [s["token"] for s in scenes]
        splits = self.splits()
        if split not in splits:
            raise DataError(f"unknown split {split!r}: not in the mini splits nor in "
                            f"{self.table_root / SPLITS_FILE} (known: {', '.join(sorted(splits))})")
        names = set(splits[split])
        return [s["token"] for s in scenes if s["name"] in names]


def check_records(path: Path, records: Any, required: Sequence[str], offset: int = 0) -> None:
    """DataError naming ``path`` unless ``records`` is a list of objects that all hold the ``required`` fields.

    ``offset``: index of ``records[0]`` in the table (for the record numbers in the messages)."""
    if not isinstance(records, list):
        raise DataError(f"corrupt table {path}: expected a JSON list of records")
    for i, rec in enumerate(records, start=offset):
        if not isinstance(rec, dict):
            raise DataError(f"corrupt table {path}: record {i} is not an object")
        missing = [k for k in required if k not in rec]
        if missing:
            raise DataError(f"corrupt table {path}: record {i} lacks field(s) {', '.join(missing)}")


class NuScenesTables(TableReader):
    """The nuScenes tables of one version directory read into memory, with the devkit's token indexes and reverse
    indexes (the plain reader; :func:`beverse.data.index.open_tables` serves the same from an on-disk index).

    Args:
        dataroot: dataset root (contains ``<version>/``, ``samples/``, ``maps/``).
        version: version directory name (any string, e.g. ``v1.0-mini``).
    """

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_root = self.dataroot / version
        if not self.table_root.is_dir():
            raise DataError(f"missing table directory: {self.table_root}")
        self._tables: dict[str, list[dict[str, Any]]] = {}
        self._index: dict[str, dict[str, dict[str, Any]]] = {}
        for name in TABLE_NAMES:
            self._load_table(name)
        if not self._tables["map"]:
            raise DataError(f"corrupt table {self.table_path('map')}: the map table is empty")
        self._build_reverse_index()

    # -- loading -----------------------------------------------------------------------------------------------

    def _load_table(self, name: str) -> None:
        path = self.table_path(name)
        records = load_json(path)
        check_records(path, records, REQUIRED_FIELDS[name])
        self._tables[name] = records
        self._index[name] = {rec["token"]: rec for rec in records}

    def _build_reverse_index(self) -> None:
        # sample['data'] from key frames only, sample['anns'] in annotation file order (devkit semantics).
        self._sample_data: dict[str, dict[str, str]] = {t: {} for t in self._index["sample"]}
        self._sample_anns: dict[str, list[str]] = {t: [] for t in self._index["sample"]}
        self._sd_channel: dict[str, str] = {}
        for sd in self._tables["sample_data"]:
            cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"], referrer="sample_data")
            sensor = self.get("sensor", cs["sensor_token"], referrer="calibrated_sensor")
            self._sd_channel[sd["token"]] = sensor["channel"]
            if sd["is_key_frame"]:
                if sd["sample_token"] not in self._sample_data:
                    raise DataError(f"corrupt table {self.table_path('sample_data')}: record {sd['token']} refers "
                                    f"to unknown sample {sd['sample_token']}")
                self._sample_data[sd["sample_token"]][sensor["channel"]] = sd["token"]
        for ann in self._tables["sample_annotation"]:
            if ann["sample_token"] not in self._sample_anns:
                raise DataError(f"corrupt table {self.table_path('sample_annotation')}: record {ann['token']} "
                                f"refers to unknown sample {ann['sample_token']}")
            self._sample_anns[ann["sample_token"]].append(ann["token"])

    # -- access ------------------------------------------------------------------------------------------------

    def table(self, name: str) -> list[dict[str, Any]]:
        return self._tables[name]

    def get(self, table: str, token: str, referrer: str | None = None) -> dict[str, Any]:
        try:
            return self._index[table][token]
        except KeyError:
            raise self._missing(table, token, referrer) from None

    def _keyframes(self, sample_token: str) -> dict[str, str]:
        return self._sample_data[sample_token]

    def _annotations(self, sample_token: str) -> list[str]:
        return self._sample_anns[sample_token]

    def channel_of_sample_data(self, sd_token: str) -> str:
        return self._sd_channel[sd_token]


# ----------------------------------------------------------------------------------------------------------------
# Sample info (docs/PAPER_TO_CODE.md §7.1)
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraInfo:
    """One camera key frame of a sample.

    ``sensor2lidar_*`` maps camera coordinates (x right, y down, z forward) into the sample's LIDAR_TOP frame
    through the camera's own ego pose: ``p_lidar = R p_cam + t``. ``intrinsic`` is for the stored image
    (``width`` x ``height`` as recorded in sample_data).
    """

    channel: str
    sample_data_token: str
    data_path: Path
    depth_path: Path | None
    timestamp: int
    width: int
    height: int
    intrinsic: np.ndarray  # [3, 3]
    sensor2lidar_rotation: np.ndarray  # [3, 3]
    sensor2lidar_translation: np.ndarray  # [3]


@dataclass(frozen=True)
class SampleInfo:
    """The mmdet3d/BEVerse info of one keyframe (docs/PAPER_TO_CODE.md §7.1), geometry in float64.

    Boxes are in the LIDAR_TOP frame: ``gt_boxes`` [n, 7] = (x, y, z_centre, w, l, h, yaw) with
    yaw = -yaw_nus - pi/2 (mmdet3d 0.17 LiDAR convention, docs/PAPER_TO_CODE.md §2); ``gt_velocity`` [n, 2] (vx, vy) m/s in the
    LiDAR frame, NaN where the devkit cannot estimate it.
    """

    token: str
    scene_token: str
    timestamp: int
    location: str
    lidar_path: Path
    lidar2ego_rotation: np.ndarray  # [3, 3]
    lidar2ego_translation: np.ndarray  # [3]
    ego2global: np.ndarray  # [4, 4] of the LIDAR_TOP key frame's ego pose
    cams: dict[str, CameraInfo]
    gt_boxes: np.ndarray  # [n, 7]
    gt_velocity: np.ndarray  # [n, 2]
    gt_names: tuple[str, ...]  # raw nuScenes category names
    gt_labels: np.ndarray  # [n] int64, global class ids or -1
    instance_tokens: tuple[str, ...]
    visibility: np.ndarray  # [n] int64, 1..4
    num_lidar_pts: np.ndarray  # [n] int64
    num_radar_pts: np.ndarray  # [n] int64
    annotation_tokens: tuple[str, ...]

    @property
    def valid_flag(self) -> np.ndarray:
        """[n] bool: lidar + radar points > 0 (mmdet3d converter)."""
        return (self.num_lidar_pts + self.num_radar_pts) > 0

    @property
    def lidar2ego(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.lidar2ego_rotation
        m[:3, 3] = self.lidar2ego_translation
        return m


def depth_path_for(dataroot: Path, channel: str, image_filename: str) -> Path | None:
    """Depth PNG of an image if the dataset ships one: ``<dataroot>/depth/<channel>/<image stem>.png``.

    The file name is tried as the image's stem + ``.png`` and as the full basename + ``.png``; None if neither
    exists.
    """
    name = Path(image_filename).name
    folder = dataroot / "depth" / channel
    for cand in (folder / (Path(name).stem + ".png"), folder / (name + ".png")):
        if cand.is_file():
            return cand
    return None


def _camera_intrinsic(tables: TableReader, cs: dict[str, Any]) -> np.ndarray:
    k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
    if k.shape != (3, 3):
        raise DataError(f"corrupt calibration in {tables.table_path('calibrated_sensor')}: record {cs['token']} "
                        f"camera_intrinsic has shape {k.shape}, expected 3x3")
    if not np.isfinite(k).all() or not abs(np.linalg.det(k)) > 1e-9 or not (k[0, 0] > 0 and k[1, 1] > 0):
        raise DataError(f"corrupt calibration in {tables.table_path('calibrated_sensor')}: record {cs['token']} "
                        f"camera_intrinsic {k.tolist()} is not finite or singular (focal lengths must be > 0)")
    return k


def _pose(tables: TableReader, rec: dict[str, Any], table: str) -> np.ndarray:
    try:
        t = np.asarray(rec["translation"], dtype=np.float64).reshape(3)
        q = np.asarray(rec["rotation"], dtype=np.float64).reshape(4)
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError(f"translation {t.tolist()} / rotation {q.tolist()} is not finite")
        return pose_matrix(t, q)
    except (ValueError, TypeError, KeyError) as exc:
        raise DataError(f"corrupt {table} record {rec.get('token')} in {tables.table_path(table)}: {exc}") from exc


def build_sample_info(tables: TableReader, sample_token: str,
                      camera_names: Iterable[str] = CAMERA_NAMES,
                      class_names: Sequence[str] = CLASS_NAMES) -> SampleInfo:
    """The info of one keyframe with mmdet3d-converter semantics (docs/PAPER_TO_CODE.md §7.1).

    Raises DataError if a table record, the calibration or a camera key frame is missing/corrupt.
    """
    sample = tables.get("sample", sample_token)
    lidar_sd_token = tables.sample_data_token(sample_token, LIDAR_CHANNEL)
    lidar_sd = tables.get("sample_data", lidar_sd_token)
    lidar_cs = tables.calibration_of(lidar_sd_token)
    lidar_pose = tables.ego_pose_of(lidar_sd_token)
    l2e = _pose(tables, lidar_cs, "calibrated_sensor")
    e2g = _pose(tables, lidar_pose, "ego_pose")
    global2lidar = np.linalg.inv(e2g @ l2e)

    cams: dict[str, CameraInfo] = {}
    for channel in camera_names:
        sd_token = tables.sample_data_token(sample_token, channel)
        sd = tables.get("sample_data", sd_token)
        cs = tables.calibration_of(sd_token)
        c2e = _pose(tables, cs, "calibrated_sensor")
        ce2g = _pose(tables, tables.ego_pose_of(sd_token), "ego_pose")
        c2l = global2lidar @ ce2g @ c2e
        cams[channel] = CameraInfo(
            channel=channel, sample_data_token=sd_token, data_path=tables.dataroot / sd["filename"],
            depth_path=depth_path_for(tables.dataroot, channel, sd["filename"]), timestamp=int(sd["timestamp"]),
            width=int(sd.get("width", 0)), height=int(sd.get("height", 0)), intrinsic=_camera_intrinsic(tables, cs),
            sensor2lidar_rotation=c2l[:3, :3].copy(), sensor2lidar_translation=c2l[:3, 3].copy(),
        )

    ann_tokens = tables.annotation_tokens(sample_token)
    n = len(ann_tokens)
    boxes = np.zeros((n, 7))
    velo = np.zeros((n, 2))
    names, inst, labels, vis, nl, nr = [], [], [], [], [], []
    r_g2l = global2lidar[:3, :3]
    for i, tok in enumerate(ann_tokens):
        ann = tables.get("sample_annotation", tok)
        box_pose = _pose(tables, ann, "sample_annotation")
        in_lidar = global2lidar @ box_pose
        size = np.asarray(ann["size"], dtype=np.float64).reshape(3)  # (w, l, h)
        yaw_nus = quaternion_yaw_pitch_roll_yaw(matrix_to_quaternion(in_lidar[:3, :3]))
        boxes[i, :3] = in_lidar[:3, 3]
        boxes[i, 3:6] = size
        boxes[i, 6] = -yaw_nus - math.pi / 2
        v_global = tables.box_velocity(tok)
        velo[i] = (r_g2l @ v_global)[:2]  # NaN propagates
        cat = tables.category_name(ann)
        names.append(cat)
        labels.append(category_to_label(cat, class_names))
        inst.append(ann["instance_token"])
        try:
            vis.append(int(ann["visibility_token"]))
        except (TypeError, ValueError):
            raise DataError(f"corrupt table {tables.table_path('sample_annotation')}: visibility_token "
                            f"{ann['visibility_token']!r} of {tok} is not '1'..'4'") from None
        nl.append(int(ann.get("num_lidar_pts", 0)))
        nr.append(int(ann.get("num_radar_pts", 0)))

    return SampleInfo(
        token=sample_token, scene_token=sample["scene_token"], timestamp=int(sample["timestamp"]),
        location=tables.scene_location(sample["scene_token"]), lidar_path=tables.dataroot / lidar_sd["filename"],
        lidar2ego_rotation=l2e[:3, :3].copy(), lidar2ego_translation=l2e[:3, 3].copy(), ego2global=e2g,
        cams=cams, gt_boxes=boxes, gt_velocity=velo, gt_names=tuple(names),
        gt_labels=np.asarray(labels, dtype=np.int64), instance_tokens=tuple(inst),
        visibility=np.asarray(vis, dtype=np.int64), num_lidar_pts=np.asarray(nl, dtype=np.int64),
        num_radar_pts=np.asarray(nr, dtype=np.int64), annotation_tokens=tuple(ann_tokens),
    )
