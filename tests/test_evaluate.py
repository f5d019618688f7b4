"""Evaluation: output files and keys, perfect map / motion IoU with ground-truth outputs, version / checkpoint
defaults, the devkit scene view, and (with sample_data) the devkit detection metrics through the CLI."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from train_fakes import FakeBEVDataset, fake_collate, toy_config  # noqa: E402

from beverse.evaluate import (DEMO_CHECKPOINT, DET_KEYS, EVAL_SPLIT_NAME, MAP_KEYS, MOTION_KEYS,  # noqa: E402
                              _make_view, complete_scenes, default_checkpoint, evaluate, format_metrics)
from beverse.data.motion_labels import aligned_motion_labels  # noqa: E402
from beverse.data.versions import resolve_version  # noqa: E402
from beverse.distributed import teardown_distributed  # noqa: E402
from beverse.model.beverse import BEVerse  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATA = REPO / "sample_data"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """2 shared CPU cores: one intra-op thread is faster than an oversubscribed pool."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = toy_config(motion_step=2.0)
    return cfg, BEVerse(cfg), FakeBEVDataset(cfg, n=2)


def test_evaluate_writes_both_files_with_every_key(setup, tmp_path, capsys):
    cfg, model, ds = setup
    metrics = evaluate(cfg, model, ds, tmp_path, collate_fn=fake_collate)
    assert set(metrics) == {"det", "map", "motion"}
    assert tuple(metrics["det"]) == DET_KEYS and tuple(metrics["map"]) == MAP_KEYS
    assert tuple(metrics["motion"]) == MOTION_KEYS
    # no nuScenes dataroot behind the fake dataset: det metrics are null, with the reason printed
    assert all(v is None for v in metrics["det"].values())
    assert "detection metrics unavailable" in capsys.readouterr().err
    for v in list(metrics["map"].values()) + list(metrics["motion"].values()):
        assert v is not None and 0.0 <= v <= 100.0
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    results = json.loads((tmp_path / "results_nusc.json").read_text())
    assert results["meta"]["use_camera"] is True and results["meta"]["use_lidar"] is False
    assert set(results["results"]) == {"fake-0", "fake-1"}
    for records in results["results"].values():
        for r in records:
            assert {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                    "detection_score", "attribute_name"} <= set(r)


def _ground_truth_forward(model: BEVerse, cfg):
    """A forward whose map and motion outputs are the batch's labels (one-hot logits, GT centerness / offsets)."""
    original = model.forward

    def forward(batch, **kwargs):
        out = original(batch, **kwargs)
        semantic = batch["semantic_indices"]
        out.outputs["map"] = F.one_hot(semantic, cfg.head.map.num_classes).permute(0, 3, 1, 2).float() * 10.0
        gt = aligned_motion_labels(batch, cfg, augmented=False)
        seg = gt["motion_segmentation"].clamp(max=1)
        centre = gt["instance_centerness"].clamp(1e-4, 1 - 1e-4)
        out.outputs["motion"] = {
            "segmentation": F.one_hot(seg, 2).permute(0, 1, 4, 2, 3).float() * 10.0,
            "instance_center": torch.logit(centre),
            "instance_offset": gt["instance_offset"].masked_fill(gt["instance_offset"] == 255, 0.0),
            "instance_flow": gt["instance_flow"].masked_fill(gt["instance_flow"] == 255, 0.0),
        }
        return out

    return forward


def test_ground_truth_outputs_score_100(setup, tmp_path, monkeypatch):
    cfg, model, ds = setup
    monkeypatch.setattr(model, "forward", _ground_truth_forward(model, cfg))
    metrics = evaluate(cfg, model, ds, tmp_path, collate_fn=fake_collate, batch_size=2, verbose=False)
    for k in MAP_KEYS:
        assert metrics["map"][k] == pytest.approx(100.0)
    assert metrics["motion"]["iou_short"] == pytest.approx(100.0)
    assert metrics["motion"]["iou_long"] == pytest.approx(100.0)
    # the instance post-processing recovers the GT instances from GT centres / offsets / flows
    assert metrics["motion"]["vpq_short"] == pytest.approx(100.0)
    assert metrics["motion"]["vpq_long"] == pytest.approx(100.0)


def test_motion_metrics_skip_samples_with_invalid_frames(setup, tmp_path):
    cfg, model, _ = setup
    ds = FakeBEVDataset(cfg, n=2, invalid_past_every=1)  # every sample misses its oldest frame
    metrics = evaluate(cfg, model, ds, tmp_path, collate_fn=fake_collate, verbose=False)
    assert all(v is None for v in metrics["motion"].values())
    assert metrics["map"]["mIoU"] is not None


def test_resolve_version_and_default_checkpoint(tmp_path):
    with pytest.raises(ValueError):
        resolve_version(tmp_path)
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "maps").mkdir()
    assert resolve_version(tmp_path) == "v1.0-mini"
    assert resolve_version(tmp_path, "v1.0-trainval") == "v1.0-trainval"
    (tmp_path / "v1.0-trainval").mkdir()
    with pytest.raises(ValueError, match="2"):
        resolve_version(tmp_path)
    assert default_checkpoint("nano") == DEMO_CHECKPOINT
    assert DEMO_CHECKPOINT.parts[-3:] == ("sample_data", "checkpoints", "nano.pth")
    with pytest.raises(ValueError):
        default_checkpoint("tiny")


class _Scenes:
    scenes = [("t0", "scene-0001", ["a", "b"]), ("t1", "scene-0002", ["c", "d"])]


def test_devkit_view_holds_only_completely_evaluated_scenes(tmp_path):
    assert complete_scenes(_Scenes(), {"a", "b", "c"}) == ["scene-0001"]
    root = tmp_path / "root"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "maps").mkdir()
    (root / "v1.0-mini" / "sample.json").write_text("[]")
    (root / "v1.0-mini" / "splits.json").write_text(json.dumps({"mine": ["scene-0002"]}))
    view = tmp_path / "view"
    view.mkdir()
    _make_view(root, "v1.0-mini", ["scene-0001"], view)
    assert (view / "maps").is_symlink() and (view / "v1.0-mini" / "sample.json").is_symlink()
    splits = json.loads((view / "v1.0-mini" / "splits.json").read_text())
    assert splits == {"mine": ["scene-0002"], EVAL_SPLIT_NAME: ["scene-0001"]}
    # the dataroot itself is untouched
    assert json.loads((root / "v1.0-mini" / "splits.json").read_text()) == {"mine": ["scene-0002"]}


def test_format_metrics_table():
    text = format_metrics({"det": dict.fromkeys(DET_KEYS), "map": {"mIoU": 48.7123}, "motion": {"iou_short": 1.0}})
    lines = text.splitlines()
    assert lines[0].split() == ["task", "metric", "value"]
    assert any(line.split() == ["det", "mAP", "-"] for line in lines)
    assert any(line.split() == ["map", "(%)", "mIoU", "48.71"] for line in lines)


@pytest.mark.slow
@pytest.mark.skipif(not (DEMO_CHECKPOINT.is_file() and SAMPLE_DATA.is_dir()), reason="no sample_data checkpoint")
def test_cli_on_sample_data_with_the_devkit(tmp_path):
    pytest.importorskip("nuscenes.eval.detection.evaluate")
    from beverse.cli import main as cli_main
    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset

    version = resolve_version(SAMPLE_DATA)
    ds = BEVerseDataset(SAMPLE_DATA, version, get_config("nano"), None, train=False)
    first_scene = ds.scenes[0][2]
    rc = cli_main(["eval", "--config", "nano", "--dataroot", str(SAMPLE_DATA), "--out", str(tmp_path),
                   "--limit", str(len(first_scene)), "--threads", "1"])
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert 0.0 <= metrics["det"]["mAP"] <= 1.0 and 0.0 <= metrics["det"]["NDS"] <= 1.0
    assert all(v is None or math.isfinite(v) for v in metrics["det"].values())
    results = json.loads((tmp_path / "results_nusc.json").read_text())
    assert set(results["results"]) == set(first_scene)


@pytest.mark.slow
def test_generated_dataroot_train_then_eval_through_the_cli(tmp_path):
    """End to end on a freshly generated 1-scene dataroot: `beverse train` 2 steps, then `beverse eval` with the
    devkit on the whole scene (motion is scored on the samples whose 7 frames are valid)."""
    pytest.importorskip("beverse.synth.cli")
    pytest.importorskip("nuscenes.eval.detection.evaluate")
    from beverse.cli import main as cli_main

    root, train_out, eval_out = tmp_path / "root", tmp_path / "train", tmp_path / "eval"
    assert cli_main(["generate", "--out", str(root), "--scenes", "1", "--samples-per-scene", "8",
                     "--image-size", "352x198", "--lidar-beams", "8", "--lidar-azimuths", "90"]) == 0
    # no --split: a v1.0-mini dataroot without a "train" split trains on mini_train
    assert cli_main(["train", "--config", "nano", "--dataroot", str(root), "--out", str(train_out), "--max-iters",
                     "2", "--batch-size", "1", "--threads", "1", "--log-every", "1", "--depth-weight", "1.0",
                     "--no-past-grad"]) == 0
    logged = [json.loads(line) for line in (train_out / "log.jsonl").read_text().splitlines()]
    # the auxiliary depth loss is logged and near the uniform-distribution value log(59) = 4.08 at the start
    assert len(logged) == 2 and all(1.0 < rec["depth.loss_depth"] < 8.0 for rec in logged)
    assert cli_main(["eval", "--config", "nano", "--checkpoint", str(train_out / "latest.pth"), "--dataroot",
                     str(root), "--out", str(eval_out), "--threads", "1"]) == 0
    metrics = json.loads((eval_out / "metrics.json").read_text())
    assert all(v is None or 0.0 <= v for v in metrics["det"].values())  # TP errors may be NaN -> null
    assert 0.0 <= metrics["det"]["mAP"] <= 1.0 and 0.0 <= metrics["det"]["NDS"] <= 1.0
    assert all(v is not None and 0.0 <= v <= 100.0 for v in metrics["map"].values())
    assert all(v is not None and 0.0 <= v <= 100.0 for v in metrics["motion"].values())
    assert (eval_out / "det_eval" / "metrics_summary.json").is_file()
    assert len(json.loads((eval_out / "results_nusc.json").read_text())["results"]) == 8


def _eval_rank(rank: int, world_size: int, port: int, out: str) -> None:
    """One torchrun-like process: its own process group member, model and dataset built as in one process."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        torch.manual_seed(0)
        cfg = toy_config(motion_step=2.0)
        metrics = evaluate(cfg, BEVerse(cfg), FakeBEVDataset(cfg, n=5), out, collate_fn=fake_collate,
                           verbose=False)
        assert (metrics != {}) == (rank == 0)  # only rank 0 reports
    finally:
        teardown_distributed()


def test_two_gloo_processes_evaluate_like_one(tmp_path):
    """``torchrun --nproc_per_node 2 -m beverse eval``: shards of 3 and 2 samples, gathered on rank 0, give the
    metrics and the submission of a single process exactly."""
    import socket

    import torch.multiprocessing as mp

    torch.manual_seed(0)
    cfg = toy_config(motion_step=2.0)
    single = evaluate(cfg, BEVerse(cfg), FakeBEVDataset(cfg, n=5), tmp_path / "one", collate_fn=fake_collate,
                      verbose=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_eval_rank, args=(2, port, str(tmp_path / "two")), nprocs=2, join=True)
    assert json.loads((tmp_path / "two" / "metrics.json").read_text()) == single
    one = json.loads((tmp_path / "one" / "results_nusc.json").read_text())
    two = json.loads((tmp_path / "two" / "results_nusc.json").read_text())
    assert set(two["results"]) == {f"fake-{i}" for i in range(5)} and two == one
    assert all(v is not None for v in single["map"].values())
