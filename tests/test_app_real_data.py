"""The studio on a real nuScenes-schema dataroot written by ``beverse generate`` (1 scene x 3 keyframes):
``beverse serve`` as a subprocess, ``beverse record``, and the session's depth probe against the depth PNGs."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import torch

from bench.load import stop_server
from beverse.checkpoint import save_checkpoint
from beverse.cli import main as beverse_main
from test_app_fixtures import free_port, primed_model
from test_viewers_rerun import check_content

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    rc = beverse_main(["generate", "--out", str(root), "--scenes", "1", "--samples-per-scene", "3"])
    assert rc == 0
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "primed.pth"
    save_checkpoint(primed_model(), path, meta={"note": "random weights, primed biases (tests)"})
    return path


def test_session_on_real_data_and_depth_png(dataroot):
    from app.dataset_view import DatasetView
    from app.session import ModelSession
    from beverse.data.dataset import BEVerseDataset

    torch.set_num_threads(2)
    model = primed_model()
    ds = BEVerseDataset(dataroot, "v1.0-mini", model.cfg)
    session = ModelSession(model, DatasetView(ds), random_weights=True)
    token = ds.scenes[0][2][1]
    r = session.predict(token)
    f = r.frame
    assert r.work["images_encoded"] == 12  # frames t-2 (= t-1's scene start stand-in) and t-1 are two samples
    assert f.gt_boxes is not None and f.map_iou is not None and f.scene_name == ds.scenes[0][1]
    assert all(c.gt_depth is not None for c in f.cameras), "depth PNGs are read"
    probe = session.depth_probe(token, "CAM_FRONT", 176.0, 120.0)  # the road right in front of the car
    assert probe.gt_depth is not None and 1.0 < probe.gt_depth < 30.0


def test_record_cli(dataroot, checkpoint, tmp_path):
    out = tmp_path / "out" / "scene.rrd"
    rc = beverse_main(["record", "--dataroot", str(dataroot), "--checkpoint", str(checkpoint), "--samples", "1:3",
                       "--out", str(out)])
    assert rc == 0 and out.is_file() and not list(out.parent.glob("*.tmp"))
    check_content(out, 2, gt_per_frame=None)


def test_record_cli_streams_each_keyframe_once(dataroot, checkpoint, tmp_path, monkeypatch):
    """``beverse record`` over a 3-keyframe scene encodes 3 x 6 images (a forward per keyframe: 3 x 18), counted at
    the model's image-view encoder; ``--device cpu`` goes through ``load_model``."""
    import beverse.loading

    images, devices = [], []
    real = beverse.loading.load_model

    def counting_load(*args, **kwargs):
        loaded = real(*args, **kwargs)
        devices.append(str(loaded.device))
        encode = loaded.model.image_view_encoder

        def counted(imgs):
            images.append(imgs.shape[0] * imgs.shape[1] if imgs.dim() == 5 else imgs.shape[0])
            return encode(imgs)
        loaded.model.image_view_encoder = counted
        return loaded

    monkeypatch.setattr(beverse.loading, "load_model", counting_load)
    out = tmp_path / "all.rrd"
    rc = beverse_main(["record", "--dataroot", str(dataroot), "--checkpoint", str(checkpoint), "--samples", "0:3",
                       "--device", "cpu", "--out", str(out)])
    assert rc == 0 and devices == ["cpu"]
    assert sum(images) == 3 * 6 and len(images) == 3
    check_content(out, 3, gt_per_frame=None)


def test_record_cli_bad_inputs(dataroot, tmp_path, capsys):
    out = str(tmp_path / "x.rrd")
    assert beverse_main(["record", "--dataroot", str(dataroot), "--scene", "nope", "--out", out]) == 2
    assert "unknown scene" in capsys.readouterr().err
    assert beverse_main(["record", "--dataroot", str(dataroot), "--samples", "5:9", "--out", out]) == 2
    assert "selects no keyframe" in capsys.readouterr().err
    assert beverse_main(["record", "--dataroot", str(dataroot), "--out", str(tmp_path / "x.txt")]) == 2
    assert beverse_main(["record", "--dataroot", str(dataroot), "--device", "tpu", "--out", out]) == 2
    assert "invalid device" in capsys.readouterr().err
    assert not os.path.exists(out)


def test_serve_cli_end_to_end(dataroot, checkpoint, tmp_path):
    port, vport, rport, gport = free_port(), free_port(), free_port(), free_port()
    cmd = [sys.executable, "-m", "beverse", "serve", "--dataroot", str(dataroot), "--checkpoint", str(checkpoint),
           "--port", str(port), "--viser-port", str(vport), "--rerun-port", str(rport),
           "--rerun-grpc-port", str(gport), "--recordings", str(tmp_path / "rec")]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        base = f"http://127.0.0.1:{port}"
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                if httpx.get(base + "/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() - t0 < 240, "beverse serve did not come up"
            time.sleep(0.5)
        health = httpx.get(base + "/api/health").json()
        assert health["random_weights"] is False and health["checkpoint"] == str(checkpoint)
        assert health["viewers"]["viser"] == f"http://127.0.0.1:{vport}/"
        assert health["viewers"]["rerun"].startswith(f"http://127.0.0.1:{rport}/?url=")
        scenes = httpx.get(base + "/api/scenes").json()
        token = httpx.get(f"{base}/api/scenes/{scenes[0]['token']}/samples").json()[0]["token"]
        r = httpx.post(f"{base}/api/samples/{token}/predict", json={}, timeout=300)
        assert r.status_code == 200 and r.json()["boxes"]
        assert httpx.get(f"http://127.0.0.1:{vport}/", timeout=10).status_code == 200
        assert httpx.get(f"http://127.0.0.1:{rport}/", timeout=10).status_code == 200
        assert scenes[0]["name"] in httpx.get(base + "/").text
    finally:
        stop_server(proc)
    for p in (port, vport, rport, gport):
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{p}/", timeout=2)
