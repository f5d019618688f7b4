"""bf16 mixed precision on the CPU: the fused bf16 forward is close to fp32, the reference model runs under bf16
autocast (the sparse BEV pooling stays fp32), and a bf16 training step keeps fp32 master weights and fp32 losses."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fakes import FakeBEVDataset, fake_collate, toy_config  # noqa: E402

import beverse.train as train_module  # noqa: E402
from beverse.inference.fuse import fuse  # noqa: E402
from beverse.model.beverse import BEVerse  # noqa: E402
from beverse.precision import Precision  # noqa: E402
from beverse.testing import random_batch  # noqa: E402
from beverse.train import Trainer, parse_args  # noqa: E402

BF16_RELATIVE_TOLERANCE = 0.03
"""Max |bf16 - fp32| of every output tensor, relative to that tensor's max |fp32| (bf16 keeps 8 mantissa bits,
about 0.4 % per rounding; measured 0.3-1.0 % through the whole random-weight toy model)."""


def flat(x) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, dict):
        return [t for k in sorted(x) for t in flat(x[k])]
    return [t for v in x for t in flat(v)]


@pytest.fixture(scope="module")
def toy():
    cfg = toy_config()
    torch.manual_seed(0)
    return BEVerse(cfg).eval(), random_batch(cfg, seed=1)


def test_fused_bf16_forward_is_close_to_fp32_and_returns_fp32(toy):
    model, batch = toy
    with torch.inference_mode():
        ref = fuse(model, Precision.FP32)(batch)
        low = fuse(model, "bf16")(batch)
    pairs = list(zip(flat(ref.outputs) + [ref.present_bev], flat(low.outputs) + [low.present_bev]))
    assert len(pairs) > 10
    worst = 0.0
    for a, b in pairs:
        assert b.dtype == torch.float32 and b.is_contiguous()
        rel = float((a - b).abs().max()) / max(float(a.abs().max()), 1e-6)
        worst = max(worst, rel)
    assert worst <= BF16_RELATIVE_TOLERANCE
    assert worst > 0  # it really ran in bf16 (fp32 would agree to ~1e-6 with itself)


def test_reference_model_under_bf16_autocast_pools_in_fp32(toy):
    """The sparse-CSR pooling has no bf16 kernel: under autocast it is run in fp32 (cast in), output fp32."""
    model, batch = toy
    with torch.inference_mode():
        ref = model(batch)
        with Precision.BF16.autocast("cpu"):
            out = model(batch)
    assert out.bev_frames.dtype == torch.float32  # pooled in fp32
    assert out.image_features.dtype == torch.bfloat16  # the convolutions ran in bf16
    rel = float((out.present_bev.float() - ref.present_bev).abs().max()) / float(ref.present_bev.abs().max())
    assert 0 < rel <= BF16_RELATIVE_TOLERANCE


def test_bf16_train_step_updates_fp32_master_weights_and_computes_losses_in_fp32(tmp_path, monkeypatch):
    cfg = toy_config()
    args = parse_args(["--config", "nano", "--dataroot", "unused", "--out", str(tmp_path), "--batch-size", "1",
                       "--threads", "1", "--precision", "bf16", "--max-iters", "1"])
    trainer = Trainer(cfg, args, dataset=FakeBEVDataset(cfg, n=1), collate_fn=fake_collate)
    assert trainer.precision is Precision.BF16
    seen: dict[str, object] = {}
    real_task_losses = train_module.task_losses

    def spy(cfg_, outputs, batch, aligned, *rest):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["dtypes"] = {t.dtype for t in flat(outputs)}
        losses = real_task_losses(cfg_, outputs, batch, aligned, *rest)
        seen["loss_dtypes"] = {v.dtype for d in losses.values() for v in d.values()}
        return losses

    real_forward = BEVerse.forward

    def forward_spy(self, *a, **k):
        seen["forward_autocast"] = torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu")
        return real_forward(self, *a, **k)

    monkeypatch.setattr(train_module, "task_losses", spy)
    monkeypatch.setattr(BEVerse, "forward", forward_spy)
    before = {n: p.detach().clone() for n, p in trainer.module.named_parameters() if p.requires_grad}
    values = trainer.train_step(fake_collate([trainer.dataset[0]]))
    assert seen["forward_autocast"] == torch.bfloat16  # the model ran under bf16 autocast
    assert seen["autocast"] is False and seen["dtypes"] == {torch.float32}  # losses outside autocast, fp32 inputs
    assert seen["loss_dtypes"] == {torch.float32}
    assert all(torch.isfinite(torch.tensor(v)) for v in values.values())
    params = dict(trainer.module.named_parameters())
    assert all(params[n].dtype == torch.float32 for n in before)  # master weights stay fp32
    changed = [n for n, p in before.items() if not torch.equal(p, params[n])]
    assert len(changed) > 0.9 * len(before)
    # the optimizer state is fp32 too
    state = next(iter(trainer.optimizer.state.values()))
    assert state["exp_avg"].dtype == torch.float32
