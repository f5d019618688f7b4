"""Fused inference: exact reformulations of the convolutional modules for eval-mode forwards without autograd.

The reference modules keep the paper's structure and the checkpoints' names; in eval mode under ``torch.no_grad()``
or ``torch.inference_mode()`` (and without autocast) their ``forward`` calls the functions here instead, which
compute the same function from the same parameters with fewer, larger kernels:

* BatchNorm (running statistics) folded into the preceding convolution: ``w' = w * s``, ``b' = beta - mu * s``
  with ``s = gamma / sqrt(var + eps)`` (ResNet image encoder, FPN neck, task encoders, decoders, temporal model).
* Sibling convolutions reading the same input merged into one: the CenterPoint sub-heads (36 in nano: one
  32 -> 576 conv, their second layers one grouped conv), the motion task heads, a task-encoder BasicBlock's conv1
  and its strided shortcut, a TemporalBlock's three 1x1 entries and its projection.
* Concatenated conv inputs split by part: the iterative-flow step computes the latent's share once for all steps;
  the temporal pyramid pooling (spatially constant) enters the aggregation as a per-frame bias.
* The last TemporalBlock only evaluates the present frame (the model's only output), the one before it the frames
  that one reads.
* Channels-last (NHWC) storage inside, the standard layout at module outputs.

Results equal the reference to float rounding (``tests/test_fused.py``; the bench prints the max |diff| of every
run). The folded weights are cached per module and rebuilt when a parameter or buffer changes (``data_ptr`` and
``_version``: ``load_state_dict``, an optimiser step, a BN statistics update, ``.to()``). Not seen: in-place edits
through ``.data``, and in-place edits of parameters that are themselves inference tensors (created inside
``inference_mode``), which have no version counter. :func:`reference_execution` switches the whole process back to
the reference forwards (the benchmark times both in one run).
"""
from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_ENABLED = True
_CACHE_ATTR = "_fused_cache"
GROUP_OUT_MULTIPLE = 4
"""Output channels per group of the fused second-layer grouped convolutions are padded to a multiple of this
(oneDNN's grouped kernel was 2.8x faster with 4 outputs per group than with 3 on this CPU, ``bench/README.md``)."""

CL = torch.channels_last


def to_cl(x: Tensor) -> Tensor:
    """NHWC storage (no-op if already so): oneDNN convolutions run on it without reorders, 1.5-2.5x faster at the
    BEV sizes here. Module outputs go back to the standard layout (:func:`to_std`) so callers may ``.view`` them."""
    return x.contiguous(memory_format=CL)


def to_std(x: Tensor) -> Tensor:
    return x.contiguous()


@contextlib.contextmanager
def reference_execution() -> Iterator[None]:
    """Within the block every module runs its reference (unfused) forward."""
    global _ENABLED
    previous, _ENABLED = _ENABLED, False
    try:
        yield
    finally:
        _ENABLED = previous


def active(module: nn.Module) -> bool:
    """Fused path applies: enabled, eval mode, no autograd recording, no autocast (the folded weights are built in
    the parameters' dtype; under autocast the reference forwards run)."""
    return (_ENABLED and not module.training and not torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu"))


def _state_key(modules: tuple[nn.Module, ...]) -> tuple:
    # inference tensors (a model built or moved inside torch.inference_mode) have no version counter: for them
    # only a new storage (load_state_dict into fresh tensors, .to()) is seen
    return tuple((t.data_ptr(), -1 if t.is_inference() else t._version, t.dtype, t.device) for m in modules
                 for t in (*m.parameters(), *m.buffers()))


def cached(module: nn.Module, build: Callable[[nn.Module], Any], deps: tuple[nn.Module, ...] | None = None) -> Any:
    """``build(module)`` cached on ``module`` until a parameter or buffer of ``deps`` (default: the module itself)
    changes."""
    key = _state_key(deps or (module,))
    entry = module.__dict__.get(_CACHE_ATTR)
    if entry is None or entry[0] != key:
        entry = (key, build(module))
        module.__dict__[_CACHE_ATTR] = entry
    return entry[1]


# ---- folding ------------------------------------------------------------------------------------------------
def fold_bn(weight: Tensor, bn: nn.modules.batchnorm._BatchNorm, bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Conv weight ``[Co, ...]`` (+ bias) followed by ``bn`` in eval mode -> one conv's ``(weight, bias)``."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = weight * scale.view(-1, *([1] * (weight.dim() - 1)))
    b = bn.bias - bn.running_mean * scale
    if bias is not None:
        b = b + bias * scale
    w = w.detach()
    return (to_cl(w) if w.dim() == 4 else w), b.detach()


def _conv_bn(conv: nn.Conv2d, bn: nn.modules.batchnorm._BatchNorm) -> tuple[Tensor, Tensor]:
    return fold_bn(conv.weight, bn, conv.bias)


def _grouped_second_layer(convs: list[nn.Conv2d]) -> tuple[Tensor, Tensor, list[int], int]:
    """Second-layer convs ``mid_i -> k_i`` (equal mid, equal kernel) as one grouped conv weight, outputs per group
    padded to ``P`` (a multiple of :data:`GROUP_OUT_MULTIPLE`): ``(weight [n P, mid, kh, kw], bias [n P], ks, P)``."""
    ks = [c.out_channels for c in convs]
    per = int(math.ceil(max(ks) / GROUP_OUT_MULTIPLE) * GROUP_OUT_MULTIPLE)
    ref = convs[0].weight
    weight = ref.new_zeros(len(convs) * per, *ref.shape[1:])
    bias = ref.new_zeros(len(convs) * per)
    for i, c in enumerate(convs):
        weight[i * per:i * per + c.out_channels] = c.weight.detach()
        if c.bias is not None:
            bias[i * per:i * per + c.out_channels] = c.bias.detach()
    return to_cl(weight), bias, ks, per


def _split_groups(y: Tensor, ks: list[int], per: int) -> list[Tensor]:
    return [y[:, i * per:i * per + k].contiguous() for i, k in enumerate(ks)]


# ---- CenterPoint detection head -----------------------------------------------------------------------------
def _build_center_head(head: nn.Module) -> dict[str, Any]:
    shared_w, shared_b = _conv_bn(head.shared_conv.conv, head.shared_conv.bn)
    firsts, seconds, names = [], [], []
    for g, group in enumerate(head.task_heads):
        for name in group.head_names:
            seq = getattr(group, name)
            firsts.append(_conv_bn(seq[0].conv, seq[0].bn))
            seconds.append(seq[1])
            names.append((g, name))
    w1 = to_cl(torch.cat([w for w, _ in firsts]))
    b1 = torch.cat([b for _, b in firsts])
    w2, b2, ks, per = _grouped_second_layer(seconds)
    return {"shared": (shared_w, shared_b), "first": (w1, b1), "second": (w2, b2), "ks": ks, "per": per,
            "names": names, "groups": len(head.task_heads)}


def center_head(head: nn.Module, x: Tensor) -> list[dict[str, Tensor]]:
    """CenterHead forward: shared conv, all sub-heads' first convs as one conv, their second convs as one grouped
    conv. ``[B, C, H, W] -> [{reg, height, dim, rot, vel, heatmap}, ...]`` per class group."""
    p = cached(head, _build_center_head)
    x = F.relu_(F.conv2d(to_cl(x), *p["shared"], padding=1))
    h = F.relu_(F.conv2d(x, *p["first"], padding=1))
    y = F.conv2d(h, *p["second"], padding=p["second"][0].shape[-1] // 2, groups=len(p["ks"]))
    out: list[dict[str, Tensor]] = [{} for _ in range(p["groups"])]
    for (g, name), t in zip(p["names"], _split_groups(y, p["ks"], p["per"])):
        out[g][name] = t
    return out


# ---- conv-bn-relu task heads (map, motion) ------------------------------------------------------------------
def _build_task_heads(heads: nn.ModuleDict) -> dict[str, Any]:
    firsts = [fold_bn(seq[0].weight, seq[1]) for seq in heads.values()]
    w2, b2, ks, per = _grouped_second_layer([seq[3] for seq in heads.values()])
    return {"first": (to_cl(torch.cat([w for w, _ in firsts])), torch.cat([b for _, b in firsts])),
            "second": (w2, b2), "ks": ks, "per": per, "names": list(heads.keys())}


def task_heads(heads: nn.ModuleDict, x: Tensor) -> dict[str, Tensor]:
    """Several ``conv_bn_relu_head`` on the same input ``[N, C, H, W]`` -> ``{name: [N, k, H, W]}``."""
    p = cached(heads, _build_task_heads)
    h = F.relu_(F.conv2d(to_cl(x), *p["first"], padding=1))
    y = F.conv2d(h, *p["second"], groups=len(p["ks"]))
    return dict(zip(p["names"], _split_groups(y, p["ks"], p["per"])))


# ---- generic conv + BN (+ ReLU) blocks ------------------------------------------------------------------------
def conv_bn_relu(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: Tensor) -> Tensor:
    """``relu(bn(conv(x)))`` with the BN folded (cached on ``conv``, rebuilt when ``conv`` or ``bn`` changes)."""
    w, b = cached(conv, lambda _: _conv_bn(conv, bn), deps=(conv, bn))
    return F.relu_(F.conv2d(x, w, b, conv.stride, conv.padding))


def conv_bn_act(block: nn.Module, x: Tensor) -> Tensor:
    """ConvModule (``conv``/``bn``) or ConvBlock (``conv``/``norm``): folded conv + ReLU."""
    return conv_bn_relu(block.conv, block.bn if hasattr(block, "bn") else block.norm, x)


def _build_basic_block(block: nn.Module) -> dict[str, Any]:
    w1, b1 = _conv_bn(block.conv1, block.bn1)
    w2, b2 = _conv_bn(block.conv2, block.bn2)
    p: dict[str, Any] = {"second": (w2, b2), "cout": w1.shape[0]}
    ds = block.downsample
    if isinstance(ds, nn.Conv2d) and ds.kernel_size == block.conv1.kernel_size and ds.stride == block.conv1.stride:
        # mmdet layout of the task encoder: 3x3 biased strided shortcut -> one conv with conv1
        p["first"] = (to_cl(torch.cat([w1, ds.weight.detach()])), torch.cat([b1, ds.bias.detach()]))
        p["merged_shortcut"] = True
    else:
        p["first"] = (w1, b1)
        p["merged_shortcut"] = False
        if isinstance(ds, nn.Sequential):  # torchvision layout: 1x1 conv + BN
            p["shortcut"] = _conv_bn(ds[0], ds[1])
    return p


def basic_block(block: nn.Module, x: Tensor) -> Tensor:
    """BasicBlock ``relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut(x))`` with folded BN; the 3x3 strided shortcut
    of the task encoder is computed by the same convolution as conv1."""
    p = cached(block, _build_basic_block)
    c1 = block.conv1
    y = F.conv2d(x, *p["first"], c1.stride, c1.padding)
    if p["merged_shortcut"]:
        out, identity = y[:, :p["cout"]], y[:, p["cout"]:]
    else:
        out = y
        if "shortcut" in p:
            ds = block.downsample[0]
            identity = F.conv2d(x, *p["shortcut"], ds.stride, ds.padding)
        else:
            identity = x
    out = F.conv2d(F.relu(out), *p["second"], padding=block.conv2.padding)
    return F.relu_(out + identity)


def _build_bottleneck(block: nn.Module) -> dict[str, Any]:
    layers = block.layers
    p = {"down": _conv_bn(layers.conv_down_project, layers.abn_down_project[0]),
         "conv": _conv_bn(layers.conv, layers.abn[0]),
         "up": _conv_bn(layers.conv_up_project, layers.abn_up_project[0])}
    if block.projection is not None:
        p["skip"] = _conv_bn(block.projection.conv_skip_proj, block.projection.bn_skip_proj)
    return p


def bottleneck(block: nn.Module, x: Tensor) -> Tensor:
    """FIERY Bottleneck with folded BN (dropout p = 0 is the identity in eval)."""
    p = cached(block, _build_bottleneck)
    conv = block.layers.conv
    r = F.relu_(F.conv2d(x, *p["down"]))
    r = F.relu_(F.conv2d(r, *p["conv"], conv.stride, conv.padding))
    r = F.relu_(F.conv2d(r, *p["up"]))
    if block.projection is None:
        return r + x
    if block.downsample:
        x = F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2), value=0.0)
        x = F.max_pool2d(x, 2, 2)
    return r + F.conv2d(x, *p["skip"])


# ---- temporal model -------------------------------------------------------------------------------------------
def _build_temporal_block(block: nn.Module) -> dict[str, Any]:
    path0, path1, path2 = block.convolution_paths
    entries = [path0[0], path1[0], path2]
    ws, bs = zip(*(fold_bn(e.conv.weight[:, :, 0, 0, 0], e.norm) for e in entries))
    ws, bs = list(ws), list(bs)
    h = ws[0].shape[0]
    if block.projection is not None:
        w, b = fold_bn(block.projection[0].weight[:, :, 0, 0, 0], block.projection[1])
        ws.append(w)
        bs.append(b)
    w0, b0 = fold_bn(path0[1].conv.weight, path0[1].norm)  # [h, h, kt, 3, 3]
    kt = w0.shape[2]
    w0 = w0.permute(0, 2, 1, 3, 4).reshape(h, kt * h, *w0.shape[-2:])  # input channels ordered oldest frame first
    w1, b1 = fold_bn(path1[1].conv.weight[:, :, 0], path1[1].norm)
    pp = block.pyramid_pooling.features[0].conv_bn_relu
    wp, bp = fold_bn(pp.conv.weight[:, :, 0, 0, 0], pp.norm)
    agg = block.aggregation[0]
    wa, ba = fold_bn(agg.conv.weight[:, :, 0, 0, 0], agg.norm)
    wa = wa[:, :, None, None]
    return {"entry": (to_cl(torch.cat(ws)[:, :, None, None]), torch.cat(bs)), "h": h, "kt": kt,
            "path0": (to_cl(w0), b0), "path1": (to_cl(w1), b1), "pool": (wp, bp),
            "agg": [to_cl(wa[:, i * h:(i + 1) * h]) for i in range(3)], "agg_pool": wa[:, 3 * h:, 0, 0],
            "agg_bias": ba, "projection": block.projection is not None}


def temporal_block(block: nn.Module, x: Tensor, frames: int, batch: int, keep: int) -> Tensor:
    """TemporalBlock on time-major 2D maps ``x [T * B, C, H, W]`` (frame t = rows ``t*B:(t+1)*B``) ->
    ``[keep * B, C', H, W]``: the last ``keep`` frames of the block output (causal, so the kept frames need only
    the last ``keep + kt - 1`` input frames for the temporal conv and ``keep + 1`` for the pyramid pooling)."""
    p = cached(block, _build_temporal_block)
    h, kt, b = p["h"], p["kt"], batch
    first = frames - keep
    lo = max(first - (kt - 1), 0)  # oldest frame the kept outputs read
    e = F.conv2d(x[lo * b:], *p["entry"])  # [(T - lo) B, 3h (+ C'), H, W]
    e[:, :3 * h].relu_()
    a = e[:, :h]
    # path 0: causal (kt, 3, 3) conv = 3x3 conv over [a_{t-kt+1}, ..., a_t] stacked on channels (zeros before t = 0)
    stack = []
    for j in range(kt):
        shift = kt - 1 - j  # frames back
        rows = []
        for t in range(first, frames):
            s = t - shift
            rows.append(a[(s - lo) * b:(s - lo + 1) * b] if s >= 0 else torch.zeros_like(a[:b]))
        stack.append(torch.cat(rows) if len(rows) > 1 else rows[0])
    k0 = (first - lo) * b
    out0 = F.relu_(F.conv2d(torch.cat(stack, 1), *p["path0"], padding=p["path0"][0].shape[-1] // 2))
    out1 = F.relu_(F.conv2d(e[k0:, h:2 * h], *p["path1"], padding=p["path1"][0].shape[-1] // 2))
    # pyramid pooling: per frame the mean of the spatial means of frames t-1 and t (t = 0: its own), 1x1 conv
    m = x.mean((2, 3)).view(frames, b, -1)
    pooled = torch.cat([m[:1], 0.5 * (m[:-1] + m[1:])])[first:].flatten(0, 1)  # [keep B, C]
    pool_feat = F.relu_(F.linear(pooled, *p["pool"]))
    bias = F.linear(pool_feat, p["agg_pool"], p["agg_bias"])  # [keep B, C'] spatially constant
    # aggregation 1x1 over [out0, out1, path2, pool]: one conv per part summed (no concat), pool part as a bias
    wa0, wa1, wa2 = p["agg"]
    y = F.conv2d(out0, wa0).add_(F.conv2d(out1, wa1)).add_(F.conv2d(e[k0:, 2 * h:3 * h], wa2))
    y = F.relu_(y.add_(bias[:, :, None, None]))
    skip = e[k0:, 3 * h:] if p["projection"] else x[first * b:]
    return skip + y


def temporal_blocks(blocks: nn.Sequential, x: Tensor) -> Tensor:
    """The temporal model's blocks on ``x [B, S, C, H, W]`` -> present frame ``[B, C', H, W]`` (the only frame the
    model outputs); earlier blocks keep as many frames as the later blocks read."""
    b, s = x.shape[:2]
    needs = [1]  # frames the output of block i must provide, last block first
    for block in reversed(list(blocks)[1:]):
        kt = block.convolution_paths[0][1].conv.weight.shape[2]
        needs.append(min(s, needs[-1] + max(kt - 1, 1)))
    needs.reverse()
    y = to_cl(x.transpose(0, 1).reshape(s * b, *x.shape[2:]))
    frames = s
    for block, keep in zip(blocks, needs):
        y = temporal_block(block, y, frames, b, keep)
        frames = keep
    return to_std(y)


# ---- sequential conv / BN / ReLU stacks -----------------------------------------------------------------------
def _build_sequential(seq: nn.Sequential) -> list[tuple[str, Any]]:
    ops: list[tuple[str, Any]] = []
    mods = list(seq)
    i = 0
    while i < len(mods):
        m = mods[i]
        if isinstance(m, nn.Conv2d):
            nxt = mods[i + 1] if i + 1 < len(mods) else None
            if isinstance(nxt, nn.BatchNorm2d):
                w, b = _conv_bn(m, nxt)
                i += 1
            else:
                w = to_cl(m.weight.detach())
                b = None if m.bias is None else m.bias.detach()
            ops.append(("conv", (w, b, m.stride, m.padding, m.groups)))
        elif isinstance(m, nn.ReLU):
            ops.append(("relu", None))
        else:  # a BN without a conv before it, an upsample, ...: as it is
            ops.append(("module", m))
        i += 1
    return ops


def sequential(seq: nn.Sequential, x: Tensor) -> Tensor:
    """An ``nn.Sequential`` of Conv2d / BatchNorm2d / ReLU (other modules run as they are) with each BN folded into
    the conv before it."""
    for kind, arg in cached(seq, _build_sequential):
        if kind == "conv":
            w, b, stride, padding, groups = arg
            x = F.conv2d(x, w, b, stride, padding, 1, groups)
        elif kind == "relu":
            x = F.relu_(x)
        else:
            x = arg(x)
    return x


# ---- iterative flow (motion decoder) --------------------------------------------------------------------------
def _build_res_future_prediction(pred: nn.Module) -> dict[str, Any]:
    latent_dim = pred.offset_pred.in_channels - pred.spatial_conv.conv.in_channels
    cell = pred.gru_cells[0]
    c = cell.hidden_size
    wo, bo = _conv_bn(pred.offset_conv.conv, pred.offset_conv.norm)  # input [latent, state]
    wg = torch.cat([cell.conv_update.weight, -cell.conv_reset.weight]).detach()  # input [moved, latent, state]
    bg = torch.cat([cell.conv_update.bias + cell.gru_bias_init, -(cell.conv_reset.bias + cell.gru_bias_init)]).detach()
    wt, bt = _conv_bn(cell.conv_state_tilde.conv, cell.conv_state_tilde.norm)  # input [moved, latent, reset state]
    ws, bs = _conv_bn(pred.spatial_conv.conv, pred.spatial_conv.norm)
    moved, lat, st = slice(0, c), slice(c, c + latent_dim), slice(c + latent_dim, None)
    return {"c": c, "offset_channels": wo.shape[0],
            # everything that reads the latent, once: [offset | gates | tilde] latent parts, with all their biases
            "latent": (to_cl(torch.cat([wo[:, :latent_dim], wg[:, lat], wt[:, lat]])), torch.cat([bo, bg, bt])),
            # everything that reads the (unwarped) state at the start of a step: [offset | gates] state parts
            "state": to_cl(torch.cat([wo[:, latent_dim:], wg[:, st]])),
            "offset_pred": (to_cl(pred.offset_pred.weight.detach()), pred.offset_pred.bias.detach()),
            # everything that reads the warped state: [gates | tilde] moved parts
            "moved": to_cl(torch.cat([wg[:, moved], wt[:, moved]])),
            "tilde_reset": to_cl(wt[:, st]), "spatial": (to_cl(ws), bs)}


def res_future_prediction(pred: nn.Module, latent: Tensor, state: Tensor) -> Tensor:
    """ResFuturePrediction with one GRU block, same function as the reference.

    Every concatenated conv input is split by input part and the parts' weights are stacked by what they read: the
    latent (constant over the steps: once, with all biases), the state at the start of a step (offset conv and
    gates), the warped state (gates and candidate), the reset state (candidate). ``1 - sigmoid(r) = sigmoid(-r)``
    (reset weights negated when folded) and ``(1 - u) h + u h~ = lerp(h, h~, u)``.
    ``latent [B, L, H, W], state [B, C, H, W] -> [B, n_future, C, H, W]``.
    """
    from beverse.model.heads.future_prediction import warp_with_flow

    p = cached(pred, _build_res_future_prediction)
    c, co = p["c"], p["offset_channels"]
    latent, state = to_cl(latent), to_cl(state)
    lat = F.conv2d(latent, *p["latent"], padding=1)
    lat_offset, lat_gates, lat_tilde = lat[:, :co], lat[:, co:co + 2 * c], lat[:, co + 2 * c:]
    outs = []
    for _ in range(pred.n_future):
        s = F.conv2d(state, p["state"], padding=1)
        hidden = F.relu_(s[:, :co] + lat_offset)
        moved = to_cl(warp_with_flow(state, F.conv2d(hidden, *p["offset_pred"])))
        m = F.conv2d(moved, p["moved"], padding=1)
        gates = torch.sigmoid_(m[:, :2 * c] + s[:, co:] + lat_gates)
        update, keep = gates[:, :c], gates[:, c:]  # keep = 1 - reset
        tilde = F.relu_(F.conv2d(keep * state, p["tilde_reset"], padding=1).add_(m[:, 2 * c:]).add_(lat_tilde))
        state = F.relu_(F.conv2d(torch.lerp(state, tilde, update), *p["spatial"], padding=1))
        outs.append(state)
    return torch.stack(outs, 1)
