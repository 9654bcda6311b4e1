"""The dashboard's sign-in: an API key (auditor or requester scope) exchanged for a signed, expiring, HTTP-only
session cookie, and the CSRF tokens of its few forms.

Why a cookie and not the key itself in the browser: a page's script never sees the key, and the cookie cannot be
read by script at all (``HttpOnly``). The cookie holds no secret, only *which* key signed in::

    rff_dashboard = itsdangerous.URLSafeTimedSerializer(secret_key, salt="rff-dashboard-session")
                    .dumps({"k": api key ID, "n": random nonce})

signed (HMAC-SHA1 over a key derived from ``RFF_SECRET_KEY`` and the salt, itsdangerous' default) and timestamped:
older than ``dashboard_session_s`` it is refused, as is any byte changed. ``RFF_SECRET_KEY`` is the setting whose
placeholder values production refuses (:mod:`service.settings`), so a production cookie is never signed with a
known key. Every request looks the key row up again, so revoking the key ends its dashboard sessions at once, and
the scopes and tenant are the key's current ones, never the cookie's. ``SameSite=Lax``; ``Secure`` when the page
was served over HTTPS.

CSRF: the sign-out form carries ``HMAC(secret, "csrf" ‖ nonce)`` of the session; the sign-in form (before any
session exists) a token that is also in a short-lived signed cookie (double submit). A POST whose token is missing
or does not match is refused with 403 before anything happens. ``SameSite`` alone would already stop cross-site
POSTs in current browsers; the tokens hold where it does not (older browsers, same-site subdomains).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from sqlalchemy import select
from starlette.requests import Request
from starlette.responses import Response

from service.auth import Principal
from service.db import autocommit_connection
from service.models import ApiKey
from service.settings import Settings

__all__ = ["CSRF_COOKIE", "SESSION_COOKIE", "SIGN_IN_SCOPES", "DashboardSession", "SessionCodec"]

SESSION_COOKIE = "rff_dashboard"
CSRF_COOKIE = "rff_dashboard_csrf"
SIGN_IN_SCOPES = ("auditor", "requester")
"""A key with either (or ``admin``) may sign in; an operator-only key may not (the dashboard is for the people who
answer for requests, not for running the models)."""
_CSRF_COOKIE_S = 3600


@dataclass(frozen=True)
class DashboardSession:
    """A valid session cookie's content: the key that signed in and the session's CSRF nonce."""

    key_id: str
    nonce: str


class SessionCodec:
    """Signs and reads the session cookie and the CSRF tokens under the deployment's secret key."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.max_age_s = settings.dashboard_session_s
        self._session = URLSafeTimedSerializer(settings.secret_key, salt="rff-dashboard-session")
        self._csrf = URLSafeTimedSerializer(settings.secret_key, salt="rff-dashboard-sign-in-csrf")

    # ------------------------------------------------------------------ session cookie
    def issue(self, key_id: str) -> str:
        return self._session.dumps({"k": key_id, "n": secrets.token_urlsafe(16)})

    def read(self, request: Request) -> DashboardSession | None:
        """The request's session, or None when the cookie is missing, altered or expired."""
        raw = request.cookies.get(SESSION_COOKIE)
        if not raw:
            return None
        try:
            data = self._session.loads(raw, max_age=self.max_age_s)
        except (SignatureExpired, BadSignature):
            return None
        if not isinstance(data, dict) or not isinstance(data.get("k"), str) or not isinstance(data.get("n"), str):
            return None
        return DashboardSession(key_id=data["k"], nonce=data["n"])

    def set_cookie(self, response: Response, request: Request, value: str) -> None:
        response.set_cookie(SESSION_COOKIE, value, max_age=self.max_age_s, path="/dashboard", httponly=True,
                            samesite="lax", secure=request.url.scheme == "https")

    @staticmethod
    def clear_cookie(response: Response) -> None:
        response.delete_cookie(SESSION_COOKIE, path="/dashboard")

    # ------------------------------------------------------------------ CSRF
    def session_csrf(self, session: DashboardSession) -> str:
        """The CSRF token of a signed-in session's forms."""
        return hmac.new(self.settings.secret_key.encode(), b"csrf\x00" + session.nonce.encode(),
                        hashlib.sha256).hexdigest()

    def check_session_csrf(self, session: DashboardSession, token: object) -> bool:
        return isinstance(token, str) and hmac.compare_digest(self.session_csrf(session), token)

    def sign_in_csrf(self, request: Request) -> tuple[str, str | None]:
        """The sign-in form's token, and the cookie value to set (None when the request's cookie still holds
        one)."""
        current = self._read_sign_in_cookie(request)
        if current is not None:
            return current, None
        token = secrets.token_urlsafe(24)
        return token, self._csrf.dumps(token)

    def check_sign_in_csrf(self, request: Request, token: object) -> bool:
        current = self._read_sign_in_cookie(request)
        return current is not None and isinstance(token, str) and hmac.compare_digest(current, token)

    def _read_sign_in_cookie(self, request: Request) -> str | None:
        raw = request.cookies.get(CSRF_COOKIE)
        if not raw:
            return None
        try:
            token = self._csrf.loads(raw, max_age=_CSRF_COOKIE_S)
        except (SignatureExpired, BadSignature):
            return None
        return token if isinstance(token, str) else None

    @staticmethod
    def set_sign_in_cookie(response: Response, request: Request, value: str) -> None:
        response.set_cookie(CSRF_COOKIE, value, max_age=_CSRF_COOKIE_S, path="/dashboard", httponly=True,
                            samesite="strict", secure=request.url.scheme == "https")


def principal_of_key(settings: Settings, key_id: str) -> Principal | None:
    """The principal of a key by its ID, now: None when the key is gone or revoked (its sessions end with it)."""
    with autocommit_connection(settings) as conn:
        row = conn.execute(select(ApiKey.id, ApiKey.tenant_id, ApiKey.scopes, ApiKey.revoked_at)
                           .where(ApiKey.id == key_id)).one_or_none()
    if row is None or row.revoked_at is not None:
        return None
    return Principal(key_id=row.id, tenant_id=row.tenant_id, scopes=frozenset(row.scopes))
