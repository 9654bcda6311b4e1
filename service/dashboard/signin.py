"""Who is signed in to the dashboard: the FastAPI dependency every page takes, and the page-level scope check.

A page request without a valid session cookie (missing, altered, expired, or its key revoked since) is sent to the
sign-in page with ``next`` set to where it was going (303); the JSON that the request page polls answers 401
instead, as a script cannot follow a sign-in. The key's requests count against its API rate limit like any other.
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlencode

from fastapi import Request
from fastapi.concurrency import run_in_threadpool

from service.auth import Principal
from service.dashboard.session import SIGN_IN_SCOPES, DashboardSession, SessionCodec, principal_of_key
from service.problems import ProblemError

__all__ = ["NeedsSignIn", "SignedIn", "current", "require_page_scope"]


class NeedsSignIn(Exception):
    """Raised by :func:`current` for a page request without a valid session (answered with a redirect)."""

    def __init__(self, location: str) -> None:
        super().__init__(location)
        self.location = location


@dataclass(frozen=True)
class SignedIn:
    """A signed-in dashboard user: the key's principal (current tenant and scopes) and the sign-out CSRF token."""

    principal: Principal
    csrf_token: str

    @property
    def scopes(self) -> list[str]:
        return sorted(self.principal.scopes)


async def current(request: Request) -> SignedIn:
    codec: SessionCodec = request.app.state.rff_dashboard
    state = request.app.state.rff
    session: DashboardSession | None = codec.read(request)
    principal = None if session is None else await run_in_threadpool(principal_of_key, state.settings,
                                                                     session.key_id)
    if session is None or principal is None or not principal.has_any(SIGN_IN_SCOPES):
        if request.url.path.startswith("/dashboard/api/"):
            raise ProblemError(401, "unauthenticated", "Not signed in to the dashboard (or the session expired).")
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise NeedsSignIn("/dashboard/sign-in?" + urlencode({"next": target}))
    route = request.scope.get("route")
    state.rate_limiter.check(principal, getattr(route, "path", request.url.path))
    return SignedIn(principal=principal, csrf_token=codec.session_csrf(session))


def require_page_scope(signed: SignedIn, scope: str, what: str) -> Principal:
    """The principal, when it holds ``scope``; else a 403 page saying which scope the page needs."""
    if not signed.principal.has(scope):
        held = ", ".join(signed.scopes) or "none"
        raise ProblemError(403, "forbidden", f"To {what} the dashboard needs a key with the {scope!r} scope (or "
                                             f"'admin'); this key has: {held}.", required_scopes=[scope, "admin"])
    return signed.principal
