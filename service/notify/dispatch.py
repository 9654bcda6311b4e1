"""The dispatcher: sends the deliveries that are due, at least once, with retries and a log of every attempt.

:func:`dispatch_due` (the ``rff.deliver_webhooks`` task, sent by beat every ``webhook_dispatch_interval_s`` and
once when a worker starts) takes due deliveries one at a time::

    claim    (transaction 1) the oldest due ``pending`` delivery, ``FOR UPDATE SKIP LOCKED`` (several dispatchers
             never take the same one); attempts += 1; next_attempt_at = now + claim (2 × timeout + 30 s): if this
             process dies while sending, the delivery is due again then; an attempt row, outcome ``sending``
    send     check the destination again (:mod:`service.notify.destinations`: allow-list, every resolved address)
             and POST the event's stored body to a checked address — the ``Host`` header, the TLS server name and
             the certificate check stay the URL's host (against ``certifi``'s authorities, or
             ``webhook_ca_bundle``'s) —, signed for this attempt (:mod:`service.notify.signing`); no redirects,
             no proxies, the response body is never read
    record   (transaction 2) 2xx → ``delivered``; else, with attempts left, ``retry`` and the next attempt after

             d_n = min(webhook_backoff_max_s, webhook_backoff_base_s · 2^(n−1)),   wait ~ U(d_n / 2, d_n)

             (n = attempts so far; "equal jitter", so receivers that failed together do not retry together);
             after ``webhook_max_attempts`` attempts, ``failed``. A delivery to a deleted endpoint is
             ``abandoned``.

At least once, not exactly once: a crash after the receiver answered and before transaction 2 sends the event
again, with the same ``webhook-id``, which is how the receiver de-duplicates. An attempt cut short that way
stays in the log as ``interrupted``.
"""

from __future__ import annotations

import logging
import random
import ssl
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from typing import Any

import httpx
from sqlalchemy import select, update

from service.db import session_scope
from service.models import WebhookAttempt, WebhookDelivery, WebhookEndpoint, WebhookEvent, utcnow
from service.notify.destinations import Destination, RefusedDestination, Resolver, check, system_resolver
from service.notify.signing import endpoint_secret, request_secret, signed_headers
from service.settings import Settings

__all__ = ["USER_AGENT", "DispatchReport", "backoff_s", "dispatch_due"]

log = logging.getLogger(__name__)

USER_AGENT = "rff-webhooks/1"
_CLAIM_MARGIN_S = 30.0
_ERROR_CHARS = 500

Clock = Callable[[], datetime]


@dataclass
class DispatchReport:
    """Delivery IDs per outcome of one dispatch round."""

    delivered: list[str] = field(default_factory=list)
    retry: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    abandoned: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "counts": {k: len(v) for k, v in asdict(self).items()}}


@dataclass(frozen=True)
class _Claimed:
    delivery_id: str
    attempt_id: str
    attempt: int
    url: str
    message_id: str
    body: str
    secret: str


def backoff_s(settings: Settings, attempts: int, rng: random.Random | None = None) -> float:
    """The wait after the ``attempts``-th failed attempt (the module docstring's d_n with equal jitter)."""
    step = min(settings.webhook_backoff_max_s, settings.webhook_backoff_base_s * 2 ** max(0, attempts - 1))
    return step / 2 + (rng or random).uniform(0, step / 2)


def _claim_one(settings: Settings, now: datetime, report: DispatchReport) -> _Claimed | None:
    with session_scope(settings) as s:
        while True:
            delivery = s.execute(select(WebhookDelivery).where(
                WebhookDelivery.status == "pending", WebhookDelivery.next_attempt_at <= now)
                .order_by(WebhookDelivery.next_attempt_at, WebhookDelivery.id).limit(1)
                .with_for_update(skip_locked=True)).scalar_one_or_none()
            if delivery is None:
                return None
            if delivery.endpoint_id is not None:
                endpoint = s.get(WebhookEndpoint, delivery.endpoint_id)
                if endpoint is None or endpoint.deleted_at is not None:
                    delivery.status, delivery.next_attempt_at = "abandoned", None
                    delivery.last_error = "the webhook endpoint was deleted"
                    report.abandoned.append(delivery.id)
                    s.flush()
                    continue
                secret = endpoint_secret(settings, endpoint.id, endpoint.secret_salt)
            else:
                secret = request_secret(settings, delivery.request_id)
            event = s.get(WebhookEvent, delivery.event_id)
            assert event is not None  # a foreign key
            # An attempt of this delivery still "sending" was cut short: its claim ran out.
            s.execute(update(WebhookAttempt).where(WebhookAttempt.delivery_id == delivery.id,
                                                   WebhookAttempt.outcome == "sending")
                      .values(outcome="interrupted", finished_at=now,
                              error="the dispatcher stopped before recording an answer"))
            delivery.attempts += 1
            delivery.next_attempt_at = now + timedelta(seconds=2 * settings.webhook_timeout_s + _CLAIM_MARGIN_S)
            attempt = WebhookAttempt(delivery_id=delivery.id, attempt=delivery.attempts, started_at=now)
            s.add(attempt)
            s.flush()
            return _Claimed(delivery.id, attempt.id, delivery.attempts, delivery.url, event.id, event.body, secret)


def _post(settings: Settings, destination: Destination, addresses: list[str], body: bytes,
          headers: dict[str, str]) -> int:
    """POST to the first of ``addresses`` that accepts a connection; the status code. Raises ``httpx`` errors."""
    extensions = {"sni_hostname": destination.host} if destination.scheme == "https" else {}
    verify: ssl.SSLContext | bool = True
    if settings.webhook_ca_bundle is not None:
        verify = ssl.create_default_context(cafile=str(settings.webhook_ca_bundle))
    error: httpx.ConnectError | None = None
    with httpx.Client(trust_env=False, follow_redirects=False, timeout=settings.webhook_timeout_s,
                      verify=verify) as client:
        for address in addresses:
            netloc = f"[{address}]" if ":" in address else address
            url = f"{destination.scheme}://{netloc}:{destination.port}{destination.target}"
            try:
                with client.stream("POST", url, content=body, extensions=extensions,
                                   headers={**headers, "Host": destination.host_header}) as response:
                    return response.status_code
            except httpx.ConnectError as exc:
                error = exc
    assert error is not None
    raise error


def _send(settings: Settings, claimed: _Claimed, at: datetime, resolve: Resolver) -> tuple[int | None, str | None]:
    """One attempt: (status code or None, error or None)."""
    try:
        destination, addresses = check(claimed.url, settings, resolve)
    except RefusedDestination as exc:
        return None, f"destination refused: {exc.reason}"
    body = claimed.body.encode()
    headers = {"content-type": "application/json", "user-agent": USER_AGENT,
               **signed_headers(claimed.secret, claimed.message_id, body, at)}
    try:
        status = _post(settings, destination, addresses, body, headers)
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"[:_ERROR_CHARS]
    return status, None if 200 <= status < 300 else f"HTTP {status}"


def _record(settings: Settings, claimed: _Claimed, status: int | None, error: str | None, now: datetime,
            rng: random.Random | None, report: DispatchReport) -> None:
    with session_scope(settings) as s:
        delivery = s.get(WebhookDelivery, claimed.delivery_id, with_for_update=True)
        attempt = s.get(WebhookAttempt, claimed.attempt_id)
        assert delivery is not None and attempt is not None
        attempt.finished_at, attempt.status_code, attempt.error = now, status, error
        current = delivery.attempts == claimed.attempt and delivery.status == "pending"
        if error is None:
            attempt.outcome = "delivered"
            if delivery.status != "delivered":
                delivery.status, delivery.delivered_at, delivery.next_attempt_at = "delivered", now, None
                delivery.last_status_code, delivery.last_error = status, None
            report.delivered.append(delivery.id)
            return
        if not current:  # another dispatcher re-claimed it after our claim ran out: its attempt decides
            attempt.outcome = "retry"
            return
        delivery.last_status_code, delivery.last_error = status, error
        if delivery.attempts >= settings.webhook_max_attempts:
            attempt.outcome = delivery.status = "failed"
            delivery.next_attempt_at = None
            report.failed.append(delivery.id)
            return
        attempt.outcome = "retry"
        delivery.next_attempt_at = attempt.next_attempt_at = now + timedelta(
            seconds=backoff_s(settings, delivery.attempts, rng))
        report.retry.append(delivery.id)


def dispatch_due(settings: Settings, *, clock: Clock = utcnow, resolve: Resolver = system_resolver,
                 limit: int = 1000, rng: random.Random | None = None) -> DispatchReport:
    """Send every delivery due now (at most ``limit`` attempts), as the module docstring says."""
    report = DispatchReport()
    for _ in range(limit):
        claimed = _claim_one(settings, clock(), report)
        if claimed is None:
            break
        status, error = _send(settings, claimed, clock(), resolve)
        if error is not None:
            log.warning("webhook delivery %s (attempt %d, %s): %s", claimed.delivery_id, claimed.attempt,
                        claimed.url, error)
        _record(settings, claimed, status, error, clock(), rng, report)
    if any(asdict(report).values()):
        log.info("webhooks: %s", {k: len(v) for k, v in asdict(report).items()})
    return report
