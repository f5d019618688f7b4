"""Image-view encoder: Swin (docs/PAPER_TO_CODE.md §4.1), ResNet (CPU presets), FPN_LSS (§4.2), key templates (§5.2), counts (§5.3)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from beverse.config import ResNetConfig, SwinConfig
from beverse.model import swin as swin_module
from beverse.model.image_encoder import FPN_LSS, build_backbone
from beverse.model.resnet import ResNet, convert_torchvision_resnet
from beverse.model.swin import (
    PatchMerging, ShiftWindowMSA, SwinTransformer, convert_imagenet_swin, relative_position_index,
    shifted_window_mask, shifted_window_regions, unfold_2x2,
)

DATA_DIR = Path(__file__).resolve().parent / "data"  # official state-dict manifests (tests/data/README.md)
SWIN_T = SwinConfig()
SWIN_S = SwinConfig(depths=(2, 2, 18, 2))
TOY_SWIN = SwinConfig(embed_dims=16, depths=(2, 2, 2, 2), num_heads=(1, 2, 2, 4), window_size=3,
                      out_indices=(0, 1, 2, 3))


def trainable(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def official_entries(tsv: str, prefixes: tuple[str, ...]) -> list[tuple[str, tuple[int, ...], str]]:
    rows = []
    for line in (DATA_DIR / tsv).read_text().splitlines()[1:]:
        name, shape, dtype = line.split("\t")
        if name.startswith(prefixes):
            rows.append((name, tuple(int(s) for s in shape.split(",")) if shape else (), dtype))
    return rows


def our_entries(module: nn.Module, prefix: str) -> list[tuple[str, tuple[int, ...], str]]:
    return [(prefix + k, tuple(v.shape), str(v.dtype).removeprefix("torch."))
            for k, v in module.state_dict().items()]


def randomize_(module: nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3 + (1.0 if p.ndim == 1 else 0.0) * 0.5)


# ------------------------------------------------------------------------------------------------------------------
# Parameter counts and key templates
# ------------------------------------------------------------------------------------------------------------------

def test_swin_tiny_and_small_parameter_counts():
    with torch.device("meta"):
        tiny, small = SwinTransformer(SWIN_T), SwinTransformer(SWIN_S)
    assert trainable(tiny) == 27_520_122
    assert trainable(small) == 48_838_026
    assert trainable(tiny.patch_embed) == 4_896
    assert trainable(tiny.stages[0].downsample) == 74_496
    assert trainable(tiny.stages[2].blocks) == 10_658_952
    assert trainable(tiny.stages[3].blocks) == 14_183_856
    assert tiny.stages[3].downsample is None


def test_neck_parameter_count():
    assert trainable(FPN_LSS(1152, 512)) == 7_669_760


def test_tiny_state_dict_matches_official_keys():
    with torch.device("meta"):
        backbone, neck = SwinTransformer(SWIN_T), FPN_LSS(1152, 512)
    ours = our_entries(backbone, "img_backbone.") + our_entries(neck, "img_neck.")
    assert ours == official_entries("official_keys_tiny.tsv", ("img_backbone.", "img_neck."))
    assert sum(name.endswith("relative_position_index") for name, _, _ in ours) == 12


def test_small_state_dict_matches_official_keys():
    with torch.device("meta"):
        backbone, neck = SwinTransformer(SWIN_S), FPN_LSS(1152, 512)
    ours = our_entries(backbone, "img_backbone.") + our_entries(neck, "img_neck.")
    assert ours == official_entries("official_keys_small.tsv", ("img_backbone.", "img_neck."))


# ------------------------------------------------------------------------------------------------------------------
# Swin building blocks
# ------------------------------------------------------------------------------------------------------------------

def test_relative_position_index_values():
    index = relative_position_index(7)
    assert index.shape == (49, 49) and index.dtype == torch.int64
    assert index[0, :10].tolist() == [84, 83, 82, 81, 80, 79, 78, 71, 70, 69]
    assert index.max().item() == 168 and index.min().item() == 0
    assert torch.all(index.diagonal() == 84)
    # (dr, dc) and (-dr, -dc) land symmetric around the centre entry 84 of the 13 x 13 table.
    assert torch.all(index + index.T == 168)
    buffer = SwinTransformer(TOY_SWIN).stages[0].blocks[0].attn.w_msa.relative_position_index
    assert torch.equal(buffer, relative_position_index(3))
    assert "stages.0.blocks.0.attn.w_msa.relative_position_index" in SwinTransformer(TOY_SWIN).state_dict()


def test_unfold_2x2_channel_major_order():
    # token (row, col), channel c holds 100 c + 10 row + col
    h, w, c = 2, 4, 2
    grid = torch.tensor([[[100 * ch + 10 * r + q for ch in range(c)] for q in range(w)] for r in range(h)],
                        dtype=torch.float32)
    merged, hw = unfold_2x2(grid.view(1, h * w, c), (h, w))
    assert hw == (1, 2)
    assert merged[0, 0].tolist() == [0, 1, 10, 11, 100, 101, 110, 111]
    assert merged[0, 1].tolist() == [2, 3, 12, 13, 102, 103, 112, 113]


def test_unfold_2x2_pads_odd_sizes_and_matches_nn_unfold():
    h, w, c = 3, 3, 2
    grid = torch.tensor([[[100 * ch + 10 * r + q for ch in range(c)] for q in range(w)] for r in range(h)],
                        dtype=torch.float32)
    merged, hw = unfold_2x2(grid.view(1, h * w, c), (h, w))
    assert hw == (2, 2)
    assert merged[0, 3].tolist() == [22, 0, 0, 0, 122, 0, 0, 0]  # bottom-right: only (2, 2) is real
    x = torch.randn(2, 5, 7, 6)
    ours, hw = unfold_2x2(x.reshape(2, 35, 6), (5, 7))
    reference = F.unfold(F.pad(x.permute(0, 3, 1, 2), (0, 1, 0, 1)), kernel_size=2, stride=2).transpose(1, 2)
    assert hw == (3, 4) and torch.equal(ours, reference)


def test_shifted_window_regions_and_mask_small_case():
    # padded 4 x 4 map, window 2, shift 1: row / col bands [0, 2), [2, 3), [3, 4)
    regions = shifted_window_regions(4, 4, window_size=2, shift_size=1)
    assert regions.tolist() == [[0, 0, 1, 2], [0, 0, 1, 2], [3, 3, 4, 5], [6, 6, 7, 8]]
    mask = shifted_window_mask(4, 4, window_size=2, shift_size=1)
    assert mask.shape == (4, 4, 4)
    m = -100.0
    assert mask[0].tolist() == [[0.0] * 4] * 4  # window (0, 0): regions 0, 0, 0, 0
    assert mask[1].tolist() == [[0, m, 0, m], [m, 0, m, 0], [0, m, 0, m], [m, 0, m, 0]]  # regions 1, 2, 1, 2
    assert mask[2].tolist() == [[0, 0, m, m], [0, 0, m, m], [m, m, 0, 0], [m, m, 0, 0]]  # regions 3, 3, 6, 6
    assert mask[3].tolist() == [[0 if i == j else m for j in range(4)] for i in range(4)]  # regions 4, 5, 7, 8


def reference_window_attention(msa: ShiftWindowMSA, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Per-window loop with explicit softmax; bias index and regions from pixel coordinates."""
    b, _, c = x.shape
    h, w = hw
    ws, s, attn = msa.window_size, msa.shift_size, msa.w_msa
    heads, hd = attn.num_heads, c // attn.num_heads
    hp, wp = -(-h // ws) * ws, -(-w // ws) * ws
    grid = torch.zeros(b, hp, wp, c)
    grid[:, :h, :w] = x.view(b, h, w, c)
    grid = torch.roll(grid, (-s, -s), (1, 2))
    out = torch.zeros_like(grid)

    def region(r: int, q: int) -> tuple[int, int]:
        band = lambda i, n: 0 if i < n - ws else (1 if i < n - s else 2)  # noqa: E731
        return band(r, hp), band(q, wp)

    for r0 in range(0, hp, ws):
        for c0 in range(0, wp, ws):
            coords = [(r0 + i, c0 + j) for i in range(ws) for j in range(ws)]
            tokens = torch.stack([grid[:, r, q] for r, q in coords], 1)  # [B, N, C]
            q, k, v = attn.qkv(tokens).view(b, len(coords), 3, heads, hd).permute(2, 0, 3, 1, 4)
            logits = (q * hd ** -0.5) @ k.transpose(-1, -2)
            for i, (ri, ci) in enumerate(coords):
                for j, (rj, cj) in enumerate(coords):
                    idx = (ri - rj + ws - 1) * (2 * ws - 1) + (ci - cj + ws - 1)
                    logits[:, :, i, j] += attn.relative_position_bias_table[idx]
                    if s > 0 and region(ri, ci) != region(rj, cj):
                        logits[:, :, i, j] -= 100.0
            y = attn.proj((logits.softmax(-1) @ v).transpose(1, 2).reshape(b, len(coords), c))
            for n, (r, q_) in enumerate(coords):
                out[:, r, q_] = y[:, n]
    out = torch.roll(out, (s, s), (1, 2))[:, :h, :w]
    return out.reshape(b, h * w, c)


@pytest.mark.parametrize("shift", [0, 1])
def test_window_attention_matches_explicit_per_window_reference(shift: int):
    torch.manual_seed(0)
    msa = ShiftWindowMSA(embed_dims=8, num_heads=2, window_size=3, shift_size=shift)
    with torch.no_grad():
        msa.w_msa.relative_position_bias_table.normal_()
    x = torch.randn(2, 5 * 7, 8)  # 5 x 7 map, padded to 6 x 9
    with torch.no_grad():
        assert torch.allclose(msa(x, (5, 7)), reference_window_attention(msa, x, (5, 7)), atol=1e-5)


def test_patch_merging_with_converted_weights_matches_microsoft_concat_order():
    torch.manual_seed(0)
    c = 3
    merge = PatchMerging(c, 2 * c)
    ms_norm_w, ms_norm_b, ms_red = torch.randn(4 * c), torch.randn(4 * c), torch.randn(2 * c, 4 * c)
    converted = convert_imagenet_swin({
        "layers.0.downsample.norm.weight": ms_norm_w, "layers.0.downsample.norm.bias": ms_norm_b,
        "layers.0.downsample.reduction.weight": ms_red,
    })
    prefix = "stages.0.downsample."
    merge.load_state_dict({k.removeprefix(prefix): v for k, v in converted.items()})
    x = torch.randn(2, 4, 6, c)
    # Microsoft: concat x[0::2, 0::2], x[1::2, 0::2], x[0::2, 1::2], x[1::2, 1::2]
    ms_cat = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
    expected = F.layer_norm(ms_cat, (4 * c,), ms_norm_w, ms_norm_b, eps=1e-5) @ ms_red.T
    ours, hw = merge(x.reshape(2, 24, c), (4, 6))
    assert hw == (2, 3)
    with torch.no_grad():
        assert torch.allclose(ours, expected.reshape(2, 6, 2 * c), atol=1e-5)


# ------------------------------------------------------------------------------------------------------------------
# Swin end to end
# ------------------------------------------------------------------------------------------------------------------

def test_swin_tiny_output_shapes_at_paper_resolution():
    model = SwinTransformer(SWIN_T).eval()
    assert model.out_channels == (384, 768)
    with torch.inference_mode():
        outs = model(torch.randn(1, 3, 256, 704))
    assert [tuple(o.shape) for o in outs] == [(1, 384, 16, 44), (1, 768, 8, 22)]
    # Each output passed its own LayerNorm (default init): per-pixel channel mean 0, variance 1.
    for o in outs:
        assert torch.allclose(o.mean(1), torch.zeros(()), atol=1e-4)
        assert torch.allclose(o.var(1, unbiased=False), torch.ones(()), atol=1e-3)


def test_swin_pads_odd_sizes_and_returns_every_requested_stage():
    model = SwinTransformer(TOY_SWIN).eval()
    assert model.out_channels == (16, 32, 64, 128)
    assert {f"norm{i}.weight" for i in range(4)} <= set(model.state_dict())
    with torch.inference_mode():
        outs = model(torch.randn(2, 3, 30, 58))  # patch embed pads to 32 x 60 -> 8 x 15 tokens
    assert [tuple(o.shape) for o in outs] == [(2, 16, 8, 15), (2, 32, 4, 8), (2, 64, 2, 4), (2, 128, 1, 2)]


def test_swin_batch_elements_are_independent():
    model = SwinTransformer(TOY_SWIN).eval()
    randomize_(model)
    x = torch.randn(3, 3, 48, 64)
    with torch.inference_mode():
        batched = model(x)
        single = model(x[1:2])
    for a, b in zip(batched, single):
        assert torch.allclose(a[1:2], b, atol=1e-4)


def test_with_cp_checkpoints_only_in_training_and_keeps_gradients(monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    plain = SwinTransformer(TOY_SWIN)
    cp = SwinTransformer(SwinConfig(**{**TOY_SWIN.__dict__, "with_cp": True}))
    cp.load_state_dict(plain.state_dict())
    calls = []
    real_checkpoint = swin_module.checkpoint
    monkeypatch.setattr(swin_module, "checkpoint", lambda *a, **k: calls.append(1) or real_checkpoint(*a, **k))
    x = torch.randn(1, 3, 24, 24, requires_grad=True)
    grads = []
    for model in (plain, cp):
        x.grad = None
        sum(o.square().sum() for o in model.train()(x)).backward()
        grads.append(x.grad.clone())
    assert len(calls) == sum(TOY_SWIN.depths)
    assert torch.allclose(grads[0], grads[1], atol=1e-5)
    with torch.no_grad():
        cp.eval()(x)
    assert len(calls) == sum(TOY_SWIN.depths)


def to_microsoft_format(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Inverse of the conversion, written from the Microsoft layout (concat order (0,0), (1,0), (0,1), (1,1))."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        if key.startswith("norm"):  # our output norms have no ImageNet counterpart
            continue
        if ".downsample." in key:
            c = value.shape[-1] // 4
            ms = torch.empty_like(value)
            for p, (kh, kw) in enumerate([(0, 0), (1, 0), (0, 1), (1, 1)]):
                for ch in range(c):
                    ms[..., p * c + ch] = value[..., ch * 4 + kh * 2 + kw]
            value = ms
        key = (key.replace("stages.", "layers.").replace("attn.w_msa.", "attn.")
               .replace("ffn.layers.0.0.", "mlp.fc1.").replace("ffn.layers.1.", "mlp.fc2.")
               .replace("patch_embed.projection.", "patch_embed.proj."))
        out[key] = value.clone()
    out["layers.0.blocks.1.attn_mask"] = torch.zeros(4, 9, 9)
    out["norm.weight"], out["norm.bias"] = torch.ones(128), torch.zeros(128)
    out["head.weight"], out["head.bias"] = torch.zeros(1000, 128), torch.zeros(1000)
    return {"model": out}


def test_imagenet_conversion_round_trip():
    source = SwinTransformer(TOY_SWIN).eval()
    randomize_(source, seed=1)
    ms = to_microsoft_format(source.state_dict())
    assert "layers.1.downsample.reduction.weight" in ms["model"] and "layers.0.blocks.0.mlp.fc1.weight" in ms["model"]
    converted = convert_imagenet_swin(ms)
    assert not any(k.startswith(("head", "layers")) or k.endswith("attn_mask") or k.startswith("norm.")
                   for k in converted)
    target = SwinTransformer(TOY_SWIN).eval()
    result = target.load_state_dict(converted, strict=False)
    assert result.unexpected_keys == []
    assert sorted(result.missing_keys) == sorted(f"norm{i}.{p}" for i in range(4) for p in ("weight", "bias"))
    for i in range(4):
        getattr(target, f"norm{i}").load_state_dict(getattr(source, f"norm{i}").state_dict())
    x = torch.randn(1, 3, 36, 48)
    with torch.inference_mode():
        for a, b in zip(source(x), target(x)):
            assert torch.equal(a, b)


# ------------------------------------------------------------------------------------------------------------------
# ResNet, neck, factory
# ------------------------------------------------------------------------------------------------------------------

def test_resnet18_shapes_names_and_count():
    model = ResNet(ResNetConfig(depth=18)).eval()
    assert trainable(model) == 11_176_512  # torchvision resnet18 (11,689,512) minus fc (513,000)
    assert model.out_channels == (256, 512)
    sd = model.state_dict()
    assert sd["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1)
    assert sd["layer4.1.bn2.running_var"].shape == (512,)
    assert not any(k.startswith("layer1.0.downsample") for k in sd)
    with torch.inference_mode():
        outs = model(torch.randn(2, 3, 128, 352))
    assert [tuple(o.shape) for o in outs] == [(2, 256, 8, 22), (2, 512, 4, 11)]


def test_resnet34_count_and_torchvision_conversion():
    with torch.device("meta"):
        r34 = ResNet(ResNetConfig(depth=34))
    assert trainable(r34) == 21_284_672  # torchvision resnet34 (21,797,672) minus fc (513,000)
    model = ResNet(ResNetConfig(depth=18))
    tv = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    tv["fc.weight"], tv["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    converted = convert_torchvision_resnet(tv)
    assert "fc.weight" not in converted and "fc.bias" not in converted
    model.load_state_dict(converted)  # strict
    assert torch.equal(model.layer3[1].conv2.weight, tv["layer3.1.conv2.weight"])


def test_fpn_lss_upsamples_aligned_and_concats_high_res_first():
    neck = FPN_LSS(in_channels=2, out_channels=1).eval()
    with torch.no_grad():
        for conv in (neck.up.conv[0], neck.up.conv[3]):
            conv.weight.zero_()
        neck.up.conv[0].weight[0, 1, 1, 1] = 1.0  # centre tap on channel 1 = upsampled stride-32 map
        neck.up.conv[3].weight[0, 0, 1, 1] = 1.0
    high = torch.full((1, 1, 4, 4), 7.0)
    low = torch.tensor([[[[0.0, 1.0], [2.0, 3.0]]]])  # value 2 i + j
    with torch.inference_mode():
        out = neck([high, low])
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij")
    expected = (2 * rows + cols) / 3 / (1 + 1e-5)  # align_corners=True: source = dst / 3; two eval BNs
    assert out.shape == (1, 1, 4, 4)
    assert torch.allclose(out[0, 0], expected, atol=1e-5)


def test_fpn_lss_shapes_and_channel_check():
    neck = FPN_LSS(768, 128).eval()  # nano preset: ResNet-18 layer3 + layer4 -> 128
    with torch.inference_mode():
        out = neck([torch.randn(2, 256, 8, 22), torch.randn(2, 512, 4, 11)])
    assert out.shape == (2, 128, 8, 22)
    with pytest.raises(ValueError, match="in_channels"):
        neck([torch.randn(1, 256, 8, 22), torch.randn(1, 256, 4, 11)])


def test_build_backbone_dispatch():
    with torch.device("meta"):
        swin = build_backbone(SWIN_T)
        resnet = build_backbone(ResNetConfig())
    assert isinstance(swin, SwinTransformer) and swin.out_channels == (384, 768)
    assert isinstance(resnet, ResNet) and resnet.out_channels == (256, 512)
    assert sum(swin.out_channels) == 1152 and sum(resnet.out_channels) == 768
    with pytest.raises(TypeError):
        build_backbone(object())  # type: ignore[arg-type]
