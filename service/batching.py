"""Micro-batching: many callers' items handled by one function call in a background thread.

``BatchRunner(handle, ...)`` runs ``threads`` daemon threads (started by :meth:`BatchRunner.start` or the first
submit). :meth:`BatchRunner.submit` queues an item and
returns a :class:`concurrent.futures.Future`; a free thread takes every item waiting (at most ``max_batch``)
and calls ``handle(items)``, which returns one outcome per item: a result, or an exception to raise to that
caller. Nothing waits to fill a batch: under light load a batch is one item (no added latency); under load the
items that arrived while the previous batch ran go together, so per-batch costs (round trips, commits) are paid
once for all of them. An exception escaping ``handle`` fails every item of its batch.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Generic, TypeVar

__all__ = ["BatchRunner"]

T = TypeVar("T")
R = TypeVar("R")

log = logging.getLogger(__name__)

_STOP = object()


class BatchRunner(Generic[T, R]):
    def __init__(self, handle: Callable[[Sequence[T]], Sequence[R | BaseException]], *, max_batch: int,
                 threads: int = 1, name: str = "batch") -> None:
        if max_batch < 1 or threads < 1:
            raise ValueError("max_batch and threads must be at least 1")
        self._handle = handle
        self._max_batch = max_batch
        self._queue: queue.SimpleQueue[tuple[T, Future[R]] | object] = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(threads)]
        self._lock = threading.Lock()
        self._started = self._stopped = False
        self.batches = 0
        self.items = 0

    def start(self) -> None:
        with self._lock:
            if not self._started:
                self._started = True
                for t in self._threads:
                    t.start()

    def submit(self, item: T) -> Future[R]:
        """Queue ``item`` (starting the threads on first use); the future holds its outcome."""
        if self._stopped:
            raise RuntimeError("the batch runner is stopped")
        if not self._started:
            self.start()
        future: Future[R] = Future()
        self._queue.put((item, future))
        return future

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
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            batch = [first]
            stop_after = False
            while len(batch) < self._max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is _STOP:
                    stop_after = True
                    break
                batch.append(nxt)
            self._run_batch(batch)  # type: ignore[arg-type]
            if stop_after:
                return

    def _run_batch(self, batch: list[tuple[T, Future[R]]]) -> None:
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
        for (_, future), outcome in zip(batch, outcomes, strict=True):
            if isinstance(outcome, BaseException):
                future.set_exception(outcome)
            else:
                future.set_result(outcome)
