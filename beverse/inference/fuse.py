"""Fusion as a compile step: ``fuse(model, precision) -> model``, an inference-only copy of a loaded model that
computes the same function with fewer, larger kernels.

Like ``torch.ao.quantization.fuse_modules``, the compile step replaces sub-modules of a copy by fused modules
built once from the reference modules' parameters; the reference modules (``beverse.model``) know nothing of it
(this package imports ``beverse.model``, never the reverse). What is reformulated:

* BatchNorm (running statistics) folded into the preceding convolution: ``w' = w * s``, ``b' = beta - mu * s``
  with ``s = gamma / sqrt(var + eps)`` (ResNet image encoder, FPN neck, task encoders, decoders, temporal model).
* Sibling convolutions reading the same input merged into one: the CenterPoint sub-heads (36 in nano: one
  32 -> 576 conv, their second layers one grouped conv), the motion task heads, a task-encoder BasicBlock's conv1
  and its strided shortcut, a TemporalBlock's three 1x1 entries and its projection.
* Concatenated conv inputs split by part: the iterative-flow step computes the latent's share once for all steps;
  the temporal pyramid pooling (spatially constant) enters the aggregation as a per-frame bias.
* The last TemporalBlock only evaluates the present frame (the model's only output), the one before it the frames
  that one reads.
* Channels-last (NHWC) storage inside; the image neck, the task encoders, the temporal model and every stage
  method of the fused :class:`FusedBEVerse` return the standard layout (callers may ``.view`` them).
* ``precision`` bf16 / fp16: every stage method of the fused model runs under autocast (the sparse BEV pooling
  stays float32, ``beverse.model.view_transformer``) and returns float32 tensors.

Results equal the reference to float rounding (``tests/test_fused.py`` compares ``model(b)`` with
``fuse(model)(b)``). The fused copy is for inference (eval mode, no autograd: the folded weights are buffers); the
original model is not modified, and a later change of its parameters is not seen by the copy: fuse again.
"""
from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from beverse.model import layers, resnet
from beverse.model.beverse import BEVerse, StageOutputs
from beverse.model.heads.detection import CenterHead
from beverse.model.heads.future_prediction import ResFuturePrediction, warp_with_flow
from beverse.model.heads.motion import MotionHead
from beverse.model.image_encoder import FPN_LSS
from beverse.model.task_encoder import BevEncode
from beverse.model.temporal import Temporal3DConvModel, TemporalBlock
from beverse.precision import Precision

GROUP_OUT_MULTIPLE = 4
"""Output channels per group of the fused second-layer grouped convolutions are padded to a multiple of this
(oneDNN's grouped kernel was 2.8x faster with 4 outputs per group than with 3 on this CPU, ``bench/README.md``)."""

CL = torch.channels_last


def to_cl(x: Tensor) -> Tensor:
    """NHWC storage (no-op if already so): oneDNN convolutions run on it without reorders, 1.5-2.5x faster at the
    BEV sizes here."""
    return x.contiguous(memory_format=CL)


def to_std(x: Tensor) -> Tensor:
    """The standard (NCHW-contiguous) layout."""
    return x.contiguous()


# ---- folding --------------------------------------------------------------------------------------------------
@torch.no_grad()
def fold_bn(weight: Tensor, bn: nn.modules.batchnorm._BatchNorm, bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Conv weight ``[Co, ...]`` (+ bias ``[Co]``) followed by ``bn`` in eval mode -> one conv's ``(weight, bias)``
    (4-D weights channels-last)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = weight * scale.view(-1, *([1] * (weight.dim() - 1)))
    b = bn.bias - bn.running_mean * scale
    if bias is not None:
        b = b + bias * scale
    w = w.detach().clone()
    return (to_cl(w) if w.dim() == 4 else w), b.detach().clone()


def _conv_bn(conv: nn.Conv2d, bn: nn.modules.batchnorm._BatchNorm) -> tuple[Tensor, Tensor]:
    return fold_bn(conv.weight, bn, conv.bias)


@torch.no_grad()
def _grouped_second_layer(convs: list[nn.Conv2d]) -> tuple[Tensor, Tensor, list[int], int]:
    """Second-layer convs ``mid_i -> k_i`` (equal mid, equal kernel) as one grouped conv weight, outputs per group
    padded to ``P`` (a multiple of :data:`GROUP_OUT_MULTIPLE`): ``(weight [n P, mid, kh, kw], bias [n P], ks, P)``."""
    ks = [c.out_channels for c in convs]
    per = int(math.ceil(max(ks) / GROUP_OUT_MULTIPLE) * GROUP_OUT_MULTIPLE)
    ref = convs[0].weight
    weight = ref.new_zeros(len(convs) * per, *ref.shape[1:])
    bias = ref.new_zeros(len(convs) * per)
    for i, c in enumerate(convs):
        weight[i * per:i * per + c.out_channels] = c.weight
        if c.bias is not None:
            bias[i * per:i * per + c.out_channels] = c.bias
    return to_cl(weight), bias, ks, per


def _split_groups(y: Tensor, ks: list[int], per: int) -> list[Tensor]:
    return [y[:, i * per:i * per + k].contiguous() for i, k in enumerate(ks)]


class _Folded(nn.Module):
    """Base of the fused modules: folded weights are buffers (they follow ``.to(device)``, are not trained)."""

    def _buf(self, name: str, t: Tensor | None) -> None:
        self.register_buffer(name, None if t is None else t.detach().clone(memory_format=torch.preserve_format),
                             persistent=False)


# ---- conv + BN (+ ReLU) ---------------------------------------------------------------------------------------
class FoldedConv2d(_Folded):
    """``conv`` followed by ``bn`` (optional) and a ReLU (optional) as one convolution with the BN folded.
    ``[B, Ci, H, W] -> [B, Co, H', W']`` (channels-last)."""

    def __init__(self, conv: nn.Conv2d, bn: nn.modules.batchnorm._BatchNorm | None = None, relu: bool = False):
        super().__init__()
        if bn is not None:
            w, b = _conv_bn(conv, bn)
        else:
            w, b = to_cl(conv.weight.detach()), None if conv.bias is None else conv.bias.detach()
        self._buf("weight", w)
        self._buf("bias", b)
        self.stride, self.padding, self.dilation, self.groups = conv.stride, conv.padding, conv.dilation, conv.groups
        self.relu = relu

    def forward(self, x: Tensor) -> Tensor:
        y = F.conv2d(to_cl(x), self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        return F.relu_(y) if self.relu else y


def _fold_sequential(seq: nn.Sequential) -> nn.Sequential:
    """A Sequential of Conv2d / BatchNorm2d / ReLU / others with every (Conv2d, BatchNorm2d) pair folded: the conv
    becomes a :class:`FoldedConv2d`, the BN an ``nn.Identity`` (indices kept, so slices such as ``up2[1:]`` stay
    valid)."""
    mods = list(seq)
    out: list[nn.Module] = []
    i = 0
    while i < len(mods):
        m = mods[i]
        nxt = mods[i + 1] if i + 1 < len(mods) else None
        if isinstance(m, nn.Conv2d) and isinstance(nxt, nn.BatchNorm2d):
            out += [FoldedConv2d(m, nxt), nn.Identity()]
            i += 2
            continue
        out.append(FoldedConv2d(m) if isinstance(m, nn.Conv2d) else m)
        i += 1
    return nn.Sequential(*out)


# ---- residual blocks ------------------------------------------------------------------------------------------
class FusedBasicBlock(_Folded):
    """BasicBlock ``relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut(x))`` with folded BN (both layouts: the task
    encoder's 3x3 biased strided shortcut is computed by the same convolution as conv1; torchvision's 1x1 + BN
    shortcut is folded)."""

    def __init__(self, block: layers.BasicBlock | resnet.BasicBlock):
        super().__init__()
        w1, b1 = _conv_bn(block.conv1, block.bn1)
        w2, b2 = _conv_bn(block.conv2, block.bn2)
        self._buf("w2", w2)
        self._buf("b2", b2)
        self.cout = w1.shape[0]
        self.stride, self.padding, self.padding2 = block.conv1.stride, block.conv1.padding, block.conv2.padding
        ds = block.downsample
        self.merged_shortcut = (isinstance(ds, nn.Conv2d) and ds.kernel_size == block.conv1.kernel_size
                                and ds.stride == block.conv1.stride)
        if self.merged_shortcut:
            w1 = to_cl(torch.cat([w1, ds.weight.detach()]))
            b1 = torch.cat([b1, ds.bias.detach()])
        self._buf("w1", w1)
        self._buf("b1", b1)
        self.shortcut: FoldedConv2d | None = None
        if isinstance(ds, nn.Sequential):  # torchvision layout: 1x1 conv + BN
            self.shortcut = FoldedConv2d(ds[0], ds[1])
        elif isinstance(ds, nn.Conv2d) and not self.merged_shortcut:
            self.shortcut = FoldedConv2d(ds)

    def forward(self, x: Tensor) -> Tensor:
        x = to_cl(x)
        y = F.conv2d(x, self.w1, self.b1, self.stride, self.padding)
        if self.merged_shortcut:
            out, identity = y[:, :self.cout], y[:, self.cout:]
        else:
            out = y
            identity = x if self.shortcut is None else self.shortcut(x)
        out = F.conv2d(F.relu(out), self.w2, self.b2, padding=self.padding2)
        return F.relu_(out + identity)


class FusedBottleneck(_Folded):
    """FIERY Bottleneck with folded BN (dropout p = 0 is the identity in eval)."""

    def __init__(self, block: layers.Bottleneck):
        super().__init__()
        lay = block.layers
        self.down = FoldedConv2d(lay.conv_down_project, lay.abn_down_project[0], relu=True)
        self.conv = FoldedConv2d(lay.conv, lay.abn[0], relu=True)
        self.up = FoldedConv2d(lay.conv_up_project, lay.abn_up_project[0], relu=True)
        self.downsample = block.downsample
        self.skip = None if block.projection is None else FoldedConv2d(block.projection.conv_skip_proj,
                                                                       block.projection.bn_skip_proj)

    def forward(self, x: Tensor) -> Tensor:
        r = self.up(self.conv(self.down(x)))
        if self.skip is None:
            return r + x
        if self.downsample:
            x = F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2), value=0.0)
            x = F.max_pool2d(x, 2, 2)
        return r + self.skip(x)


# ---- decoders ---------------------------------------------------------------------------------------------------
class FusedCenterHead(_Folded):
    """CenterHead: shared conv, all sub-heads' first convs as one conv, their second convs as one grouped conv.
    ``[B, C, H, W] -> [{reg, height, dim, rot, vel, heatmap}, ...]`` per class group (standard layout)."""

    def __init__(self, head: CenterHead):
        super().__init__()
        self.class_groups = head.class_groups
        self.shared = FoldedConv2d(head.shared_conv.conv, head.shared_conv.bn, relu=True)
        firsts, seconds, self.names = [], [], []
        for g, group in enumerate(head.task_heads):
            for name in group.head_names:
                seq = getattr(group, name)
                firsts.append(_conv_bn(seq[0].conv, seq[0].bn))
                seconds.append(seq[1])
                self.names.append((g, name))
        self._buf("w1", to_cl(torch.cat([w for w, _ in firsts])))
        self._buf("b1", torch.cat([b for _, b in firsts]))
        w2, b2, self.ks, self.per = _grouped_second_layer(seconds)
        self._buf("w2", w2)
        self._buf("b2", b2)
        self.groups = len(head.task_heads)

    def forward(self, x: Tensor) -> list[dict[str, Tensor]]:
        h = F.relu_(F.conv2d(self.shared(x), self.w1, self.b1, padding=1))
        y = F.conv2d(h, self.w2, self.b2, padding=self.w2.shape[-1] // 2, groups=len(self.ks))
        out: list[dict[str, Tensor]] = [{} for _ in range(self.groups)]
        for (g, name), t in zip(self.names, _split_groups(y, self.ks, self.per)):
            out[g][name] = t
        return out


class FusedTaskHeads(_Folded):
    """Several ``conv_bn_relu_head`` on the same input as two convolutions (the first layers stacked, the second
    layers one grouped conv). ``[N, C, H, W] -> {name: [N, k, H, W]}``."""

    def __init__(self, heads: nn.ModuleDict):
        super().__init__()
        firsts = [fold_bn(seq[0].weight, seq[1]) for seq in heads.values()]
        self._buf("w1", to_cl(torch.cat([w for w, _ in firsts])))
        self._buf("b1", torch.cat([b for _, b in firsts]))
        w2, b2, self.ks, self.per = _grouped_second_layer([seq[3] for seq in heads.values()])
        self._buf("w2", w2)
        self._buf("b2", b2)
        self.names = list(heads.keys())

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        h = F.relu_(F.conv2d(to_cl(x), self.w1, self.b1, padding=1))
        y = F.conv2d(h, self.w2, self.b2, groups=len(self.ks))
        return dict(zip(self.names, _split_groups(y, self.ks, self.per)))


class FusedMotionHead(MotionHead):
    """MotionHead whose task heads (shared over frames) run as one :class:`FusedTaskHeads`; the rest of the
    reference forward (distributions, future prediction) is inherited."""

    fused_task_heads: FusedTaskHeads

    def apply_task_heads(self, states: Tensor) -> dict[str, Tensor]:
        batch, frames = states.shape[:2]
        ys = self.fused_task_heads(states.flatten(0, 1))
        return {key: y.view(batch, frames, *y.shape[1:]) for key, y in ys.items()}


class FusedResFuturePrediction(_Folded):
    """ResFuturePrediction with one GRU block, same function as the reference.

    Every concatenated conv input is split by input part and the parts' weights are stacked by what they read: the
    latent (constant over the steps: once, with all biases), the state at the start of a step (offset conv and
    gates), the warped state (gates and candidate), the reset state (candidate). ``1 - sigmoid(r) = sigmoid(-r)``
    (reset weights negated when folded) and ``(1 - u) h + u h~ = lerp(h, h~, u)``.
    ``latent [B, L, H, W], state [B, C, H, W] -> [B, n_future, C, H, W]``.
    """

    def __init__(self, pred: ResFuturePrediction):
        super().__init__()
        self.n_future = pred.n_future
        latent_dim = pred.offset_pred.in_channels - pred.spatial_conv.conv.in_channels
        cell = pred.gru_cells[0]
        c = self.c = cell.hidden_size
        wo, bo = _conv_bn(pred.offset_conv.conv, pred.offset_conv.norm)  # input [latent, state]
        wg = torch.cat([cell.conv_update.weight, -cell.conv_reset.weight]).detach()  # input [moved, latent, state]
        bg = torch.cat([cell.conv_update.bias + cell.gru_bias_init,
                        -(cell.conv_reset.bias + cell.gru_bias_init)]).detach()
        wt, bt = _conv_bn(cell.conv_state_tilde.conv, cell.conv_state_tilde.norm)  # input [moved, latent, reset state]
        ws, bs = _conv_bn(pred.spatial_conv.conv, pred.spatial_conv.norm)
        moved, lat, st = slice(0, c), slice(c, c + latent_dim), slice(c + latent_dim, None)
        self.co = wo.shape[0]
        # everything that reads the latent, once: [offset | gates | tilde] latent parts, with all their biases
        self._buf("w_latent", to_cl(torch.cat([wo[:, :latent_dim], wg[:, lat], wt[:, lat]])))
        self._buf("b_latent", torch.cat([bo, bg, bt]))
        # everything that reads the (unwarped) state at the start of a step: [offset | gates] state parts
        self._buf("w_state", to_cl(torch.cat([wo[:, latent_dim:], wg[:, st]])))
        self._buf("w_offset", to_cl(pred.offset_pred.weight.detach()))
        self._buf("b_offset", pred.offset_pred.bias.detach())
        # everything that reads the warped state: [gates | tilde] moved parts
        self._buf("w_moved", to_cl(torch.cat([wg[:, moved], wt[:, moved]])))
        self._buf("w_tilde_reset", to_cl(wt[:, st]))
        self._buf("w_spatial", to_cl(ws))
        self._buf("b_spatial", bs)

    def forward(self, latent: Tensor, state: Tensor) -> Tensor:
        c, co = self.c, self.co
        latent, state = to_cl(latent), to_cl(state)
        lat = F.conv2d(latent, self.w_latent, self.b_latent, padding=1)
        lat_offset, lat_gates, lat_tilde = lat[:, :co], lat[:, co:co + 2 * c], lat[:, co + 2 * c:]
        state = state.to(lat.dtype)  # the convolutions' dtype (bf16 / fp16 under autocast): lerp needs one dtype
        outs = []
        for _ in range(self.n_future):
            s = F.conv2d(state, self.w_state, padding=1)
            hidden = F.relu_(s[:, :co] + lat_offset)
            moved = to_cl(warp_with_flow(state, F.conv2d(hidden, self.w_offset, self.b_offset)))
            m = F.conv2d(moved, self.w_moved, padding=1)
            gates = torch.sigmoid_(m[:, :2 * c] + s[:, co:] + lat_gates)
            update, keep = gates[:, :c], gates[:, c:]  # keep = 1 - reset
            tilde = F.relu_(F.conv2d(keep * state, self.w_tilde_reset, padding=1).add_(m[:, 2 * c:]).add_(lat_tilde))
            state = F.relu_(F.conv2d(torch.lerp(state, tilde, update), self.w_spatial, self.b_spatial, padding=1))
            outs.append(state)
        return torch.stack(outs, 1)


# ---- temporal model -------------------------------------------------------------------------------------------
class FusedTemporalBlock(_Folded):
    """TemporalBlock on time-major 2D maps; see :meth:`forward`."""

    def __init__(self, block: TemporalBlock):
        super().__init__()
        path0, path1, path2 = block.convolution_paths
        entries = [path0[0], path1[0], path2]
        ws, bs = map(list, zip(*(fold_bn(e.conv.weight[:, :, 0, 0, 0], e.norm) for e in entries)))
        h = self.h = ws[0].shape[0]
        self.projection = block.projection is not None
        if self.projection:
            w, b = fold_bn(block.projection[0].weight[:, :, 0, 0, 0], block.projection[1])
            ws.append(w)
            bs.append(b)
        w0, b0 = fold_bn(path0[1].conv.weight, path0[1].norm)  # [h, h, kt, 3, 3]
        kt = self.kt = w0.shape[2]
        w0 = w0.permute(0, 2, 1, 3, 4).reshape(h, kt * h, *w0.shape[-2:])  # input channels oldest frame first
        w1, b1 = fold_bn(path1[1].conv.weight[:, :, 0], path1[1].norm)
        pp = block.pyramid_pooling.features[0].conv_bn_relu
        wp, bp = fold_bn(pp.conv.weight[:, :, 0, 0, 0], pp.norm)
        agg = block.aggregation[0]
        wa, ba = fold_bn(agg.conv.weight[:, :, 0, 0, 0], agg.norm)
        wa = wa[:, :, None, None]
        self._buf("w_entry", to_cl(torch.cat(ws)[:, :, None, None]))
        self._buf("b_entry", torch.cat(bs))
        self._buf("w_path0", to_cl(w0))
        self._buf("b_path0", b0)
        self._buf("w_path1", to_cl(w1))
        self._buf("b_path1", b1)
        self._buf("w_pool", wp)
        self._buf("b_pool", bp)
        for i in range(3):
            self._buf(f"w_agg{i}", to_cl(wa[:, i * h:(i + 1) * h]))
        self._buf("w_agg_pool", wa[:, 3 * h:, 0, 0])
        self._buf("b_agg", ba)

    def forward(self, x: Tensor, frames: int, batch: int, keep: int) -> Tensor:
        """``x [T * B, C, H, W]`` time-major (frame t = rows ``t*B:(t+1)*B``) -> ``[keep * B, C', H, W]``: the last
        ``keep`` frames of the block output (causal, so the kept frames need only the last ``keep + kt - 1`` input
        frames for the temporal conv and ``keep + 1`` for the pyramid pooling)."""
        h, kt, b = self.h, self.kt, batch
        first = frames - keep
        lo = max(first - (kt - 1), 0)  # oldest frame the kept outputs read
        e = F.conv2d(x[lo * b:], self.w_entry, self.b_entry)  # [(T - lo) B, 3h (+ C'), H, W]
        e[:, :3 * h].relu_()
        a = e[:, :h]
        # path 0: causal (kt, 3, 3) conv = 3x3 conv over [a_{t-kt+1}, ..., a_t] stacked on channels (zeros before 0)
        stack = []
        for j in range(kt):
            shift = kt - 1 - j  # frames back
            rows = []
            for t in range(first, frames):
                s = t - shift
                rows.append(a[(s - lo) * b:(s - lo + 1) * b] if s >= 0 else torch.zeros_like(a[:b]))
            stack.append(torch.cat(rows) if len(rows) > 1 else rows[0])
        k0 = (first - lo) * b
        out0 = F.relu_(F.conv2d(torch.cat(stack, 1), self.w_path0, self.b_path0, padding=self.w_path0.shape[-1] // 2))
        out1 = F.relu_(F.conv2d(e[k0:, h:2 * h], self.w_path1, self.b_path1, padding=self.w_path1.shape[-1] // 2))
        # pyramid pooling: per frame the mean of the spatial means of frames t-1 and t (t = 0: its own), 1x1 conv
        m = x.mean((2, 3)).view(frames, b, -1)
        pooled = torch.cat([m[:1], 0.5 * (m[:-1] + m[1:])])[first:].flatten(0, 1)  # [keep B, C]
        pool_feat = F.relu_(F.linear(pooled, self.w_pool, self.b_pool))
        bias = F.linear(pool_feat, self.w_agg_pool, self.b_agg)  # [keep B, C'] spatially constant
        # aggregation 1x1 over [out0, out1, path2, pool]: one conv per part summed (no concat), pool part as a bias
        y = F.conv2d(out0, self.w_agg0).add_(F.conv2d(out1, self.w_agg1)).add_(F.conv2d(e[k0:, 2 * h:3 * h],
                                                                                         self.w_agg2))
        y = F.relu_(y.add_(bias[:, :, None, None].to(y.dtype)))
        skip = e[k0:, 3 * h:] if self.projection else x[first * b:]
        return skip + y


class FusedTemporalBlocks(nn.Module):
    """Replaces ``Temporal3DConvModel.model``: ``[B, C, S, H, W] -> [B, C', 1, H, W]``, the present frame only (the
    only frame the temporal model outputs); earlier blocks keep as many frames as the later blocks read."""

    def __init__(self, blocks: nn.Sequential):
        super().__init__()
        self.blocks = nn.ModuleList(FusedTemporalBlock(b) for b in blocks)

    def forward(self, x: Tensor) -> Tensor:
        b, _, s = x.shape[:3]
        needs = [1]  # frames the output of block i must provide, last block first
        for block in reversed(list(self.blocks)[1:]):
            needs.append(min(s, needs[-1] + max(block.kt - 1, 1)))
        needs.reverse()
        y = to_cl(x.permute(2, 0, 1, 3, 4).reshape(s * b, *x.shape[1:2], *x.shape[3:]))
        frames = s
        for block, keep in zip(self.blocks, needs):
            y = block(y, frames, b, keep)
            frames = keep
        return to_std(y).unsqueeze(2)


# ---- the model ------------------------------------------------------------------------------------------------
def _float32(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        return to_std(obj.float() if obj.is_floating_point() else obj)
    if isinstance(obj, dict):
        return {k: _float32(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_float32(v) for v in obj)
    return obj


class FusedBEVerse(BEVerse):
    """BEVerse whose sub-modules were fused by :func:`fuse`; every stage method runs under the autocast of
    ``precision`` and returns float32 tensors in the standard layout (so the studio's caches, the post-processing
    and the viewers see the same dtypes as with the reference model)."""

    precision: Precision
    reference_trainable_parameters: int

    def trainable_parameters(self) -> int:
        """The source model's count (the fused copy holds folded buffers, not trainable parameters)."""
        return self.reference_trainable_parameters

    def _autocast(self):
        return self.precision.autocast(self.frustum_device())

    def frustum_device(self) -> torch.device:
        return self.transformer.frustum.device

    def image_view_encoder(self, imgs: Tensor) -> Tensor:
        with self._autocast():
            return _float32(super().image_view_encoder(imgs))

    def lift(self, features: Tensor) -> tuple[Tensor, Tensor]:
        with self._autocast():
            return _float32(super().lift(features))

    def splat(self, depth: Tensor, context: Tensor, cams) -> Tensor:
        return _float32(super().splat(depth, context, cams))

    def spatio_temporal(self, *args, **kwargs) -> Tensor:
        with self._autocast():
            return _float32(super().spatio_temporal(*args, **kwargs))

    def decode(self, out: StageOutputs, *args, **kwargs) -> StageOutputs:
        with self._autocast():
            super().decode(out, *args, **kwargs)
        out.shared_feature = _float32(out.shared_feature)
        out.task_features = _float32(out.task_features)
        out.outputs = _float32(out.outputs)
        return out


def _std_output(module: nn.Module, args: Any, output: Any) -> Any:
    return to_std(output) if isinstance(output, Tensor) else output


def _convert(module: nn.Module) -> nn.Module:
    """The fused replacement of ``module`` (its children converted first), or ``module`` itself with converted
    children."""
    if isinstance(module, (layers.ConvModule, layers.ConvBlock)):
        return FoldedConv2d(module.conv, module.bn if isinstance(module, layers.ConvModule) else module.norm, relu=True)
    if isinstance(module, (layers.BasicBlock, resnet.BasicBlock)):
        return FusedBasicBlock(module)
    if isinstance(module, layers.Bottleneck):
        return FusedBottleneck(module)
    if isinstance(module, CenterHead):
        return FusedCenterHead(module)
    if isinstance(module, ResFuturePrediction) and module.flow_warp and len(module.gru_cells) == 1:
        return FusedResFuturePrediction(module)
    if isinstance(module, Temporal3DConvModel):
        module.model = FusedTemporalBlocks(module.model)
        return module
    if isinstance(module, MotionHead):
        fused_heads = FusedTaskHeads(module.task_heads)
        for name, child in list(module.named_children()):
            if name != "task_heads":
                setattr(module, name, _convert(child))
        del module.task_heads
        module.__class__ = FusedMotionHead  # inherits the reference forward, overrides apply_task_heads
        module.fused_task_heads = fused_heads
        return module
    if isinstance(module, nn.Sequential) and any(isinstance(m, nn.BatchNorm2d) for m in module):
        module = _fold_sequential(module)
    for name, child in list(module.named_children()):
        setattr(module, name, _convert(child))
    if isinstance(module, resnet.ResNet):  # the stem: conv1 + bn1 folded, ReLU kept
        module.conv1, module.bn1 = FoldedConv2d(module.conv1, module.bn1), nn.Identity()
    if isinstance(module, (FPN_LSS, BevEncode)):
        module.register_forward_hook(_std_output)
    return module


@torch.no_grad()
def fuse(model: nn.Module, precision: Precision | str = Precision.FP32) -> nn.Module:
    """An inference copy of ``model`` (a :class:`BEVerse` or any of its sub-modules) with the fused modules of this
    file; ``model`` itself is left as it is. A BEVerse becomes a :class:`FusedBEVerse` running in ``precision``
    (autocast for bf16 / fp16)."""
    if model.training:
        raise ValueError("fuse() needs a model in eval mode (the BN running statistics are folded): call .eval()")
    precision = Precision(precision)
    fused = _convert(copy.deepcopy(model)).eval()
    for p in fused.parameters():
        p.requires_grad_(False)
    if isinstance(fused, BEVerse):
        fused.__class__ = FusedBEVerse
        fused.precision = precision
        fused.reference_trainable_parameters = model.trainable_parameters()
    return fused
