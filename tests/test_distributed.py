"""beverse.distributed: shards tile the work, and 2 gloo processes on CPU gather exactly the one-process result."""
from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import torch.distributed as dist
import torch.multiprocessing as mp

from beverse.distributed import (gather_to_main, merge_in_order, shard_groups, shard_indices, teardown_distributed,
                                 world)


@pytest.mark.parametrize("n, w", [(0, 1), (7, 1), (7, 2), (10, 3), (2, 4)])
def test_shard_indices_tile_the_range_in_order(n, w):
    blocks = [shard_indices(n, r, w) for r in range(w)]
    assert [i for b in blocks for i in b] == list(range(n))
    assert max(map(len, blocks)) - min(map(len, blocks)) <= 1


def test_shard_groups_balanced_and_disjoint():
    sizes = [40, 40, 12, 40, 39, 5]
    parts = [shard_groups(sizes, r, 2) for r in range(2)]
    assert sorted(parts[0] + parts[1]) == list(range(6))
    # largest first onto the least loaded: 40->r0, 40->r1, 40->r0, 39->r1, 12->r1, 5->r0
    assert parts == [[0, 3, 5], [1, 2, 4]]
    assert [sum(sizes[g] for g in p) for p in parts] == [85, 91]
    with pytest.raises(ValueError):
        shard_groups(sizes, 2, 2)


def test_shard_groups_one_big_group_alone_and_more_ranks_than_groups():
    # 3 -> r0; then r1 is the least loaded for each of the three 1s (1, 2, 3 <= 3)
    assert [shard_groups([3, 1, 1, 1], r, 2) for r in range(2)] == [[0], [1, 2, 3]]
    assert [shard_groups([5, 2], r, 3) for r in range(3)] == [[0], [1], []]
    assert [shard_groups([], r, 2) for r in range(2)] == [[], []]


def test_merge_in_order_refuses_duplicates():
    assert merge_in_order([[(2, "c"), (0, "a")], [(1, "b")]]) == ["a", "b", "c"]
    with pytest.raises(ValueError, match="index 1"):
        merge_in_order([[(1, "b")], [(1, "b")]])


def _per_sample(i: int) -> dict:
    """A stand-in for a per-sample evaluation result (deterministic in the sample index)."""
    return {"token": f"s{i}", "tp": i % 3, "score": (i * 37 % 11) / 10.0}


def _metrics(results: list[dict]) -> dict:
    return {"n": len(results), "tp": sum(r["tp"] for r in results),
            "mean_score": sum(r["score"] for r in results) / len(results), "order": [r["token"] for r in results]}


def _worker(rank: int, world_size: int, port: int, n: int, out: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        assert world() == (rank, world_size)
        mine = [(i, _per_sample(i)) for i in shard_indices(n, rank, world_size)]
        parts = gather_to_main(mine)
        if rank == 0:
            Path(out).write_text(json.dumps(_metrics(merge_in_order(parts))))
        else:
            assert parts is None
    finally:
        teardown_distributed()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_gather_the_single_process_metrics(tmp_path):
    n = 23
    single = _metrics(merge_in_order(gather_to_main([(i, _per_sample(i)) for i in shard_indices(n, 0, 1)])))
    out = tmp_path / "metrics.json"
    mp.spawn(_worker, args=(2, _free_port(), n, str(out)), nprocs=2, join=True)
    assert json.loads(out.read_text()) == single
