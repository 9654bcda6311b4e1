"""A short-lived, per-process cache of authenticated API keys, so that a hot route skips the key lookup.

Every request used to look its key up (a query and an HMAC check, on a thread-pool hop). With
``auth_cache_s > 0`` a key that authenticated is remembered for that many seconds, under the SHA-256 of the
presented key (the key itself is not kept). Revoking a key through this process forgets it at once; a key
revoked through *another* API process stops working here within ``auth_cache_s`` — the trade this cache makes,
as a signed-token scheme would with its expiry. ``auth_cache_s = 0`` turns the cache off (every request checks
the database). Unknown or bad keys are never cached, so a key created elsewhere works at once.

**One lookup per key at a time** (:meth:`AuthCache.get_or_load`): under load, a hot key's entry expiring sent
every request that arrived before the first lookup finished to its own thread-pool hop and query (12 at a time per
process at 24 connections, every ``auth_cache_s``); they now wait for the first one's. A lookup that began before
:meth:`AuthCache.forget_key` is not cached, and a request after it starts a lookup of its own. With
``auth_cache_s = 0`` every request still does its own lookup.
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable

from service.auth import Principal

__all__ = ["AuthCache"]


class AuthCache:
    def __init__(self, ttl_s: float, max_entries: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._entries: OrderedDict[bytes, tuple[Principal, float]] = OrderedDict()
        self._lock = threading.Lock()
        # Per event loop: a task can be awaited only from its own (a test client runs each request in a loop of its
        # own; uvicorn has one per process).
        self._loading: dict[tuple[asyncio.AbstractEventLoop, bytes], asyncio.Task[Principal | None]] = {}
        self._generation = 0  # bumped by forget_key: a lookup begun before it is not cached

    @staticmethod
    def _digest(raw_key: str) -> bytes:
        return hashlib.sha256(raw_key.encode()).digest()

    def get(self, raw_key: str) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        digest = self._digest(raw_key)
        with self._lock:
            entry = self._entries.get(digest)
            if entry is None:
                return None
            if entry[1] < time.monotonic():
                del self._entries[digest]
                return None
            return entry[0]

    def _store(self, digest: bytes, principal: Principal) -> None:
        # Under self._lock.
        self._entries[digest] = (principal, time.monotonic() + self.ttl_s)
        self._entries.move_to_end(digest)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)

    async def get_or_load(self, raw_key: str, load: Callable[[], Awaitable[Principal | None]]) -> Principal | None:
        """The principal cached for ``raw_key``, else the result of ``await load()`` (cached when not None), one
        ``load`` per key and event loop at a time: callers that miss meanwhile wait for it."""
        hit = self.get(raw_key)
        if hit is not None:
            return hit
        if self.ttl_s <= 0:
            return await load()
        digest = self._digest(raw_key)
        slot = (asyncio.get_running_loop(), digest)
        with self._lock:
            pending = self._loading.get(slot)
            if pending is None:
                pending = self._loading[slot] = asyncio.ensure_future(self._load(slot, load, self._generation))
        # Shielded: a caller that gives up (its client went away) does not cancel the others' lookup.
        return await asyncio.shield(pending)

    async def _load(self, slot: tuple[asyncio.AbstractEventLoop, bytes],
                    load: Callable[[], Awaitable[Principal | None]], generation: int) -> Principal | None:
        principal = None
        try:
            principal = await load()
        finally:
            # One critical section: no caller can miss both the finished lookup and its cached answer.
            with self._lock:
                if self._loading.get(slot) is asyncio.current_task():
                    del self._loading[slot]
                if principal is not None and generation == self._generation:
                    self._store(slot[1], principal)
        return principal

    def forget_key(self, key_id: str) -> None:
        """Drop every entry of the key ``key_id`` (it was revoked)."""
        with self._lock:
            for digest in [d for d, (p, _) in self._entries.items() if p.key_id == key_id]:
                del self._entries[digest]
            self._generation += 1
            self._loading.clear()  # later callers look the key up afresh
