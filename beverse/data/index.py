"""On-disk columnar index of a nuScenes version directory: built once, then memory-mapped (seconds, little RAM).

The plain reader (:class:`beverse.data.nuscenes.NuScenesTables`) parses all 13 JSON tables into Python objects: on
v1.0-trainval (2.6 M sample_data rows, 1.4 M annotations, 2.2 GB of JSON) that is about a minute and several GB per
process, and forked loader workers copy those object pages as reference counts change. :class:`IndexedTables` serves
exactly the same records (the same :class:`~beverse.data.nuscenes.TableReader` methods, so
:func:`~beverse.data.nuscenes.build_sample_info` and the dataset run unchanged) from an index that holds only what
the reader needs:

* ``sample``: token, timestamp, scene, prev/next; per sample the key-frame sample_data row of every channel
  (``sample['data']``, file order, the last key frame wins) and its annotation rows (``sample['anns']``, file order);
* ``sample_data``: the **key frames** only (sweeps are validated while building, then dropped), with filename,
  timestamp, size, and the ego pose / calibration tokens;
* ``ego_pose``: the poses the key frames refer to;
* ``sample_annotation``: tokens, links, boxes, counts, attribute sets, and the devkit ``box_velocity`` computed at
  build time (same float64 arithmetic, so the values are bit-equal);
* ``instance``: token -> category token; the small tables (category, attribute, visibility, sensor,
  calibrated_sensor, log, scene, map) as their JSON records.

Records whose fields do not fit a column (a translation that is not 3 numbers, a visibility that is not a string,
...) are kept verbatim in ``irregular.json`` and served as such, so the per-sample errors the plain reader raises
lazily (bad calibration, missing key frame, dangling token) are raised the same way, at the same time.

Choices:

* **Storage: NumPy ``.npy`` files opened with ``np.load(mmap_mode="r")``.** A column is one ``.npy`` file (fixed
  width byte strings for tokens and file names, int64 / float64 arrays for numbers). The format is NumPy's own,
  documented and versioned; opening is an ``mmap`` with no parsing, pages are loaded on first touch and shared by
  every process that maps the file (DataLoader workers, forked or spawned, share one copy in the page cache instead
  of holding a Python object graph each). Token look-ups are :func:`numpy.searchsorted` on a sorted copy of the
  token column, so there is no per-process hash table either. Arrow IPC (pyarrow) would also memory-map, but it
  adds a dependency for the reader and its variable-length strings cannot be binary-searched in place.
* **JSON parsing: msgspec** (already installed with viser), decoding into typed ``Struct`` classes that declare only
  the fields the reader uses: unknown fields are skipped in C without creating Python objects, required fields are
  validated while parsing. Big tables are split into their records first (``msgspec.Raw``, zero-copy slices of the
  file bytes) and decoded in chunks, so the build holds the file bytes plus one chunk of records, not the whole
  object graph; the records are not tracked by the cyclic garbage collector (``gc=False``, and collection is off
  while building). Files msgspec refuses (``NaN`` literals, which Python's ``json`` writes) fall back to the stdlib
  parser with the same checks.

The index lives in ``<dataroot>/<version>/.beverse-index/`` when that folder is writable, else in the user cache
(``$XDG_CACHE_HOME/beverse/index`` or ``~/.cache/beverse/index``); ``$BEVERSE_INDEX_DIR`` or ``index_dir=`` picks
another parent folder. It is keyed by the size and mtime of the 13 tables and the index format: an edited table
rebuilds it on the next open. See docs/DATA_INDEX.md.
"""
from __future__ import annotations

import gc
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import msgspec
import numpy as np

from beverse.data.nuscenes import (
    REQUIRED_FIELDS, TABLE_NAMES, DataError, NuScenesTables, TableReader, check_records, load_json,
)

__all__ = [
    "INDEX_FORMAT", "ENV_INDEX_DIR", "ENV_NO_INDEX", "INDEX_DIRNAME", "IndexedTables", "open_tables", "build_index",
    "index_location", "index_key",
]

INDEX_FORMAT = 1
"""Bumped whenever the layout or the build semantics change (an index of another format is rebuilt)."""
ENV_INDEX_DIR = "BEVERSE_INDEX_DIR"
"""Environment variable: parent folder of the indexes (overrides the default location)."""
ENV_NO_INDEX = "BEVERSE_NO_INDEX"
"""Environment variable: ``1`` makes :func:`open_tables` use the plain reader."""
INDEX_DIRNAME = ".beverse-index"
SMALL_TABLES = ("category", "attribute", "visibility", "sensor", "calibrated_sensor", "log", "scene", "map")
CHUNK_RECORDS = 200_000
"""Records decoded per chunk while building (bounds the build's peak memory)."""


# ----------------------------------------------------------------------------------------------------------------
# Typed records (only the fields the reader uses; others are skipped while parsing)
# ----------------------------------------------------------------------------------------------------------------

class _Sample(msgspec.Struct, gc=False):
    token: str
    timestamp: int
    scene_token: str
    prev: str
    next: str


class _SampleData(msgspec.Struct, gc=False):
    token: str
    sample_token: str
    ego_pose_token: str
    calibrated_sensor_token: str
    filename: str
    timestamp: int
    is_key_frame: bool
    width: int = 0
    height: int = 0


_Vec3 = tuple[float, float, float]
_Vec4 = tuple[float, float, float, float]


class _EgoPose(msgspec.Struct, gc=False):
    token: str
    translation: _Vec3
    rotation: _Vec4
    timestamp: int


class _Annotation(msgspec.Struct, gc=False):
    token: str
    sample_token: str
    instance_token: str
    visibility_token: str
    attribute_tokens: list[str]
    translation: _Vec3
    size: _Vec3
    rotation: _Vec4
    prev: str
    next: str
    num_lidar_pts: int = 0
    num_radar_pts: int = 0


class _Instance(msgspec.Struct, gc=False):
    token: str
    category_token: str


_STRUCTS: dict[str, type[msgspec.Struct]] = {
    "sample": _Sample, "sample_data": _SampleData, "ego_pose": _EgoPose, "sample_annotation": _Annotation,
    "instance": _Instance,
}


# ----------------------------------------------------------------------------------------------------------------
# Location and key
# ----------------------------------------------------------------------------------------------------------------

def index_key(table_root: Path) -> dict[str, Any]:
    """What an index is valid for: the format and (size, mtime_ns) of each of the 13 tables."""
    files = {}
    for name in TABLE_NAMES:
        path = table_root / f"{name}.json"
        try:
            st = path.stat()
        except OSError:
            raise DataError(f"missing file: {path}") from None
        files[name] = [st.st_size, st.st_mtime_ns]
    return {"format": INDEX_FORMAT, "tables": files}


def _user_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "beverse" / "index"


def _writable(folder: Path) -> bool:
    return folder.is_dir() and os.access(folder, os.W_OK | os.X_OK)


def index_location(dataroot: str | Path, version: str, index_dir: str | Path | None = None) -> Path:
    """Folder of the index of ``<dataroot>/<version>``.

    ``index_dir`` (or ``$BEVERSE_INDEX_DIR``) is a parent folder shared by many dataroots: the index goes into a
    sub-folder named after the version and a hash of the table folder's absolute path. Without either, the index
    sits beside the tables (``<version>/.beverse-index``) if that folder is writable, else in the user cache.
    """
    table_root = (Path(dataroot) / version).resolve()
    tag = f"{version}-{hashlib.sha1(str(table_root).encode()).hexdigest()[:16]}"
    parent = index_dir if index_dir is not None else os.environ.get(ENV_INDEX_DIR) or None
    if parent is not None:
        return Path(parent) / tag
    if _writable(table_root):
        return table_root / INDEX_DIRNAME
    return _user_cache() / tag


# ----------------------------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------------------------

def _str_column(values: list[str]) -> np.ndarray:
    """Fixed-width UTF-8 byte strings (``S<w>``); an empty list gives ``S1``."""
    try:
        return np.array(values, dtype="S") if values else np.zeros(0, "S1")
    except UnicodeEncodeError:
        return np.array([v.encode("utf-8") for v in values], dtype="S")


def _validation_message(path: Path, exc: msgspec.ValidationError, offset: int) -> DataError:
    text = str(exc)
    if "missing required field" in text and "`$[" in text:
        field = text.split("`")[1]
        i = int(text.rsplit("$[", 1)[1].split("]")[0]) + offset
        return DataError(f"corrupt table {path}: record {i} lacks field(s) {field}")
    if text.startswith("Expected `array`"):
        return DataError(f"corrupt table {path}: expected a JSON list of records")
    return DataError(f"corrupt table {path}: {text}")


class _Builder:
    """Parses the tables (msgspec, chunked) and writes the columns of one index into ``out``."""

    def __init__(self, reader_root: Path, out: Path, bar: Any) -> None:
        self.root = reader_root
        self.out = out
        self.bar = bar
        self.irregular: dict[str, dict[int, dict[str, Any]]] = {}

    def path(self, name: str) -> Path:
        return self.root / f"{name}.json"

    def save(self, name: str, array: np.ndarray) -> None:
        np.save(self.out / f"{name}.npy", np.ascontiguousarray(array), allow_pickle=False)

    def save_lookup(self, table: str, tokens: np.ndarray) -> None:
        order = np.argsort(tokens, kind="stable").astype(np.int64)
        self.save(f"{table}.token", tokens)
        self.save(f"{table}.sorted", tokens[order])
        self.save(f"{table}.order", order)

    def read_bytes(self, name: str) -> bytes:
        path = self.path(name)
        if not path.is_file():
            raise DataError(f"missing file: {path}")
        try:
            return path.read_bytes()
        except OSError as exc:
            raise DataError(f"corrupt JSON file {path}: {exc}") from exc

    def records(self, name: str) -> Iterable[tuple[int, list[Any]]]:
        """(offset, typed records) chunks of a big table, in file order; irregular records set aside."""
        path = self.path(name)
        data = self.read_bytes(name)
        struct = _STRUCTS[name]
        decoder = msgspec.json.Decoder(list[struct])
        try:
            raws = msgspec.json.decode(data, type=list[msgspec.Raw])
        except msgspec.ValidationError as exc:
            raise _validation_message(path, exc, 0) from None
        except msgspec.DecodeError:  # NaN literals or a corrupt file: the stdlib parser decides
            yield from self._generic_records(name, data)
            return
        del data
        for start in range(0, len(raws), CHUNK_RECORDS):
            part = raws[start:start + CHUNK_RECORDS]
            blob = b"[" + b",".join(part) + b"]"
            try:
                chunk = decoder.decode(blob)
            except msgspec.ValidationError:
                chunk = self._convert_each(name, [msgspec.json.decode(r) for r in part], start)
            self.bar.update(len(blob))
            yield start, chunk

    def all_records(self, name: str) -> list[Any]:
        """All typed records of a table in file order; irregular ones replaced by their placeholders."""
        out: list[Any] = []
        for off, chunk in self.records(name):
            if None in chunk:
                chunk = [r if r is not None else self.placeholder(name, off + i) for i, r in enumerate(chunk)]
            out.extend(chunk)
        return out

    def _generic_records(self, name: str, data: bytes) -> Iterable[tuple[int, list[Any]]]:
        path = self.path(name)
        try:
            records = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataError(f"corrupt JSON file {path}: {exc}") from exc
        check_records(path, records, REQUIRED_FIELDS[name])
        self.bar.update(len(data))
        yield 0, self._convert_each(name, records, 0)

    def _convert_each(self, name: str, records: list[Any], offset: int) -> list[Any]:
        """Typed records one by one; a record of the wrong types is kept verbatim (served as is)."""
        check_records(self.path(name), records, REQUIRED_FIELDS[name], offset)
        struct = _STRUCTS[name]
        out: list[Any] = []
        for i, rec in enumerate(records):
            try:
                out.append(msgspec.convert(rec, struct))
            except msgspec.ValidationError:
                self.irregular.setdefault(name, {})[offset + i] = rec
                out.append(None)
        return out

    def placeholder(self, name: str, row: int) -> Any:
        """A typed stand-in (token only, NaN/zero fields) for an irregular record in the columns."""
        raw = self.irregular[name][row]
        token = raw.get("token") if isinstance(raw, dict) else None
        if not isinstance(token, str):
            raise DataError(f"corrupt table {self.path(name)}: record {row} has a token that is not a string")
        nan3, nan4 = (float("nan"),) * 3, (float("nan"),) * 4
        if name == "sample_annotation":
            return _Annotation(token, "", "", "", [], nan3, nan3, nan4, "", "")
        if name == "ego_pose":
            return _EgoPose(token, nan3, nan4, 0)
        if name == "instance":
            return _Instance(token, "")
        if name == "sample":
            return _Sample(token, 0, "", "", "")
        return _SampleData(token, "", "", "", "", 0, True)


def _lookup_rows(sorted_tokens: np.ndarray, order: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Row of each key (the last record with that token, as a dict index keeps), -1 where absent."""
    if len(sorted_tokens) == 0:
        return np.full(len(keys), -1, np.int64)
    if keys.dtype.itemsize > sorted_tokens.dtype.itemsize:  # never truncate a key: widen the tokens instead
        sorted_tokens = sorted_tokens.astype(keys.dtype)
    pos = np.searchsorted(sorted_tokens, keys, side="right") - 1
    ok = (pos >= 0) & (sorted_tokens[np.maximum(pos, 0)] == keys)
    return np.where(ok, order[np.maximum(pos, 0)], -1)


def build_index(dataroot: str | Path, version: str, out: str | Path, progress: bool | None = None) -> Path:
    """Build the index of ``<dataroot>/<version>`` into the folder ``out`` (replaced atomically). Returns ``out``.

    Raises the same DataError as the plain reader's constructor for a missing or corrupt table, an empty map table,
    a key frame or annotation of an unknown sample, or a sample_data record whose calibration or sensor is missing.
    """
    table_root = Path(dataroot) / version
    if not table_root.is_dir():
        raise DataError(f"missing table directory: {table_root}")
    out = Path(out)
    key = index_key(table_root)
    total = sum(size for size, _ in key["tables"].values())
    show = progress if progress is not None else total > 64 * 2**20
    from tqdm import tqdm

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    t0 = time.perf_counter()
    gc_was_enabled = gc.isenabled()
    gc.disable()  # millions of acyclic records: the cyclic collector would only re-scan them, again and again
    try:
        with tqdm(total=total, unit="B", unit_scale=True, desc=f"index {version}", disable=not show,
                  file=sys.stderr) as bar:
            manifest = _build_into(table_root, tmp, bar)
        manifest.update(key=key, version=version, table_root=str(table_root.resolve()),
                        build_s=round(time.perf_counter() - t0, 3))
        (tmp / ".gitignore").write_text("*\n")
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        if _index_valid(out, key):  # another process built it meanwhile: keep theirs (it may be open already)
            shutil.rmtree(tmp, ignore_errors=True)
            return out
        if out.exists():
            shutil.rmtree(out, ignore_errors=True)  # a stale index (processes that mapped it keep their pages)
        try:
            os.rename(tmp, out)
        except OSError:
            if not _index_valid(out, key):
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if gc_was_enabled:
            gc.enable()
    return out


def _build_into(root: Path, out: Path, bar: Any) -> dict[str, Any]:
    b = _Builder(root, out, bar)
    # -- small tables: verbatim records (same checks as the plain reader) --------------------------------------
    small: dict[str, list[dict[str, Any]]] = {}
    for name in SMALL_TABLES:
        path = root / f"{name}.json"
        data = b.read_bytes(name)
        try:
            records = msgspec.json.decode(data)
        except msgspec.DecodeError:
            records = load_json(path)
        check_records(path, records, REQUIRED_FIELDS[name])
        small[name] = records
        bar.update(len(data))
    if not small["map"]:
        raise DataError(f"corrupt table {root / 'map.json'}: the map table is empty")
    (out / "small.json").write_text(json.dumps(small))  # stdlib: keeps NaN literals as the tables had them
    cs_by = {c["token"]: c for c in small["calibrated_sensor"]}
    sensor_by = {s["token"]: s for s in small["sensor"]}

    def channel_of_cs(cs_token: str) -> str:
        cs = cs_by.get(cs_token)
        if cs is None:
            raise DataError(f"corrupt table {root / 'calibrated_sensor.json'}: no record with token {cs_token!r} "
                            f"(referenced from sample_data.json)")
        sensor = sensor_by.get(cs["sensor_token"])
        if sensor is None:
            raise DataError(f"corrupt table {root / 'sensor.json'}: no record with token {cs['sensor_token']!r} "
                            f"(referenced from calibrated_sensor.json)")
        return sensor["channel"]

    # -- instance ----------------------------------------------------------------------------------------------
    inst = b.all_records("instance")
    b.save_lookup("instance", _str_column([r.token for r in inst]))
    b.save("instance.category_token", _str_column([r.category_token for r in inst]))
    del inst

    # -- sample ------------------------------------------------------------------------------------------------
    smp = b.all_records("sample")
    sample_tokens = _str_column([r.token for r in smp])
    b.save_lookup("sample", sample_tokens)
    b.save("sample.timestamp", np.asarray([r.timestamp for r in smp], np.int64))
    for k in ("scene_token", "prev", "next"):
        b.save(f"sample.{k}", _str_column([getattr(r, k) for r in smp]))
    n_sample = len(sample_tokens)
    s_sorted = np.load(out / "sample.sorted.npy")
    s_order = np.load(out / "sample.order.npy")
    del smp

    # -- sample_data: validate every record, keep the key frames -------------------------------------------------
    channels: dict[str, int] = {}
    chan_of_cs: dict[str, int] = {}
    kf_all: list[_SampleData] = []
    for off, chunk in b.records("sample_data"):
        if None in chunk:
            j = chunk.index(None)
            raw = b.irregular["sample_data"][off + j]
            raise DataError(f"corrupt table {root / 'sample_data.json'}: record {off + j} "
                            f"({raw.get('token')!r}) has fields of the wrong type")
        for cs_token in {r.calibrated_sensor_token for r in chunk}.difference(chan_of_cs):
            chan_of_cs[cs_token] = channels.setdefault(channel_of_cs(cs_token), len(channels))
        kf_all.extend(r for r in chunk if r.is_key_frame)
    kf_channel = np.asarray([chan_of_cs[r.calibrated_sensor_token] for r in kf_all], np.int64)
    kf_sample_tokens = [r.sample_token for r in kf_all]
    kf_sample = _lookup_rows(s_sorted, s_order, _str_column(kf_sample_tokens))
    if (kf_sample < 0).any():
        j = int(np.flatnonzero(kf_sample < 0)[0])
        raise DataError(f"corrupt table {root / 'sample_data.json'}: record {kf_all[j].token} refers to unknown "
                        f"sample {kf_sample_tokens[j]}")
    b.save_lookup("sample_data", _str_column([r.token for r in kf_all]))
    for k in ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename"):
        b.save(f"sample_data.{k}", _str_column([getattr(r, k) for r in kf_all]))
    for k in ("timestamp", "width", "height"):
        b.save(f"sample_data.{k}", np.asarray([getattr(r, k) for r in kf_all], np.int64))
    keyframes = np.full((n_sample, max(len(channels), 1)), -1, np.int64)
    # rows grow in file order, so the maximum is the last key frame of a (sample, channel): the devkit's dict keeps it
    np.maximum.at(keyframes, (kf_sample, kf_channel), np.arange(len(kf_all)))
    b.save("sample.keyframes", keyframes)
    needed_poses = {r.ego_pose_token for r in kf_all}
    del kf_all, kf_channel, kf_sample, kf_sample_tokens

    # -- ego_pose: the key frames' poses -------------------------------------------------------------------------
    poses: list[_EgoPose] = []
    ep_irregular: dict[int, dict[str, Any]] = {}
    for off, chunk in b.records("ego_pose"):
        if None not in chunk:
            poses.extend(r for r in chunk if r.token in needed_poses)
            continue
        for i, r in enumerate(chunk):
            if r is None:
                raw = b.irregular["ego_pose"][off + i]
                token = raw.get("token") if isinstance(raw, dict) else None
                if not (isinstance(token, str) and token in needed_poses):
                    continue
                ep_irregular[len(poses)] = raw
                r = b.placeholder("ego_pose", off + i)
            elif r.token not in needed_poses:
                continue
            poses.append(r)
    b.irregular["ego_pose"] = ep_irregular
    b.save_lookup("ego_pose", _str_column([r.token for r in poses]))
    b.save("ego_pose.translation", np.asarray([r.translation for r in poses], np.float64).reshape(-1, 3))
    b.save("ego_pose.rotation", np.asarray([r.rotation for r in poses], np.float64).reshape(-1, 4))
    b.save("ego_pose.timestamp", np.asarray([r.timestamp for r in poses], np.int64))
    del poses, needed_poses

    # -- sample_annotation ---------------------------------------------------------------------------------------
    anns = b.all_records("sample_annotation")
    for i in b.irregular.get("sample_annotation", {}):
        raw = b.irregular["sample_annotation"][i]
        anns[i].sample_token = raw.get("sample_token") if isinstance(raw.get("sample_token"), str) else ""
        if not anns[i].sample_token:
            raise DataError(f"corrupt table {root / 'sample_annotation.json'}: record {anns[i].token} refers to "
                            f"unknown sample {raw.get('sample_token')}")
    attr_sets: dict[tuple[str, ...], int] = {}
    a_attr = [attr_sets.setdefault(tuple(r.attribute_tokens), len(attr_sets)) for r in anns]
    a = {k: [getattr(r, k) for r in anns] for k in ("token", "sample_token", "prev", "next")}
    ann_tokens = _str_column(a["token"])
    ann_sample = _lookup_rows(s_sorted, s_order, _str_column(a["sample_token"]))
    if (ann_sample < 0).any():
        j = int(np.flatnonzero(ann_sample < 0)[0])
        raise DataError(f"corrupt table {root / 'sample_annotation.json'}: record {a['token'][j]} refers to "
                        f"unknown sample {a['sample_token'][j]}")
    b.save_lookup("sample_annotation", ann_tokens)
    b.save("sample_annotation.sample", ann_sample)
    for k in ("instance_token", "visibility_token"):
        b.save(f"sample_annotation.{k}", _str_column([getattr(r, k) for r in anns]))
    for k in ("prev", "next"):
        b.save(f"sample_annotation.{k}", _str_column(a[k]))
    trans = np.asarray([r.translation for r in anns], np.float64).reshape(-1, 3)
    b.save("sample_annotation.translation", trans)
    b.save("sample_annotation.size", np.asarray([r.size for r in anns], np.float64).reshape(-1, 3))
    b.save("sample_annotation.rotation", np.asarray([r.rotation for r in anns], np.float64).reshape(-1, 4))
    b.save("sample_annotation.num_lidar_pts", np.asarray([r.num_lidar_pts for r in anns], np.int64))
    b.save("sample_annotation.num_radar_pts", np.asarray([r.num_radar_pts for r in anns], np.int64))
    del anns
    b.save("sample_annotation.attributes", np.asarray(a_attr, np.int64))
    # sample['anns']: annotation rows grouped by sample, file order inside a sample (stable sort)
    by_sample = np.argsort(ann_sample, kind="stable")
    offsets = np.zeros(n_sample + 1, np.int64)
    np.cumsum(np.bincount(ann_sample, minlength=n_sample), out=offsets[1:])
    b.save("sample.ann_rows", by_sample.astype(np.int64))
    b.save("sample.ann_offsets", offsets)
    # devkit box_velocity, vectorised with the same float64 operations; rows it cannot reproduce are left to the
    # generic TableReader.box_velocity (which raises the plain reader's errors)
    a_sorted, a_order = np.load(out / "sample_annotation.sorted.npy"), np.load(out / "sample_annotation.order.npy")
    prev_s, next_s = _str_column(a["prev"]), _str_column(a["next"])
    has_prev, has_next = prev_s != b"", next_s != b""
    prev_row = _lookup_rows(a_sorted, a_order, prev_s)
    next_row = _lookup_rows(a_sorted, a_order, next_s)
    idx = np.arange(len(ann_tokens))
    first = np.where(has_prev, prev_row, idx)
    last = np.where(has_next, next_row, idx)
    irregular_rows = np.zeros(len(ann_tokens), bool)
    irregular_rows[list(b.irregular.get("sample_annotation", {}))] = True
    generic = (has_prev & (prev_row < 0)) | (has_next & (next_row < 0)) | irregular_rows
    generic |= irregular_rows[np.maximum(first, 0)] | irregular_rows[np.maximum(last, 0)]
    irregular_samples = np.zeros(n_sample, bool)
    irregular_samples[list(b.irregular.get("sample", {}))] = True
    generic |= irregular_samples[ann_sample[np.maximum(first, 0)]] | irregular_samples[ann_sample[np.maximum(last, 0)]]
    first, last = np.maximum(first, 0), np.maximum(last, 0)
    ts = np.load(out / "sample.timestamp.npy")
    with np.errstate(divide="ignore", invalid="ignore"):
        pos_diff = trans[last] - trans[first]
        time_diff = 1e-6 * ts[ann_sample[last]] - 1e-6 * ts[ann_sample[first]]
        max_diff = np.where(has_prev & has_next, 1.5 * 2, 1.5)
        velo = pos_diff / time_diff[:, None]
    velo[(time_diff > max_diff) | ~(has_prev | has_next)] = np.nan
    b.save("sample_annotation.velocity", velo)
    b.save("sample_annotation.velocity_generic", generic)

    irregular = {name: {str(k): v for k, v in rows.items()} for name, rows in b.irregular.items() if rows}
    (out / "irregular.json").write_text(json.dumps(irregular))
    return {"channels": list(channels), "attribute_sets": [list(t) for t in attr_sets],
            "counts": {"sample": n_sample, "sample_data_keyframes": int(len(np.load(out / "sample_data.token.npy",
                                                                                      mmap_mode="r"))),
                       "sample_annotation": int(len(ann_tokens)), "instance": int(len(np.load(
                           out / "instance.token.npy", mmap_mode="r")))}}


# ----------------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------------

class _Column:
    """A memory-mapped table: token look-up by binary search, fields read per row."""

    def __init__(self, folder: Path, table: str, fields: Iterable[str]) -> None:
        self.token = np.load(folder / f"{table}.token.npy", mmap_mode="r")
        self.sorted = np.load(folder / f"{table}.sorted.npy", mmap_mode="r")
        self.order = np.load(folder / f"{table}.order.npy", mmap_mode="r")
        self.fields = {f: np.load(folder / f"{table}.{f}.npy", mmap_mode="r") for f in fields}
        self.width = self.sorted.dtype.itemsize

    def row(self, token: str) -> int:
        """Row of ``token`` (the last record with it), -1 if absent."""
        key = token.encode("utf-8")
        if len(key) > self.width or not key or len(self.sorted) == 0:
            return -1
        i = int(np.searchsorted(self.sorted, key, side="right")) - 1
        if i >= 0 and self.sorted[i] == key:
            return int(self.order[i])
        return -1


def _s(value: np.bytes_) -> str:
    return bytes(value).decode("utf-8")


class IndexedTables(TableReader):
    """The records of one version directory served from its memory-mapped index (see the module docstring).

    Open with :func:`open_tables`. Pickling keeps only the paths: a spawned DataLoader worker maps the same files.
    ``table()`` gives the small tables, ``sample``, ``instance`` and ``sample_annotation``; ``sample_data`` and
    ``ego_pose`` hold the key frames (and their poses) only, so ``table()`` refuses those two.
    """

    def __init__(self, dataroot: str | Path, version: str, folder: str | Path) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_root = self.dataroot / version
        self.folder = Path(folder)
        self._open()

    def _open(self) -> None:
        f = self.folder
        self.manifest = json.loads((f / "manifest.json").read_text())
        small_text = (f / "small.json").read_bytes()
        try:
            self._small: dict[str, list[dict[str, Any]]] = msgspec.json.decode(small_text)
        except msgspec.DecodeError:
            self._small = json.loads(small_text)
        self._small_by = {name: {r["token"]: r for r in recs} for name, recs in self._small.items()}
        self._irregular = {name: {int(k): v for k, v in rows.items()}
                           for name, rows in json.loads((f / "irregular.json").read_text()).items()}
        self._channels: list[str] = self.manifest["channels"]
        self._attr_sets: list[list[str]] = self.manifest["attribute_sets"]
        self._sample = _Column(f, "sample", ("timestamp", "scene_token", "prev", "next"))
        self._keyframe_rows = np.load(f / "sample.keyframes.npy", mmap_mode="r")
        self._ann_rows = np.load(f / "sample.ann_rows.npy", mmap_mode="r")
        self._ann_offsets = np.load(f / "sample.ann_offsets.npy", mmap_mode="r")
        self._sd = _Column(f, "sample_data", ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename",
                                              "timestamp", "width", "height"))
        self._ep = _Column(f, "ego_pose", ("translation", "rotation", "timestamp"))
        self._ann = _Column(f, "sample_annotation", (
            "sample", "instance_token", "visibility_token", "prev", "next", "translation", "size", "rotation",
            "num_lidar_pts", "num_radar_pts", "attributes", "velocity", "velocity_generic"))
        self._inst = _Column(f, "instance", ("category_token",))
        self._readers: dict[str, tuple[_Column, Callable[[int], dict[str, Any]]]] = {
            "sample": (self._sample, self._sample_record), "sample_data": (self._sd, self._sd_record),
            "ego_pose": (self._ep, self._ep_record), "sample_annotation": (self._ann, self._ann_record),
            "instance": (self._inst, self._inst_record),
        }

    def __getstate__(self) -> dict[str, Any]:
        return {"dataroot": self.dataroot, "version": self.version, "folder": self.folder}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.dataroot, self.version, self.folder = state["dataroot"], state["version"], state["folder"]
        self.table_root = self.dataroot / self.version
        self._open()

    # -- records -----------------------------------------------------------------------------------------------

    def _sample_record(self, i: int) -> dict[str, Any]:
        c = self._sample.fields
        return {"token": _s(self._sample.token[i]), "timestamp": int(c["timestamp"][i]),
                "scene_token": _s(c["scene_token"][i]), "prev": _s(c["prev"][i]), "next": _s(c["next"][i])}

    def _sd_record(self, i: int) -> dict[str, Any]:
        c = self._sd.fields
        return {"token": _s(self._sd.token[i]), "sample_token": _s(c["sample_token"][i]),
                "ego_pose_token": _s(c["ego_pose_token"][i]),
                "calibrated_sensor_token": _s(c["calibrated_sensor_token"][i]), "filename": _s(c["filename"][i]),
                "timestamp": int(c["timestamp"][i]), "is_key_frame": True, "width": int(c["width"][i]),
                "height": int(c["height"][i])}

    def _ep_record(self, i: int) -> dict[str, Any]:
        c = self._ep.fields
        return {"token": _s(self._ep.token[i]), "translation": c["translation"][i].tolist(),
                "rotation": c["rotation"][i].tolist(), "timestamp": int(c["timestamp"][i])}

    def _ann_record(self, i: int) -> dict[str, Any]:
        c = self._ann.fields
        return {"token": _s(self._ann.token[i]), "sample_token": _s(self._sample.token[int(c["sample"][i])]),
                "instance_token": _s(c["instance_token"][i]), "visibility_token": _s(c["visibility_token"][i]),
                "attribute_tokens": list(self._attr_sets[int(c["attributes"][i])]),
                "translation": c["translation"][i].tolist(), "size": c["size"][i].tolist(),
                "rotation": c["rotation"][i].tolist(), "prev": _s(c["prev"][i]), "next": _s(c["next"][i]),
                "num_lidar_pts": int(c["num_lidar_pts"][i]), "num_radar_pts": int(c["num_radar_pts"][i])}

    def _inst_record(self, i: int) -> dict[str, Any]:
        return {"token": _s(self._inst.token[i]), "category_token": _s(self._inst.fields["category_token"][i])}

    def _record(self, table: str, row: int) -> dict[str, Any]:
        raw = self._irregular.get(table, {}).get(row)
        if raw is not None:
            return dict(raw)
        return self._readers[table][1](row)

    # -- TableReader primitives --------------------------------------------------------------------------------

    def get(self, table: str, token: str, referrer: str | None = None) -> dict[str, Any]:
        small = self._small_by.get(table)
        if small is not None:
            try:
                return small[token]
            except KeyError:
                raise self._missing(table, token, referrer) from None
        if table not in self._readers:
            raise KeyError(f"unknown table {table!r}")
        row = self._readers[table][0].row(token) if isinstance(token, str) else -1
        if row < 0:
            raise self._missing(table, token, referrer)
        return self._record(table, row)

    def table(self, name: str) -> list[dict[str, Any]]:
        if name in self._small:
            return self._small[name]
        if name in ("sample_data", "ego_pose"):
            raise DataError(f"the index of {self.table_root} holds the key frames of {name} only; use "
                            f"NuScenesTables for the whole table")
        column = self._readers[name][0]
        return [self._record(name, i) for i in range(len(column.token))]

    def _sample_row(self, sample_token: str) -> int:
        row = self._sample.row(sample_token)
        if row < 0:
            raise KeyError(sample_token)
        return row

    def _keyframes(self, sample_token: str) -> dict[str, str]:
        rows = self._keyframe_rows[self._sample_row(sample_token)]
        return {ch: _s(self._sd.token[int(r)]) for ch, r in zip(self._channels, rows) if r >= 0}

    def _annotations(self, sample_token: str) -> list[str]:
        i = self._sample_row(sample_token)
        rows = self._ann_rows[int(self._ann_offsets[i]):int(self._ann_offsets[i + 1])]
        return [_s(t) for t in self._ann.token[np.asarray(rows)]]

    def box_velocity(self, ann_token: str, max_time_diff: float = 1.5) -> np.ndarray:
        row = self._ann.row(ann_token)
        if row < 0 or max_time_diff != 1.5 or bool(self._ann.fields["velocity_generic"][row]):
            return super().box_velocity(ann_token, max_time_diff)
        return np.array(self._ann.fields["velocity"][row], dtype=np.float64)

    def channel_of_sample_data(self, sd_token: str) -> str:
        """Channel of a key-frame sample_data record."""
        row = self._sd.row(sd_token)
        if row < 0:
            raise KeyError(sd_token)
        hits = np.flatnonzero(np.asarray(self._keyframe_rows) == row)
        return self._channels[int(hits[0]) % len(self._channels)]


def _index_valid(folder: Path, key: dict[str, Any]) -> bool:
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return manifest.get("key") == key


def open_tables(dataroot: str | Path, version: str, *, index: bool | None = None,
                index_dir: str | Path | None = None, progress: bool | None = None) -> TableReader:
    """The tables of ``<dataroot>/<version>``: from the index (built first if absent or stale) or plain.

    Args:
        index: True = use the index; False = the plain in-memory reader; None = the index unless
            ``$BEVERSE_NO_INDEX=1``.
        index_dir: parent folder of the index (default: :func:`index_location`).
        progress: show a tqdm bar while building (None = only for tables over 64 MB).
    """
    if index is None:
        index = os.environ.get(ENV_NO_INDEX, "") not in ("1", "true", "yes")
    if not index:
        return NuScenesTables(dataroot, version)
    table_root = Path(dataroot) / version
    if not table_root.is_dir():
        raise DataError(f"missing table directory: {table_root}")
    folder = index_location(dataroot, version, index_dir)
    for attempt in range(3):  # another process may replace a stale index between our check and our open
        key = index_key(table_root)
        if not _index_valid(folder, key):
            build_index(dataroot, version, folder, progress=progress)
        try:
            return IndexedTables(dataroot, version, folder)
        except (FileNotFoundError, ValueError):
            if attempt == 2:
                raise
    raise AssertionError("unreachable")
