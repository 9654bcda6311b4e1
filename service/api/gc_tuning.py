"""Garbage-collector tuning of an API process (``settings.api_gc_gen0_threshold``).

A request allocates thousands of short-lived objects (SQLAlchemy statements and rows, pydantic models, dicts), and
CPython's default collector starts a young-generation pass every 700 net allocations and, every hundred of those,
a full pass over everything alive, the application's startup objects (modules, routes, schemas, the ORM
registry) included. Under load those passes were about a tenth of the API's CPU and the largest single
contributor to its p99 latency.

:func:`tune_gc` does what long-running Python servers commonly do: one collection, then ``gc.freeze()`` (startup
objects move to a permanent generation that no pass walks) and a larger young-generation threshold. Reference
counting still frees every object that is not part of a cycle immediately; only cyclic garbage waits longer.
"""

from __future__ import annotations

import gc
from collections.abc import Callable

__all__ = ["tune_gc"]


def tune_gc(gen0_threshold: int) -> Callable[[], None]:
    """Freeze what is alive now and set the young-generation threshold to ``gen0_threshold`` (0: change nothing).
    Returns the function undoing it (the app's shutdown calls it, so tests building many apps leave the
    interpreter as they found it)."""
    if gen0_threshold <= 0:
        return lambda: None
    before = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(gen0_threshold, *before[1:])

    def restore() -> None:
        gc.unfreeze()
        gc.set_threshold(*before)

    return restore
