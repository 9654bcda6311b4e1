"""Signing secrets and Standard Webhooks signatures (the ``standardwebhooks`` package's ``v1`` scheme).

Each delivery carries::

    webhook-id:        msg_<event>         the same on every destination and every retry of one event
    webhook-timestamp: t                   Unix seconds of this attempt
    webhook-signature: v1,<base64 HMAC-SHA256(secret, id "." t "." body)>

A receiver checks it with ``standardwebhooks.Webhook(secret).verify(body, headers)``, which also refuses a
timestamp more than five minutes off (replays).

No secret is stored. Each is derived from the settings' ``secret_key``::

    endpoint secret = whsec_ base64( HMAC-SHA256(secret_key, "rff-webhook-endpoint" 0x00 endpoint_id 0x00 salt) )
    request secret  = whsec_ base64( HMAC-SHA256(secret_key, "rff-status-callback" 0x00 request_id) )

so the database alone signs nothing. An endpoint's secret is shown once, when it is created; its random ``salt``
(kept on the row) makes a re-created endpoint's secret a new one. A request's secret, which signs the callbacks
to its own ``status_callback_urls``, is given in the 202 answer that accepted it. Rotating ``secret_key`` changes
every secret (as it changes the keyed trajectory hashes): keep it stable per deployment.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
from datetime import datetime

from standardwebhooks import Webhook

from service.settings import Settings

__all__ = ["SECRET_PREFIX", "endpoint_secret", "new_salt", "request_secret", "signed_headers"]

SECRET_PREFIX = "whsec_"


def _derive(settings: Settings, *parts: str) -> str:
    message = b"\x00".join(p.encode() for p in parts)
    digest = hmac.new(settings.secret_key.encode(), message, hashlib.sha256).digest()
    return SECRET_PREFIX + base64.b64encode(digest).decode()


def new_salt() -> str:
    return secrets.token_hex(16)


def endpoint_secret(settings: Settings, endpoint_id: str, salt: str) -> str:
    """The signing secret of a webhook endpoint (see the module docstring)."""
    return _derive(settings, "rff-webhook-endpoint", endpoint_id, salt)


def request_secret(settings: Settings, request_id: str) -> str:
    """The signing secret of the callbacks to a deletion request's own ``status_callback_urls``."""
    return _derive(settings, "rff-status-callback", request_id)


def signed_headers(secret: str, message_id: str, body: bytes, at: datetime) -> dict[str, str]:
    """The three Standard Webhooks headers of one attempt sending ``body`` at ``at``."""
    return {"webhook-id": message_id, "webhook-timestamp": str(int(at.timestamp())),
            "webhook-signature": Webhook(secret).sign(message_id, at, body)}
