"""Sharding work over ``torchrun`` processes and gathering the results (evaluation, recording).

A launcher (``torchrun --nproc_per_node N -m beverse eval ...``) starts N processes with ``RANK`` / ``WORLD_SIZE``
in their environment. Each process takes its shard of the work, and the results are gathered on rank 0 in the order
a single process would have produced them, so anything computed from them there (metrics, a submission file) is
identical to a one-process run:

* :func:`shard_indices` -- a contiguous block of ``range(n)`` per rank (sizes differ by at most one); contiguous,
  so a temporal window mostly stays in one process;
* :func:`shard_groups` -- whole groups (e.g. the samples of a scene, for ``record`` or streamed evaluation) per
  rank, balanced by size (largest first onto the least loaded rank; deterministic);
* :func:`gather_to_main` -- any picklable object from every rank to rank 0 (``torch.distributed.gather_object``;
  works with gloo on CPU and nccl on CUDA), ``[obj]`` without a process group;
* :func:`merge_in_order` -- ``(index, item)`` pairs from all ranks back into index order.

Wiring (evaluation): shard ``range(len(dataset))`` with :func:`shard_indices`, run the model on the ``Subset``,
collect ``(index, per-sample result)`` pairs (or an accumulator that can be merged), :func:`gather_to_main`, and on
rank 0 :func:`merge_in_order` then compute the metrics as today.

Wiring (recording, ``torchrun ... -m beverse record --split NAME --out DIR``): :func:`shard_groups` over the
keyframe counts of the scenes, each process writes its scenes' ``DIR/<scene>.rrd``, and :func:`gather_to_main`
brings what each wrote (and what failed) to rank 0 for the summary (:mod:`viewers.record_cli`).
"""
from __future__ import annotations

import gc
import os
from dataclasses import dataclass
from typing import Any, Iterable, Sequence, TypeVar

import torch
import torch.distributed as dist

from beverse.loading import resolve_device

__all__ = ["world", "shard_indices", "shard_groups", "gather_to_main", "merge_in_order", "DistInfo",
           "launched_by_torchrun", "setup_distributed", "teardown_distributed"]

T = TypeVar("T")


def world() -> tuple[int, int]:
    """(rank, world size) of this process: from the initialised process group, else torchrun's environment
    (``RANK`` / ``WORLD_SIZE``), else (0, 1)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _check(rank: int, world_size: int) -> None:
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in a world of {world_size} process(es)")


def shard_indices(n: int, rank: int, world_size: int) -> range:
    """The contiguous block of ``range(n)`` that ``rank`` processes; the blocks of ranks 0..W-1 tile ``range(n)``
    in order and their sizes differ by at most one."""
    _check(rank, world_size)
    base, extra = divmod(n, world_size)
    start = rank * base + min(rank, extra)
    return range(start, start + base + (1 if rank < extra else 0))


def shard_groups(sizes: Sequence[int], rank: int, world_size: int) -> list[int]:
    """Indices of the groups (of the given sizes) that ``rank`` processes, ascending; every group goes to exactly
    one rank, largest groups first onto the rank with the least work so far (ties: lower group index, lower rank)."""
    _check(rank, world_size)
    load = [0] * world_size
    mine: list[int] = []
    for g in sorted(range(len(sizes)), key=lambda i: (-sizes[i], i)):
        r = min(range(world_size), key=lambda k: (load[k], k))
        load[r] += sizes[g]
        if r == rank:
            mine.append(g)
    return sorted(mine)


def gather_to_main(obj: Any) -> list[Any] | None:
    """``obj`` of every rank, in rank order, on rank 0 (None on the others); ``[obj]`` without a process group."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return [obj]
    out: list[Any] | None = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
    dist.gather_object(obj, out, dst=0)
    return out


def merge_in_order(parts: Iterable[Iterable[tuple[int, T]]]) -> list[T]:
    """``(index, item)`` pairs of all ranks -> the items in index order; an index given twice is an error."""
    pairs = sorted((p for part in parts for p in part), key=lambda p: p[0])
    for (a, _), (b, _) in zip(pairs, pairs[1:]):
        if a == b:
            raise ValueError(f"index {a} was produced by more than one process")
    return [item for _, item in pairs]


# Process placement under torchrun (training, evaluation, recording)
@dataclass(frozen=True)
class DistInfo:
    """Process placement: ``rank`` of ``world_size`` processes, ``device`` of this process."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_by_torchrun() -> bool:
    """True when the environment of ``torchrun`` is present (RANK and WORLD_SIZE)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def setup_distributed(device: str | torch.device = "auto") -> DistInfo:
    """Initialise torch.distributed when launched by torchrun (gloo on CPU, nccl on CUDA); pick the device
    (``device`` as :func:`beverse.loading.resolve_device`; under torchrun CUDA rank ``LOCAL_RANK`` unless ``cpu``)."""
    chosen = resolve_device(device)
    cuda = chosen.type == "cuda"
    if not launched_by_torchrun():
        return DistInfo(device=chosen)
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if cuda:
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return DistInfo(rank, world, local_rank, device)


def teardown_distributed() -> None:
    """Destroy the process group, after collecting unreachable objects.

    Whatever still references the group's work (a ``DistributedDataParallel`` reducer in a reference cycle, say)
    would otherwise be freed during interpreter finalisation, after the group's worker threads are gone; gloo then
    aborts the process at exit ("terminate called without an active exception"). Callers release their own
    references (the model, the trainer) before calling this, as ``beverse train`` does by returning from ``train``.
    """
    if dist.is_available() and dist.is_initialized():
        gc.collect()
        dist.destroy_process_group()
