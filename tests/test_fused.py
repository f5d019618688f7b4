"""Fused inference (beverse.model.fused) computes the reference modules' function from the same parameters."""
from dataclasses import replace

import pytest
import torch
from torch import nn

from beverse.config import DET_GRID, TemporalConfig, get_config
from beverse.model import fused
from beverse.model.beverse import BEVerse
from beverse.model.heads.motion import MotionHead
from beverse.model.layers import BasicBlock, ConvModule
from beverse.model.temporal import Temporal3DConvModel
from beverse.testing import random_batch


def randomise(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial BN statistics and affine parameters (fresh BNs fold to the identity, which would hide errors)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.2)
    return model.eval()


def flat(x) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, dict):
        return [t for k in sorted(x) for t in flat(x[k])]
    return [t for v in x for t in flat(v)]


def assert_same(a, b, rtol: float = 1e-4) -> None:
    ta, tb = flat(a), flat(b)
    assert len(ta) == len(tb) and ta
    for x, y in zip(ta, tb):
        assert x.shape == y.shape and x.dtype == y.dtype
        scale = max(float(y.abs().max()), 1e-3)
        assert float((x - y).abs().max()) <= rtol * scale, float((x - y).abs().max())


def both(fn):
    with torch.no_grad():
        with fused.reference_execution():
            ref = fn()
        return ref, fn()


def test_fold_bn_hand_computed():
    conv = nn.Conv2d(1, 1, 1, bias=True)
    bn = nn.BatchNorm2d(1, eps=0.0).eval()
    with torch.no_grad():
        conv.weight.fill_(2.0)
        conv.bias.fill_(1.0)
        bn.running_mean.fill_(3.0)
        bn.running_var.fill_(4.0)
        bn.weight.fill_(5.0)
        bn.bias.fill_(6.0)
    w, b = fused.fold_bn(conv.weight, bn, conv.bias)
    # y = 5 * (2x + 1 - 3) / 2 + 6 = 5x + 1
    assert float(w.flatten()[0]) == pytest.approx(5.0) and float(b[0]) == pytest.approx(1.0)


def test_nano_whole_forward_matches_reference():
    cfg = get_config("nano")
    torch.manual_seed(0)
    model = randomise(BEVerse(cfg))
    batch = random_batch(cfg, batch_size=2, seed=3)
    ref, out = both(lambda: model(batch))
    assert_same(out.present_bev, ref.present_bev)
    assert_same(out.shared_feature, ref.shared_feature)
    assert_same(out.outputs, ref.outputs)
    # the outputs keep the standard layout (callers .view them)
    assert all(t.is_contiguous() for t in flat(out.outputs) + [out.present_bev, out.shared_feature])


def test_fused_path_really_runs_and_is_cached():
    cfg = get_config("nano")
    model = randomise(BEVerse(cfg))
    head = model.pts_bbox_head.task_decoders["3dod"]
    x = torch.randn(1, cfg.head.task_encoder.out_channels, 16, 16)
    with torch.no_grad():
        head(x)
    cache = head.__dict__[fused._CACHE_ATTR][1]
    n_sub = len(head.task_heads) * len(head.task_heads[0].head_names)
    assert cache["first"][0].shape[0] == n_sub * cfg.head.det.head_conv  # all sub-heads in one conv
    with torch.no_grad():
        head(x)
    assert head.__dict__[fused._CACHE_ATTR][1] is cache  # unchanged parameters: not rebuilt


def test_per_task_encoders_fiery_and_single_frame_motion():
    """Non-shared task encoders (the paper's layout), FIERY's future predictor (reference fallback inside, fused
    task heads) and the single-frame motion head."""
    base = get_config("nano")
    head = replace(base.head, shared_feature=False,
                   motion=replace(base.head.motion, future_predictor="fiery", n_gru_blocks=2))
    cfg = replace(base, head=head)
    model = randomise(BEVerse(cfg), seed=1)
    present = torch.randn(2, 32, 64, 64)
    ref, out = both(lambda: model.pts_bbox_head(present))
    assert_same(out, ref)
    single = randomise(MotionHead(32, replace(base.head.motion, n_future=0)), seed=2)
    x = torch.randn(1, 32, 20, 24)
    ref, out = both(lambda: single(x))
    assert_same(out, ref)


@pytest.mark.parametrize("frames", [2, 3, 4])
def test_temporal_model_any_length_invalid_frames_and_egopose(frames):
    grid = DET_GRID.with_resolution(3.2)
    model = randomise(Temporal3DConvModel(16, grid, TemporalConfig(receptive_field=frames)), seed=frames)
    torch.manual_seed(frames)
    x = torch.randn(2, frames, 16, *grid.shape)
    ego = torch.randn(2, frames, 6) * 0.2
    valid = torch.ones(2, frames, dtype=torch.bool)
    valid[1, 0] = False  # docs/QUIRKS.md #4 fill on the second sample
    ref, out = both(lambda: model(x, ego, valid))
    assert_same(out, ref)
    assert out.shape == (2, 16, *grid.shape)


def test_basic_block_layouts():
    block = randomise(BasicBlock(8, 16, stride=2))  # task-encoder layout: 3x3 biased strided shortcut
    x = torch.randn(1, 8, 13, 11)  # odd sizes
    ref, out = both(lambda: block(x))
    assert_same(out, ref)
    assert out.shape == (1, 16, 7, 6)
    cm = randomise(ConvModule(8, 4, 3, stride=2))
    ref, out = both(lambda: cm(x))
    assert_same(out, ref)


def test_cache_follows_the_parameters():
    """A checkpoint load, an optimiser step or a BN statistics update rebuilds the folded weights."""
    cfg = get_config("nano")
    a = randomise(BEVerse(cfg), seed=0)
    b = randomise(BEVerse(cfg), seed=5)
    with torch.no_grad():
        for p in b.pts_bbox_head.parameters():
            p.mul_(1.1)
    x = torch.randn(1, 32, 64, 64)
    with torch.no_grad():
        before = a.pts_bbox_head(x)
        a.load_state_dict(b.state_dict())
        after = a.pts_bbox_head(x)
        with fused.reference_execution():
            expected = b.pts_bbox_head(x)
    assert_same(after, expected)
    assert float((flat(before)[0] - flat(after)[0]).abs().max()) > 1e-3
    # a training-mode forward updates the BN running statistics: the next eval forward must use the new ones
    a.train()
    a.pts_bbox_head(x)
    a.eval()
    ref, out = both(lambda: a.pts_bbox_head(x))
    assert_same(out, ref)


def test_training_and_autograd_use_the_reference_path():
    cfg = get_config("nano")
    model = randomise(BEVerse(cfg))
    det = model.pts_bbox_head.task_decoders["3dod"]
    x = torch.randn(1, 32, 16, 16, requires_grad=True)
    out = det(x)  # eval mode but autograd on: the folded (detached) weights must not be used
    sum(t.sum() for t in flat(out)).backward()
    assert x.grad is not None and det.shared_conv.conv.weight.grad is not None
    assert fused._CACHE_ATTR not in det.__dict__
    with fused.reference_execution():
        assert not fused.active(det)


def test_model_built_inside_inference_mode():
    """Parameters created under inference_mode are inference tensors (no version counter): still fused, still equal."""
    cfg = get_config("nano")
    with torch.inference_mode():
        model = BEVerse(cfg).eval()
        x = torch.randn(1, 32, 64, 64)
        out = model.pts_bbox_head(x)
        with fused.reference_execution():
            ref = model.pts_bbox_head(x)
    assert_same(out, ref)
