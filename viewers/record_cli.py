"""``beverse record``: run the model over keyframes and write rerun ``.rrd`` recordings (studio blueprint).

Two modes:

* one scene: ``beverse record --scene NAME --samples A:B --out FILE.rrd`` (default: the first scene) writes one
  recording;
* many scenes: ``beverse record --split NAME --out DIR`` (the scenes of a split: the mini splits or the version's
  ``splits.json``) or ``--scenes a,b,c`` (names or tokens) writes one recording per scene, ``DIR/<scene name>.rrd``
  (rerun's nuScenes example convention: one recording per scene; an existing file of that name is replaced).
  ``--samples A:B`` then selects the keyframes of every scene. Under
  ``torchrun --nproc_per_node N -m beverse record --split ...`` each process records its shard of whole scenes
  (:func:`beverse.distributed.shard_groups`, balanced by keyframe count; CUDA rank ``LOCAL_RANK`` or the CPU); the
  files are the same set one process writes, with equal contents (recording ids and wall-clock times aside). Rank 0
  prints a summary (scenes, keyframes, bytes, seconds) once every process is done; a scene that fails on any rank
  is reported there and the command exits 1.

Every recording has the same content and layout as the studio's live rerun stream and is written atomically by
:func:`viewers.record.write_recording` (a temp file beside the target, renamed when complete). The keyframes go
through the studio's frame pipeline (:class:`viewers.pipeline.FramePipeline` over :mod:`beverse.streaming`): each
keyframe encodes its own 6 images and reuses the cached BEVs of its past frames (a 40-keyframe scene encodes 40 x 6
images, not 40 x 18). The model is loaded by :func:`beverse.loading.load_model` on ``--device`` in ``--precision``;
without a checkpoint its random weights are seeded (:data:`RANDOM_WEIGHTS_SEED`), so every process of a sharded run
holds the same model. Flags are checked (dataset, split, scenes, keyframe ranges, ``--out``) before the model loads.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

if TYPE_CHECKING:
    from beverse.config import BEVerseConfig
    from beverse.data.dataset import BEVerseDataset
    from beverse.distributed import DistInfo

DEFAULT_DATAROOT = Path("sample_data")
DEFAULT_VERSION = "v1.0-mini"
DEFAULT_CHECKPOINT = Path("sample_data/checkpoints/nano.pth")
RANDOM_WEIGHTS_SEED = 0
"""torch seed of the model's random weights when no checkpoint is given (equal in every process)."""
FILE_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,150}")
"""Scene names that are used as they are for ``DIR/<scene>.rrd`` (nuScenes: ``scene-0061``)."""
SHOWN_SCENES = 20
"""Scene names listed in an "unknown scene" error (a trainval dataroot has 850)."""


def scene_list(text: str) -> list[str]:
    """``--scenes a,b,c``: scene names or tokens, comma-separated, none empty, none twice."""
    names = [s.strip() for s in str(text).split(",")]
    if not names or any(not s for s in names):
        raise argparse.ArgumentTypeError(f"{text!r}: expected scene names separated by commas (a,b,c)")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r} names a scene twice")
    return names


scene_list.__name__ = "scene list"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT)
    parser.add_argument("--version", default=DEFAULT_VERSION)
    from beverse import cli_args
    from beverse.config import PRESETS

    parser.add_argument("--config", default="nano", type=cli_args.choice_of(*PRESETS), help="model preset")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"weights (default: {DEFAULT_CHECKPOINT} if it exists, else random weights)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--scene", default=None, help="one scene, name or token (default: the first scene)")
    which.add_argument("--split", default=None,
                       help="record every scene of this split, one DIR/<scene>.rrd each (shards under torchrun)")
    which.add_argument("--scenes", default=None, type=scene_list,
                       help="record these scenes (names or tokens, a,b,c), one DIR/<scene>.rrd each")
    parser.add_argument("--samples", default=":",
                        help="keyframe index range A:B of the scene, of every scene with --split / --scenes "
                             "(Python slice)")
    parser.add_argument("--score-threshold", type=cli_args.float_in(0.0, 1.0), default=0.3,
                        help="minimum score of logged boxes (0..1)")
    parser.add_argument("--threads", type=cli_args.int_at_least(1, 1024), default=None,
                        help="torch CPU threads (default: up to 2)")
    parser.add_argument("--out", type=Path, required=True,
                        help="the .rrd file to write; with --split / --scenes the folder of the DIR/<scene>.rrd")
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


# ---------------------------------------------------------------------------------------------------------------
# What to record
# ---------------------------------------------------------------------------------------------------------------
Scene = tuple[str, str, list[str]]
"""``(scene token, scene name, sample tokens in time order)``, as :attr:`BEVerseDataset.scenes`."""


@dataclass(frozen=True)
class SceneJob:
    """One recording to write: the keyframes ``tokens`` (time order) of scene ``name`` into ``path``."""

    scene_token: str
    name: str
    tokens: tuple[str, ...]
    path: Path


@dataclass(frozen=True)
class SceneRecord:
    """A written recording: ``keyframes`` of scene ``name`` in ``path`` (``bytes`` long) in ``seconds``, by
    process ``rank``."""

    name: str
    path: Path
    keyframes: int
    bytes: int
    seconds: float
    rank: int


@dataclass(frozen=True)
class ShardResult:
    """What one process did: its written recordings (in the order written) and its failures (one line each)."""

    rank: int
    records: tuple[SceneRecord, ...]
    errors: tuple[str, ...]


def unknown_scene(name: str, scenes: Sequence[Scene]) -> str:
    names = [s[1] for s in scenes]
    shown = ", ".join(names[:SHOWN_SCENES]) + (f", ... ({len(names)} in all)" if len(names) > SHOWN_SCENES else "")
    return f"unknown scene {name!r}; scenes: {shown}"


def find_scene(key: str, scenes: Sequence[Scene]) -> Scene:
    """The scene whose token or name is ``key``; ValueError (listing the scenes) if none."""
    scene = next((s for s in scenes if key in (s[0], s[1])), None)
    if scene is None:
        raise ValueError(unknown_scene(key, scenes))
    return scene


def plan_scenes(scenes: Sequence[Scene], samples: str, out_dir: Path) -> list[SceneJob]:
    """One :class:`SceneJob` per scene (in the given order): the ``samples`` range of its keyframes into
    ``out_dir/<name>.rrd``. ValueError for a range that selects nothing in a scene, a name that is not a plain
    file name, or two scenes of one name (they would write one file)."""
    jobs: list[SceneJob] = []
    seen: set[str] = set()
    for token, name, tokens in scenes:
        if not FILE_NAME_RE.fullmatch(name):
            raise ValueError(f"scene {name!r} is not a plain file name (letters, digits, '.', '_', '-'); record it "
                             f"alone with --scene {token} --out FILE.rrd")
        if name in seen:
            raise ValueError(f"two scenes are called {name!r}; record them one at a time with --scene TOKEN")
        seen.add(name)
        try:
            indices = parse_range(samples, len(tokens))
        except ValueError as exc:
            raise ValueError(f"scene {name}: {exc}") from None
        jobs.append(SceneJob(token, name, tuple(tokens[i] for i in indices), out_dir / f"{name}.rrd"))
    return jobs


# ---------------------------------------------------------------------------------------------------------------
# Recording
# ---------------------------------------------------------------------------------------------------------------
def _frames(pipeline, tokens: Sequence[str]) -> Iterator:
    """The :class:`viewers.frame.StudioFrame` of each keyframe, in order, through the frame pipeline (streamed)."""
    for token in tokens:
        yield pipeline.frame(token)


def record_shard(pipeline, jobs: Sequence[SceneJob], score_threshold: float, rank: int = 0, world_size: int = 1,
                 progress: bool = True) -> ShardResult:
    """Write the recordings of this process's shard of ``jobs``: whole scenes, balanced by keyframe count over
    ``world_size`` processes (:func:`beverse.distributed.shard_groups`). A scene that fails (an unusable sample, a
    full disk) leaves no file, is noted in ``errors`` and the next scene is recorded."""
    from tqdm import tqdm

    from beverse.distributed import shard_groups
    from viewers.record import write_recording

    mine = [jobs[g] for g in shard_groups([len(j.tokens) for j in jobs], rank, world_size)]
    records: list[SceneRecord] = []
    errors: list[str] = []
    where = f"[rank {rank}/{world_size}] " if world_size > 1 else ""
    with tqdm(total=sum(len(j.tokens) for j in mine), unit="keyframe", position=rank, disable=not progress,
              dynamic_ncols=True) as bar:
        for k, job in enumerate(mine, 1):
            bar.set_description(f"{where}record {job.name} ({k}/{len(mine)})")
            start = time.perf_counter()
            try:
                n = write_recording(_frames(pipeline, job.tokens), job.path, score_threshold,
                                    on_frame=lambda _: bar.update(1))
            except Exception as exc:  # noqa: BLE001 - reported on rank 0 with the scene; the other scenes go on
                errors.append(f"scene {job.name} (rank {rank}): {type(exc).__name__}: {exc}")
                continue
            records.append(SceneRecord(job.name, job.path, n, job.path.stat().st_size,
                                       time.perf_counter() - start, rank))
    return ShardResult(rank, tuple(records), tuple(errors))


def record_scenes(pipeline, jobs: Sequence[SceneJob], score_threshold: float,
                  progress: bool = True) -> tuple[ShardResult, list[ShardResult] | None]:
    """:func:`record_shard` of this process (rank and world size of the process group, else one process) and
    every process's :class:`ShardResult` gathered on rank 0 in rank order (None on the other ranks)."""
    from beverse.distributed import gather_to_main, world

    rank, world_size = world()
    mine = record_shard(pipeline, jobs, score_threshold, rank, world_size, progress)
    return mine, gather_to_main(mine)


def format_summary(jobs: Sequence[SceneJob], parts: Sequence[ShardResult], seconds: float, out_dir: Path) -> str:
    """Rank 0's report: totals (scenes, keyframes, bytes, seconds, processes), one line per scene in ``jobs``
    order, then the failures."""
    done = {r.name: r for part in parts for r in part.records}
    errors = [e for part in parts for e in part.errors]
    total_bytes = sum(r.bytes for r in done.values())
    lines = [f"recorded {len(done)} of {len(jobs)} scenes, {sum(r.keyframes for r in done.values())} keyframes, "
             f"{total_bytes:,} bytes ({total_bytes / 2 ** 20:.1f} MiB) into {out_dir} in {seconds:.1f} s "
             f"({len(parts)} process{'es' if len(parts) != 1 else ''})"]
    width = max((len(j.name) for j in jobs), default=0)
    for job in jobs:
        r = done.get(job.name)
        lines.append(f"  {job.name:<{width}}  " + ("FAILED" if r is None else
                     f"{r.keyframes:4d} keyframes  {r.bytes:>12,} bytes  {r.seconds:7.1f} s  rank {r.rank}"))
    lines += [f"error: {e}" for e in errors]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------------------------
def _out_error(exc: Exception) -> int:
    print(f"error: argument --out: {exc}", file=sys.stderr)
    return 2


def main(args: argparse.Namespace) -> int:
    import torch

    from beverse import cli_args
    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset
    from beverse.data.nuscenes import DataError
    from beverse.distributed import launched_by_torchrun, setup_distributed, teardown_distributed

    many = args.split is not None or args.scenes is not None
    try:  # --out: a folder for many scenes, a .rrd file for one
        if many:
            if args.out.suffix == ".rrd":
                raise argparse.ArgumentTypeError(f"{str(args.out)!r}: with --split / --scenes --out is a folder "
                                                 f"(it receives one <scene>.rrd per scene)")
            out = cli_args.creatable_dir(str(args.out))
        else:
            out = cli_args.file_with_suffix(".rrd")(str(args.out))
    except argparse.ArgumentTypeError as exc:
        return _out_error(exc)
    if not many and launched_by_torchrun() and int(os.environ["WORLD_SIZE"]) > 1:
        print("error: under torchrun record --split NAME or --scenes a,b,c --out DIR (one scene is one process's "
              "work)", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads or min(torch.get_num_threads(), 2))
    cfg = get_config(args.config)
    try:
        dataset = BEVerseDataset(args.dataroot, args.version, cfg, split=None, train=False)
    except Exception as exc:
        print(f"error: cannot open the dataset at {args.dataroot} ({args.version}): {exc}", file=sys.stderr)
        return 2
    scenes = dataset.scenes
    if not scenes:
        print("error: the dataset has no scenes", file=sys.stderr)
        return 2
    try:
        if args.split is not None:
            try:
                in_split = dataset.tables.scenes_of_split(args.split)  # table order
            except DataError as exc:
                raise ValueError(str(exc)) from None
            by_token = {s[0]: s for s in scenes}
            chosen = [by_token[t] for t in in_split if t in by_token]
            if not chosen:
                raise ValueError(f"split {args.split!r} has no scene in {args.dataroot / args.version}")
            missing = len(set(dataset.tables.splits()[args.split])) - len(chosen)
            if missing and int(os.environ.get("RANK", 0)) == 0:
                print(f"WARNING: {missing} scene(s) of split {args.split!r} are not in this dataroot; recording "
                      f"the {len(chosen)} that are", file=sys.stderr)
        elif args.scenes is not None:
            chosen = [find_scene(key, scenes) for key in args.scenes]
        else:
            chosen = [scenes[0] if args.scene is None else find_scene(args.scene, scenes)]
        jobs = plan_scenes(chosen, args.samples, out) if many else [
            SceneJob(chosen[0][0], chosen[0][1], tuple(chosen[0][2][i] for i in parse_range(
                args.samples, len(chosen[0][2]))), out)]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    checkpoint = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    try:
        info = setup_distributed(getattr(args, "device", "auto"))  # under torchrun: this rank's group and device
    except ValueError as exc:  # a device that is not there
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        return _record(args, cfg, checkpoint, info, dataset, jobs, out, many)
    finally:
        teardown_distributed()


def _record(args: argparse.Namespace, cfg: BEVerseConfig, checkpoint: Path | None, info: DistInfo,
            dataset: BEVerseDataset, jobs: list[SceneJob], out: Path, many: bool) -> int:
    """Load the model on this process's device, record ``jobs`` (one scene, or this rank's shard of many) and
    report: the one file written, or on rank 0 the summary of every process (seconds: from rank 0's start of
    recording, after its model load, until every process is done)."""
    import torch

    from beverse.checkpoint import CheckpointError
    from beverse.loading import load_model
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline

    if checkpoint is None and info.is_main:
        print("WARNING: no checkpoint: recording predictions of RANDOM WEIGHTS", file=sys.stderr)
    torch.manual_seed(RANDOM_WEIGHTS_SEED)
    try:
        loaded = load_model(cfg, checkpoint, info.device, getattr(args, "precision", "fp32"))
    except (CheckpointError, ValueError) as exc:  # bad checkpoint, device / precision
        print(f"error: {exc}", file=sys.stderr)
        return 2
    pipeline = FramePipeline(loaded.model, DatasetView(dataset), random_weights=loaded.random_weights,
                             autocast=loaded.autocast)
    start = time.perf_counter()
    if not many:  # one scene: its file, as before
        job = jobs[0]
        part = record_shard(pipeline, jobs, args.score_threshold)
        if part.errors:
            print(f"error: {part.errors[0]}", file=sys.stderr)
            return 1
        print(f"wrote {job.path} ({part.records[0].keyframes} keyframes of {job.name}, "
              f"{job.path.stat().st_size / 2 ** 20:.1f} MiB)")
        return 0
    mine, parts = record_scenes(pipeline, jobs, args.score_threshold, progress=True)
    if parts is None:  # not rank 0: rank 0 reports
        return 1 if mine.errors else 0
    print(format_summary(jobs, parts, time.perf_counter() - start, out))
    return 1 if any(p.errors for p in parts) else 0
