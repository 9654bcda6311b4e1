"""A short-lived, per-process cache of authenticated API keys, so that a hot route skips the key lookup.

Every request used to look its key up (a query and an HMAC check, on a thread-pool hop). With
``auth_cache_s > 0`` a key that authenticated is remembered for that many seconds, under the SHA-256 of the
presented key (the key itself is not kept). Revoking a key through this process forgets it at once; a key
revoked through *another* API process stops working here within ``auth_cache_s`` — the trade this cache makes,
as a signed-token scheme would with its expiry. ``auth_cache_s = 0`` turns the cache off (every request checks
the database). Unknown or bad keys are never cached, so a key created elsewhere works at once.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict

from service.auth import Principal

__all__ = ["AuthCache"]


class AuthCache:
    def __init__(self, ttl_s: float, max_entries: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._entries: OrderedDict[bytes, tuple[Principal, float]] = OrderedDict()
        self._lock = threading.Lock()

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

    def put(self, raw_key: str, principal: Principal) -> None:
        if self.ttl_s <= 0:
            return
        digest = self._digest(raw_key)
        with self._lock:
            self._entries[digest] = (principal, time.monotonic() + self.ttl_s)
            self._entries.move_to_end(digest)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)

    def forget_key(self, key_id: str) -> None:
        """Drop every entry of the key ``key_id`` (it was revoked)."""
        with self._lock:
            for digest in [d for d, (p, _) in self._entries.items() if p.key_id == key_id]:
                del self._entries[digest]
