"""Broken data: each test breaks one thing in a copy of a small generated dataroot (1 scene x 8 keyframes, 352x198
JPEGs) and runs the real studio API on loopback over it. A sample whose files are missing or corrupt is reported as
unusable (422, the message names the file), the samples whose inputs do not touch the broken file keep working,
and the server keeps serving. Dataroot-wide damage (a truncated table) stops ``beverse serve`` with a message that
names the file, never a traceback.

Blast radius (by design of the dataset): a sample's item reads the images of its past 2 frames and the tables
(poses, calibration, boxes) of its future 4 frames, so a broken JPEG of keyframe k makes k, k+1, k+2 unusable and
a broken calibration record of keyframe k makes k-4 .. k+2 unusable.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from app.cli import add_arguments as serve_arguments
from app.cli import main as serve_main
from beverse.cli import main as beverse_main
from beverse.config import get_config
from beverse.data.dataset import BEVerseDataset
from reliability_helpers import assert_serving, studio_server
from test_app_fixtures import FakeDataset, primed_model

VERSION = "v1.0-mini"
BROKEN = 7  # the keyframe whose files are broken (the last one: only 3..6 share its windows)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("gen") / "dataroot"
    assert beverse_main(["generate", "--out", str(root), "--scenes", "1", "--samples-per-scene", "8", "--seed", "1",
                         "--image-size", "352x198"]) == 0
    return root


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    return primed_model()  # silent detection groups: a light post-processing


def _copy(base: Path, tmp_path: Path) -> Path:
    root = tmp_path / "dataroot"
    shutil.copytree(base, root)
    return root


def _table(root: Path, name: str) -> Path:
    return root / VERSION / f"{name}.json"


def _tokens(root: Path) -> list[str]:
    return BEVerseDataset(root, VERSION, get_config("nano")).scenes[0][2]


def _sample_data(root: Path, token: str, channel: str) -> dict:
    sd = json.loads(_table(root, "sample_data").read_text())
    return next(r for r in sd if r["sample_token"] == token and f"/{channel}/" in r["filename"] and r["is_key_frame"])


def _serve(model, root: Path, tmp_path: Path):
    return studio_server(model, BEVerseDataset(root, VERSION, model.cfg), tmp_path, label=str(root))


def _check_unusable(client, token: str, *needles: str) -> None:
    """Every per-sample endpoint refuses ``token`` with a 422 JSON message containing ``needles``."""
    for r in (client.post(f"/api/samples/{token}/predict", json={}),
              client.get(f"/api/samples/{token}/depth", params={"camera": "CAM_FRONT", "u": 100, "v": 60}),
              client.get(f"/api/samples/{token}/bev/map_pred.png")):
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert "unusable" in detail and token in detail
        for needle in needles:
            assert needle in detail, (needle, detail)


def _check_works(client, token: str) -> None:
    """The sample loads (every file of its item is read) and runs through the image encoder and depth net: the
    depth probe is the cheapest endpoint that does both (a full predict is 3-10x slower on a busy 2-core box)."""
    r = client.get(f"/api/samples/{token}/depth", params={"camera": "CAM_FRONT", "u": 176, "v": 100})
    assert r.status_code == 200, r.text
    assert r.json()["gt_depth"] is not None


def test_missing_jpeg(base, model, tmp_path):
    root = _copy(base, tmp_path)
    tokens = _tokens(root)
    rec = _sample_data(root, tokens[5], "CAM_BACK_LEFT")
    (root / rec["filename"]).unlink()
    with _serve(model, root, tmp_path) as (_, client):
        for k in (5, 6, 7):  # the file is an input (present or past frame) of keyframes 5..7
            _check_unusable(client, tokens[k], "missing image file", rec["filename"])
        _check_works(client, tokens[4])
        assert_serving(client)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_jpeg(base, model, tmp_path, damage):
    root = _copy(base, tmp_path)
    tokens = _tokens(root)
    rec = _sample_data(root, tokens[BROKEN], "CAM_FRONT")
    path = root / rec["filename"]
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 3], "garbage": b"\xff\xd8\xff" + b"\x00junk" * 50}[damage])
    with _serve(model, root, tmp_path) as (_, client):
        _check_unusable(client, tokens[BROKEN], "corrupt image file", rec["filename"])
        _check_works(client, tokens[4])
        assert_serving(client)


def test_missing_camera(base, model, tmp_path):
    root = _copy(base, tmp_path)
    tokens = _tokens(root)
    rec = _sample_data(root, tokens[BROKEN], "CAM_BACK")
    table = [r for r in json.loads(_table(root, "sample_data").read_text()) if r["token"] != rec["token"]]
    _table(root, "sample_data").write_text(json.dumps(table))
    with _serve(model, root, tmp_path) as (_, client):
        _check_unusable(client, tokens[BROKEN], "sample_data.json", "CAM_BACK")
        _check_works(client, tokens[0])
        assert_serving(client)


@pytest.mark.parametrize("intrinsic, rotation", [
    ([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], None),  # singular
    ([[500.0, 0.0, 176.0], [0.0, math.nan, 99.0], [0.0, 0.0, 1.0]], None),  # NaN focal length
    (None, [math.nan, 0.0, 0.0, 0.0]),  # NaN extrinsic rotation
])
def test_bad_calibration(base, model, tmp_path, intrinsic, rotation):
    """A calibrated_sensor record used by one keyframe only (a copy with its own token) is singular / NaN."""
    root = _copy(base, tmp_path)
    tokens = _tokens(root)
    rec = _sample_data(root, tokens[BROKEN], "CAM_FRONT_RIGHT")
    cs_table = json.loads(_table(root, "calibrated_sensor").read_text())
    bad = dict(next(c for c in cs_table if c["token"] == rec["calibrated_sensor_token"]), token="broken-calibration")
    if intrinsic is not None:
        bad["camera_intrinsic"] = intrinsic
    if rotation is not None:
        bad["rotation"] = rotation
    _table(root, "calibrated_sensor").write_text(json.dumps(cs_table + [bad]))  # NaN written as a NaN literal
    sd_table = json.loads(_table(root, "sample_data").read_text())
    for r in sd_table:
        if r["token"] == rec["token"]:
            r["calibrated_sensor_token"] = "broken-calibration"
    _table(root, "sample_data").write_text(json.dumps(sd_table))
    with _serve(model, root, tmp_path) as (_, client):
        _check_unusable(client, tokens[BROKEN], "calibrated_sensor", "broken-calibration")
        _check_works(client, tokens[1])  # its label window (1..5) does not reach keyframe 7
        assert_serving(client)


def test_absent_map_file(base, model, tmp_path):
    root = _copy(base, tmp_path)
    tokens = _tokens(root)
    maps = list((root / "maps" / "expansion").glob("*.json"))
    assert maps
    for m in maps:
        m.unlink()
    with _serve(model, root, tmp_path) as (_, client):
        # the map GT of every keyframe of the (only) location needs it: all report the file, the server serves on
        _check_unusable(client, tokens[3], "missing file", str(Path("maps") / "expansion"))
        assert_serving(client)
        assert client.get("/api/scenes").json()[0]["sample_count"] == 8


def test_scene_start_has_fewer_than_three_past_frames(base, model, tmp_path):
    """Keyframes 0 and 1 have 0 and 1 past frames: the present frame stands in for the missing ones."""
    with _serve(model, base, tmp_path) as (srv, client):
        tokens = _tokens(base)
        first = client.post(f"/api/samples/{tokens[0]}/predict", json={})
        assert first.status_code == 200, first.text
        j = first.json()
        assert j["index_in_scene"] == 0 and j["gt_box_count"] is not None
        assert j["work"]["images_encoded"] == 6 and j["work"]["bev_frames_computed"] == 1
        _check_works(client, tokens[1])  # 1 past frame: loads and encodes
        assert srv.studio.session.counters.images_encoded == 12  # only keyframe 1 was new


def _serve_cli(root: Path, capsys) -> tuple[int, str]:
    import argparse

    p = argparse.ArgumentParser()
    serve_arguments(p)
    args = p.parse_args(["--dataroot", str(root), "--no-viser", "--no-rerun", "--port", "0"])
    rc = serve_main(args)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("table, damage", [
    ("sample_annotation", "truncate"), ("sample", "truncate"), ("calibrated_sensor", "not-a-list"),
    ("scene", "missing-field"), ("ego_pose", "delete"), ("sample_data", "empty"),
])
def test_broken_table_stops_serve_with_the_file_named(base, tmp_path, capsys, table, damage):
    root = _copy(base, tmp_path)
    path = _table(root, table)
    text = path.read_text()
    if damage == "truncate":
        path.write_text(text[: len(text) // 2])
    elif damage == "not-a-list":
        path.write_text(json.dumps({"token": "x"}))
    elif damage == "missing-field":
        rows = json.loads(text)
        del rows[0]["name"]
        path.write_text(json.dumps(rows))
    elif damage == "delete":
        path.unlink()
    else:
        path.write_text("")
    rc, err = _serve_cli(root, capsys)
    assert rc == 2
    assert f"{table}.json" in err and "error:" in err
    assert "Traceback" not in err


class _NaNCalibration(FakeDataset):
    """The fake dataset, with NaN intrinsics for one sample and a singular one for another."""

    def load_sample(self, token):
        item = super().load_sample(token)
        if token == "sample-0-1":
            item["intrins"][..., 0, 0] = float("nan")
        if token == "sample-0-2":
            item["intrins"][-1, 2] = 0.0
        return item


def test_non_finite_model_inputs_are_refused_before_the_model(model, tmp_path):
    """Any dataset: an item with NaN / singular calibration never reaches the model (whose outputs would be NaN)."""
    with studio_server(model, _NaNCalibration(root=tmp_path / "data"), tmp_path) as (srv, client):
        r = client.post("/api/samples/sample-0-1/predict", json={})
        assert r.status_code == 422 and "intrins contain NaN" in r.json()["detail"]
        r = client.post("/api/samples/sample-0-2/predict", json={})
        assert r.status_code == 422 and "singular" in r.json()["detail"]
        assert srv.studio.session.counters.images_encoded == 0
        _check_works(client, "sample-1-0")
        assert_serving(client)
