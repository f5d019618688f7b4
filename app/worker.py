"""The single model worker thread: every model / cache call of the studio runs here, one at a time.

HTTP handlers ``await worker.run(fn, ...)`` (the event loop stays free); viser callbacks, which run on viser's own
thread pool, block on ``worker.call(fn, ...)``. Calls made from the worker thread itself run inline.
"""
from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, TypeVar

T = TypeVar("T")

THREAD_NAME = "beverse-model"


class ModelWorker:
    def __init__(self) -> None:
        self._ready = threading.Event()
        self._thread_id: int | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=THREAD_NAME,
                                            initializer=self._mark)
        self._executor.submit(lambda: None).result()
        self.calls = 0

    def _mark(self) -> None:
        self._thread_id = threading.get_ident()
        self._ready.set()

    def on_worker(self) -> bool:
        return threading.get_ident() == self._thread_id

    def call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` on the worker and wait for it (re-raises its exception)."""
        if self.on_worker():
            return fn(*args, **kwargs)
        self.calls += 1
        return self._executor.submit(fn, *args, **kwargs).result()

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Await ``fn`` run on the worker from a coroutine."""
        self.calls += 1
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, lambda: fn(*args, **kwargs))

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
