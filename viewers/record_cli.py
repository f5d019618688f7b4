"""``beverse record``: run the model over keyframes of a scene and write a rerun ``.rrd`` (studio blueprint).

The recording has the same content and layout as the studio's live rerun stream; it is written to a temp file
beside ``--out`` and renamed when complete. The keyframes go through the studio's frame pipeline
(:class:`viewers.pipeline.FramePipeline` over :mod:`beverse.streaming`): each keyframe encodes its own 6 images and
reuses the cached BEVs of its past frames (a 40-keyframe scene encodes 40 x 6 images, not 40 x 18). The model is
loaded by :func:`beverse.loading.load_model` on ``--device`` in ``--precision``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Iterator

DEFAULT_DATAROOT = Path("sample_data")
DEFAULT_VERSION = "v1.0-mini"
DEFAULT_CHECKPOINT = Path("sample_data/checkpoints/nano.pth")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT)
    parser.add_argument("--version", default=DEFAULT_VERSION)
    from beverse import cli_args
    from beverse.config import PRESETS

    parser.add_argument("--config", default="nano", type=cli_args.choice_of(*PRESETS), help="model preset")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"weights (default: {DEFAULT_CHECKPOINT} if it exists, else random weights)")
    parser.add_argument("--scene", default=None, help="scene name or token (default: the first scene)")
    parser.add_argument("--samples", default=":", help="keyframe index range A:B in the scene (Python slice)")
    parser.add_argument("--score-threshold", type=cli_args.float_in(0.0, 1.0), default=0.3,
                        help="minimum score of logged boxes (0..1)")
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                        help="torch CPU threads (default: up to 2)")
    parser.add_argument("--out", type=cli_args.file_with_suffix(".rrd"), required=True,
                        help="the .rrd file to write")
    from beverse.loading import add_runtime_arguments

    add_runtime_arguments(parser, default_precision="fp32")


def parse_range(text: str, n: int) -> range:
    """``"A:B"`` (either side optional, negatives from the end) -> indices in ``0..n-1``; ValueError if empty."""
    if ":" not in text:
        raise ValueError(f"--samples {text!r}: expected A:B")
    a, b = text.split(":", 1)
    try:
        start = int(a) if a.strip() else None
        stop = int(b) if b.strip() else None
    except ValueError:
        raise ValueError(f"--samples {text!r}: A and B must be integers") from None
    out = range(n)[slice(start, stop)]
    if len(out) == 0:
        raise ValueError(f"--samples {text!r} selects no keyframe of a scene with {n}")
    return out


def _frames(pipeline, tokens: list[str]) -> Iterator:
    """The :class:`viewers.frame.StudioFrame` of each keyframe, in order, through the frame pipeline (streamed)."""
    for token in tokens:
        yield pipeline.frame(token)


def main(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from beverse.checkpoint import CheckpointError
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline
    from viewers.record import write_recording

    if args.out.suffix != ".rrd":
        print(f"error: --out {args.out} must end in .rrd", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads or min(torch.get_num_threads(), 2))
    checkpoint = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    if checkpoint is None:
        print("WARNING: no checkpoint: recording predictions of RANDOM WEIGHTS", file=sys.stderr)
    try:
        loaded = load_model(args.config, checkpoint, getattr(args, "device", "auto"),
                            getattr(args, "precision", "fp32"))
    except (KeyError, CheckpointError, ValueError) as exc:  # unknown preset, bad checkpoint, device / precision
        print(f"error: {exc}", file=sys.stderr)
        return 2
    model = loaded.model
    try:
        dataset = BEVerseDataset(args.dataroot, args.version, model.cfg, split=None, train=False)
    except Exception as exc:
        print(f"error: cannot open the dataset at {args.dataroot} ({args.version}): {exc}", file=sys.stderr)
        return 2
    scenes = dataset.scenes
    if not scenes:
        print("error: the dataset has no scenes", file=sys.stderr)
        return 2
    scene = scenes[0] if args.scene is None else next(
        (s for s in scenes if args.scene in (s[0], s[1])), None)
    if scene is None:
        print(f"error: unknown scene {args.scene!r}; scenes: {', '.join(s[1] for s in scenes)}", file=sys.stderr)
        return 2
    scene_token, scene_name, sample_tokens = scene
    try:
        indices = parse_range(args.samples, len(sample_tokens))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tokens = [sample_tokens[i] for i in indices]
    with tqdm(total=len(tokens), unit="sample", desc=f"record {scene_name}") as bar:
        pipeline = FramePipeline(model, DatasetView(dataset), random_weights=loaded.random_weights,
                                 autocast=loaded.autocast)
        n = write_recording(_frames(pipeline, tokens), args.out, args.score_threshold,
                            on_frame=lambda _: bar.update(1))
    print(f"wrote {args.out} ({n} keyframes of {scene_name}, {args.out.stat().st_size / 2 ** 20:.1f} MiB)")
    return 0
