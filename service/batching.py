"""Micro-batching: many callers' items handled by one function call in a background thread.

``BatchRunner(handle, ...)`` runs ``threads`` daemon threads (started by :meth:`BatchRunner.start` or the first
submit). :meth:`BatchRunner.submit` queues an item and returns a :class:`concurrent.futures.Future`; ``await``
:meth:`BatchRunner.run` does the same from a coroutine. A free thread takes every item waiting (at most
``max_batch``) and calls ``handle(items)``, which returns one outcome per item: a result, or an exception to raise
to that caller. The items that arrived while the previous batch ran go together, so per-batch costs (round trips,
commits) are paid once for all of them. An exception escaping ``handle`` fails every item of its batch.

**Linger.** While it is busy (its previous batch held more than one item), a thread waits up to ``linger_s`` after
the first item for more to arrive before it runs the batch. Without it, a thread finishing a batch finds only the
few requests the event loop has parsed meanwhile (the loop and the thread share one GIL) and runs small batches:
with two API processes on two cores, 1 ms of linger took the deletion-request load (wrk, 32 connections) from 522
to 653–681 req/s and its API CPU per request from 2.2 to 1.7 ms. An idle thread (previous batch of one) does not
wait: a lone request gets no added latency.

**After the answers.** ``after_batch(items, outcomes)``, when given, runs on the batch's thread once the callers
have their outcomes (the coroutines' wake-up is queued first): work the callers need not wait for, such as the
intake's enqueue of the jobs it committed. Its exceptions are logged, never given to callers, whose answers are
out.

Coroutines waiting in :meth:`BatchRunner.run` are woken once per batch and event loop (one
``call_soon_threadsafe`` settling all of that loop's items), not once per item: each thread-safe wake-up writes to
the loop's self-pipe and costs the loop a select round.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

__all__ = ["BatchRunner"]

T = TypeVar("T")
R = TypeVar("R")

log = logging.getLogger(__name__)

_STOP = object()


@dataclass(frozen=True)
class _Awaiting:
    """Where the outcome of an item submitted by :meth:`BatchRunner.run` goes."""

    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[Any]


def _settle(pairs: list[tuple[asyncio.Future[Any], Any]]) -> None:
    # In the loop's thread. A caller that gave up (cancelled) simply gets nothing.
    for future, outcome in pairs:
        if future.cancelled():
            continue
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)


class BatchRunner(Generic[T, R]):
    def __init__(self, handle: Callable[[Sequence[T]], Sequence[R | BaseException]], *, max_batch: int,
                 threads: int = 1, linger_s: float = 0.0, name: str = "batch",
                 after_batch: Callable[[Sequence[T], Sequence[R | BaseException]], None] | None = None) -> None:
        if max_batch < 1 or threads < 1:
            raise ValueError("max_batch and threads must be at least 1")
        if linger_s < 0:
            raise ValueError("linger_s must not be negative")
        self._linger_s = linger_s
        self._handle = handle
        self._after_batch = after_batch
        self._max_batch = max_batch
        self._queue: queue.SimpleQueue[tuple[T, Future[R] | _Awaiting] | object] = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(threads)]
        self._lock = threading.Lock()
        self._started = self._stopped = False
        self.batches = 0
        self.items = 0
        self._done = threading.Condition()
        self._submitted = self._finished = 0  # items; finished counts after after_batch

    def start(self) -> None:
        with self._lock:
            if not self._started:
                self._started = True
                for t in self._threads:
                    t.start()

    def submit(self, item: T) -> Future[R]:
        """Queue ``item`` (starting the threads on first use); the future holds its outcome."""
        future: Future[R] = Future()
        self._put(item, future)
        return future

    async def run(self, item: T) -> R:
        """Queue ``item`` and wait for its outcome without blocking the event loop."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[R] = loop.create_future()
        self._put(item, _Awaiting(loop, future))
        return await future

    def _put(self, item: T, sink: Future[R] | _Awaiting) -> None:
        if self._stopped:
            raise RuntimeError("the batch runner is stopped")
        if not self._started:
            self.start()
        with self._done:
            self._submitted += 1
        self._queue.put((item, sink))

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Wait until every item submitted before this call is handled, its ``after_batch`` included; False if
        ``timeout`` passed first."""
        with self._done:
            target = self._submitted
            return self._done.wait_for(lambda: self._finished >= target, timeout)

    def stop(self, timeout: float = 30.0) -> None:
        """Handle what is queued, then end the threads."""
        with self._lock:
            if not self._started or self._stopped:
                return
            self._stopped = True
        for _ in self._threads:
            self._queue.put(_STOP)
        for t in self._threads:
            t.join(timeout)

    def _run(self) -> None:
        busy = False  # the previous batch held more than one item
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            batch = [first]
            stop_after = False
            deadline = time.monotonic() + (self._linger_s if busy else 0.0)
            while len(batch) < self._max_batch:
                left = deadline - time.monotonic()
                try:
                    nxt = self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is _STOP:
                    stop_after = True
                    break
                batch.append(nxt)
            busy = len(batch) > 1
            self._run_batch(batch)  # type: ignore[arg-type]
            if stop_after:
                return

    def _run_batch(self, batch: list[tuple[T, Future[R] | _Awaiting]]) -> None:
        items = [item for item, _ in batch]
        try:
            outcomes = list(self._handle(items))
            if len(outcomes) != len(items):
                raise RuntimeError(f"the batch handler returned {len(outcomes)} outcomes for {len(items)} items")
        except BaseException as exc:  # the callers get it
            log.exception("batch of %d failed", len(items))
            outcomes = [exc] * len(items)
        self.batches += 1
        self.items += len(items)
        by_loop: dict[asyncio.AbstractEventLoop, list[tuple[asyncio.Future[Any], Any]]] = {}
        for (_, sink), outcome in zip(batch, outcomes, strict=True):
            if isinstance(sink, _Awaiting):
                by_loop.setdefault(sink.loop, []).append((sink.future, outcome))
            elif isinstance(outcome, BaseException):
                sink.set_exception(outcome)
            else:
                sink.set_result(outcome)
        for loop, pairs in by_loop.items():
            try:
                loop.call_soon_threadsafe(_settle, pairs)
            except RuntimeError:  # the loop is closed: nobody is waiting any more
                log.warning("dropped %d outcome(s) for a closed event loop", len(pairs))
        if self._after_batch is not None:
            try:
                self._after_batch(items, outcomes)
            except Exception:  # the callers have their answers; nothing to give it to
                log.exception("after_batch failed for a batch of %d", len(items))
        with self._done:
            self._finished += len(items)
            self._done.notify_all()
