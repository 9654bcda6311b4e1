"""RFC 9457 problem details: every error the API answers is ``application/problem+json``.

A problem has ``type`` (a URI naming the kind of problem), ``title`` (the same for every occurrence of that
type), ``status``, ``detail`` (this occurrence, precisely: which IDs, which field), ``instance`` (the request
path) and extension members (``unknown_ids``, ``errors``, ...). Our types are relative URIs
``/problems/<slug>``; ``GET /problems/<slug>`` on the API describes each one (see :data:`PROBLEM_TYPES`).
Plain HTTP errors without a more specific meaning (an unknown route, a wrong method) use ``about:blank``
with the status phrase as title, as RFC 9457 §4.2.1 says.

Route code raises :class:`ProblemError`; the handlers installed by :func:`install_problem_handlers` turn it,
Starlette's ``HTTPException``, FastAPI's validation errors (and its 400 for a body it could not parse), a
database outage and a storage that refuses writes (503), and any unhandled exception into problems.

No problem shows a server path: messages from readers and the file system name the files they failed on
(``/tmp/tmpab12/x/ds/manifest.json: manifest missing``), so every ``detail`` (and each listed error's
``message``) passes through a :class:`PathRedactor` that keeps only the last component
(``…/manifest.json: manifest missing``). It redacts paths under the service's own directories (data dir,
artifact root, temporary dir, code, interpreter, home, working dir) and any absolute path under a usual top-level
directory (``/tmp``, ``/var``, ``/home``, ...), also inside URLs such as ``sqlite:////srv/rff.sqlite3``. A
trajectory ID that looks like such a path is shortened in messages too; the ``unknown_ids``-style members,
which list the caller's own input, are left as they are.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import sys
import tempfile
import uuid
from collections.abc import Iterable, Mapping, Sequence
from http import HTTPStatus
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = [
    "PROBLEM_JSON",
    "PROBLEM_TYPES",
    "ContentTooLarge",
    "PathRedactor",
    "ProblemError",
    "install_problem_handlers",
    "problem_response",
    "problem_type_uri",
    "validation_problem",
]

PROBLEM_JSON = "application/problem+json"

log = logging.getLogger(__name__)

PROBLEM_TYPES: dict[str, tuple[str, str]] = {
    # slug: (title, what it means and what to do)
    "unauthenticated": ("Authentication required",
                        "No API key, or a malformed, unknown or revoked one. Send 'Authorization: Bearer <key>' "
                        "or 'X-API-Key: <key>'."),
    "forbidden": ("Missing scope", "The API key is valid but lacks the scope this operation needs."),
    "not-found": ("Resource not found",
                  "No resource with this ID exists for the caller's tenant (other tenants' resources are "
                  "indistinguishable from missing ones)."),
    "validation-error": ("Request validation failed",
                         "One or more fields of the request are invalid; 'errors' lists each with its location."),
    "malformed-json": ("Malformed JSON body", "The request body is not valid JSON."),
    "content-too-large": ("Content too large",
                          "The request body exceeds the limit of this endpoint ('limit_bytes')."),
    "unknown-trajectories": ("Unknown trajectory IDs",
                             "Some named trajectory IDs are not in any of the tenant's datasets ('unknown_ids', "
                             "'unknown_count')."),
    "already-deleted": ("Trajectories already deleted",
                        "Some named trajectories were already erased by an earlier deletion request ('deleted')."),
    "no-model-holds-trajectories": ("No model holds these trajectories",
                                    "The request names a model whose newest version was not trained on data "
                                    "holding the named trajectories, so there is nothing to unlearn on it (omit "
                                    "model_id to erase every copy)."),
    "data-in-use": ("The data is still in use",
                    "A job still needs the data (pending or running on the dataset), or a model version is trained "
                    "on it ('jobs', 'model_versions'); wait for the jobs, or erase the trajectories with a deletion "
                    "request, which unlearns them from the models."),
    "dataset-deleted": ("Dataset deleted",
                        "Every version of the dataset was purged and its trajectories erased; only keyed hashes "
                        "remain."),
    "trajectory-deleted": ("Trajectory deleted",
                           "The trajectory was erased by a deletion request; only its keyed hash remains."),
    "conflict": ("Conflict", "The request conflicts with the current state of the resource."),
    "job-not-cancellable": ("Job cannot be cancelled", "Only a pending job can be cancelled."),
    "job-not-awaiting-decision": ("Job awaits no decision",
                                  "Only a job in needs_attention takes a decision ('job_status' says its state)."),
    "decision-not-supported": ("Decision not supported",
                               "The job needs attention for a reason accept and retry do not apply to."),
    "version-not-held": ("Version not held", "The run's held model version was already accepted or discarded."),
    "version-held": ("Version held by the utility gate",
                     "A held version goes live only through POST /v1/jobs/{id}/decision with action accept."),
    "base-superseded": ("Base superseded",
                        "The held version's base is no longer the model's current version; retry instead."),
    "line-moved": ("Dataset line moved",
                   "While the decision was pending, another model's request dropped trajectories the base holds; "
                   "the held weights still hold them, so accepting would misstate the data. Retry instead."),
    "extension-out-of-range": ("Deadline extension out of range",
                               "extend_to must be later than the request's current due_at and no later than two "
                               "further months after its window (GDPR Art. 12(3)); 'latest_due_at' says how far."),
    "request-closed": ("Request closed",
                       "The deletion request is completed or cancelled: it has no deadline left to extend."),
    "decision-body-mismatch": ("Decision body does not fit the action",
                               "method and method_config belong to a retry; an accept takes the held run as it is."),
    "retry-unchanged": ("Retry unchanged",
                        "A retry must change the method or the method_config: the same would compute the same "
                        "result."),
    "idempotency-key-in-use": ("Idempotency key in use",
                               "A request with this Idempotency-Key is still being processed; retry later."),
    "idempotency-key-reused": ("Idempotency key reused",
                               "This Idempotency-Key was already used with a different request."),
    "invalid-idempotency-key": ("Invalid Idempotency-Key",
                                "The Idempotency-Key header must be 1 to 255 visible ASCII characters."),
    "invalid-page-token": ("Invalid page token",
                           "The page_token was not issued by this service for this listing, or was altered."),
    "invalid-upload": ("Invalid upload", "The uploaded file could not be read in the declared format."),
    "decoded-too-large": ("Upload decodes to too much",
                          "The uploaded file is within the upload limit, but its arrays would decode to more than "
                          "RFF_MAX_DECODED_BYTES ('limit_bytes'); 'decoded_bytes' says how much its headers declare. "
                          "Nothing was read."),
    "environment-required": ("Environment required",
                             "The uploaded file names no environment (D4RL files never do): send the form field "
                             "env_id with one of 'valid_values'."),
    "unknown-environment": ("Unknown environment",
                            "The env_id given, or the environment the file names, is not a known task suite; "
                            "'valid_values' lists the accepted names."),
    "environment-mismatch": ("Environment mismatch",
                             "The file names one environment and the form field env_id another; they must agree "
                             "(leave env_id out to use the file's)."),
    "callback-destination-refused": ("Callback destination refused",
                                     "A status callback URL breaks a destination rule ('reason'): https only, a "
                                     "host in RFF_WEBHOOK_ALLOWED_HOSTS, and no private, loopback, link-local or "
                                     "multicast address (outside development mode); 'url' names it."),
    "certificate-not-issued": ("Certificate not issued yet",
                               "The deletion certificate is written when the request's job succeeds."),
    "tree-size-out-of-range": ("Tree size out of range",
                               "A tree size must be between 0 and the audit log's current size ('tree_size'), and a "
                               "consistency proof's first size at most its second."),
    "rate-limited": ("Too many requests",
                     "The API key sent more requests than its rate limit allows (RFF_RATE_LIMIT, per key). Wait the "
                     "seconds the Retry-After header (and retry_after_s) gives, then retry; a job's or request's "
                     "status is cheapest polled with If-None-Match (304 while nothing changed)."),
    "service-unavailable": ("Service unavailable", "A dependency (database or broker) is not reachable."),
    "storage-unavailable": ("Artifact store unavailable",
                            "The artifact store refused a write (read-only, full, or not permitted); nothing of the "
                            "request was stored or recorded. Retry later."),
    "internal-error": ("Internal server error",
                       "An unexpected error; it was logged under 'request_id'. Retrying may help."),
    # What a job can end with (stored in the job's ``error`` by the worker, served by GET /v1/jobs/{id}).
    "invalid-job-config": ("Invalid job configuration",
                           "A field of the job's method or training config is unknown or out of range; the detail "
                           "names it. Submit a new request with a valid config."),
    "job-input-rejected": ("The job's inputs were rejected",
                           "rff_core refused the inputs (e.g. a request naming every trajectory the model was "
                           "trained on); the detail says why."),
    "job-error": ("The job failed", "An unexpected error inside the job; nothing was written. The detail names it."),
    "job-timeout": ("The job exceeded its time limit",
                    "The job ran past RFF_JOB_TIME_LIMIT_S (soft limit: 95 %) and was stopped; nothing was written."),
    "job-lease-expired": ("The job's worker stopped too many times",
                          "The worker running the job died RFF_MAX_ATTEMPTS times (killed, out of memory); the job "
                          "is not retried again."),
    "model-has-no-version": ("The model has no version to start from",
                             "Unlearning needs a trained or registered model version."),
    "training-data-purged": ("The model's training data was purged",
                             "The dataset version the model was trained on no longer exists, so it cannot be "
                             "unlearned; retrain it on the current dataset version."),
    "unknown-job-kind": ("Unknown job kind", "The job row names a kind the worker does not run."),
    "model-trained-meanwhile": ("A model was trained on the data meanwhile",
                                "A purge job found a model version trained on the data it was to purge (trained "
                                "after the request was accepted); nothing was purged. A new deletion request "
                                "unlearns it from that model."),
}


_SYSTEM_DIRS = ("app", "data", "dev", "etc", "home", "lib", "media", "mnt", "nix", "opt", "private", "proc", "root",
                "run", "sys", "srv", "tmp", "Users", "usr", "var", "Volumes", "work")
"""Top-level directories whose absolute paths are redacted wherever they appear (besides the service's own)."""
_PATH_TAIL = r"(?:/[^\s'\"`,;:()\[\]{}<>]*)?"


class PathRedactor:
    """Replaces server paths in a message by ``…/<last component>`` (see the module docstring)."""

    def __init__(self, roots: Iterable[str | os.PathLike[str]] = ()) -> None:
        found: set[str] = set()
        for root in roots:
            for form in (os.fspath(root), os.path.realpath(root)):
                form = form.rstrip("/")
                if form.startswith("/") and len(form) > 1:
                    found.add(form)
        alternatives = [re.escape(r) for r in sorted(found, key=len, reverse=True)]
        alternatives.append("/(?:" + "|".join(_SYSTEM_DIRS) + ")(?=/|\\b)")
        # Not inside a relative path or a word ("ds/tmp/x", "a.tmp"); a URL's "sqlite:///" before one is fine.
        self._pattern = re.compile(r"(?<![\w.\-~])(?:" + "|".join(alternatives) + r")(?![\w.\-])" + _PATH_TAIL)

    @classmethod
    def for_service(cls, *extra: str | os.PathLike[str]) -> PathRedactor:
        """The service's own directories (plus ``extra``, e.g. the settings' data dir and artifact root)."""
        roots: list[str | os.PathLike[str]] = [tempfile.gettempdir(), Path(__file__).resolve().parents[1],
                                                sys.prefix, sys.base_prefix, sys.exec_prefix, Path.home(),
                                                Path.cwd(), *extra]
        return cls(roots)

    @staticmethod
    def _shorten(match: re.Match[str]) -> str:
        name = match.group(0).rstrip("/").rsplit("/", 1)[-1]
        return f"…/{name}" if name else "…"

    def __call__(self, text: str) -> str:
        return self._pattern.sub(self._shorten, text)

    def body(self, body: dict[str, Any]) -> dict[str, Any]:
        """A problem body with its ``detail`` and its listed errors' ``message`` redacted."""
        out = dict(body)
        if isinstance(out.get("detail"), str):
            out["detail"] = self(out["detail"])
        errors = out.get("errors")
        if isinstance(errors, list):
            out["errors"] = [{**e, "message": self(e["message"])} if isinstance(e, dict)
                             and isinstance(e.get("message"), str) else e for e in errors]
        return out


def problem_type_uri(slug: str) -> str:
    if slug not in PROBLEM_TYPES:
        raise KeyError(f"unknown problem type {slug!r}")
    return f"/problems/{slug}"


class ProblemError(Exception):
    """Raise from route code to answer with a problem. ``slug`` picks the type (and default title)."""

    def __init__(self, status: int, slug: str, detail: str, *, title: str | None = None,
                 headers: Mapping[str, str] | None = None, **extensions: Any) -> None:
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.title = title or PROBLEM_TYPES[slug][0]
        self.detail = detail
        self.headers = dict(headers or {})
        self.extensions = extensions

    def body(self, instance: str) -> dict[str, Any]:
        return {"type": problem_type_uri(self.slug), "title": self.title, "status": self.status,
                "detail": self.detail, "instance": instance, **self.extensions}


class ContentTooLarge(StarletteHTTPException):
    """A request body past its endpoint's limit (raised while the body streams in; see service.api.limits)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, detail=f"The request body exceeds the limit of {limit} bytes for this endpoint.")
        self.limit = limit


def problem_response(status: int, *, type_: str = "about:blank", title: str | None = None, detail: str,
                     instance: str, headers: Mapping[str, str] | None = None, **extensions: Any) -> JSONResponse:
    """A problem+json response (``title`` defaults to the HTTP status phrase)."""
    body = {"type": type_, "title": title or HTTPStatus(status).phrase, "status": status, "detail": detail,
            "instance": instance, **extensions}
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=dict(headers or {}))


def _loc_pointer(loc: Sequence[Any]) -> str:
    """JSON pointer of a body location (``("body", "a", 0)`` → ``#/a/0``); other locations get none."""
    if not loc or loc[0] != "body":
        return ""
    return "#/" + "/".join(str(p).replace("~", "~0").replace("/", "~1") for p in loc[1:])


def _describe_error(err: Mapping[str, Any]) -> dict[str, Any]:
    loc = list(err.get("loc", ()))
    message = str(err.get("msg", ""))
    if err.get("type") == "value_error":  # pydantic prefixes our validators' messages; the field says enough
        message = message.removeprefix("Value error, ")
    out: dict[str, Any] = {"location": loc, "field": ".".join(str(p) for p in loc[1:]) or str(loc[0] if loc else ""),
                           "message": message, "type": err.get("type", "")}
    pointer = _loc_pointer(loc)
    if pointer:
        out["pointer"] = pointer
    return out


def validation_problem(errors: Sequence[Mapping[str, Any]], instance: str) -> JSONResponse:
    """A 422 listing every invalid field with its location (or a 400 for a body that is not JSON at all)."""
    described = [_describe_error(e) for e in errors]
    json_errors = [e for e in errors if e.get("type") == "json_invalid"]
    if json_errors:
        err = json_errors[0]
        loc = tuple(err.get("loc", ("body",)))
        reason = (err.get("ctx") or {}).get("error", "invalid JSON")
        where = f" at character {loc[-1]}" if len(loc) > 1 else ""
        return problem_response(400, type_=problem_type_uri("malformed-json"), title=PROBLEM_TYPES["malformed-json"][0],
                                detail=f"The request body is not valid JSON: {reason}{where}.",
                                instance=instance, errors=described)
    parts = [f"{d['field'] or d['location']}: {d['message']}" for d in described]
    noun = "field is" if len(described) == 1 else "fields are"
    return problem_response(422, type_=problem_type_uri("validation-error"),
                            title=PROBLEM_TYPES["validation-error"][0],
                            detail=f"{len(described)} {noun} invalid — " + "; ".join(parts), instance=instance,
                            errors=described)


def _instance(request: Request) -> str:
    return request.url.path


def _redacted(request: Request, response: JSONResponse) -> JSONResponse:
    """``response`` with server paths redacted from its problem body (the app's :class:`PathRedactor`)."""
    import json

    redactor: PathRedactor = getattr(request.app.state, "problem_redactor", None) or _DEFAULT_REDACTOR
    body = json.loads(response.body)
    clean = redactor.body(body)
    if clean == body:
        return response
    headers = {k: v for k, v in response.headers.items() if k.lower() not in ("content-length", "content-type")}
    return JSONResponse(clean, status_code=response.status_code, media_type=PROBLEM_JSON, headers=headers)


_DEFAULT_REDACTOR = PathRedactor.for_service()


async def _problem_error_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ProblemError)
    return _redacted(request, JSONResponse(exc.body(_instance(request)), status_code=exc.status,
                                           media_type=PROBLEM_JSON, headers=exc.headers))


_BODY_PARSE_FAILED = "There was an error parsing the body"  # FastAPI's 400 for a JSON body json.loads raised on


def _unparsable_reason(cause: BaseException | None) -> str:
    if isinstance(cause, RecursionError):
        return "it nests arrays and objects too deeply"
    if isinstance(cause, UnicodeDecodeError):
        return f"it is not UTF-8 ({cause.reason})"
    return "it cannot be parsed"


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers on this path (Starlette's 405 names only the first route's)."""
    methods: set[str] = set()
    routes = [*getattr(request.app.state, "problem_routes", ()), *request.app.router.routes]
    for route in routes:
        regex, route_methods = getattr(route, "path_regex", None), getattr(route, "methods", None)
        if regex is not None and route_methods and regex.match(request.url.path):
            methods |= set(route_methods)
    return sorted(methods)


async def _http_exception_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    return _redacted(request, _http_problem(request, exc))


def _http_problem(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    content_type = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if exc.status_code == 400 and exc.detail == _BODY_PARSE_FAILED and content_type.endswith("json"):
        reason = _unparsable_reason(exc.__cause__)
        return problem_response(400, type_=problem_type_uri("malformed-json"),
                                title=PROBLEM_TYPES["malformed-json"][0],
                                detail=f"The request body is not valid JSON: {reason}.", instance=_instance(request),
                                errors=[{"location": ["body"], "field": "", "message": reason,
                                         "type": "json_invalid"}])
    if isinstance(exc, ContentTooLarge):
        return problem_response(413, type_=problem_type_uri("content-too-large"),
                                title=PROBLEM_TYPES["content-too-large"][0], detail=str(exc.detail),
                                instance=_instance(request), limit_bytes=exc.limit)
    status = exc.status_code
    phrase = HTTPStatus(status).phrase
    detail = exc.detail if isinstance(exc.detail, str) and exc.detail != phrase else None
    if status == 404:
        detail = detail or f"No route matches {request.method} {request.url.path}."
    elif status == 405:
        allowed = ", ".join(_allowed_methods(request)) or (exc.headers or {}).get("Allow", "")
        exc.headers = {**(exc.headers or {}), "Allow": allowed}
        detail = detail or f"{request.method} is not allowed on {request.url.path}" + (
            f"; allowed: {allowed}." if allowed else ".")
    elif status == 413:
        detail = detail or "The request body is too large."
    return problem_response(status, detail=detail or phrase, instance=_instance(request), headers=exc.headers)


async def _validation_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return _redacted(request, validation_problem(exc.errors(), _instance(request)))


async def _database_unavailable_handler(request: Request, exc: Exception) -> JSONResponse:
    # A dropped or refused database connection is a dependency outage, not a bug: 503 and the driver's reason.
    log.error("database unavailable on %s %s: %s", request.method, request.url.path, exc)
    return problem_response(503, type_=problem_type_uri("service-unavailable"),
                            title=PROBLEM_TYPES["service-unavailable"][0],
                            detail="The database is not reachable; retry later.", instance=_instance(request),
                            headers={"Retry-After": "5"})


_STORAGE_REFUSALS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT})
"""The errnos of a filesystem that refuses to store (not of a bug, such as a missing file)."""


async def _os_error_handler(request: Request, exc: Exception) -> JSONResponse:
    # The API writes files only to the artifact store (uploads staged there, bundles stored there); every write
    # is before the database commit, so a refused write leaves nothing behind but what the GC collects.
    assert isinstance(exc, OSError)
    if exc.errno not in _STORAGE_REFUSALS:
        return await _unhandled_handler(request, exc)
    log.error("artifact store refused a write on %s %s: %s", request.method, request.url.path, exc)
    return problem_response(503, type_=problem_type_uri("storage-unavailable"),
                            title=PROBLEM_TYPES["storage-unavailable"][0],
                            detail=f"The artifact store cannot be written ({os.strerror(exc.errno or 0)}); nothing "
                                   "of this request was stored. Retry later.",
                            instance=_instance(request), headers={"Retry-After": "30"})


async def _unhandled_handler(request: Request, exc: Exception) -> JSONResponse:
    request_id = str(uuid.uuid4())
    log.error("unhandled error %s on %s %s", request_id, request.method, request.url.path, exc_info=exc)
    return problem_response(500, type_=problem_type_uri("internal-error"), title=PROBLEM_TYPES["internal-error"][0],
                            detail=f"An unexpected error occurred ({type(exc).__name__}); it was logged under "
                                   f"request_id {request_id}.",
                            instance=_instance(request), request_id=request_id)


def install_problem_handlers(app: FastAPI, private_dirs: Iterable[str | os.PathLike[str]] = (),
                             routes: Sequence[Any] = ()) -> None:
    """Route every error class through problem+json (the ``Exception`` handler also covers Starlette's 500), with
    server paths redacted (``private_dirs``: the app's directories, beside :meth:`PathRedactor.for_service`'s).

    ``routes``: the app's routes with their full paths (FastAPI nests included routers), for a 405's ``Allow``.
    """
    app.state.problem_redactor = PathRedactor.for_service(*private_dirs)
    app.state.problem_routes = list(routes)
    app.add_exception_handler(ProblemError, _problem_error_handler)
    app.add_exception_handler(StarletteHTTPException, _http_exception_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(OperationalError, _database_unavailable_handler)
    app.add_exception_handler(OSError, _os_error_handler)
    app.add_exception_handler(Exception, _unhandled_handler)
