"""The fused inference model (``beverse.inference.fuse``) computes the reference modules' function from the same
parameters: ``model(b)`` against ``fuse(model)(b)``."""
from dataclasses import replace

import pytest
import torch
from torch import nn

from beverse.config import DET_GRID, TemporalConfig, get_config
from beverse.inference.fuse import FusedBEVerse, FusedCenterHead, fold_bn, fuse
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


def both(model: nn.Module, fn):
    """``fn(model)`` and ``fn(fuse(model))`` without autograd."""
    fused = fuse(model)
    with torch.no_grad():
        return fn(model), fn(fused)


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
    w, b = fold_bn(conv.weight, bn, conv.bias)
    # y = 5 * (2x + 1 - 3) / 2 + 6 = 5x + 1
    assert float(w.flatten()[0]) == pytest.approx(5.0) and float(b[0]) == pytest.approx(1.0)


def test_nano_whole_forward_matches_reference():
    cfg = get_config("nano")
    torch.manual_seed(0)
    model = randomise(BEVerse(cfg))
    batch = random_batch(cfg, batch_size=2, seed=3)
    ref, out = both(model, lambda m: m(batch))
    assert_same(out.present_bev, ref.present_bev)
    assert_same(out.shared_feature, ref.shared_feature)
    assert_same(out.outputs, ref.outputs)
    # the outputs keep the standard layout (callers .view them)
    assert all(t.is_contiguous() for t in flat(out.outputs) + [out.present_bev, out.shared_feature])


def test_fuse_builds_fused_modules_once_and_leaves_the_model_alone():
    cfg = get_config("nano")
    model = randomise(BEVerse(cfg))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fused = fuse(model)
    assert isinstance(fused, FusedBEVerse) and type(model) is BEVerse
    assert fused.trainable_parameters() == model.trainable_parameters() > 0
    head = fused.pts_bbox_head.task_decoders["3dod"]
    assert isinstance(head, FusedCenterHead)
    n_sub = len(head.names)
    assert n_sub == len(cfg.head.det.tasks) * 6 and head.w1.shape[0] == n_sub * cfg.head.det.head_conv  # one conv
    # no BatchNorm is left in the fused copy; the reference model still has all of them, unchanged
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in fused.modules())
    assert any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(ValueError, match="eval mode"):
        fuse(model.train())


def test_reference_modules_do_not_import_the_inference_package():
    """Imports go one way: beverse.inference imports beverse.model, never the reverse (no hooks in the reference)."""
    import ast
    import pathlib
    import beverse.model
    root = pathlib.Path(beverse.model.__file__).parent
    imported = set()
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                imported.add(node.module or "")
            elif isinstance(node, ast.Import):
                imported.update(a.name for a in node.names)
    assert "beverse.model.multitask_head" in imported  # the walk sees the package's imports
    assert not [m for m in imported if m.startswith("beverse.inference") or "fused" in m]


def test_per_task_encoders_fiery_and_single_frame_motion():
    """Non-shared task encoders (the paper's layout), FIERY's future predictor (reference fallback inside, fused
    task heads) and the single-frame motion head."""
    base = get_config("nano")
    head = replace(base.head, shared_feature=False,
                   motion=replace(base.head.motion, future_predictor="fiery", n_gru_blocks=2))
    cfg = replace(base, head=head)
    model = randomise(BEVerse(cfg), seed=1)
    present = torch.randn(2, 32, 64, 64)
    ref, out = both(model.pts_bbox_head, lambda m: m(present))
    assert_same(out, ref)
    single = randomise(MotionHead(32, replace(base.head.motion, n_future=0)), seed=2)
    x = torch.randn(1, 32, 20, 24)
    ref, out = both(single, lambda m: m(x))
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
    ref, out = both(model, lambda m: m(x, ego, valid))
    assert_same(out, ref)
    assert out.shape == (2, 16, *grid.shape)


def test_basic_block_layouts():
    block = randomise(BasicBlock(8, 16, stride=2))  # task-encoder layout: 3x3 biased strided shortcut
    x = torch.randn(1, 8, 13, 11)  # odd sizes
    ref, out = both(block, lambda m: m(x))
    assert_same(out, ref)
    assert out.shape == (1, 16, 7, 6)
    cm = randomise(ConvModule(8, 4, 3, stride=2))
    ref, out = both(cm, lambda m: m(x))
    assert_same(out, ref)


def test_fuse_after_a_checkpoint_load_uses_the_new_weights():
    """Fusing is a compile step: fuse after loading (the fused copy does not follow later changes of the source)."""
    cfg = get_config("nano")
    a = randomise(BEVerse(cfg), seed=0)
    b = randomise(BEVerse(cfg), seed=5)
    with torch.no_grad():
        for p in b.pts_bbox_head.parameters():
            p.mul_(1.1)
    x = torch.randn(1, 32, 64, 64)
    stale = fuse(a)
    a.load_state_dict(b.state_dict())
    with torch.no_grad():
        expected = b.pts_bbox_head(x)
        assert_same(fuse(a).pts_bbox_head(x), expected)
        assert float((flat(stale.pts_bbox_head(x))[0] - flat(expected)[0]).abs().max()) > 1e-3


def test_model_built_inside_inference_mode():
    """Parameters created under inference_mode are inference tensors (no version counter): still fused, still equal."""
    cfg = get_config("nano")
    with torch.inference_mode():
        model = BEVerse(cfg).eval()
        x = torch.randn(1, 32, 64, 64)
        ref = model.pts_bbox_head(x)
        out = fuse(model).pts_bbox_head(x)
    assert_same(out, ref)
