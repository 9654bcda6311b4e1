"""Per-API-key rate limits, counted by the ``limits`` library: 429 ``rate-limited`` problems with ``Retry-After``.

Every request that presents a valid key is one hit on each of the key's limits (``RFF_RATE_LIMIT``, e.g.
``100/second;3000/minute``), checked right after authentication (:func:`service.api.deps.get_principal`), so an
unknown or forged key never spends a real key's allowance, and the endpoints that need no key (``/healthz``,
``/readyz``, ``/metrics``, ``/problems/{slug}``, the OpenAPI document) are never limited. The first limit a hit
exceeds answers 429 with the seconds until the key's window lets one more request through (``Retry-After`` and
``retry_after_s``, at least 1) and the limit it exceeded; ``rff_rate_limited_total{route}`` counts them.

The counters live where ``Settings.resolved_rate_limit_storage_url`` says: the deployment's Redis in production
(every API process on every machine shares a key's counters: one Lua script call per limit and request), and
in-process memory in the embedded default (each API process counts on its own). The check runs on the event loop
with the synchronous Redis client (a thread-pool hop would cost more than the round trip) under short socket
timeouts.

**Fail open.** When the counters cannot be reached, the request goes through uncounted (a limiter outage must not
take the API down with it): the error is logged and counted (``rff_rate_limiter_errors_total``), and for
:data:`BACKOFF_S` seconds the process does not try the storage again, so only one request per period waits out a
timeout.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

from limits import RateLimitItem, parse_many
from limits.errors import StorageError
from limits.storage import Storage, storage_from_string
from limits.strategies import (
    FixedWindowRateLimiter,
    MovingWindowRateLimiter,
    RateLimiter,
    SlidingWindowCounterRateLimiter,
)

from service.auth import Principal
from service.metrics import Metrics
from service.problems import ProblemError
from service.settings import Settings

__all__ = ["BACKOFF_S", "KeyRateLimiter"]

log = logging.getLogger(__name__)

BACKOFF_S = 5.0
"""After the counters' storage failed, how long a process lets requests through without trying it again."""
_SOCKET_TIMEOUT_S = 0.25
"""Redis connect and read timeout of the limiter: a stalled Redis holds one request (and the event loop) this long
at most, once per :data:`BACKOFF_S`."""
_STRATEGIES: dict[str, type[RateLimiter]] = {"sliding-window-counter": SlidingWindowCounterRateLimiter,
                                            "fixed-window": FixedWindowRateLimiter,
                                            "moving-window": MovingWindowRateLimiter}
_NAMESPACE = "rff-key"


def _storage(url: str) -> Storage:
    options: dict[str, Any] = {}
    if url.startswith(("redis", "rediss")):
        options = {"socket_timeout": _SOCKET_TIMEOUT_S, "socket_connect_timeout": _SOCKET_TIMEOUT_S}
    return storage_from_string(url, wrap_exceptions=True, **options)


def _describe(item: RateLimitItem) -> str:
    """``100 per 1 second`` → ``100/second``; ``10 per 5 minutes`` → ``10 per 5 minutes``."""
    unit = item.GRANULARITY.name
    return f"{item.amount}/{unit}" if item.multiples == 1 else f"{item.amount} per {item.multiples} {unit}s"


class KeyRateLimiter:
    """The limits of ``settings`` applied to each API key, with the app's ``metrics`` counting refusals."""

    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.items: list[RateLimitItem] = parse_many(settings.rate_limit) if settings.rate_limit_enabled else []
        self.storage_url = settings.resolved_rate_limit_storage_url
        self.metrics = metrics
        self._strategy: RateLimiter | None = None
        self._strategy_kind = _STRATEGIES[settings.rate_limit_strategy]
        self._lock = threading.Lock()
        self._down_until = 0.0

    @property
    def enabled(self) -> bool:
        return bool(self.items)

    @property
    def strategy(self) -> RateLimiter:
        # Built on first use: an app whose Redis is down still starts (and answers /healthz).
        if self._strategy is None:
            with self._lock:
                if self._strategy is None:
                    self._strategy = self._strategy_kind(_storage(self.storage_url))
        return self._strategy

    def check(self, principal: Principal, route: str) -> None:
        """One hit on each limit of ``principal``'s key; a :class:`ProblemError` 429 at the first one exceeded."""
        if not self.items or time.monotonic() < self._down_until:
            return
        try:
            for item in self.items:
                if not self.strategy.hit(item, _NAMESPACE, principal.key_id):
                    raise self._refusal(item, principal, route)
        except StorageError as exc:
            self._down_until = time.monotonic() + BACKOFF_S
            self.metrics.rate_limiter_errors.inc()
            log.warning("rate limiter: %s unreachable, requests pass unlimited for %.0f s: %s",
                        self.storage_url.split("@")[-1], BACKOFF_S, exc.storage_error)

    def _refusal(self, item: RateLimitItem, principal: Principal, route: str) -> ProblemError:
        try:
            reset_at = self.strategy.get_window_stats(item, _NAMESPACE, principal.key_id).reset_time
            retry_after = max(1, math.ceil(reset_at - time.time()))
        except StorageError:
            retry_after = item.get_expiry()
        self.metrics.rate_limited.labels(route).inc()
        limit = _describe(item)
        return ProblemError(429, "rate-limited",
                            f"API key {principal.key_id} exceeded its rate limit of {limit}; retry in {retry_after} s.",
                            headers={"Retry-After": str(retry_after)}, limit=limit, retry_after_s=retry_after)
