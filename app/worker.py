"""The single model worker thread, its bounded queue, cancellation of abandoned work, and the other bounded pools.

Every model / cache call of the studio runs on :class:`ModelWorker`'s one thread, one at a time. HTTP handlers
``await worker.run(fn, ...)`` (the event loop stays free); viser callbacks, which run on viser's own thread pool,
block on ``worker.call(fn, ...)``. Calls made from the worker thread itself run inline.

* **Bounded queue.** ``run`` admits at most ``max_pending`` HTTP calls (queued + running); past that it raises
  :class:`Busy` at once (the API answers 503 with ``Retry-After``), so a flood cannot build an unbounded backlog.
  ``call`` (viewer callbacks, recordings: each bounded by its own pool) is not counted.
* **Cancellation.** Each HTTP request gets a :class:`CancelToken` (:class:`ClientGone` middleware) that fires when
  its client disconnects. A queued job whose token fired is skipped; a running one stops at the next stage boundary,
  where the session calls :func:`raise_if_cancelled` (it raises :class:`Cancelled`). The token travels in a context
  variable, so a recording running on its own pool and calling ``worker.call`` per keyframe is cancelled too.
* **Background work.** :meth:`ModelWorker.background` queues low-priority work (the studio's prefetch of the next
  keyframe) under its own :class:`CancelToken`; every foreground call (``call``, ``run``) fires the tokens of the
  background jobs first, so a queued one is skipped and a running one stops at its next stage boundary (what it
  finished stays in the stage cache). A user never waits for background work longer than one stage.
* :class:`BoundedPool`: small executors with their own bound (recordings, PNG encoding), so neither can starve the
  other or asyncio's default pool.
* :class:`ResultMemo`: finished answers by request, read from the event loop without queueing (a cached answer never
  waits behind model work).
"""
from __future__ import annotations

import asyncio
import contextvars
import dataclasses
import logging
import math
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Hashable, TypeVar

from viewers.pipeline import Cancelled  # one exception for "stopped at a stage boundary"

T = TypeVar("T")
log = logging.getLogger("beverse.studio")

THREAD_NAME = "beverse-model"
DEFAULT_MAX_PENDING = 8
"""HTTP model calls admitted at once (queued + running): 16 load clients of which ~2/3 ask for model work keep
about this many waiting; each waits at most ~8 model calls."""


class Busy(RuntimeError):
    """The queue is full; ``retry_after`` (seconds) is when a retry may find room."""

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after

    def __str__(self) -> str:
        return str(self.args[0])




class CancelToken:
    """Fires once (thread-safe); callbacks run when it fires."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._callbacks: list[Callable[[], Any]] = []
        self._lock = threading.Lock()
        self.finished = False
        """Set by the code that ran the work (background jobs: when they end, cancelled or not)."""

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def cancel(self) -> None:
        with self._lock:
            if self._event.is_set():
                return
            self._event.set()
            callbacks, self._callbacks = self._callbacks, []
        for cb in callbacks:
            cb()

    def on_cancel(self, cb: Callable[[], Any]) -> None:
        with self._lock:
            if not self._event.is_set():
                self._callbacks.append(cb)
                return
        cb()


REQUEST_TOKEN: contextvars.ContextVar[CancelToken | None] = contextvars.ContextVar("beverse_request_token",
                                                                                  default=None)
"""The cancellation token of the HTTP request being served (set by :class:`ClientGone`)."""
_running = threading.local()


def job_cancelled() -> bool:
    """Whether the client of the job running on this thread went away (the session's ``cancelled`` hook)."""
    token = getattr(_running, "token", None)
    return token is not None and token.cancelled


def raise_if_cancelled() -> None:
    """Stage boundary: raise :class:`Cancelled` if the job running on this thread was abandoned by its client."""
    token = getattr(_running, "token", None)
    if token is not None and token.cancelled:
        raise Cancelled("the client went away; the work stopped at a stage boundary")


def _job(fn: Callable[..., T], token: CancelToken | None, args: tuple, kwargs: dict) -> Callable[[], T]:
    def run() -> T:
        if token is not None and token.cancelled:
            raise Cancelled("the client went away before its work started")
        outer = getattr(_running, "token", None)
        _running.token = token if token is not None else outer
        try:
            return fn(*args, **kwargs)
        finally:
            _running.token = outer
    return run


class ModelWorker:
    def __init__(self, max_pending: int = DEFAULT_MAX_PENDING) -> None:
        if max_pending < 1:
            raise ValueError("max_pending must be at least 1")
        self.max_pending = max_pending
        self._ready = threading.Event()
        self._thread_id: int | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=THREAD_NAME,
                                            initializer=self._mark)
        self._executor.submit(lambda: None).result()
        self._lock = threading.Lock()
        self.calls = 0
        self.pending = 0
        self.rejected = 0
        self.cancelled = 0
        self._mean_s = 0.5  # running mean of a model call (Retry-After estimate)
        self._background: set[CancelToken] = set()
        self.background_done = 0
        self.background_stopped = 0

    def _mark(self) -> None:
        self._thread_id = threading.get_ident()
        self._ready.set()

    def on_worker(self) -> bool:
        return threading.get_ident() == self._thread_id

    def _timed(self, job: Callable[[], T]) -> Callable[[], T]:
        def run() -> T:
            t0 = time.perf_counter()
            try:
                return job()
            except Cancelled:
                with self._lock:
                    self.cancelled += 1
                raise
            finally:
                self._mean_s = 0.8 * self._mean_s + 0.2 * (time.perf_counter() - t0)
        return run

    def _preempt(self) -> None:
        """Fire the tokens of the background jobs (queued: skipped; running: stops at its next stage boundary)."""
        with self._lock:
            tokens = list(self._background)
        for t in tokens:
            t.cancel()

    def background(self, fn: Callable[..., Any], *args: Any) -> CancelToken:
        """Queue ``fn(*args)`` as background work (not counted, never waited for; see the module docstring).
        Returns its token (``cancel()`` stops it); errors are logged."""
        token = CancelToken()
        with self._lock:
            self._background.add(token)

        def run() -> None:
            try:
                _job(fn, token, args, {})()
                with self._lock:
                    self.background_done += 1
            except Cancelled:
                with self._lock:
                    self.background_stopped += 1
            except Exception:
                log.exception("background work on the model worker failed")
            finally:
                token.finished = True
                with self._lock:
                    self._background.discard(token)
        self._executor.submit(run)
        return token

    def wait_background(self, timeout: float = 60.0) -> bool:
        """Block until no background job is queued or running (benchmarks, tests); False on timeout."""
        t0 = time.monotonic()
        while True:
            with self._lock:
                if not self._background:
                    return True
            if time.monotonic() - t0 > timeout:
                return False
            time.sleep(0.005)

    def call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` on the worker and wait for it (re-raises its exception); honours the caller's request token.
        Background work yields to it (:meth:`background`)."""
        token = REQUEST_TOKEN.get()
        if self.on_worker():
            return _job(fn, token, args, kwargs)()
        self._preempt()
        self.calls += 1
        return self._executor.submit(self._timed(_job(fn, token, args, kwargs))).result()

    def retry_after(self) -> int:
        """Seconds until the queue has probably drained enough for one more call."""
        return max(1, min(60, math.ceil(self._mean_s * max(1, self.pending))))

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Await ``fn`` run on the worker from a coroutine; :class:`Busy` when ``max_pending`` calls wait already."""
        token = REQUEST_TOKEN.get()
        self._preempt()
        with self._lock:
            if self.pending >= self.max_pending:
                self.rejected += 1
                raise Busy(f"the model is busy: {self.pending} requests are queued or running (the limit is "
                           f"{self.max_pending}); retry later", self.retry_after())
            self.pending += 1
            self.calls += 1
        try:
            future: Future = self._executor.submit(self._timed(_job(fn, token, args, kwargs)))
        except BaseException:
            self._done(None)
            raise
        future.add_done_callback(self._done)
        if token is not None:
            token.on_cancel(lambda: self._drop(future))  # a job still queued is dropped at once
        try:
            return await asyncio.wrap_future(future)
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if future.cancelled() and token is not None and token.cancelled and \
                    (task is None or task.cancelling() == 0):
                raise Cancelled("the client went away before its work started") from None
            future.cancel()
            raise

    def _drop(self, future: Future) -> None:
        if future.cancel():
            with self._lock:
                self.cancelled += 1

    def _done(self, _: Any) -> None:
        with self._lock:
            self.pending -= 1

    def stats(self) -> dict[str, Any]:
        return {"pending": self.pending, "max_pending": self.max_pending, "rejected": self.rejected,
                "cancelled": self.cancelled, "calls": self.calls, "background_done": self.background_done,
                "background_stopped": self.background_stopped}

    def shutdown(self) -> None:
        """Stop background work at its next stage boundary, drop queued calls, wait for the running one."""
        self._preempt()
        self._executor.shutdown(wait=True, cancel_futures=True)


class BoundedPool:
    """A small thread pool that admits at most ``max_pending`` jobs (queued + running) and raises :class:`Busy`
    past that; jobs run in the caller's context (its request token included)."""

    def __init__(self, name: str, workers: int, max_pending: int) -> None:
        self.name, self.max_pending = name, max_pending
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"beverse-{name}")
        self._lock = threading.Lock()
        self.pending = 0
        self.rejected = 0

    async def run(self, fn: Callable[..., T], *args: Any, retry_after: int = 5) -> T:
        with self._lock:
            if self.pending >= self.max_pending:
                self.rejected += 1
                raise Busy(f"too many {self.name} jobs at once ({self.pending}, the limit is {self.max_pending}); "
                           f"retry later", retry_after)
            self.pending += 1
        ctx = contextvars.copy_context()
        try:
            future = self._executor.submit(ctx.run, fn, *args)
        except BaseException:
            self._done(None)
            raise
        future.add_done_callback(self._done)
        return await asyncio.wrap_future(future)

    def _done(self, _: Any) -> None:
        with self._lock:
            self.pending -= 1

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


class ResultMemo:
    """The last ``capacity`` finished answers by key (thread-safe): the event loop answers a repeated request from
    here without queueing behind model work. It holds references only (the frames also live in the stage cache)."""

    def __init__(self, capacity: int = 16) -> None:
        self.capacity = capacity
        self._data: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0

    def get(self, key: Hashable) -> Any | None:
        with self._lock:
            value = self._data.get(key)
            if value is not None:
                self._data.move_to_end(key)
                self.hits += 1
            return value

    def peek(self, key: Hashable) -> Any | None:
        """The answer for ``key`` or None, without counting a hit or refreshing it."""
        with self._lock:
            return self._data.get(key)

    def put(self, key: Hashable, value: Any) -> None:
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self.capacity:
                self._data.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


def replayed(result: Any, session: Any) -> Any:
    """A memoised :class:`app.session.PredictResult` as this call's answer: no work done, the session's current
    totals and cache statistics (read without the worker: plain numbers it updates in place)."""
    stats = session.stats()
    totals = stats["totals"]
    zero = {k: ({t: 0 for t in v} if isinstance(v, dict) else 0) for k, v in totals.items()}
    return dataclasses.replace(result, timings={"total": 0.0}, work=zero, totals=totals, cache=dict(stats["cache"]))


class ClientGone:
    """ASGI middleware: gives each HTTP request a :class:`CancelToken` (in :data:`REQUEST_TOKEN`) that fires when
    the client disconnects before the reply is sent. A pump task owns ``receive`` from the start and hands the
    messages to the application; once it sees ``http.disconnect`` every later ``receive`` returns that message.
    Install it inside :class:`app.api.BodySizeLimit` (which has read the bounded body already)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        token = CancelToken()
        reset = REQUEST_TOKEN.set(token)
        messages: asyncio.Queue = asyncio.Queue()
        state = {"finished": False, "gone": None}

        async def pump() -> None:
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    if not state["finished"]:
                        token.cancel()
                    await messages.put(message)
                    return
                await messages.put(message)

        async def wrapped_receive() -> dict:
            if state["gone"] is not None:
                return state["gone"]
            message = await messages.get()
            if message["type"] == "http.disconnect":
                state["gone"] = message
            return message

        task = asyncio.ensure_future(pump())
        try:
            await self.app(scope, wrapped_receive, send)
        finally:
            state["finished"] = True
            REQUEST_TOKEN.reset(reset)
            if not task.done():
                task.cancel()
