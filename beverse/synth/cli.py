"""``beverse generate``: write a synthetic nuScenes-schema dataroot.

Example (the shipped sample set)::

    beverse generate --out sample_data/nuscenes --scenes 4 --samples-per-scene 40 --seed 0
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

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
    parser.add_argument("--out", type=Path, required=True, help="dataroot to write (created if missing)")
    parser.add_argument("--scenes", type=int, default=4, help="number of scenes (default 4)")
    parser.add_argument("--samples-per-scene", type=int, default=40, help="keyframes per scene at 2 Hz (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="world and traffic seed (default 0)")
    parser.add_argument("--version", default="v1.0-mini", help="table directory name (default v1.0-mini)")
    parser.add_argument("--image-size", type=parse_image_size, default=(704, 396),
                        help="stored image size WxH (default 704x396 = 0.44 x 1600x900)")
    parser.add_argument("--jpeg-quality", type=int, default=85, help="JPEG quality (default 85)")
    parser.add_argument("--lidar-beams", type=int, default=32, help="LiDAR beams (default 32)")
    parser.add_argument("--lidar-azimuths", type=int, default=360, help="LiDAR azimuth steps per sweep (default 360)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing synthetic dataset of this version in --out")


def main(args: argparse.Namespace) -> int:
    if args.scenes < 1 or args.samples_per_scene < 2:
        print("need at least 1 scene and 2 samples per scene")
        return 2
    opts = GenerateOptions(out=args.out, n_scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                           seed=args.seed, version=args.version, image_size=tuple(args.image_size),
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
