"""``beverse generate``: write a synthetic nuScenes-schema dataroot.

Example (the shipped sample set)::

    beverse generate --out sample_data --scenes 4 --samples-per-scene 40 --seed 0

With ``--replicate-from DIR`` it writes a large table set instead (``beverse.synth.replicate``): ``--scenes`` copies
of DIR's scenes with fresh tokens, ``--sweeps`` non-key-frame records per key frame and channel, DIR's images
shared through symlinks. v1.0-trainval size (852 scenes, 34k samples, 2.6 M sample_data rows, 2.2 GB of JSON)::

    beverse generate --replicate-from sample_data --scenes 852 --out /tmp/trainval --version v1.0-trainval
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from beverse import cli_args
from beverse.synth.replicate import ReplicateOptions, replicate_dataroot
from beverse.synth.writer import GenerateOptions, OutputExistsError, generate_dataset

__all__ = ["add_arguments", "main", "parse_image_size"]


def parse_image_size(text: str) -> tuple[int, int]:
    """``"704x396"`` -> (704, 396) (width, height in pixels)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 704x396, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size too small: {text!r}")
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=cli_args.creatable_dir, required=True,
                        help="dataroot to write (created if missing)")
    parser.add_argument("--scenes", type=cli_args.int_at_least(1, 100_000), default=4,
                        help="number of scenes (default 4)")
    parser.add_argument("--samples-per-scene", type=cli_args.int_at_least(1, 100_000), default=40,
                        help="keyframes per scene at 2 Hz (default 40)")
    parser.add_argument("--seed", type=cli_args.non_negative_int, default=0, help="world and traffic seed (default 0)")
    parser.add_argument("--version", default=None,
                        help="table directory name (default v1.0-mini; v1.0-trainval with --replicate-from)")
    parser.add_argument("--image-size", type=parse_image_size, default=(704, 396),
                        help="stored image size WxH (default 704x396 = 0.44 x 1600x900)")
    parser.add_argument("--jpeg-quality", type=cli_args.int_at_least(1, 100), default=85,
                        help="JPEG quality (default 85)")
    parser.add_argument("--lidar-beams", type=cli_args.int_at_least(1, 1024), default=32,
                        help="LiDAR beams (default 32)")
    parser.add_argument("--lidar-azimuths", type=cli_args.int_at_least(1, 36_000), default=360,
                        help="LiDAR azimuth steps per sweep (default 360)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing synthetic dataset of this version in --out")
    parser.add_argument("--replicate-from", type=Path, default=None, metavar="DIR",
                        help="replicate DIR's scenes into --scenes scenes (tables only; images shared by symlinks)")
    parser.add_argument("--source-version", default=None,
                        help="version directory of --replicate-from (default: its only one)")
    parser.add_argument("--sweeps", type=int, default=10,
                        help="with --replicate-from: non-key-frame sample_data records per key frame and channel "
                             "(default 10: 77 rows per sample, about the real set's 76)")


def _source_version(root: Path) -> str:
    found = sorted(p.name for p in root.iterdir() if (p / "scene.json").is_file()) if root.is_dir() else []
    if len(found) != 1:
        raise ValueError(f"{root}: expected exactly one version directory with scene.json, found {found or 'none'}"
                         " (pass --source-version)")
    return found[0]


def _replicate(args: argparse.Namespace) -> int:
    try:
        version = args.source_version or _source_version(args.replicate_from)
        opts = ReplicateOptions(source=args.replicate_from, out=args.out, n_scenes=args.scenes,
                                source_version=version, version=args.version or "v1.0-trainval",
                                sweeps=args.sweeps, overwrite=args.overwrite)
        with tqdm(total=opts.n_scenes, unit="scene", desc="replicate") as bar:
            report = replicate_dataroot(opts, progress=bar.update)
    except (ValueError, FileExistsError, OSError) as exc:
        print(f"error: {exc}")
        return 1
    print(json.dumps(asdict(report), indent=1))
    return 0


def main(args: argparse.Namespace) -> int:
    if args.replicate_from is not None:
        if args.scenes < 1 or args.sweeps < 0:
            print("need at least 1 scene and --sweeps >= 0")
            return 2
        return _replicate(args)
    if args.scenes < 1 or args.samples_per_scene < 2:
        print("need at least 1 scene and 2 samples per scene")
        return 2
    opts = GenerateOptions(out=args.out, n_scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                           seed=args.seed, version=args.version or "v1.0-mini", image_size=tuple(args.image_size),
                           jpeg_quality=args.jpeg_quality, lidar_beams=args.lidar_beams,
                           lidar_azimuths=args.lidar_azimuths, overwrite=args.overwrite)
    try:
        with tqdm(total=opts.n_scenes * opts.samples_per_scene, unit="sample", desc="generate") as bar:
            report = generate_dataset(opts, progress=bar.update)
    except OutputExistsError as exc:
        print(f"error: {exc}")
        return 1
    summary = asdict(report)
    print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in summary.items()}, indent=1))
    return 0
