"""``beverse info``: parameters, state-dict entries, GFLOPs and input size of a preset."""
from __future__ import annotations

import argparse
import json

import torch
from torch.utils.flop_counter import FlopCounterMode

from beverse.checkpoint import manifest_lines
from beverse.config import CAMERA_NAMES, PRESETS, BEVerseConfig, get_config
from beverse.model.beverse import BEVerse, Stage, StageOutputs


def count_flops(cfg: BEVerseConfig, batch_size: int = 1) -> dict[str, float]:
    """FLOPs (2 per multiply-accumulate) of one forward at the preset's input size: S frames x 6 cameras.

    Counted with ``torch.utils.flop_counter`` on the ``meta`` device (no memory, seconds). The BEV pooling is a
    sum (no multiply-accumulates); it is bypassed with a tensor of the pooled shape.
    """
    with torch.device("meta"):
        model = BEVerse(cfg).eval()
        s, n = cfg.receptive_field, len(CAMERA_NAMES)
        h, w = cfg.image_encoder.image_size
        imgs = torch.zeros(batch_size, s, n, 3, h, w)
        egomotion = torch.zeros(batch_size, s + cfg.n_future, 6)
        grid = cfg.view_transformer.grid
        bev = torch.zeros(batch_size, s, cfg.view_transformer.context_channels, grid.nx[1], grid.nx[0])
    counts: dict[str, float] = {}
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            feats = model.image_view_encoder(imgs)
        counts["image_encoder"] = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            model.lift(feats)
        counts["view_transformer"] = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            present = model.spatio_temporal(bev, egomotion)
        counts["temporal"] = fc.get_total_flops()
        out = StageOutputs(present_bev=present)
        with FlopCounterMode(display=False) as fc:
            model.decode(out, stop_after=Stage.HEADS)
        counts["heads"] = fc.get_total_flops()
    counts["total"] = sum(counts.values())
    return {k: v / 1e9 for k, v in counts.items()}


def summary(cfg: BEVerseConfig, with_flops: bool = True) -> dict:
    with torch.device("meta"):
        model = BEVerse(cfg)
    by_module = {name: sum(p.numel() for p in m.parameters() if p.requires_grad) for name, m in model.named_children()}
    info = {
        "config": cfg.name,
        "params_total": model.trainable_parameters(),
        "params_by_module": by_module,
        "state_dict_entries": len(model.state_dict()),
        "input_size": {"frames": cfg.receptive_field, "cameras": len(CAMERA_NAMES),
                       "height": cfg.image_encoder.image_size[0], "width": cfg.image_encoder.image_size[1]},
        "tasks": list(cfg.head.tasks),
    }
    if with_flops:
        fl = count_flops(cfg)
        info["gflops"] = round(fl["total"], 1)
        info["gflops_by_stage"] = {k: round(v, 2) for k, v in fl.items() if k != "total"}
        info["gmacs"] = round(fl["total"] / 2, 1)
        # per new keyframe when the past frames' image features are cached: images of one frame only
        past = (cfg.receptive_field - 1) / cfg.receptive_field
        streaming = fl["total"] - past * (fl["image_encoder"] + fl["view_transformer"])
        info["gflops_streaming"] = round(streaming, 1)
        info["gmacs_streaming"] = round(streaming / 2, 1)
    return info


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="nano", choices=list(PRESETS))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--keys", action="store_true", help="print name<TAB>shape<TAB>dtype per state-dict entry")
    p.add_argument("--no-flops", action="store_true", help="skip the GFLOPs count")


def main(args: argparse.Namespace) -> int:
    cfg = get_config(args.config)
    if args.keys:
        with torch.device("meta"):
            model = BEVerse(cfg)
        print("\n".join(manifest_lines(model)))
        return 0
    info = summary(cfg, with_flops=not args.no_flops)
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"BEVerse preset {info['config']}: {info['params_total']:,} trainable parameters, "
          f"{info['state_dict_entries']} state-dict entries, tasks {', '.join(info['tasks'])}")
    for name, n in info["params_by_module"].items():
        print(f"  {name:<16} {n:>12,}")
    ins = info["input_size"]
    print(f"input: {ins['frames']} frames x {ins['cameras']} cameras x {ins['height']}x{ins['width']}")
    if "gflops" in info:
        print(f"GFLOPs (2 per MAC): {info['gflops']:.1f}  ({info['gmacs']:.1f} GMACs); per streamed keyframe "
              f"(past image features cached): {info['gflops_streaming']:.1f} ({info['gmacs_streaming']:.1f} GMACs)")
        for k, v in info["gflops_by_stage"].items():
            print(f"  {k:<16} {v:>10.2f}")
    return 0
