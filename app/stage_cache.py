"""The studio's stage cache: the byte-bounded LRU of :mod:`beverse.cache` (one implementation, shared with the
streamed forward of :mod:`beverse.streaming`)."""
from __future__ import annotations

from beverse.cache import DEFAULT_CACHE_BYTES, ByteLRU, CacheStats, nbytes

__all__ = ["DEFAULT_CACHE_BYTES", "ByteLRU", "CacheStats", "nbytes"]
