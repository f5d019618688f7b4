"""The memory-mapped table index (beverse.data.index) against the plain reader, the devkit, and edited tables; the
replicated large table set (beverse.synth.replicate)."""
from __future__ import annotations

import json
import math
import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from beverse.data.index import INDEX_DIRNAME, IndexedTables, index_location, open_tables
from beverse.data.nuscenes import DataError, NuScenesTables, build_sample_info
from beverse.synth.replicate import ReplicateOptions, replicate_dataroot
from beverse.synth.writer import GenerateOptions, generate_dataset
from test_data import VERSION, build_dataroot

BIG_TABLES = ("sample", "sample_annotation", "instance")


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A generated 2-scene x 6-sample dataroot (small images and LiDAR: the tables are what matters here)."""
    root = tmp_path_factory.mktemp("src") / "root"
    generate_dataset(GenerateOptions(out=root, n_scenes=2, samples_per_scene=6, seed=5, image_size=(128, 72),
                                     lidar_beams=4, lidar_azimuths=30))
    return root


@pytest.fixture(scope="module")
def replica(source, tmp_path_factory) -> Path:
    """300 scenes (1800 samples, 3 sweeps per key frame and channel) replicated from ``source``."""
    out = tmp_path_factory.mktemp("rep") / "root"
    report = replicate_dataroot(ReplicateOptions(source=source, out=out, n_scenes=300, source_version=VERSION,
                                                 version="v1.0-trainval", sweeps=3))
    assert report.n_scenes == 300 and report.n_samples == 1800
    return out


def _assert_info_equal(a, b) -> None:
    for f in a.__dataclass_fields__:
        va, vb = getattr(a, f), getattr(b, f)
        if f == "cams":
            assert va.keys() == vb.keys()
            for ch in va:
                for g in va[ch].__dataclass_fields__:
                    x, y = getattr(va[ch], g), getattr(vb[ch], g)
                    assert (np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y), (f, ch, g)
        elif isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and np.array_equal(va, vb, equal_nan=True), f
        else:
            assert va == vb, f


def test_replica_index_equals_plain_reader(replica, tmp_path):
    plain = NuScenesTables(replica, "v1.0-trainval")
    idx = open_tables(replica, "v1.0-trainval", index_dir=tmp_path / "cache")
    assert isinstance(idx, IndexedTables)
    assert idx.manifest["counts"]["sample"] == 1800
    assert len(plain.table("sample_data")) == 300 * 7 * (6 + 5 * 3)  # per scene and channel: 6 key frames, 5 x 3 sweeps
    assert idx.manifest["counts"]["sample_data_keyframes"] == 1800 * 7
    assert idx.scenes_of_split(None) == plain.scenes_of_split(None)
    assert idx.splits() == plain.splits() and len(plain.splits()["synth_val"]) == 150
    for name in BIG_TABLES:  # every record the index serves is the plain record (fields the reader reads)
        for rec in plain.table(name):
            got = idx.get(name, rec["token"])
            assert {k: rec[k] for k in got} == got, (name, rec["token"])
    for ann in plain.table("sample_annotation"):
        assert np.array_equal(idx.box_velocity(ann["token"]), plain.box_velocity(ann["token"]), equal_nan=True)
    for st in plain.scenes_of_split(None):
        samples = plain.scene_sample_tokens(st)
        assert idx.scene_sample_tokens(st) == samples
        for s in samples:
            assert idx.channels_of(s) == plain.channels_of(s)
            assert idx.annotation_tokens(s) == plain.annotation_tokens(s)
    for s in [r["token"] for r in plain.table("sample")][::7]:
        _assert_info_equal(build_sample_info(plain, s), build_sample_info(idx, s))


def test_second_open_maps_the_index_and_an_edited_table_rebuilds_it(tmp_path):
    root = build_dataroot(tmp_path / "a", n_a=3, n_b=2)
    idx = open_tables(root, VERSION)
    folder = root / VERSION / INDEX_DIRNAME
    assert idx.folder == folder and (folder / "manifest.json").is_file()
    assert (folder / ".gitignore").read_text() == "*\n"  # a dataroot inside a repository stays clean
    built = json.loads((folder / "manifest.json").read_text())["key"]
    stamp = (folder / "sample.token.npy").stat().st_mtime_ns
    again = open_tables(root, VERSION)
    assert (folder / "sample.token.npy").stat().st_mtime_ns == stamp  # not rebuilt
    assert isinstance(again._sample.token, np.memmap)
    # edit a table: its size and mtime change -> rebuilt, and the new value is served
    path = root / VERSION / "sample.json"
    rows = json.loads(path.read_text())
    rows[1]["timestamp"] += 123
    path.write_text(json.dumps(rows))
    edited = open_tables(root, VERSION)
    assert json.loads((folder / "manifest.json").read_text())["key"] != built
    assert edited.get("sample", rows[1]["token"])["timestamp"] == rows[1]["timestamp"]
    assert NuScenesTables(root, VERSION).get("sample", rows[1]["token"]) == edited.get("sample", rows[1]["token"])


def test_index_location_override_and_user_cache(tmp_path, monkeypatch):
    root = build_dataroot(tmp_path / "a", n_a=2, n_b=1)
    assert index_location(root, VERSION) == root / VERSION / INDEX_DIRNAME
    monkeypatch.setenv("BEVERSE_INDEX_DIR", str(tmp_path / "env"))
    loc = index_location(root, VERSION)
    assert loc.parent == tmp_path / "env" and loc.name.startswith(VERSION + "-")
    assert index_location(root, VERSION, tmp_path / "arg").parent == tmp_path / "arg"
    monkeypatch.delenv("BEVERSE_INDEX_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr("beverse.data.index._writable", lambda folder: False)  # e.g. a read-only dataset mount
    assert index_location(root, VERSION).parent == tmp_path / "xdg" / "beverse" / "index"
    assert isinstance(open_tables(root, VERSION), IndexedTables)
    monkeypatch.setenv("BEVERSE_NO_INDEX", "1")
    assert type(open_tables(root, VERSION)) is NuScenesTables


def test_pickled_index_reopens_the_same_files(tmp_path):
    """What a spawned DataLoader worker receives: the paths only, then it maps the same files."""
    root = build_dataroot(tmp_path / "a", n_a=3, n_b=1)
    idx = open_tables(root, VERSION)
    blob = pickle.dumps(idx)
    assert len(blob) < 2000
    other = pickle.loads(blob)
    s = idx.table("sample")[1]["token"]
    _assert_info_equal(build_sample_info(idx, s), build_sample_info(other, s))


def _error(fn, kind: type[Exception] = DataError) -> str:
    with pytest.raises(kind) as exc:
        fn()
    return f"{type(exc.value).__name__}: {exc.value}"


def test_lazy_errors_equal_the_plain_reader(tmp_path):
    """Odd records (NaN literals, a 2-number translation, a dangling token, a missing key frame) open fine and
    fail on the sample that uses them, with the plain reader's message."""
    root = build_dataroot(tmp_path / "a", n_a=6, n_b=1)
    t = root / VERSION
    poses = json.loads((t / "ego_pose.json").read_text())
    next(p for p in poses if p["token"] == "bbbb-scene-a-s0-CAM_FRONT")["rotation"] = [math.nan, 0.0, 0.0, 0.0]
    (t / "ego_pose.json").write_text(json.dumps(poses))  # a NaN literal: the stdlib-parser path
    anns = json.loads((t / "sample_annotation.json").read_text())
    odd = next(a for a in anns if a["sample_token"] == "bbbb-scene-a-s2")
    odd["translation"] = odd["translation"][:2]
    dangling = next(a for a in anns if a["sample_token"] == "bbbb-scene-a-s3" and a["next"])
    dangling["next"] = "no-such-annotation"
    (t / "sample_annotation.json").write_text(json.dumps(anns))
    sd = json.loads((t / "sample_data.json").read_text())
    sd = [r for r in sd if not (r["sample_token"] == "bbbb-scene-a-s1" and "CAM_BACK" in r["filename"])]
    (t / "sample_data.json").write_text(json.dumps(sd))
    plain, idx = NuScenesTables(root, VERSION), open_tables(root, VERSION)
    assert isinstance(idx, IndexedTables)
    for s in ("bbbb-scene-a-s0", "bbbb-scene-a-s1", "bbbb-scene-a-s2", "bbbb-scene-a-s3"):
        a, b = _error(lambda: build_sample_info(plain, s), Exception), _error(lambda: build_sample_info(idx, s), Exception)
        assert a == b, s
    assert "ego_pose.json" in _error(lambda: build_sample_info(idx, "bbbb-scene-a-s0"))
    assert "no key frame for channel CAM_BACK" in _error(lambda: build_sample_info(idx, "bbbb-scene-a-s1"))
    assert idx.get("sample_annotation", odd["token"])["translation"] == odd["translation"]
    assert "no-such-annotation" in _error(lambda: idx.box_velocity(dangling["token"]))


@pytest.mark.parametrize("damage", ["truncate", "not-a-list", "missing-field", "unknown-sample"])
def test_broken_tables_fail_the_build_naming_the_file(tmp_path, damage):
    root = build_dataroot(tmp_path / "a", n_a=2, n_b=1)
    path = root / VERSION / "sample_annotation.json"
    rows = json.loads(path.read_text())
    if damage == "truncate":
        path.write_text(path.read_text()[:100])
    elif damage == "not-a-list":
        path.write_text(json.dumps({"token": "x"}))
    elif damage == "missing-field":
        del rows[3]["rotation"]
        path.write_text(json.dumps(rows))
    else:
        rows[2]["sample_token"] = "nope"
        path.write_text(json.dumps(rows))
    msg = _error(lambda: open_tables(root, VERSION))
    assert "sample_annotation.json" in msg
    if damage == "missing-field":
        assert msg == _error(lambda: NuScenesTables(root, VERSION))
    assert not (root / VERSION / INDEX_DIRNAME).exists()  # nothing half-built is left


def test_replicated_tables_share_images_and_link_sweeps(source, tmp_path):
    out = tmp_path / "rep"
    replicate_dataroot(ReplicateOptions(source=source, out=out, n_scenes=5, source_version=VERSION,
                                        version="v1.0-trainval", sweeps=2))
    assert (out / "samples").is_symlink() and not os.path.isabs(os.readlink(out / "samples"))
    tables = NuScenesTables(out, "v1.0-trainval")
    assert len(tables.table("scene")) == 5 and len({s["name"] for s in tables.table("scene")}) == 5
    tokens: set[str] = set()
    for name in ("sample", "sample_data", "ego_pose", "sample_annotation", "instance", "calibrated_sensor", "log"):
        table = {r["token"] for r in tables.table(name)}
        assert len(table) == len(tables.table(name)), name
        tokens |= table
    src = NuScenesTables(source, VERSION)
    src_tokens = {r["token"] for r in src.table("sample_data")}
    assert not src_tokens & tokens  # fresh tokens, also for the copy of each source scene
    s0 = tables.scene_sample_tokens(tables.table("scene")[0]["token"])
    front = tables.get("sample_data", tables.sample_data_token(s0[0], "CAM_FRONT"))
    assert (out / front["filename"]).is_file()  # the key frame's image through the symlink
    chain, tok = [], front["token"]
    while tok:
        rec = tables.get("sample_data", tok)
        chain.append(rec)
        tok = rec["next"]
    assert [r["is_key_frame"] for r in chain] == [True, False, False] * 5 + [True]
    assert all(b["timestamp"] > a["timestamp"] for a, b in zip(chain, chain[1:]))
    assert all(tables.get("sample_data", b["token"])["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
    assert chain[1]["sample_token"] == s0[0] and chain[1]["ego_pose_token"] != front["ego_pose_token"]
    # the annotations of the copies are the source's, in new instances
    src_s0 = src.scene_sample_tokens(src.table("scene")[0]["token"])
    i_src = build_sample_info(src, src_s0[2])
    i_rep = build_sample_info(tables, s0[2])
    np.testing.assert_array_equal(i_src.gt_boxes, i_rep.gt_boxes)
    np.testing.assert_array_equal(i_src.gt_velocity, i_rep.gt_velocity)


def _devkit():
    try:
        import sklearn.metrics  # noqa: F401
    except ImportError:  # the devkit imports sklearn at module top only for one renderer: stub it
        names = ("sklearn", "sklearn.metrics", "sklearn.metrics.pairwise")
        sk, metrics, pairwise = (types.ModuleType(n) for n in names)
        sk.metrics, metrics.pairwise = metrics, pairwise
        sys.modules.update({"sklearn": sk, "sklearn.metrics": metrics, "sklearn.metrics.pairwise": pairwise})
    nuscenes = pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit not installed (make devkit)")
    return nuscenes.NuScenes


def test_index_matches_the_devkit_on_a_replica_with_sweeps(source, tmp_path):
    NuScenes = _devkit()
    out = tmp_path / "rep"
    replicate_dataroot(ReplicateOptions(source=source, out=out, n_scenes=4, source_version=VERSION,
                                        version="v1.0-trainval", sweeps=2))
    nusc = NuScenes(version="v1.0-trainval", dataroot=str(out), verbose=False)
    idx = open_tables(out, "v1.0-trainval", index_dir=tmp_path / "cache")
    assert isinstance(idx, IndexedTables)
    for rec in nusc.sample:
        assert idx.channels_of(rec["token"]) == rec["data"]
        assert idx.annotation_tokens(rec["token"]) == rec["anns"]
        info = build_sample_info(idx, rec["token"])
        _, boxes, _ = nusc.get_sample_data(rec["data"]["LIDAR_TOP"])
        by_token = {b.token: b for b in boxes}
        for i, tok in enumerate(info.annotation_tokens):
            box = by_token[tok]
            np.testing.assert_allclose(info.gt_boxes[i, :3], box.center, atol=1e-9)
            np.testing.assert_allclose(info.gt_boxes[i, 3:6], box.wlh, atol=1e-12)
            d_yaw = info.gt_boxes[i, 6] - (-box.orientation.yaw_pitch_roll[0] - math.pi / 2)
            assert abs((d_yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-9
            np.testing.assert_array_equal(idx.box_velocity(tok), nusc.box_velocity(tok))


def _open_and_count(root: str) -> int:
    return len(open_tables(root, VERSION).annotation_tokens("bbbb-scene-a-s1"))


def test_processes_opening_a_fresh_dataroot_at_once_all_succeed(tmp_path):
    import multiprocessing

    root = build_dataroot(tmp_path / "a", n_a=3, n_b=1)
    expected = len(NuScenesTables(root, VERSION).annotation_tokens("bbbb-scene-a-s1"))
    with multiprocessing.get_context("fork").Pool(3) as pool:
        counts = pool.map(_open_and_count, [str(root)] * 6)
    assert counts == [expected] * 6 and expected > 0
    assert not [p for p in (root / VERSION).iterdir() if ".tmp-" in p.name]  # no build folder left behind


def test_bench_data_reports_the_opens_side_by_side(tmp_path):
    import subprocess

    root = build_dataroot(tmp_path / "a", n_a=3, n_b=1)
    proc = subprocess.run([sys.executable, "-m", "beverse", "bench", "data", "--dataroot", str(root), "--version",
                           VERSION, "--skip", "devkit,loader", "--map-poses", "2", "--map-tiles", "2", "--json"],
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    for mode in ("index_first", "index_second", "dataset", "plain"):
        assert res[mode]["samples"] == 4 and res[mode]["seconds"] > 0, mode
        assert res[mode]["peak_rss_mib"] >= res[mode]["base_rss_mib"] > 0, mode
    assert res["index_bytes"] > 0 and res["map"]["tiled_map"]["nodes"] == 4 * res["map"]["sample_map"]["nodes"]
    assert not (root / VERSION / INDEX_DIRNAME).exists()  # the bench builds its index in a scratch folder
