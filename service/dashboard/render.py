"""Rendering helpers of the dashboard: the Jinja2 environment (templates shipped in the package, autoescaped),
the page response with its security headers, and the small presentation rules the templates share.

Days left, readable without colour: each deadline is a CSS class *and* a text, so the table says "3 days left —
urgent" whatever the screen shows:

    ===============================  ===========  =============================
    the request                      class        text
    ===============================  ===========  =============================
    closed (completed / cancelled)   ``closed``   its OpenDSR status
    open, no due date                ``none``     "no deadline"
    open, past due_at                ``overdue``  "OVERDUE by N days" ("OVERDUE" in its first day)
    open, days_left < 5              ``red``      "N days left — urgent"
    open, days_left < 10             ``amber``    "N days left — soon"
    open, otherwise                  ``ok``       "N days left"
    ===============================  ===========  =============================
"""

from __future__ import annotations

import math
from datetime import datetime
from importlib import resources
from typing import Any

from fastapi import Request
from fastapi.responses import HTMLResponse
from jinja2 import Environment, FileSystemLoader, StrictUndefined, select_autoescape

from service.api.schemas import DeletionRequestOut, JobOut
from service.dashboard import svg
from service.evidence import plot_digests

__all__ = ["SECURITY_HEADERS", "deadline", "environment", "flatten", "job_live", "outcome", "page"]

AMBER_DAYS = 10
RED_DAYS = 5

SECURITY_HEADERS = {
    # Everything is served from here: no inline script, no CDN, no frame.
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
                               "frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}


def deadline(out: DeletionRequestOut) -> tuple[str, str]:
    """(CSS class, text) of a request's deadline (module docstring)."""
    if out.opendsr_status in ("completed", "cancelled"):
        return "closed", out.opendsr_status
    if out.due_at is None or out.days_left is None:
        return "none", "no deadline"
    days = out.days_left
    if out.overdue:
        late = -days
        return "overdue", "OVERDUE" if late == 0 else f"OVERDUE by {late} day{'s' if late != 1 else ''}"
    plural = "s" if days != 1 else ""
    if days < RED_DAYS:
        return "red", f"{days} day{plural} left — urgent"
    if days < AMBER_DAYS:
        return "amber", f"{days} day{plural} left — soon"
    return "ok", f"{days} day{plural} left"


def eta_text(eta_s: float | None, status: str) -> str:
    if status not in ("pending", "running"):
        return "—"
    if eta_s is None:
        return "estimating…"
    seconds = max(0, round(eta_s))
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


def job_live(job: JobOut) -> dict[str, Any]:
    """The few fields of a job that the request page shows and updates (rendered, and polled as JSON)."""
    return {"id": job.id, "status": job.status, "phase": job.phase, "progress_percent": job.progress_percent,
            "eta": eta_text(job.eta_s, job.status)}


def number(value: Any) -> str:
    """A number for people: integers as they are, other numbers to 4 significant digits."""
    if isinstance(value, bool) or value is None:
        return {True: "yes", False: "no", None: "—"}[value]
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4g}"
    return str(value)


def flatten(value: Any, prefix: str = "", depth: int = 0) -> list[tuple[str, str]]:
    """A nested result as (dotted name, text) rows; lists of scalars joined, deep lists summarised."""
    if isinstance(value, dict):
        rows: list[tuple[str, str]] = []
        for key, item in value.items():
            rows += flatten(item, f"{prefix}.{key}" if prefix else str(key), depth + 1)
        return rows
    if isinstance(value, list):
        if all(not isinstance(v, dict | list) for v in value):
            shown = ", ".join(number(v) for v in value[:12])
            return [(prefix, f"[{shown}{', …' if len(value) > 12 else ''}]")]
        if depth > 4:
            return [(prefix, f"{len(value)} items")]
        rows = []
        for i, item in enumerate(value[:20]):
            rows += flatten(item, f"{prefix}[{i}]", depth + 1)
        return rows
    return [(prefix, number(value))]


def outcome(job: JobOut) -> dict[str, Any]:
    """What the request page shows of a finished job's result: the verdict's headline, its numbers and intervals,
    the controls and utility gate, and which evidence plots exist (:func:`service.evidence.plot_digests`)."""
    result = job.result or {}
    verdict = result.get("verdict") if isinstance(result.get("verdict"), dict) else {}
    membership = verdict.get("membership") if isinstance(verdict.get("membership"), dict) else None
    test = (membership or {}).get("test") or {}
    power = (membership or {}).get("power") or {}
    numbers: list[tuple[str, str]] = []
    picture = None
    if test:
        margin = float(test.get("margin", 0.0))
        numbers += [
            ("AUC of D_f against held-out (after)", number(test.get("auc"))),
            (f"TOST interval (level {1 - 2 * float(test.get('alpha', 0.05)):.2f})",
             f"[{number(test.get('low'))}, {number(test.get('high'))}]"),
            ("equivalence band (0.5 ± δ)", f"[{number(0.5 - margin)}, {number(0.5 + margin)}]"),
            ("standard error (max of DeLong, SE₀)", number(test.get("se"))),
            ("D_f trajectories / held-out", f"{number(test.get('n'))} / {number(test.get('n_holdout'))}"),
            ("expected power were D_f never seen", number(test.get("expected_power"))),
        ]
        if all(isinstance(test.get(k), int | float) for k in ("low", "high", "auc")):
            picture = svg.interval_svg(float(test["low"]), float(test["high"]), float(test["auc"]), margin)
    if power:
        numbers.append(("power control on the model before", "passed" if power.get("passed") else "FAILED"))
        if power.get("auc") is not None:
            numbers.append(("AUC of members against held-out (before)", number(power.get("auc"))))
        if isinstance(power.get("ci"), list) and len(power["ci"]) == 2:
            numbers.append(("its bootstrap 95 % interval", f"[{number(power['ci'][0])}, {number(power['ci'][1])}]"))
    controls = {k: v for k, v in verdict.items() if "control" in k}
    rest = {k: v for k, v in verdict.items() if k != "membership" and "control" not in k}
    return {"job": job, "headline": (membership or {}).get("label") or verdict.get("reason") or "no verdict",
            "decision": (membership or {}).get("verdict"), "reason": (membership or {}).get("reason"),
            "numbers": numbers, "interval_svg": picture, "controls": flatten(controls), "other": flatten(rest),
            "plots": list(plot_digests(result))}


def _when(value: datetime | str | None) -> str:
    if value is None:
        return "—"
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    return value.strftime("%Y-%m-%d %H:%M UTC")


def _day(value: datetime | None) -> str:
    return "—" if value is None else value.strftime("%Y-%m-%d")


def _short(value: str | None, n: int = 8) -> str:
    return "—" if not value else (value if len(value) <= n + 1 else value[:n] + "…")


def environment() -> Environment:
    directory = resources.files("service.dashboard") / "templates"
    env = Environment(loader=FileSystemLoader(str(directory)), autoescape=select_autoescape(["html"]),
                      undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters.update(when=_when, day=_day, short=_short, number=number)
    return env


_ENV: Environment | None = None


def page(request: Request, template: str, *, status: int = 200, **context: Any) -> HTMLResponse:
    """A rendered page with the dashboard's security headers."""
    global _ENV
    if _ENV is None:
        _ENV = environment()
    html = _ENV.get_template(template).render(request=request, path=request.url.path, **context)
    return HTMLResponse(html, status_code=status, headers=SECURITY_HEADERS)
