"""The whole model: parameter counts, official state-dict conformance, stage shapes, checkpoints, backward."""
import dataclasses
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from beverse.checkpoint import CheckpointError, load_checkpoint, manifest_lines, read_state_dict, save_checkpoint
from beverse.config import get_config
from beverse.info import summary
from beverse.model.beverse import BEVerse, Stage
from beverse.testing import random_batch

DATA_DIR = Path(__file__).resolve().parent / "data"  # official state-dict manifests (tests/data/README.md)


def meta_model(name: str) -> BEVerse:
    with torch.device("meta"):
        return BEVerse(get_config(name))


@pytest.mark.parametrize("name,params,entries", [
    ("tiny", 102_454_877, 1042), ("small", 123_772_781, 1210), ("tiny-det", 55_821_924, None),
    ("tiny-map", 54_893_602, None), ("tiny-motion", 62_442_259, None), ("tiny-1f", 95_988_676, None),
    ("small-1f", 117_306_580, None),
])
def test_parameter_counts_match_the_paper(name, params, entries):
    m = meta_model(name)
    assert m.trainable_parameters() == params
    if entries is not None:
        assert len(m.state_dict()) == entries


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_state_dict_equals_official_manifest(name):
    manifest = DATA_DIR / f"official_keys_{name}.tsv"
    official = [ln for ln in manifest.read_text().splitlines() if ln and not ln.startswith("#")]
    assert manifest_lines(meta_model(name)) == official


def test_info_cli_json():
    out = subprocess.run([sys.executable, "-m", "beverse", "info", "--config", "tiny", "--json"],
                         capture_output=True, text=True, check=True, timeout=120)
    info = json.loads(out.stdout)
    assert info["params_total"] == 102_454_877 and info["state_dict_entries"] == 1042
    assert set(info["params_by_module"]) == {"img_backbone", "img_neck", "transformer", "temporal_model", "pts_bbox_head"}
    assert sum(info["params_by_module"].values()) == info["params_total"]
    assert info["input_size"] == {"frames": 3, "cameras": 6, "height": 256, "width": 704}
    # Swin-T alone is 37.3 GFLOP per 256x704 image (CPU notes); 18 images plus neck, heads: thousands of GFLOPs
    assert 4000 < info["gflops"] < 5000
    assert info["gflops_by_stage"]["image_encoder"] > 18 * 37.0


def test_info_keys_cli_format():
    out = subprocess.run([sys.executable, "-m", "beverse", "info", "--config", "nano", "--keys"],
                         capture_output=True, text=True, check=True, timeout=120)
    lines = out.stdout.strip().splitlines()
    assert len(lines) == summary(get_config("nano"), with_flops=False)["state_dict_entries"]
    name, shape, dtype = lines[0].split("\t")
    assert dtype == "float32" and all(s.isdigit() for s in shape.split(","))
    assert any(ln.endswith("\t\tint64") for ln in lines)  # num_batches_tracked scalars: empty shape


def test_tiny_stage_shapes_full_size_on_meta():
    """docs/PAPER_TO_CODE.md §14.2 shapes for a Tiny forward with B = 1 (meta device: shapes without the 60 s of compute)."""
    m = meta_model("tiny").eval()
    with torch.device("meta"):
        b = random_batch(get_config("tiny"), device="meta")
    b.pop("img_is_valid")
    out = m(b)
    assert out.image_features.shape == (1, 3, 6, 512, 16, 44)
    assert out.depth.shape == (1, 3, 6, 59, 16, 44)
    assert out.bev_frames.shape == (1, 3, 64, 128, 128)
    assert out.present_bev.shape == (1, 64, 128, 128)
    assert out.outputs["map"].shape == (1, 4, 200, 400)
    assert out.outputs["motion"]["segmentation"].shape == (1, 5, 2, 200, 200)
    assert out.outputs["motion"]["instance_flow"].shape == (1, 5, 2, 200, 200)
    det = out.outputs["3dod"]
    assert [d["heatmap"].shape[1] for d in det] == [1, 2, 2, 1, 2, 2]
    assert all(d["heatmap"].shape[-2:] == (128, 128) for d in det)


@pytest.fixture(scope="module")
def nano():
    torch.manual_seed(0)
    return BEVerse(get_config("nano")).eval()


def test_nano_stage_shapes_and_stop_after(nano):
    cfg = nano.cfg
    b = random_batch(cfg)
    with torch.inference_mode():
        full = nano(b)
        part = nano(b, stop_after=Stage.PRESENT_BEV)
    assert full.image_features.shape == (1, 3, 6, 128, 8, 22)
    assert full.depth.shape == (1, 3, 6, 59, 8, 22)
    assert torch.allclose(full.depth.sum(3), torch.ones(1, 3, 6, 8, 22), atol=1e-5)
    assert full.bev_frames.shape == (1, 3, 32, 64, 64)
    assert full.present_bev.shape == (1, 32, 64, 64)
    assert full.task_features["map"].shape == (1, 32, 100, 200)
    assert full.task_features["motion"].shape == (1, 32, 50, 50)
    assert full.outputs["map"].shape == (1, 4, 100, 200)
    assert full.outputs["motion"]["segmentation"].shape == (1, 5, 2, 50, 50)
    with torch.inference_mode():  # re-decoding from the cached present BEV gives the same outputs
        redo = nano.decode(type(part)(present_bev=part.present_bev))
    assert part.outputs == {} and torch.allclose(part.present_bev, full.present_bev, atol=1e-5)
    assert torch.allclose(redo.outputs["map"], full.outputs["map"], atol=1e-5)


def test_grid_change_redecodes_one_task(nano):
    from beverse.config import BEVGrid
    b = random_batch(nano.cfg)
    with torch.inference_mode():
        out = nano(b)
        g = BEVGrid((-20.0, 20.0, 0.2), (-10.0, 10.0, 0.2))
        out.outputs.pop("map")
        nano.decode(out, grids={"map": g}, tasks=("map",))
    assert out.outputs["map"].shape == (1, 4, 100, 200)
    assert out.grids["map"] == g


def test_synthetic_official_checkpoint_loads_strictly_and_reproduces_outputs(tmp_path):
    """Random tensors with the official names and shapes, saved as an mmcv dict with `module.` prefixes."""
    cfg = get_config("tiny")
    torch.manual_seed(0)
    src = BEVerse(cfg).eval()
    sd = {f"module.{k}": (v + 0.01 * torch.randn_like(v) if v.is_floating_point() and "frustum" not in k else v)
          for k, v in src.state_dict().items()}
    path = tmp_path / "beverse_tiny.pth"
    torch.save({"meta": {"mmcv_version": "1.3.14", "CLASSES": ["car"]}, "state_dict": sd}, path)
    dst = BEVerse(cfg).eval()
    rep = load_checkpoint(dst, path)
    assert rep.ok and rep.loaded == 1042 and rep.meta["mmcv_version"] == "1.3.14"
    x = torch.randn(1, 3, 64, 192)
    present = torch.randn(1, 64, 128, 128)
    with torch.inference_mode():
        ref_feat = src.image_view_encoder(x)
        src.load_state_dict({k[7:]: v for k, v in sd.items()})
        ref_feat = src.image_view_encoder(x)
        got_feat = dst.image_view_encoder(x)
        ref_map = src.pts_bbox_head.decode("map", src.pts_bbox_head.task_feature("map", present, None, cfg.head.map.grid))
        got_map = dst.pts_bbox_head.decode("map", dst.pts_bbox_head.task_feature("map", present, None, cfg.head.map.grid))
    assert torch.equal(ref_feat, got_feat) and torch.equal(ref_map, got_map)


def test_nano_checkpoint_round_trip(tmp_path, nano):
    path = tmp_path / "nano.pth"
    save_checkpoint(nano, path, meta={"config": "nano"})
    other = BEVerse(get_config("nano")).eval()
    load_checkpoint(other, path)
    b = random_batch(nano.cfg)
    with torch.inference_mode():
        a, c = nano(b).outputs, other(b).outputs
    assert torch.equal(a["map"], c["map"]) and torch.equal(a["motion"]["instance_flow"], c["motion"]["instance_flow"])


def test_bad_checkpoints_give_clear_errors(tmp_path, nano):
    good = tmp_path / "good.pth"
    save_checkpoint(nano, good)
    trunc = tmp_path / "truncated.pth"
    trunc.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(nano, trunc)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(nano, tmp_path / "nope.pth")
    # wrong architecture: a tiny checkpoint into nano
    sd, _ = read_state_dict(good)
    shaped = dict(sd)
    key = "transformer.depthnet.weight"
    shaped[key] = torch.zeros(5, 5, 1, 1)
    shaped.pop("img_neck.up.conv.0.weight")
    shaped["extra.weight"] = torch.zeros(1)
    bad = tmp_path / "misshaped.pth"
    torch.save({"state_dict": shaped}, bad)
    before = nano.transformer.depthnet.weight.clone()
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(nano, bad)
    msg = str(e.value)
    assert key in msg and "(5, 5, 1, 1)" in msg and "img_neck.up.conv.0.weight" in msg and "extra.weight" in msg
    assert torch.equal(nano.transformer.depthnet.weight, before)  # nothing half-loaded
    # NaN weights are reported
    nan = dict(sd)
    nan[key] = torch.full_like(sd[key], float("nan"))
    nanp = tmp_path / "nan.pth"
    torch.save({"state_dict": nan}, nanp)
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(nano, nanp)


class _Exploit:
    def __reduce__(self):
        return (Path.touch, (Path("/tmp/beverse_pwned_marker"),))


def test_code_running_pickle_is_refused(tmp_path, nano):
    marker = Path("/tmp/beverse_pwned_marker")
    marker.unlink(missing_ok=True)
    p = tmp_path / "evil.pth"
    with open(p, "wb") as f:
        pickle.dump({"state_dict": {"a": _Exploit()}}, f)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(nano, p)
    assert not marker.exists()


def test_wrong_image_size_is_a_clear_error(nano):
    b = random_batch(nano.cfg, image_size=(64, 192))
    with pytest.raises(ValueError, match=r"imgs must be \[B, S, N, 3, 128, 352\]"):
        nano(b)


def test_backward_reaches_the_backbone():
    base = get_config("nano")
    cfg = dataclasses.replace(base, image_encoder=dataclasses.replace(base.image_encoder, image_size=(64, 192)))
    torch.manual_seed(0)
    m = BEVerse(cfg).train()
    b = random_batch(cfg, batch_size=2)
    h, w = cfg.head.motion.grid.shape
    fut = torch.rand(2, cfg.n_future * 6, h, w)
    out = m(b, motion_kwargs={"future_distribution_inputs": fut})
    mo = out.outputs["motion"]
    assert {"present_mu", "future_mu", "present_log_sigma", "future_log_sigma"} <= set(mo)
    loss = out.outputs["map"].square().mean() + sum(v.square().mean() for v in mo.values())
    loss = loss + sum(t.square().mean() for d in out.outputs["3dod"] for t in d.values())
    loss.backward()
    g = m.img_backbone.conv1.weight.grad
    assert g is not None and float(g.abs().sum()) > 0
    assert m.transformer.depthnet.weight.grad.abs().sum() > 0
    assert m.transformer.frustum.grad is None


@pytest.mark.slow
def test_tiny_forward_full_size_cpu():
    """One real Tiny forward at 256x704, 3 frames x 6 cameras (about a minute on 2 cores)."""
    cfg = get_config("tiny")
    m = BEVerse(cfg).eval()
    with torch.inference_mode():
        out = m(random_batch(cfg))
    assert out.outputs["motion"]["segmentation"].shape == (1, 5, 2, 200, 200)
    assert torch.isfinite(out.outputs["map"]).all()
