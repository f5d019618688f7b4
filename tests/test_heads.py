"""Tests of the task encoder (BevEncode) and the detection / map / motion decoders (docs/PAPER_TO_CODE.md §4.5-§4.8, §5.2, §5.3)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from beverse.config import (DetHeadConfig, MapHeadConfig, MotionHeadConfig, TaskEncoderConfig, get_config)
from beverse.model.heads.detection import CenterHead
from beverse.model.heads.distributions import DistributionModule
from beverse.model.heads.future_prediction import ResFuturePrediction, warp_with_flow
from beverse.model.heads.motion import MotionHead
from beverse.model.heads.semantic_map import MapHead
from beverse.model.layers import Bottleneck
from beverse.model.task_encoder import BevEncode

OFFICIAL_KEYS = Path(__file__).resolve().parent / "data" / "official_keys_tiny.tsv"  # tests/data/README.md
MOTION_KEYS = ("segmentation", "instance_center", "instance_offset", "instance_flow")
DIST_KEYS = ("present_mu", "present_log_sigma", "future_mu", "future_log_sigma")


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def official_entries(prefix: str) -> list[tuple[str, tuple[int, ...], str]]:
    """(name without prefix, shape, dtype) of the official Tiny key lines under ``prefix``."""
    out = []
    for line in OFFICIAL_KEYS.read_text().splitlines()[1:]:
        name, shape, dtype = line.split("\t")
        if name.startswith(prefix):
            dims = tuple(int(s) for s in shape.split(",")) if shape else ()
            out.append((name[len(prefix):], dims, dtype))
    assert out, prefix
    return out


def own_entries(module: nn.Module) -> list[tuple[str, tuple[int, ...], str]]:
    return [(k, tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in module.state_dict().items()]


def toy_motion_cfg(**kw) -> MotionHeadConfig:
    return dataclasses.replace(MotionHeadConfig(), latent_dim=4, n_future=2, **kw)


# ----------------------------------------------------------------------------------------------- counts and keys

def test_bev_encode_counts_and_official_keys() -> None:
    with torch.device("meta"):
        enc = BevEncode(64, TaskEncoderConfig())
    assert n_params(enc) == 18_950_784
    assert [n_params(s) for s in enc.layers] == [590_976, 2_361_600, 9_441_792]
    assert (n_params(enc.up1), n_params(enc.up2)) == (5_310_464, 1_245_952)
    mine = own_entries(enc)
    for task in ("map", "3dod", "motion"):
        assert mine == official_entries(f"pts_bbox_head.taskfeat_encoders.{task}.")


def test_det_decoder_counts_and_official_keys() -> None:
    with torch.device("meta"):
        det = CenterHead(256, DetHeadConfig())
    assert n_params(det) == 1_519_686
    assert n_params(det.shared_conv) == 147_584
    assert [n_params(g) for g in det.task_heads] == [228_299, 228_876, 228_876, 228_299, 228_876, 228_876]
    sub = [n_params(getattr(det.task_heads[0], h)) for h in ("reg", "height", "dim", "rot", "vel", "heatmap")]
    assert sub == [38_146, 37_569, 38_723, 38_146, 38_146, 37_569]
    assert own_entries(det) == official_entries("pts_bbox_head.task_decoders.3dod.")


def test_map_decoder_counts_and_official_keys() -> None:
    with torch.device("meta"):
        head = MapHead(256, MapHeadConfig())
    assert n_params(head) == 591_364
    assert own_entries(head) == official_entries("pts_bbox_head.task_decoders.map.")


def test_motion_decoder_counts_and_official_keys() -> None:
    with torch.device("meta"):
        head = MotionHead(256, MotionHeadConfig())
    assert n_params(head) == 8_140_021
    assert [n_params(head.task_heads[k]) for k in MOTION_KEYS] == [590_850, 590_593, 590_850, 590_850]
    assert (n_params(head.present_distribution), n_params(head.future_distribution)) == (309_056, 368_684)
    fp = head.future_prediction
    assert n_params(fp) == 5_099_138
    assert [n_params(m) for m in (fp.offset_conv, fp.offset_pred, fp.gru_cells, fp.spatial_conv)] == \
        [747_072, 578, 3_761_152, 590_336]
    assert own_entries(head) == official_entries("pts_bbox_head.task_decoders.motion.")


def test_single_frame_motion_head_has_only_three_heads() -> None:
    with torch.device("meta"):
        head = MotionHead(256, dataclasses.replace(MotionHeadConfig(), n_future=0))
    keys = list(head.state_dict())
    assert {k.split(".")[1] for k in keys} == {"segmentation", "instance_center", "instance_offset"}
    assert not any(("flow" in k) or ("distribution" in k) or ("future" in k) for k in keys)
    # 3 x 590.9k; consistent with the single-frame multi-task total of docs/PAPER_TO_CODE.md §5.3 (95,988,676)
    assert n_params(head) == 590_850 + 590_593 + 590_850
    assert 102_454_877 - 98_473 - 8_140_021 + n_params(head) == 95_988_676


# ----------------------------------------------------------------------------------------------- shapes

@pytest.mark.parametrize("hw", [(16, 24), (100, 100), (100, 200), (27, 35)])
def test_bev_encode_shapes(hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    cfg = TaskEncoderConfig(stage_channels=(8, 12, 16), blocks=(2, 1, 1), out_channels=6)
    enc = BevEncode(5, cfg).eval()
    with torch.no_grad():
        assert enc(torch.randn(2, 5, *hw)).shape == (2, 6, *hw)


def test_bev_encode_nano_shape_and_stage_sizes() -> None:
    cfg = get_config("nano").head
    enc = BevEncode(cfg.in_channels, cfg.task_encoder).eval()
    sizes = []
    hooks = [s.register_forward_hook(lambda m, i, o: sizes.append(tuple(o.shape[-2:]))) for s in enc.layers]
    with torch.no_grad():
        out = enc(torch.randn(1, cfg.in_channels, 128, 128))
    assert out.shape == (1, cfg.task_encoder.out_channels, 128, 128)
    assert sizes == [(64, 64), (32, 32), (16, 16)]
    for h in hooks:
        h.remove()


def test_bev_encode_exact_scale_upsampling_matches_fixed_factor() -> None:
    """For sizes divisible by 8 the size-matched resize is the official x4 / x2 scale_factor upsampling."""
    x = torch.randn(1, 3, 5, 7)
    a = F.interpolate(x, size=(20, 28), mode="bilinear", align_corners=True)
    b = F.interpolate(x, scale_factor=4, mode="bilinear", align_corners=True)
    assert torch.allclose(a, b, atol=1e-6)


def test_center_head_shapes_nano() -> None:
    cfg = get_config("nano").head
    head = CenterHead(cfg.task_encoder.out_channels, cfg.det).eval()
    with torch.no_grad():
        out = head(torch.randn(2, cfg.task_encoder.out_channels, 128, 128))
    assert len(out) == 6
    expected = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}
    for group, preds in zip(cfg.det.tasks, out):
        assert list(preds) == ["reg", "height", "dim", "rot", "vel", "heatmap"]
        for key, c in {**expected, "heatmap": len(group)}.items():
            assert preds[key].shape == (2, c, 128, 128), key


def test_center_head_init_and_heatmap_bias() -> None:
    cfg = dataclasses.replace(DetHeadConfig(), share_conv_channels=8, head_conv=8)
    head = CenterHead(16, cfg)
    # official effective init = PyTorch default (bias uniform in +-1/sqrt(fan_in)), not -2.19 (docs/QUIRKS.md #20)
    assert all(h.heatmap[1].bias.abs().max() <= 1 / (8 * 9) ** 0.5 for h in head.task_heads)
    head.init_heatmap_bias()
    assert all(torch.all(h.heatmap[1].bias == -2.19) for h in head.task_heads)
    assert not torch.all(head.task_heads[0].reg[1].bias == -2.19)


def test_map_head_shape_nano() -> None:
    cfg = get_config("nano").head
    assert cfg.map.grid.shape == (100, 200)
    head = MapHead(cfg.task_encoder.out_channels, cfg.map).eval()
    with torch.no_grad():
        assert head(torch.randn(1, 32, *cfg.map.grid.shape)).shape == (1, 4, 100, 200)


def test_motion_head_shapes_nano_eval_and_train() -> None:
    torch.manual_seed(0)
    cfg = get_config("nano").head
    mcfg = cfg.motion
    h, w = mcfg.grid.shape
    assert (h, w, mcfg.latent_dim) == (50, 50, 8)
    head = MotionHead(cfg.task_encoder.out_channels, mcfg)
    x = torch.randn(1, 32, h, w)
    t = 1 + mcfg.n_future
    head.eval()
    with torch.no_grad():
        out = head(x)
    assert set(out) == set(MOTION_KEYS)
    for key, c in zip(MOTION_KEYS, (2, 1, 2, 2)):
        assert out[key].shape == (1, t, c, h, w)
    head.train()
    labels = torch.rand(1, mcfg.n_future * 6, h, w)
    with torch.no_grad():
        out = head(x, future_distribution_inputs=labels)
    assert set(out) == set(MOTION_KEYS) | set(DIST_KEYS)
    for key in DIST_KEYS:
        assert out[key].shape == (1, 8, 13, 13)  # two stride-2 convs: 50 -> 25 -> 13
    assert out["present_log_sigma"].abs().max() <= 5 and out["future_log_sigma"].abs().max() <= 5


def test_single_frame_motion_head_outputs() -> None:
    cfg = get_config("nano-1f").head.motion
    head = MotionHead(8, cfg).train()
    out = head(torch.randn(2, 8, 12, 10), future_distribution_inputs=None)
    assert set(out) == {"segmentation", "instance_center", "instance_offset"}
    assert out["segmentation"].shape == (2, 1, 2, 12, 10)
    assert out["instance_center"].shape == (2, 1, 1, 12, 10)
    assert out["instance_offset"].shape == (2, 1, 2, 12, 10)


def test_fiery_alternative_same_shapes_and_own_keys() -> None:
    torch.manual_seed(0)
    x, labels = torch.randn(2, 8, 12, 16), torch.rand(2, 12, 12, 16)
    shapes = {}
    for predictor in ("iterative_flow", "fiery"):
        head = MotionHead(8, toy_motion_cfg(future_predictor=predictor, n_gru_blocks=2)).train()
        shapes[predictor] = {k: v.shape for k, v in head(x, labels).items()}
        keys = [k for k in head.state_dict() if k.startswith("future_prediction.")]
        if predictor == "fiery":  # own key names, no flow warp
            assert any(".spatial_grus.1." in k for k in keys) and any(".res_blocks.1.2." in k for k in keys)
            assert not any(("offset" in k) or ("gru_cells" in k) for k in keys)
    assert shapes["fiery"] == shapes["iterative_flow"]
    assert shapes["fiery"]["instance_flow"] == (2, 3, 2, 12, 16)
    with pytest.raises(ValueError):
        MotionHead(8, toy_motion_cfg(future_predictor="lstm"))  # type: ignore[arg-type]


@pytest.mark.parametrize("predictor", ["iterative_flow", "fiery"])
def test_latent_changes_only_future_frames(predictor: str) -> None:
    torch.manual_seed(1)
    head = MotionHead(8, toy_motion_cfg(future_predictor=predictor)).eval()
    x = torch.randn(1, 8, 12, 12)
    with torch.no_grad():
        a = head(x, noise=torch.zeros(1, 4, 3, 3))
        b = head(x, noise=3 * torch.randn(1, 4, 3, 3))
    for key in MOTION_KEYS:
        assert torch.equal(a[key][:, 0], b[key][:, 0])
        assert not torch.allclose(a[key][:, 1:], b[key][:, 1:])


# ----------------------------------------------------------------------------------------------- sampling

def _capture_latent(head: MotionHead) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    head.future_prediction.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    return seen


def test_inference_latent_is_present_mean_upsampled_without_align_corners() -> None:
    torch.manual_seed(2)
    head = MotionHead(8, toy_motion_cfg()).eval()
    seen = _capture_latent(head)
    x = torch.randn(1, 8, 16, 20)
    with torch.no_grad():
        out1 = head(x)
        out2 = head(x, future_distribution_inputs=torch.rand(1, 12, 16, 20))  # eval: labels not used
        mu, _ = head.present_distribution(x)
    assert mu.shape == (1, 4, 4, 5)
    expected = F.interpolate(mu, size=(16, 20), mode="bilinear", align_corners=False)
    assert torch.allclose(seen[0], expected, atol=1e-6)
    assert not torch.allclose(seen[0], F.interpolate(mu, size=(16, 20), mode="bilinear", align_corners=True))
    assert torch.equal(seen[0], seen[1]) and set(out1) == set(out2) == set(MOTION_KEYS)


def test_training_sample_uses_future_distribution_and_noise() -> None:
    torch.manual_seed(3)
    head = MotionHead(8, toy_motion_cfg()).train()
    seen = _capture_latent(head)
    x, labels = torch.randn(2, 8, 8, 8), torch.rand(2, 2, 6, 8, 8)  # [B, n_future, 6, H, W] is accepted too
    noise = torch.randn(2, 4, 2, 2)
    out = head(x, future_distribution_inputs=labels, noise=noise)
    sample = out["future_mu"] + torch.exp(out["future_log_sigma"]) * noise
    assert torch.allclose(seen[0], F.interpolate(sample.detach(), size=(8, 8), mode="bilinear"), atol=1e-6)
    with pytest.raises(ValueError):
        head(x, future_distribution_inputs=torch.rand(2, 5, 8, 8))


def test_distribution_module_odd_sizes_and_split() -> None:
    dist = DistributionModule(12, 3)
    mu, log_sigma = dist(torch.randn(2, 12, 25, 13))
    assert mu.shape == log_sigma.shape == (2, 3, 7, 4)
    assert Bottleneck(6, 6, downsample=True)(torch.randn(1, 6, 25, 13)).shape == (1, 6, 13, 7)


# ----------------------------------------------------------------------------------------------- future predictor

def test_flow_warp_hand_check() -> None:
    x = torch.arange(2 * 3 * 5, dtype=torch.float32).view(1, 2, 3, 5)
    flow = torch.zeros(1, 2, 3, 5)
    flow[:, 0] = 1.0  # +1 px in x: out[..., j] = x[..., j + 1]
    out = warp_with_flow(x, flow)
    assert torch.allclose(out[..., :-1], x[..., 1:], atol=1e-5)
    assert torch.all(out[..., -1] == 0)
    flow = torch.zeros(1, 2, 3, 5)
    flow[:, 1] = -1.0  # -1 px in y: out[..., i, :] = x[..., i - 1, :]
    out = warp_with_flow(x, flow)
    assert torch.allclose(out[..., 1:, :], x[..., :-1, :], atol=1e-5) and torch.all(out[..., 0, :] == 0)
    flow = torch.zeros(1, 2, 3, 5)
    flow[:, 0] = 0.5
    assert torch.allclose(warp_with_flow(x, flow)[..., :-1], (x[..., :-1] + x[..., 1:]) / 2, atol=1e-5)


def test_res_future_prediction_step_matches_spec_formula() -> None:
    """One step by hand: flow from [Z, s]; GRU input [warped s, Z]; GRU hidden = unwarped s (docs/QUIRKS.md #9)."""
    torch.manual_seed(4)
    c, lat = 6, 3
    pred = ResFuturePrediction(c, lat, n_future=1).eval()
    with torch.no_grad():
        pred.offset_pred.bias.copy_(torch.tensor([0.7, -0.4]))  # make the warp visible
        for bn in pred.modules():
            if isinstance(bn, nn.BatchNorm2d):
                bn.running_mean.uniform_(-0.2, 0.2)
                bn.running_var.uniform_(0.5, 1.5)
                bn.weight.uniform_(0.5, 1.5)
        z, s = torch.randn(1, lat, 9, 11), torch.randn(1, c, 9, 11)
        out = pred(z, s)

        def block(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
            bn = m.norm
            y = F.conv2d(x, m.conv.weight, padding=1)
            return F.relu(F.batch_norm(y, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps))

        flow = F.conv2d(block(pred.offset_conv, torch.cat([z, s], 1)), pred.offset_pred.weight, pred.offset_pred.bias)
        warped = warp_with_flow(s, flow)
        g_in = torch.cat([warped, z], 1)
        cell = pred.gru_cells[0]
        u = torch.sigmoid(F.conv2d(torch.cat([g_in, s], 1), cell.conv_update.weight, cell.conv_update.bias, padding=1))
        r = torch.sigmoid(F.conv2d(torch.cat([g_in, s], 1), cell.conv_reset.weight, cell.conv_reset.bias, padding=1))
        h_tilde = block(cell.conv_state_tilde, torch.cat([g_in, (1 - r) * s], 1))
        expected = block(pred.spatial_conv, (1 - u) * s + u * h_tilde)
    assert out.shape == (1, 1, c, 9, 11)
    assert torch.allclose(out[:, 0], expected, atol=1e-5)
    # the hidden state really is the unwarped one: using the warped state instead gives a different result
    with torch.no_grad():
        wrong = pred.spatial_conv(cell(g_in, warped))
    assert not torch.allclose(out[:, 0], wrong, atol=1e-3)


def test_offset_pred_init() -> None:
    torch.manual_seed(5)
    pred = ResFuturePrediction(96, 32, n_future=1)
    w = pred.offset_pred.weight
    assert torch.all(pred.offset_pred.bias == 0)
    assert abs(w.std().item() - 0.02) < 0.003 and abs(w.mean().item()) < 0.003


@pytest.mark.parametrize("detach", [True, False])
def test_detached_state_blocks_gradient_between_steps(detach: bool) -> None:
    torch.manual_seed(6)
    pred = ResFuturePrediction(4, 2, n_future=3, detach_state=detach).train()
    z = torch.randn(1, 2, 8, 8)
    p = torch.randn(1, 4, 8, 8, requires_grad=True)
    out = pred(z, p)
    g_step1 = torch.autograd.grad(out[:, 0].sum(), p, retain_graph=True)[0]
    g_step2 = torch.autograd.grad(out[:, 1].sum(), p, retain_graph=True)[0]
    assert g_step1.abs().sum() > 0
    if detach:  # step 2 sees step 1's state only through .detach()
        assert torch.all(g_step2 == 0)
    else:
        assert g_step2.abs().sum() > 0
    # the parameters still learn from every step
    pred.zero_grad()
    out[:, 2].sum().backward()
    assert pred.spatial_conv.conv.weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------- backward

def _assert_all_params_have_grad(module: nn.Module) -> None:
    missing = [n for n, p in module.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


@pytest.mark.parametrize("predictor", ["iterative_flow", "fiery"])
def test_motion_backward_reaches_inputs_and_all_parameters(predictor: str) -> None:
    torch.manual_seed(7)
    head = MotionHead(8, toy_motion_cfg(future_predictor=predictor)).train()
    x = torch.randn(2, 8, 12, 12, requires_grad=True)
    labels = torch.rand(2, 12, 12, 12, requires_grad=True)
    out = head(x, future_distribution_inputs=labels)
    sum(v.float().pow(2).mean() for v in out.values()).backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert labels.grad is not None and labels.grad.abs().sum() > 0
    _assert_all_params_have_grad(head)


def test_encoder_det_map_backward_reaches_inputs() -> None:
    torch.manual_seed(8)
    enc = BevEncode(4, TaskEncoderConfig(stage_channels=(6, 8, 10), blocks=(1, 1, 1), out_channels=8)).train()
    det = CenterHead(8, dataclasses.replace(DetHeadConfig(), share_conv_channels=6, head_conv=4)).train()
    seg = MapHead(8, MapHeadConfig()).train()
    x = torch.randn(2, 4, 16, 16, requires_grad=True)
    feat = enc(x)
    loss = seg(feat).pow(2).mean() + sum(v.pow(2).mean() for group in det(feat) for v in group.values())
    loss.backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for m in (enc, det, seg):
        _assert_all_params_have_grad(m)


def test_motion_center_bias_init() -> None:
    head = MotionHead(8, toy_motion_cfg())
    assert not torch.all(head.task_heads["instance_center"][3].bias == -2.19)
    head.init_center_bias()
    assert torch.all(head.task_heads["instance_center"][3].bias == -2.19)
