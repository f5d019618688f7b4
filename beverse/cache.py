"""A least-recently-used cache bounded by the bytes of what it holds (tensors, arrays, records of them).

Used by the streamed forward (:mod:`beverse.streaming`: cached per-frame BEV maps) and by the studio's frame
pipeline (camera parts and task layers). Not thread-safe on purpose: each owner touches it from one thread (the
studio: its single model worker thread).
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Any, Callable, Hashable

import numpy as np
import torch

DEFAULT_CACHE_BYTES = 1 << 30


def nbytes(obj: Any, _depth: int = 0) -> int:
    """Approximate memory of tensors / arrays inside ``obj`` (dicts, lists, tuples and dataclasses walked)."""
    if _depth > 6 or obj is None:
        return 0
    if isinstance(obj, torch.Tensor):
        return obj.element_size() * obj.nelement()
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, (str, bytes)):
        return len(obj)
    if isinstance(obj, dict):
        return sum(nbytes(v, _depth + 1) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(nbytes(v, _depth + 1) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(nbytes(getattr(obj, f.name), _depth + 1) for f in dataclasses.fields(obj))
    return 64


@dataclasses.dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    evictions: int = 0
    entries: int = 0
    bytes: int = 0
    capacity_bytes: int = 0


class ByteLRU:
    """LRU mapping with a byte budget; an entry larger than the whole budget is not stored."""

    def __init__(self, capacity_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        if capacity_bytes <= 0:
            raise ValueError("cache capacity must be positive")
        self.capacity = int(capacity_bytes)
        self._data: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._bytes = 0
        self._hits = self._misses = self._evictions = 0

    def get(self, key: Hashable) -> Any | None:
        """The value (marked most recent) or None; counts a hit or a miss."""
        entry = self._data.get(key)
        if entry is None:
            self._misses += 1
            return None
        self._data.move_to_end(key)
        self._hits += 1
        return entry[0]

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def put(self, key: Hashable, value: Any, size: int | None = None) -> None:
        size = nbytes(value) if size is None else int(size)
        if key in self._data:
            self._bytes -= self._data.pop(key)[1]
        if size > self.capacity:
            return
        self._data[key] = (value, size)
        self._bytes += size
        while self._bytes > self.capacity and self._data:
            _, (_, s) = self._data.popitem(last=False)
            self._bytes -= s
            self._evictions += 1

    def cached(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """The value under ``key``, computed by ``compute()`` and stored on a miss (a stored ``None`` is a hit)."""
        value = self.get(key)
        if value is None and key not in self._data:
            value = compute()
            self.put(key, value, nbytes(value))
        return value

    def clear(self) -> None:
        self._data.clear()
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._data)

    def stats(self) -> CacheStats:
        return CacheStats(self._hits, self._misses, self._evictions, len(self._data), self._bytes, self.capacity)
