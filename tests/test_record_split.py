"""``beverse record --split / --scenes --out DIR``: one ``DIR/<scene>.rrd`` per scene; under torchrun each process
records its shard of whole scenes and 2 gloo processes write the same files, with equal contents, as one process
(read back with rerun's reader: entity paths, row counts, every logged value incl. box centres and sizes; the
recording ids and wall-clock columns differ and are left out); flag errors before any model is loaded."""
from __future__ import annotations

import os
import pickle
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from rerun.chunk import RrdReader

from beverse.cli import main as beverse_main
from viewers.record_cli import SceneJob, format_summary, plan_scenes

REPO = Path(__file__).resolve().parents[1]
DATAROOT = REPO / "sample_data"
SPLIT = "synth_train"  # sample_data/v1.0-mini/splits.json: scene-0061, scene-0553, scene-0655 (40 keyframes each)
SPLIT_SCENES = ("scene-0061", "scene-0553", "scene-0655")
UNCOMPARED = {"rerun.controls.RowId", "log_time", "RecordingInfo:start_time"}
"""Columns that differ between two recordings of the same frames (row ids, wall-clock times)."""


# ---------------------------------------------------------------------------------------------------------------
# Reading recordings back
# ---------------------------------------------------------------------------------------------------------------
def content(path: Path) -> dict[str, list[tuple]]:
    """entity path -> its rows (every column but :data:`UNCOMPARED`, incl. the ``sample`` / ``horizon``
    timelines), sorted: what a viewer shows, independent of chunking and of the writer's clock."""
    rows: dict[str, list[tuple]] = {}
    for chunk in RrdReader(str(path)).store().stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in UNCOMPARED]
        cols = {n: batch.column(n).to_pylist() for n in names}
        for i in range(batch.num_rows):
            rows.setdefault(chunk.entity_path, []).append(tuple((n, repr(cols[n][i])) for n in names))
    return {k: sorted(v) for k, v in rows.items()}


def boxes(path: Path, entity: str = "/world/ego/pred_boxes") -> list[tuple]:
    """(sample, centres, half sizes) of the 3D boxes logged at ``entity``, in sample order."""
    out = []
    for chunk in RrdReader(str(path)).store().stream():
        b = chunk.to_record_batch()
        if chunk.entity_path != entity or not {"sample", "Boxes3D:centers"} <= set(b.schema.names):
            continue  # static chunks, other components of the entity
        out += zip(b.column("sample").to_pylist(), b.column("Boxes3D:centers").to_pylist(),
                   b.column("Boxes3D:half_sizes").to_pylist())
    return sorted(out, key=lambda r: r[0])


# ---------------------------------------------------------------------------------------------------------------
# Planning and flags (no model)
# ---------------------------------------------------------------------------------------------------------------
def test_plan_scenes_applies_the_range_to_every_scene(tmp_path):
    scenes = [("t0", "scene-a", ["a0", "a1", "a2", "a3"]), ("t1", "scene-b", ["b0", "b1"])]
    jobs = plan_scenes(scenes, "1:", tmp_path)
    assert jobs == [SceneJob("t0", "scene-a", ("a1", "a2", "a3"), tmp_path / "scene-a.rrd"),
                    SceneJob("t1", "scene-b", ("b1",), tmp_path / "scene-b.rrd")]
    assert [j.tokens for j in plan_scenes(scenes, "-1:", tmp_path)] == [("a3",), ("b1",)]
    with pytest.raises(ValueError, match="scene scene-b: --samples '2:4' selects no keyframe of a scene with 2"):
        plan_scenes(scenes, "2:4", tmp_path)
    with pytest.raises(ValueError, match="not a plain file name"):
        plan_scenes([("t2", "../up", ["c0"])], ":", tmp_path)
    with pytest.raises(ValueError, match="two scenes are called 'scene-a'"):
        plan_scenes([scenes[0], ("t3", "scene-a", ["d0"])], ":", tmp_path)


def _record(*flags: str) -> int:
    return beverse_main(["record", "--dataroot", str(DATAROOT), *flags])


def test_bad_flags_are_one_error_line_and_write_nothing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert _record("--split", "nope", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert "unknown split 'nope'" in err and "synth_train" in err  # the known splits are listed
    assert _record("--scenes", "scene-0061,scene-9999", "--out", str(out)) == 2
    assert "unknown scene 'scene-9999'; scenes: " in capsys.readouterr().err
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert _record("--split", SPLIT, "--out", str(a_file)) == 2
    assert "error: argument --out: " in (err := capsys.readouterr().err) and "is not a folder" in err
    assert _record("--scenes", "scene-0061", "--out", str(tmp_path / "one.rrd")) == 2
    assert "is a folder" in capsys.readouterr().err
    assert _record("--split", SPLIT, "--samples", "40:50", "--out", str(out)) == 2
    assert "scene scene-0061: --samples '40:50' selects no keyframe" in capsys.readouterr().err
    assert _record("--split", SPLIT, "--scene", "scene-0061", "--out", str(out)) == 2
    assert "not allowed with" in capsys.readouterr().err
    assert _record("--scenes", "a,,b", "--out", str(out)) == 2
    # one scene under torchrun would be written by every process: refused
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert _record("--scene", "scene-0061", "--out", str(tmp_path / "x.rrd")) == 2
    assert "under torchrun record --split" in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


# ---------------------------------------------------------------------------------------------------------------
# One process and two gloo processes
# ---------------------------------------------------------------------------------------------------------------
def _jobs(out: Path) -> list[SceneJob]:
    """The split's scenes as ``beverse record --split --samples 0:1`` plans them, plus a scene of 2 keyframes that
    do not exist (unequal work; it fails at once on whichever rank gets it and leaves no file)."""
    from beverse.config import get_config
    from beverse.data.dataset import BEVerseDataset

    ds = BEVerseDataset(DATAROOT, "v1.0-mini", get_config("nano"))
    by_name = {s[1]: s for s in ds.scenes}
    jobs = plan_scenes([by_name[n] for n in SPLIT_SCENES], "0:1", out)
    return jobs + [SceneJob(jobs[0].scene_token, "broken", ("no-such-sample", "nor-this"), out / "broken.rrd")]


def _run(out: Path) -> list:
    """What ``beverse record`` does after loading the model (a primed random-weight nano, equal in every
    process): the shard of this process recorded, the results gathered on rank 0 (None elsewhere)."""
    from beverse.data.dataset import BEVerseDataset
    from test_app_fixtures import primed_model
    from viewers.dataset_view import DatasetView
    from viewers.pipeline import FramePipeline
    from viewers.record_cli import record_scenes

    torch.set_num_threads(1)  # equal thread counts: bit-equal model outputs in both runs
    model = primed_model()
    ds = BEVerseDataset(DATAROOT, "v1.0-mini", model.cfg)
    pipeline = FramePipeline(model, DatasetView(ds), random_weights=True)
    return record_scenes(pipeline, _jobs(out), 0.3, progress=False)


def _rank(rank: int, world_size: int, port: int, out: str) -> None:
    """One ``torchrun``-launched process: torchrun's environment, the process group as ``beverse record`` opens it."""
    from beverse.distributed import setup_distributed, teardown_distributed

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    info = setup_distributed("cpu")
    try:
        assert (info.rank, info.world_size) == (rank, world_size)
        mine, parts = _run(Path(out))
        assert mine.rank == rank and (parts is None) == (rank != 0)
        if rank == 0:
            (Path(out) / "parts.pkl").write_bytes(pickle.dumps(parts))
    finally:
        teardown_distributed()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_record_the_files_of_one(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    mine, parts1 = _run(one)
    assert [p.rank for p in parts1] == [0] and parts1[0] is mine
    two.mkdir()
    mp.spawn(_rank, args=(2, _free_port(), str(two)), nprocs=2, join=True)
    parts2 = pickle.loads((two / "parts.pkl").read_bytes())
    (two / "parts.pkl").unlink()

    names = sorted(f"{n}.rrd" for n in SPLIT_SCENES)
    assert sorted(p.name for p in one.iterdir()) == names == sorted(p.name for p in two.iterdir())
    # whole scenes per process, balanced by keyframe count: sizes 1, 1, 1, 2 (broken); largest first onto the least
    # loaded rank (ties: the lower rank): broken -> r0 (2), 0061 -> r1 (1), 0553 -> r1 (2), 0655 -> r0 (3)
    assert [(p.rank, [r.name for r in p.records]) for p in parts2] == [(0, ["scene-0655"]),
                                                                         (1, ["scene-0061", "scene-0553"])]
    assert [len(p.errors) for p in parts2] == [1, 0]
    assert re.fullmatch(r"scene broken \(rank 0\): UnknownToken: unknown sample 'no-such-sample'",
                        parts2[0].errors[0])
    assert parts1[0].errors == parts2[0].errors
    for name in names:
        a, b = content(one / name), content(two / name)
        assert set(a) == set(b) and {k: len(v) for k, v in a.items()} == {k: len(v) for k, v in b.items()}
        assert a == b, name
        pred = boxes(one / name)
        assert [s for s, *_ in pred] == [0] and len(pred[0][1]) > 0  # the keyframe's predicted boxes
        assert pred == boxes(two / name)
        assert a["/world/ego/gt_boxes"]  # ground truth logged too (equal: a == b)

    summary = format_summary(_jobs(two), parts2, 12.3, two)
    total = sum((two / n).stat().st_size for n in names)
    assert summary.splitlines()[0] == (f"recorded 3 of 4 scenes, 3 keyframes, {total:,} bytes "
                                       f"({total / 2 ** 20:.1f} MiB) into {two} in 12.3 s (2 processes)")
    assert re.search(r"scene-0553\s+1 keyframes\s+[\d,]+ bytes\s+[\d.]+ s  rank 1", summary)
    assert re.search(r"broken\s+FAILED", summary) and summary.splitlines()[-1].startswith("error: scene broken")


@pytest.mark.slow
def test_torchrun_record_split_cli(tmp_path):
    """The real command line: ``torchrun --nproc_per_node 2 -m beverse record --split`` next to one process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    flags = ["-m", "beverse", "record", "--dataroot", str(DATAROOT), "--split", SPLIT, "--samples", "0:1",
             "--threads", "1", "--device", "cpu"]
    one = subprocess.run([sys.executable, *flags, "--out", str(tmp_path / "one")], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-3000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          *flags, "--out", str(tmp_path / "two")], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stdout[-3000:] + two.stderr[-3000:]
    assert two.stdout.startswith("recorded 3 of 3 scenes, 3 keyframes, ") and "(2 processes)" in two.stdout
    assert two.stdout.count("recorded ") == 1  # rank 0 alone reports
    names = sorted(f"{n}.rrd" for n in SPLIT_SCENES)
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == names
    for name in names:
        assert content(tmp_path / "one" / name) == content(tmp_path / "two" / name), name
