"""The compliance dashboard: ``/dashboard``, server-rendered HTML for the people who answer regulators.

Pages (each one reads through the ``/v1`` API's own query functions, with the same tenancy and scopes):

* ``/dashboard/requests`` — deletion requests with days left (amber < 10, red < 5, overdue flagged, all also in
  words), models touched and verdict; filter by status and receipt date, search by external ID or trajectory ID;
* ``/dashboard/requests/{id}`` — its jobs live (phase, progress, ETA, polled with ETags), the verdict with its
  numbers and intervals, the evidence pictures, the event history; ``…/certificate`` downloads the verifiable
  certificate and shows its verification;
* ``/dashboard/trajectories?id=…`` — "where is this ID?";
* ``/dashboard/models`` and ``/dashboard/models/{id}`` — versions, lineage as a graph, alias history;
* ``/dashboard/audit`` — the hash chain's verification and the latest signed checkpoint.

Sign-in takes an API key of auditor or requester scope into a signed session cookie
(:mod:`service.dashboard.session`). Templates and the static CSS/JS are package data: no build step, nothing from
another origin, so the dashboard works offline. :func:`install` adds it to an app.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.dashboard.session import SessionCodec
from service.dashboard.signin import NeedsSignIn
from service.problems import ProblemError
from service.settings import Settings

__all__ = ["PREFIX", "install"]

PREFIX = "/dashboard"
_API = "/dashboard/api/"


def _is_page(request: Request) -> bool:
    path = request.url.path
    return (path == PREFIX or path.startswith(PREFIX + "/")) and not path.startswith(_API)


def install(app: FastAPI, settings: Settings) -> None:
    """Add the dashboard's routes, static files and error pages to ``app`` (after its problem handlers)."""
    from service.dashboard import views
    from service.dashboard.render import page

    app.state.rff_dashboard = SessionCodec(settings)
    app.include_router(views.router)
    static = resources.files("service.dashboard") / "static"
    app.mount(PREFIX + "/static", StaticFiles(directory=str(static)), name="dashboard-static")

    async def needs_sign_in(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, NeedsSignIn)
        return RedirectResponse(exc.location, status_code=303)

    def html_errors(previous: Any) -> Any:
        async def handler(request: Request, exc: Exception) -> Response:
            if not _is_page(request):
                return await previous(request, exc)
            if isinstance(exc, ProblemError):
                status, title, detail = exc.status, "Not found" if exc.status == 404 else exc.title, exc.detail
                headers = {k: v for k, v in exc.headers.items() if k.lower() == "retry-after"}
            elif isinstance(exc, RequestValidationError):
                status, headers, title = 422, {}, "Invalid request"
                detail = "; ".join(f"{'.'.join(str(p) for p in e.get('loc', ())[1:])}: {e.get('msg')}"
                                   for e in exc.errors())
            else:
                assert isinstance(exc, StarletteHTTPException)
                status, headers = exc.status_code, {}
                title = "Not found" if status == 404 else "Error"
                detail = "No such page." if status == 404 else str(exc.detail)
            response = page(request, "error.html", status=status, title=title, detail=detail, signed_in=None)
            response.headers.update(headers)
            return response

        return handler

    app.add_exception_handler(NeedsSignIn, needs_sign_in)
    for kind in (ProblemError, StarletteHTTPException, RequestValidationError):
        app.add_exception_handler(kind, html_errors(app.exception_handlers[kind]))
