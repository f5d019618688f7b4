"""Training: losses and gradients of a step, exact resume, CBGS resampling, a 2-process torchrun run."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fakes import FakeBEVDataset, fake_collate, toy_config  # noqa: E402

from beverse.train import (GRAD_CLIP_NORM, ClassBalancedSampler, SkipFirst, Trainer, cbgs_indices,  # noqa: E402
                           future_distribution_inputs, parse_args, train)

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATA = REPO / "sample_data"


def _args(out: Path, *extra: str) -> object:
    return parse_args(["--config", "nano", "--dataroot", "unused", "--out", str(out), "--batch-size", "1",
                       "--log-every", "1", "--threads", "1", "--precision", "fp32", *extra])


def _expected_loss_keys(cfg) -> set[str]:
    det = {f"3dod.task{g}.{k}" for g in range(len(cfg.head.det.tasks)) for k in ("loss_heatmap", "loss_bbox")}
    motion = {f"motion.loss_motion_{k}" for k in ("seg", "centerness", "offset", "flow", "prob")}
    return det | motion | {"map.loss_semantic_seg"}


def test_two_steps_finite_losses_every_key_and_backbone_gradients(tmp_path):
    cfg = toy_config()
    trainer = Trainer(cfg, _args(tmp_path, "--max-iters", "2"), dataset=FakeBEVDataset(cfg, n=2),
                      collate_fn=fake_collate)
    lrs = []
    for i in range(2):
        values = trainer.train_step(fake_collate([trainer.dataset[i]]))
        lrs.append(trainer.optimizer.param_groups[0]["lr"])
        assert _expected_loss_keys(cfg) <= set(values)
        assert all(math.isfinite(v) for v in values.values())
        # the total is the sum of every task-weighted "loss" entry (the *_sum log entries are not added again)
        total = sum(v for k, v in values.items() if "loss" in k and k != "loss")
        assert values["loss"] == pytest.approx(total, rel=1e-5)
        assert values["3dod_sum"] + values["map_sum"] + values["motion_sum"] == pytest.approx(total, rel=1e-5)
        grads = [p.grad for p in trainer.module.img_backbone.parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads)
        assert sum(float(g.abs().sum()) for g in grads) > 0
    assert trainer.iteration == 2
    # the schedule was applied per iteration: 2 iterations -> up phase of int(0.8) = 0 iterations, so the first
    # step already runs the cosine down from 10 x base
    assert lrs[0] == pytest.approx(2e-3) and lrs[1] == pytest.approx(2e-4 * (1e-4 + 10) / 2, rel=1e-6)
    # gradients are clipped to L2 norm 35 before the step
    norm = torch.sqrt(sum((p.grad ** 2).sum() for p in trainer.module.parameters() if p.grad is not None))
    assert float(norm) <= GRAD_CLIP_NORM * (1 + 1e-4)


def test_channels_last_weights_train_like_the_standard_layout(tmp_path):
    """The default trainer stores conv weights channels-last (a faster step on CPU): same losses and gradients as
    the standard layout up to float32 rounding, and its checkpoints are written in the standard layout."""
    cfg = toy_config()
    ds = FakeBEVDataset(cfg, n=1)
    batch = fake_collate([ds[0]])
    fast = Trainer(cfg, _args(tmp_path / "a", "--max-iters", "2"), dataset=ds, collate_fn=fake_collate)
    plain = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "2", "--contiguous-weights"), dataset=ds,
                    collate_fn=fake_collate)
    plain.module.load_state_dict(fast.module.state_dict())
    convs = [m for m in fast.module.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d))]
    assert any(m.weight.dim() == 5 for m in convs)
    for m in convs:
        fmt = torch.channels_last_3d if m.weight.dim() == 5 else torch.channels_last
        assert m.weight.is_contiguous(memory_format=fmt) and m.weight.stride(1) == 1  # channels innermost
    assert fast.optimizer.defaults["fused"]  # AdamW's fused kernel
    assert all(m.weight.is_contiguous() and (m.weight[0, :, ...].numel() == m.weight.shape[1] or m.weight.stride(1) > 1)
               for m in plain.module.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)))
    torch.manual_seed(0)
    a = fast.train_step(batch)
    torch.manual_seed(0)
    b = plain.train_step(batch)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-3, abs=1e-5), k
    # the whole gradient points the same way: float32 rounding of the untrained toy's ~1e4 loss, passed through
    # the focal-loss clamps and the top-k segmentation loss, moves it by ~0.5 % of its norm; a layout bug would
    # turn it
    ga = torch.cat([p.grad.flatten() for p in fast.module.parameters() if p.grad is not None])
    gb = torch.cat([p.grad.flatten() for p in plain.module.parameters() if p.grad is not None])
    assert float(torch.nn.functional.cosine_similarity(ga, gb, dim=0)) > 0.999
    fast.save(tmp_path / "fast.pth")
    saved = _checkpoint(tmp_path / "fast.pth")["state_dict"]
    assert all(v.is_contiguous() for v in saved.values())


def test_future_distribution_inputs_channel_order():
    b, t, h, w = 1, 5, 3, 4
    aligned = {
        "motion_segmentation": torch.full((b, t, h, w), 1),
        "instance_centerness": torch.full((b, t, 1, h, w), 2.0),
        "instance_offset": torch.stack([torch.full((b, t, h, w), 3.0), torch.full((b, t, h, w), 4.0)], 2),
        "instance_flow": torch.stack([torch.full((b, t, h, w), 5.0), torch.full((b, t, h, w), 6.0)], 2),
    }
    for f in range(t):  # tag each frame
        for k in aligned:
            aligned[k][:, f] += 10 * f
    x = future_distribution_inputs(aligned, n_future=4)
    assert x.shape == (b, 24, h, w)
    # frames t+1 .. t+4, each [seg, centerness, offset_row, offset_col, flow_row, flow_col]
    expected = [10 * f + c for f in range(1, 5) for c in (1, 2, 3, 4, 5, 6)]
    assert x[0, :, 0, 0].tolist() == expected


def _checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _assert_same_optimizer_state(a: dict, b: dict) -> None:
    assert a["param_groups"] == b["param_groups"]
    assert a["state"].keys() == b["state"].keys()
    for k in a["state"]:
        for name, va in a["state"][k].items():
            assert torch.equal(va, b["state"][k][name]), (k, name)


def test_checkpoint_resume_continues_exactly(tmp_path):
    cfg = toy_config()
    ds = FakeBEVDataset(cfg, n=2)  # batch 1 -> 2 iterations per epoch
    full = train(cfg, _args(tmp_path / "a", "--max-iters", "3"), dataset=ds, collate_fn=fake_collate)
    assert full["iteration"] == 3
    epoch_ckpt = tmp_path / "a" / "epoch_1.pth"
    saved = _checkpoint(epoch_ckpt)
    assert saved["iteration"] == 2 and saved["meta"]["epoch"] == 1

    # resuming restores the iteration and an identical optimizer state
    resumed = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "3", "--resume", str(epoch_ckpt)), dataset=ds,
                      collate_fn=fake_collate)
    assert resumed.iteration == 2
    _assert_same_optimizer_state(resumed.optimizer.state_dict(), saved["optimizer"])

    # and continuing gives the same weights and optimizer state as the uninterrupted run
    summary = resumed.run()
    assert summary["iteration"] == 3
    records = [json.loads(line) for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3]
    a, b = _checkpoint(tmp_path / "a" / "latest.pth"), _checkpoint(tmp_path / "b" / "latest.pth")
    assert a["iteration"] == b["iteration"] == 3
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.allclose(a["state_dict"][k].float(), b["state_dict"][k].float(), atol=1e-6, rtol=1e-5), k
    _assert_same_optimizer_state(a["optimizer"], b["optimizer"])

    full_records = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in full_records] == [1, 2, 3]
    for r in full_records:
        assert {"lr", "beta1", "loss", "sec_per_iter", "map.loss_semantic_seg"} <= set(r)
    assert full_records[2]["loss"] == pytest.approx(records[0]["loss"], rel=1e-4)


def test_cbgs_indices_balance_classes():
    # class 0 in samples 0..3, class 1 only in sample 4, class 2 nowhere (skipped)
    sample_classes = [[0], [0], [0], [0, 0], [1]]
    idx = cbgs_indices(sample_classes, num_classes=3, rng=np.random.default_rng(0))
    # duplicated = 5; r0 = (1/3) / (4/5) -> int(4 * 0.41667) = 1; r1 = (1/3) / (1/5) -> int(1.6667) = 1
    assert len(idx) == 2 and idx[0] in (0, 1, 2, 3) and idx[1] == 4
    two = cbgs_indices(sample_classes, num_classes=2, rng=np.random.default_rng(0))
    # r0 = 0.5 / 0.8 -> int(2.5) = 2 draws from 0..3; r1 = 0.5 / 0.2 -> int(2.5) = 2 copies of sample 4
    assert len(two) == 4 and set(two[:2]) <= {0, 1, 2, 3} and two[2:] == [4, 4]
    # a sample with two classes is in both lists
    both = cbgs_indices([[0, 1], [0]], num_classes=2, rng=np.random.default_rng(0))
    assert both.count(0) >= 1
    with pytest.raises(ValueError):
        cbgs_indices([[], []], num_classes=2, rng=np.random.default_rng(0))


def test_class_balanced_sampler_shards_and_reshuffles():
    indices = [7, 7, 3, 5, 9]
    shards = [ClassBalancedSampler(indices, seed=1, rank=r, world_size=2) for r in range(2)]
    for s in shards:
        s.set_epoch(0)
    parts = [list(s) for s in shards]
    assert [len(p) for p in parts] == [3, 3] and len(shards[0]) == 3
    # 5 indices padded by wrapping to 6 = 3 per rank; together they cover the whole list
    assert sorted(parts[0] + parts[1])[:5] in (sorted(indices), sorted(indices[:4] + [indices[0]]))
    assert set(parts[0] + parts[1]) == {3, 5, 7, 9}
    assert list(shards[0]) == parts[0]  # deterministic within an epoch
    orders = set()
    for epoch in range(6):
        single = ClassBalancedSampler(indices, seed=1)
        single.set_epoch(epoch)
        order = list(single)
        assert sorted(order) == sorted(indices)
        orders.add(tuple(order))
    assert len(orders) > 1
    assert list(SkipFirst(single, 2)) == order[2:] and len(SkipFirst(single, 2)) == 3


@pytest.mark.skipif(not (SAMPLE_DATA / "v1.0-mini").is_dir(), reason="no sample_data dataroot")
def test_two_steps_on_sample_data_through_the_cli(tmp_path):
    pytest.importorskip("beverse.data.dataset")
    from beverse.cli import main as cli_main

    rc = cli_main(["train", "--config", "nano", "--dataroot", str(SAMPLE_DATA), "--out", str(tmp_path),
                   "--max-iters", "2", "--batch-size", "1", "--log-every", "1", "--threads", "1", "--cbgs"])
    assert rc == 0
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2]
    assert all(math.isfinite(r["loss"]) for r in records)
    assert (tmp_path / "latest.pth").is_file()
    # export: weights only, fp16 storage, strict-loadable; the optimizer state is gone and values round to fp16
    from beverse.checkpoint import load_checkpoint, read_state_dict
    from beverse.config import get_config
    from beverse.model.beverse import BEVerse

    out = tmp_path / "demo.pth"
    assert cli_main(["export", "--checkpoint", str(tmp_path / "latest.pth"), "--out", str(out), "--config", "nano",
                     "--note", "two steps"]) == 0
    assert out.stat().st_size < 0.6 * (tmp_path / "latest.pth").stat().st_size
    raw = torch.load(out, weights_only=True)
    assert set(raw) == {"meta", "state_dict"} and raw["meta"]["note"] == "two steps"
    assert raw["state_dict"]["img_backbone.conv1.weight"].dtype == torch.float16
    assert raw["state_dict"]["transformer.frustum"].dtype == torch.float32
    src, _ = read_state_dict(tmp_path / "latest.pth")
    model = BEVerse(get_config("nano"))
    load_checkpoint(model, out, strict=True)
    w = model.state_dict()["img_backbone.conv1.weight"]
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, src["img_backbone.conv1.weight"].half().float(), rtol=0, atol=0)


DDP_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import torch
import torch.distributed as dist
from train_fakes import FakeBEVDataset, fake_collate, toy_config
from beverse.train import parse_args, Trainer, teardown_distributed


def run_rank():
    # as `beverse train` does: the Trainer (and its DDP reducer, which holds the gloo process group) is released
    # before the process group is destroyed, never left to interpreter finalisation
    cfg = toy_config()
    args = parse_args(["--config", "nano", "--dataroot", "unused", "--out", {out!r}, "--max-iters", "2",
                       "--batch-size", "1", "--log-every", "1", "--threads", "1"])
    trainer = Trainer(cfg, args, dataset=FakeBEVDataset(cfg, n=4), collate_fn=fake_collate)
    assert dist.is_initialized() and dist.get_world_size() == 2 and dist.get_backend() == "gloo"
    assert isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel)
    summary = trainer.run()
    # the replicas stay identical: compare a backbone weight across ranks
    w = next(trainer.module.img_backbone.parameters()).detach().clone()
    gathered = [torch.zeros_like(w) for _ in range(2)]
    dist.all_gather(gathered, w)
    assert torch.allclose(gathered[0], gathered[1])
    with open({out!r} + f"/rank{{dist.get_rank()}}.done", "w") as fh:
        fh.write(str(summary["iteration"]))


try:
    run_rank()
finally:
    teardown_distributed()
"""


@pytest.mark.slow
def test_torchrun_two_processes_gloo(tmp_path):
    script = tmp_path / "ddp_train.py"
    out = tmp_path / "out"
    script.write_text(textwrap.dedent(DDP_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out))))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert [(out / f"rank{r}.done").read_text() for r in range(2)] == ["2", "2"]
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2] and all(math.isfinite(r["loss"]) for r in records)
    ckpt = torch.load(out / "latest.pth", map_location="cpu", weights_only=True)
    assert ckpt["iteration"] == 2 and not any(k.startswith("module.") for k in ckpt["state_dict"])


def test_imagenet_backbone_init_is_non_strict_and_loads_matching_weights(tmp_path):
    cfg = toy_config()
    from beverse.model.beverse import BEVerse

    source = BEVerse(cfg).img_backbone.state_dict()
    imagenet = {k: torch.full_like(v, 0.5) if v.is_floating_point() else v for k, v in source.items()}
    imagenet["fc.weight"] = torch.zeros(1000, 8)  # torchvision classifier: dropped
    path = tmp_path / "imagenet.pth"
    torch.save(imagenet, path)
    trainer = Trainer(cfg, _args(tmp_path / "out", "--max-iters", "1", "--swin-imagenet", str(path)),
                      dataset=FakeBEVDataset(cfg, n=1), collate_fn=fake_collate)
    loaded = trainer.module.img_backbone.state_dict()
    assert all(torch.equal(loaded[k], imagenet[k]) for k in source)
    # the rest of the model keeps its own initialisation
    assert not all(bool((p == 0.5).all()) for p in trainer.module.img_neck.parameters())


def test_resume_state_without_optimizer_continues_the_schedule(tmp_path):
    """`beverse export --resumable` keeps fp16 weights + the schedule position (no optimizer moments): a resumed run
    starts at the saved iteration with the saved schedule's learning rate and the saved weights (to fp16)."""
    from beverse.checkpoint import export_weights

    cfg = toy_config()
    ds = FakeBEVDataset(cfg, n=2)
    train(cfg, _args(tmp_path / "a", "--max-iters", "4"), dataset=ds, collate_fn=fake_collate)
    state = tmp_path / "state.pth"
    export_weights(tmp_path / "a" / "epoch_1.pth", state, {"note": "resume state"}, resumable=True)
    obj = _checkpoint(state)
    assert "optimizer" not in obj and obj["iteration"] == 2 and obj["scheduler"]["last_iter"] >= 1
    assert all(v.dtype == torch.float16 for k, v in obj["state_dict"].items()
               if v.is_floating_point() and "frustum" not in k)
    # smaller than the training checkpoint it came from (no moments, half precision)
    assert state.stat().st_size < 0.4 * (tmp_path / "a" / "epoch_1.pth").stat().st_size

    resumed = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "4", "--resume", str(state)), dataset=ds,
                      collate_fn=fake_collate)
    assert resumed.iteration == 2
    assert resumed.optimizer.state_dict()["state"] == {}  # fresh moments
    src = _checkpoint(tmp_path / "a" / "epoch_1.pth")["state_dict"]
    for k, v in resumed.module.state_dict().items():
        assert torch.equal(v.float(), src[k].half().float() if src[k].is_floating_point() and "frustum" not in k
                           else src[k].float()), k
    # the schedule continues where it stopped: the same LR the uninterrupted run had at iteration 3
    fresh = Trainer(cfg, _args(tmp_path / "c", "--max-iters", "4"), dataset=ds, collate_fn=fake_collate)
    for it in range(3):
        fresh.scheduler.step(it)
    resumed.scheduler.step(2)
    assert resumed.scheduler.current_lr() == pytest.approx(fresh.scheduler.current_lr(), rel=1e-9)
    assert resumed.run()["iteration"] == 4

    # a weights-only file is refused by --resume (it has no position) with a pointer to --init-from
    weights = tmp_path / "weights.pth"
    export_weights(tmp_path / "a" / "latest.pth", weights)
    from beverse.checkpoint import CheckpointError
    with pytest.raises(CheckpointError, match="--init-from"):
        Trainer(cfg, _args(tmp_path / "d", "--max-iters", "4", "--resume", str(weights)), dataset=ds,
                collate_fn=fake_collate)


def test_init_from_weights_starts_a_new_schedule(tmp_path):
    from beverse.checkpoint import export_weights

    cfg = toy_config()
    ds = FakeBEVDataset(cfg, n=2)
    train(cfg, _args(tmp_path / "a", "--max-iters", "2"), dataset=ds, collate_fn=fake_collate)
    weights = tmp_path / "weights.pth"
    export_weights(tmp_path / "a" / "latest.pth", weights, resumable=False, half=False)
    tuned = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "6", "--init-from", str(weights)), dataset=ds,
                    collate_fn=fake_collate)
    assert tuned.iteration == 0 and tuned.scheduler.total_iters == 6
    src = _checkpoint(weights)["state_dict"]
    for k, v in tuned.module.state_dict().items():
        assert torch.equal(v, src[k].to(v.dtype)), k  # loaded as is: no prior init applied on top
    with pytest.raises(SystemExit):
        _args(tmp_path / "c", "--init-from", str(weights), "--resume", str(weights))


VEL_HEADS = "pts_bbox_head.task_decoders.3dod.task_heads.*.vel"


def _trained_toy_weights(tmp_path: Path):
    """(toy config, its 2-item fake dataset, fp32 weights after 2 training iterations) for fine-tuning tests."""
    from beverse.checkpoint import export_weights

    cfg = toy_config()
    ds = FakeBEVDataset(cfg, n=2)
    train(cfg, _args(tmp_path / "a", "--max-iters", "2"), dataset=ds, collate_fn=fake_collate)
    weights = tmp_path / "w.pth"
    export_weights(tmp_path / "a" / "latest.pth", weights, half=False)
    return cfg, ds, weights


def test_train_only_changes_the_matched_modules_and_nothing_else(tmp_path):
    """``--train-only`` (the velocity re-fit): after real steps only the matched sub-heads' parameters and BN
    statistics differ from the loaded weights; every frozen tensor, BN running statistics included, is unchanged,
    and the optimizer holds only the trainable parameters."""
    cfg, ds, weights = _trained_toy_weights(tmp_path)
    args = _args(tmp_path / "b", "--max-iters", "3", "--init-from", str(weights), "--train-only", VEL_HEADS)
    trainer = Trainer(cfg, args, dataset=ds, collate_fn=fake_collate)
    n_vel = sum(p.numel() for n, p in trainer.module.named_parameters() if ".vel." in n and "3dod.task_heads." in n)
    assert sum(p.numel() for g in trainer.optimizer.param_groups for p in g["params"]) == n_vel > 0
    train(cfg, args, dataset=ds, collate_fn=fake_collate)
    before = _checkpoint(weights)["state_dict"]
    after = _checkpoint(tmp_path / "b" / "latest.pth")["state_dict"]
    changed = {k for k in before if not torch.equal(before[k], after[k].to(before[k].dtype))}
    assert changed, "nothing was trained"
    assert all(".vel." in k and "3dod.task_heads." in k for k in changed), sorted(changed)[:5]
    assert any(k.endswith("running_mean") for k in before if ".vel." not in k)  # frozen BN stats were compared
    with pytest.raises(ValueError, match="--train-only 'no.such' matches no module"):
        Trainer(cfg, _args(tmp_path / "c", "--max-iters", "2", "--train-only", "no.such"), dataset=ds,
                collate_fn=fake_collate)


def test_velocity_l2_iters_square_the_motion_residuals_then_return_to_l1(tmp_path):
    """``--velocity-l2-iters 1``: iteration 0 trains with the squared velocity / flow residuals, iteration 1 with the
    official L1; on one fixed model and batch the two penalties give different box and flow losses and the same
    heatmap and map losses."""
    from beverse.losses import Penalty
    from beverse.train import forward_losses
    cfg = toy_config()
    trainer = Trainer(cfg, _args(tmp_path, "--max-iters", "2", "--velocity-l2-iters", "1"),
                      dataset=FakeBEVDataset(cfg, n=2), collate_fn=fake_collate)
    assert trainer.motion_penalty() is Penalty.L2
    batch = fake_collate([trainer.dataset[0]])
    trainer.module.eval()
    with torch.no_grad():
        _, l2 = forward_losses(trainer.module, cfg, batch, trainer.info.device, motion_penalty=Penalty.L2)
        _, l1 = forward_losses(trainer.module, cfg, batch, trainer.info.device, motion_penalty=Penalty.L1)
    assert float(l2["motion.loss_motion_flow"]) != pytest.approx(float(l1["motion.loss_motion_flow"]))
    assert any(float(l2[k]) != pytest.approx(float(l1[k])) for k in l1 if k.endswith("loss_bbox"))
    for k in [k for k in l1 if k.endswith("loss_heatmap")] + ["map.loss_semantic_seg", "motion.loss_motion_offset"]:
        assert float(l2[k]) == pytest.approx(float(l1[k]), rel=1e-6), k
    first = trainer.train_step(batch)
    second = trainer.train_step(fake_collate([trainer.dataset[1]]))
    assert (first["velocity_l2"], second["velocity_l2"]) == (1.0, 0.0)
    assert trainer.motion_penalty() is Penalty.L1
    with pytest.raises(SystemExit):
        _args(tmp_path, "--velocity-l2-iters", "-1")


def test_reinit_gives_matched_modules_their_from_scratch_init(tmp_path):
    from beverse.model.beverse import BEVerse
    from beverse.model.init import apply_prior_init
    from beverse.train import reinit_modules

    cfg, ds, weights = _trained_toy_weights(tmp_path)
    pattern = VEL_HEADS
    tuned = Trainer(cfg, _args(tmp_path / "b", "--max-iters", "2", "--init-from", str(weights), "--reinit", pattern,
                               "--seed", "3"), dataset=ds, collate_fn=fake_collate)
    torch.manual_seed(3)
    fresh = BEVerse(cfg)
    apply_prior_init(fresh)
    trained = _checkpoint(weights)["state_dict"]
    fresh_sd = fresh.state_dict()
    n_reset = 0
    for k, v in tuned.module.state_dict().items():
        if ".vel." in k and "3dod.task_heads." in k:
            assert torch.equal(v, fresh_sd[k]), k
            n_reset += 1
        else:
            assert torch.equal(v, trained[k]), k
    assert n_reset > 0
    # the trained vel weights really differed from the fresh ones (so the check above can fail)
    assert any(not torch.equal(trained[k], fresh_sd[k]) for k in trained if ".vel." in k and k.endswith("weight"))
    with pytest.raises(ValueError, match="matches no module"):
        reinit_modules(tuned.module, ["no.such.module"])
    with pytest.raises(ValueError, match="--init-from"):
        Trainer(cfg, _args(tmp_path / "c", "--max-iters", "2", "--reinit", pattern), dataset=ds,
                collate_fn=fake_collate)


@pytest.mark.skipif(not (SAMPLE_DATA / "v1.0-mini").is_dir(), reason="no sample_data dataroot")
def test_no_augment_trains_on_the_evaluation_items(tmp_path):
    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset
    from beverse.data.versions import resolve_version
    from beverse.train import build_train_dataset

    cfg = get_config("nano")
    argv = ["--config", "nano", "--dataroot", str(SAMPLE_DATA), "--out", str(tmp_path), "--split", "all"]
    plain = build_train_dataset(cfg, parse_args([*argv, "--no-augment"]))
    augmented = build_train_dataset(cfg, parse_args(argv))
    reference = BEVerseDataset(SAMPLE_DATA, resolve_version(SAMPLE_DATA, None), cfg, None, train=False)
    assert len(plain) == len(reference) == len(augmented)
    index = 7
    got, want, aug = plain[index], reference[index], augmented[index]
    assert got["meta"]["sample_token"] == want["meta"]["sample_token"] == aug["meta"]["sample_token"]
    torch.testing.assert_close(got["aug_transform"], torch.eye(4), rtol=0, atol=0)
    for key in ("imgs", "rots", "trans", "post_rots", "post_trans", "gt_boxes", "semantic_indices"):
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=0)
    assert not torch.equal(aug["aug_transform"], torch.eye(4))
    assert not torch.equal(aug["imgs"], want["imgs"])
