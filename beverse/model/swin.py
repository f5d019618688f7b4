"""Swin Transformer image backbone, mmcv/mmseg flavour (docs/PAPER_TO_CODE.md §4.1).

Module and parameter names follow the official BEVerse checkpoint (docs/PAPER_TO_CODE.md §5.2), relative to ``img_backbone.``:
``patch_embed.{projection,norm}``, ``stages.{i}.blocks.{j}.{norm1,attn.w_msa.*,norm2,ffn.layers.*}``,
``stages.{i}.downsample.{norm,reduction}`` and one output LayerNorm ``norm{i}`` per returned stage.

Token layout inside the backbone: ``[B, L = H*W, C]`` in row-major (row = image y, col = image x) order, with the
spatial size ``(H, W)`` carried alongside.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from beverse.config import SwinConfig

PATCH_SIZE = 4
"""Stride of the patch embedding (stage-0 tokens are at 1/4 resolution)."""

MASKED_LOGIT = -100.0
"""Value added to attention logits between tokens of different regions in a shifted window (official value)."""

LAYER_NORM_EPS = 1e-5

INIT_STD = 0.02
"""Std of the truncated normal init of Linear weights and the relative position bias tables (training from scratch)."""

MICROSOFT_CHECKPOINT_KEY = "model"
"""Official Microsoft Swin checkpoints wrap their state dict under this key."""


# ---------------------------------------------------------------------------------------------------------------------
# Window helpers (pure functions, no Python loops over windows)
# ---------------------------------------------------------------------------------------------------------------------

def relative_position_index(window_size: int) -> Tensor:
    """Standard Swin relative position index ``[N, N]`` (int64, N = window_size**2) into a ``(2w-1)**2`` table.

    Entry ``[i, j]`` = ``(dr + w - 1) * (2w - 1) + (dc + w - 1)`` with ``(dr, dc)`` = position of token i minus
    position of token j (row-major tokens). For w = 7 row 0 starts 84, 83, ..., 78, 71 and the maximum is 168.
    """
    rows, cols = torch.meshgrid(torch.arange(window_size), torch.arange(window_size), indexing="ij")
    rows, cols = rows.flatten(), cols.flatten()
    d_row = rows[:, None] - rows[None, :] + window_size - 1
    d_col = cols[:, None] - cols[None, :] + window_size - 1
    return d_row * (2 * window_size - 1) + d_col


def window_partition(x: Tensor, window_size: int) -> Tensor:
    """``[B, Hp, Wp, C]`` (Hp, Wp multiples of the window) -> ``[B, nW, N, C]``, windows in row-major order."""
    b, h, w, c = x.shape
    x = x.view(b, h // window_size, window_size, w // window_size, window_size, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, -1, window_size * window_size, c)


def window_reverse(windows: Tensor, window_size: int, height: int, width: int) -> Tensor:
    """Inverse of :func:`window_partition`: ``[B, nW, N, C]`` -> ``[B, Hp, Wp, C]``."""
    b, _, _, c = windows.shape
    x = windows.view(b, height // window_size, width // window_size, window_size, window_size, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, height, width, c)


def shifted_window_regions(height: int, width: int, window_size: int, shift_size: int,
                           device: torch.device | None = None) -> Tensor:
    """Region label map ``[Hp, Wp]`` (int64, 0..8) of the cyclically shifted padded feature map.

    Rows are split into ``[0, Hp-w)``, ``[Hp-w, Hp-shift)``, ``[Hp-shift, Hp)`` (same for columns); the label is
    ``3 * row_region + col_region``.
    """
    def bands(n: int) -> Tensor:
        idx = torch.arange(n, device=device)
        return (idx >= n - window_size).long() + (idx >= n - shift_size).long()

    return bands(height)[:, None] * 3 + bands(width)[None, :]


def shifted_window_mask(height: int, width: int, window_size: int, shift_size: int,
                        device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """Additive attention mask ``[nW, N, N]`` for shifted windows on a padded ``[Hp, Wp]`` map.

    ``mask[w, i, j]`` is 0 if tokens i and j of window w lie in the same region, else ``MASKED_LOGIT`` (-100).
    """
    regions = shifted_window_regions(height, width, window_size, shift_size, device)
    windows = window_partition(regions[None, :, :, None], window_size)[0, :, :, 0]  # [nW, N]
    different = windows[:, None, :] != windows[:, :, None]
    return torch.zeros(different.shape, device=device, dtype=dtype).masked_fill_(different, MASKED_LOGIT)


# ---------------------------------------------------------------------------------------------------------------------
# Modules
# ---------------------------------------------------------------------------------------------------------------------

class PatchEmbed(nn.Module):
    """Conv2d(3 -> C, kernel = stride = 4) then LayerNorm: ``[B, 3, H, W]`` -> tokens ``[B, H/4*W/4, C]``.

    The image is zero padded right/bottom to a multiple of 4 first.
    """

    def __init__(self, embed_dims: int, in_channels: int = 3):
        super().__init__()
        self.projection = nn.Conv2d(in_channels, embed_dims, kernel_size=PATCH_SIZE, stride=PATCH_SIZE)
        self.norm = nn.LayerNorm(embed_dims, eps=LAYER_NORM_EPS)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """``[B, 3, H, W]`` -> (``[B, H'*W', C]``, ``(H', W')``) with ``H' = ceil(H / 4)``."""
        pad_b, pad_r = (-x.shape[2]) % PATCH_SIZE, (-x.shape[3]) % PATCH_SIZE
        if pad_b or pad_r:
            x = F.pad(x, (0, pad_r, 0, pad_b))
        x = self.projection(x)
        hw = (x.shape[2], x.shape[3])
        return self.norm(x.flatten(2).transpose(1, 2)), hw


class WindowMSA(nn.Module):
    """Window multi-head self-attention with a learnt relative position bias.

    Parameters: ``relative_position_bias_table [(2w-1)^2, heads]``, buffer ``relative_position_index [N, N]``,
    ``qkv`` Linear(C, 3C), ``proj`` Linear(C, C). Logits = q k^T * head_dim^-0.5 + bias (+ shift mask).
    """

    def __init__(self, embed_dims: int, num_heads: int, window_size: int):
        super().__init__()
        self.num_heads = num_heads
        self.window_size = window_size
        self.scale = (embed_dims // num_heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window_size - 1) ** 2, num_heads))
        self.register_buffer("relative_position_index", relative_position_index(window_size), persistent=True)
        self.qkv = nn.Linear(embed_dims, 3 * embed_dims)
        self.proj = nn.Linear(embed_dims, embed_dims)

    def relative_position_bias(self) -> Tensor:
        """``[heads, N, N]`` bias gathered from the table."""
        n = self.window_size ** 2
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)]
        return bias.view(n, n, self.num_heads).permute(2, 0, 1)

    def forward(self, windows: Tensor, mask: Tensor | None = None) -> Tensor:
        """``windows [B, nW, N, C]``, optional additive ``mask [nW, N, N]`` -> ``[B, nW, N, C]``.

        SDPA runs on 4-D ``[B*nW, heads, N, hd]`` with a materialised ``[B*nW, heads, N, N]`` bias: on CPU this is
        about 2x faster than 5-D inputs or a broadcast (stride-0) bias.
        """
        b, nw, n, c = windows.shape
        qkv = self.qkv(windows).view(b * nw, n, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B*nW, heads, N, hd]
        bias = self.relative_position_bias().unsqueeze(0)  # [1, heads, N, N]
        if mask is not None:
            bias = bias + mask.unsqueeze(1)  # [nW, heads, N, N]
        bias = bias.to(q.dtype).unsqueeze(0).expand(b, nw, -1, -1, -1).reshape(b * nw, self.num_heads, n, n)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(b, nw, n, c))


class ShiftWindowMSA(nn.Module):
    """(Shifted) window attention on a token map: pad to window multiples, roll, partition, attend, undo.

    The zero padding is applied after LN1 and the padded tokens are attended to (not masked), as in mmseg.
    """

    def __init__(self, embed_dims: int, num_heads: int, window_size: int, shift_size: int):
        super().__init__()
        if not 0 <= shift_size < window_size:
            raise ValueError(f"shift_size must be in [0, window_size), got {shift_size}")
        self.window_size = window_size
        self.shift_size = shift_size
        self.w_msa = WindowMSA(embed_dims, num_heads, window_size)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        """``x [B, H*W, C]`` -> ``[B, H*W, C]``."""
        b, length, c = x.shape
        h, w = hw
        if length != h * w:
            raise ValueError(f"token count {length} does not match spatial size {hw}")
        ws, shift = self.window_size, self.shift_size
        x = x.view(b, h, w, c)
        pad_b, pad_r = (-h) % ws, (-w) % ws
        if pad_b or pad_r:
            x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
        hp, wp = x.shape[1], x.shape[2]
        mask = None
        if shift > 0:
            x = torch.roll(x, shifts=(-shift, -shift), dims=(1, 2))
            mask = shifted_window_mask(hp, wp, ws, shift, device=x.device, dtype=x.dtype)
        x = window_reverse(self.w_msa(window_partition(x, ws), mask), ws, hp, wp)
        if shift > 0:
            x = torch.roll(x, shifts=(shift, shift), dims=(1, 2))
        if pad_b or pad_r:
            x = x[:, :h, :w, :]
        return x.reshape(b, h * w, c)


class FFN(nn.Module):
    """mmcv FFN: ``layers = [[Linear(C, rC), GELU], Linear(rC, C)]`` (names ``layers.0.0`` and ``layers.1``)."""

    def __init__(self, embed_dims: int, hidden_dims: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(embed_dims, hidden_dims), nn.GELU()),
            nn.Linear(hidden_dims, embed_dims),
        )

    def forward(self, x: Tensor) -> Tensor:
        """``[..., C]`` -> ``[..., C]`` (no residual; the block adds it)."""
        return self.layers(x)


class SwinBlock(nn.Module):
    """``x = x + WMSA(LN1(x)); x = x + FFN(LN2(x))`` on tokens ``[B, H*W, C]`` (no drop path)."""

    def __init__(self, embed_dims: int, num_heads: int, window_size: int, shift: bool, mlp_ratio: float,
                 with_cp: bool = False):
        super().__init__()
        self.with_cp = with_cp
        self.norm1 = nn.LayerNorm(embed_dims, eps=LAYER_NORM_EPS)
        self.attn = ShiftWindowMSA(embed_dims, num_heads, window_size, window_size // 2 if shift else 0)
        self.norm2 = nn.LayerNorm(embed_dims, eps=LAYER_NORM_EPS)
        self.ffn = FFN(embed_dims, int(embed_dims * mlp_ratio))

    def _inner_forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        x = x + self.attn(self.norm1(x), hw)
        return x + self.ffn(self.norm2(x))

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        """``[B, H*W, C]`` -> ``[B, H*W, C]``; gradient checkpointed in training when ``with_cp``."""
        if self.with_cp and self.training and x.requires_grad:
            return checkpoint(self._inner_forward, x, hw, use_reentrant=False)
        return self._inner_forward(x, hw)


def unfold_2x2(x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
    """2x2 / stride-2 neighbourhood gather in ``nn.Unfold`` channel order.

    ``x [B, H*W, C]`` (zero padded right/bottom to even size) -> ``[B, H2*W2, 4C]`` with feature index
    ``c * 4 + kh * 2 + kw`` (channel-major; kh = row offset, kw = col offset), ``(H2, W2) = ((H+1)//2, (W+1)//2)``.
    """
    b, _, c = x.shape
    h, w = hw
    x = x.view(b, h, w, c)
    if h % 2 or w % 2:
        x = F.pad(x, (0, 0, 0, w % 2, 0, h % 2))
    h2, w2 = x.shape[1] // 2, x.shape[2] // 2
    x = x.view(b, h2, 2, w2, 2, c).permute(0, 1, 3, 5, 2, 4)  # [B, H2, W2, C, kh, kw]
    return x.reshape(b, h2 * w2, 4 * c), (h2, w2)


class PatchMerging(nn.Module):
    """Downsample x2: unfold-order 2x2 gather, LayerNorm(4C), Linear(4C -> 2C, no bias)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * in_channels, eps=LAYER_NORM_EPS)
        self.reduction = nn.Linear(4 * in_channels, out_channels, bias=False)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        """``[B, H*W, C]`` -> (``[B, H2*W2, 2C]``, ``(H2, W2)``)."""
        x, hw = unfold_2x2(x, hw)
        return self.reduction(self.norm(x)), hw


class SwinStage(nn.Module):
    """``depth`` blocks alternating regular / shifted windows, then an optional patch merging."""

    def __init__(self, embed_dims: int, depth: int, num_heads: int, window_size: int, mlp_ratio: float,
                 downsample: bool, with_cp: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(
            SwinBlock(embed_dims, num_heads, window_size, shift=j % 2 == 1, mlp_ratio=mlp_ratio, with_cp=with_cp)
            for j in range(depth)
        )
        self.downsample = PatchMerging(embed_dims, 2 * embed_dims) if downsample else None

    def forward(self, x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int], Tensor, tuple[int, int]]:
        """``[B, H*W, C]`` -> (merged ``[B, H2*W2, 2C]``, ``(H2, W2)``, stage output ``[B, H*W, C]``, ``(H, W)``)."""
        for block in self.blocks:
            x = block(x, hw)
        if self.downsample is None:
            return x, hw, x, hw
        merged, merged_hw = self.downsample(x, hw)
        return merged, merged_hw, x, hw


class SwinTransformer(nn.Module):
    """Swin backbone: ``[B, 3, H, W]`` -> one map per ``cfg.out_indices``.

    Stage i output: ``[B, embed * 2^i, H / 2^(i+2), W / 2^(i+2)]`` (ceil at odd sizes), taken *before* the stage's
    patch merging and normalised by its own LayerNorm ``norm{i}``.
    """

    def __init__(self, cfg: SwinConfig):
        super().__init__()
        if len(cfg.depths) != len(cfg.num_heads):
            raise ValueError(f"depths {cfg.depths} and num_heads {cfg.num_heads} differ in length")
        num_stages = len(cfg.depths)
        if any(not 0 <= i < num_stages for i in cfg.out_indices):
            raise ValueError(f"out_indices {cfg.out_indices} out of range for {num_stages} stages")
        self.out_indices = tuple(cfg.out_indices)
        self.out_channels: tuple[int, ...] = cfg.out_channels
        self.patch_embed = PatchEmbed(cfg.embed_dims)
        self.stages = nn.ModuleList(
            SwinStage(cfg.embed_dims * 2 ** i, cfg.depths[i], cfg.num_heads[i], cfg.window_size, cfg.mlp_ratio,
                      downsample=i < num_stages - 1, with_cp=cfg.with_cp)
            for i in range(num_stages)
        )
        for i in self.out_indices:
            self.add_module(f"norm{i}", nn.LayerNorm(cfg.embed_dims * 2 ** i, eps=LAYER_NORM_EPS))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Training-from-scratch init: truncated normal(0.02) Linear weights and bias tables, zero biases."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=INIT_STD)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, WindowMSA):
                nn.init.trunc_normal_(module.relative_position_bias_table, std=INIT_STD)

    def forward(self, x: Tensor) -> list[Tensor]:
        """``[B, 3, H, W]`` -> list of ``[B, C_i, H_i, W_i]`` for i in ``out_indices`` (in that order)."""
        x, hw = self.patch_embed(x)
        outs: dict[int, Tensor] = {}
        last = max(self.out_indices)
        for i, stage in enumerate(self.stages):
            x, next_hw, out, out_hw = stage(x, hw)
            if i in self.out_indices:
                out = getattr(self, f"norm{i}")(out)
                outs[i] = out.view(out.shape[0], *out_hw, out.shape[2]).permute(0, 3, 1, 2).contiguous()
            if i == last:
                break
            hw = next_hw
        return [outs[i] for i in self.out_indices]


# ---------------------------------------------------------------------------------------------------------------------
# ImageNet pre-training weights (official Microsoft Swin release) -> our names
# ---------------------------------------------------------------------------------------------------------------------

MICROSOFT_MERGE_ORDER = ((0, 0), (1, 0), (0, 1), (1, 1))
"""(row, col) offsets of the four position blocks of the Microsoft PatchMerging concat, in concat order."""


def _merge_positions_to_unfold(v: Tensor) -> Tensor:
    """Reorder the last dim from Microsoft position-major ``p * C + c`` to unfold ``c * 4 + kh * 2 + kw``."""
    c = v.shape[-1] // 4
    by_position = v.reshape(*v.shape[:-1], 4, c)
    slot_to_position = [MICROSOFT_MERGE_ORDER.index((kh, kw)) for kh in range(2) for kw in range(2)]
    return by_position[..., slot_to_position, :].transpose(-1, -2).reshape(v.shape)


def convert_imagenet_swin(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """Official Microsoft ImageNet Swin state dict -> :class:`SwinTransformer` names (load non-strict).

    Drops ``head.*``, the final ``norm.*`` (norm2/norm3 keep their init) and the resolution-specific ``attn_mask``
    buffers; renames ``layers`` -> ``stages``, ``attn.`` -> ``attn.w_msa.``, ``mlp.fc1`` -> ``ffn.layers.0.0``,
    ``mlp.fc2`` -> ``ffn.layers.1``, ``patch_embed.proj`` -> ``patch_embed.projection``; permutes the patch-merging
    ``reduction.weight`` ``[2C, 4C]`` (input dim) and ``norm`` ``[4C]`` into unfold channel order.
    A dict wrapped under ``"model"`` (the release format) is unwrapped.
    """
    inner = state_dict.get(MICROSOFT_CHECKPOINT_KEY)
    if isinstance(inner, dict):
        state_dict = inner
    converted: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        parts = key.split(".")
        if parts[0] in ("head", "norm") or parts[-1] == "attn_mask":
            continue
        if parts[0] == "patch_embed":
            key = key.replace("patch_embed.proj.", "patch_embed.projection.", 1)
        elif parts[0] == "layers":
            key = "stages" + key[len("layers"):]
            if ".downsample." in key:
                value = _merge_positions_to_unfold(value)
            key = (key.replace(".attn.", ".attn.w_msa.", 1)
                   .replace(".mlp.fc1.", ".ffn.layers.0.0.", 1)
                   .replace(".mlp.fc2.", ".ffn.layers.1.", 1))
        converted[key] = value
    return converted
