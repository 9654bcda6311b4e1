"""The dashboard without a browser (FastAPI's test client on the real PostgreSQL): sign-in and its refusals, the
session cookie's flags, tampering and expiry, CSRF on both forms, tenancy (another tenant's objects are "not
found" pages), the pages' content, the request list's filters and search, and the polled JSON's ETags.

The browser tests (tests/e2e/test_dashboard_browser.py) drive the same pages in Chromium against ``rff serve``."""

from __future__ import annotations

import html
import re
import time

import itsdangerous.timed
import pytest
from fastapi.testclient import TestClient
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz

from service.dashboard.session import CSRF_COOKIE, SESSION_COOKIE, SessionCodec

_TOKEN = re.compile(r'name="csrf_token" value="([^"]+)"')


@pytest.fixture(scope="module")
def world(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    """Tenant A with a dataset, a model and a deletion request with an external ID; tenant B with its own."""
    tmp = tmp_path_factory.mktemp("dashboard")
    with module_database(pg_template, tmp) as settings:
        client, _ = make_client(settings)
        a, b = make_tenant(settings, "dash-a"), make_tenant(settings, "dash-b")
        ds = upload_npz(client, a, tmp, "fleet", ["arm-1/run-1", "arm-1/run-2", "arm-1/run-3"])
        model_id, _ = add_model(settings, a, "arm-policy", ds["latest_version"]["id"], tmp)
        r = client.post("/v1/deletion-requests", headers=a.headers("requester"),
                        json={"trajectory_ids": ["arm-1/run-2"], "reason": "consent withdrawn",
                              "external_id": "DSR-A-0001"})
        assert r.status_code == 202, r.text
        ds_b = upload_npz(client, b, tmp, "other", ["b-1", "b-2"])
        rb = client.post("/v1/deletion-requests", headers=b.headers("requester"),
                         json={"trajectory_ids": ["b-1"], "reason": "r", "external_id": "DSR-B-0001"})
        assert rb.status_code == 202, rb.text
        yield {"client": client, "settings": settings, "a": a, "b": b, "model_id": model_id,
               "request_id": r.json()["request_id"], "job_id": r.json()["jobs"][0]["id"], "ds_b": ds_b}


def _fresh(world) -> TestClient:  # type: ignore[no-untyped-def]
    """A client of the same app with an empty cookie jar, not following redirects."""
    return TestClient(world["client"].app, raise_server_exceptions=False, follow_redirects=False)


def _sign_in(client: TestClient, key: str, next_path: str = ""):  # type: ignore[no-untyped-def]
    form = client.get("/dashboard/sign-in")
    assert form.status_code == 200
    token = _TOKEN.search(form.text).group(1)  # type: ignore[union-attr]
    return client.post("/dashboard/sign-in", data={"api_key": key, "csrf_token": token, "next": next_path})


def _signed_in(world, tenant: str = "a", scope: str = "requester") -> TestClient:  # type: ignore[no-untyped-def]
    client = _fresh(world)
    r = _sign_in(client, world[tenant].keys[scope])
    assert r.status_code == 303, r.text
    return client


def test_no_cookie_redirects_to_sign_in(world) -> None:  # type: ignore[no-untyped-def]
    client = _fresh(world)
    for path in ("/dashboard/requests", f"/dashboard/requests/{world['request_id']}", "/dashboard/models",
                 "/dashboard/audit"):
        r = client.get(path)
        assert r.status_code == 303
        assert r.headers["location"].startswith("/dashboard/sign-in?next=%2Fdashboard%2F")
    polled = client.get(f"/dashboard/api/requests/{world['request_id']}")
    assert polled.status_code == 401 and polled.headers["content-type"] == "application/problem+json"


def test_sign_in_sets_a_signed_http_only_cookie_and_goes_to_next(world) -> None:  # type: ignore[no-untyped-def]
    client = _fresh(world)
    r = _sign_in(client, world["a"].keys["requester"], "/dashboard/models")
    assert r.status_code == 303 and r.headers["location"] == "/dashboard/models"
    cookie = next(v for k, v in r.headers.multi_items() if k == "set-cookie" and v.startswith(SESSION_COOKIE))
    assert "HttpOnly" in cookie and "SameSite=lax" in cookie and "Path=/dashboard" in cookie
    assert world["a"].keys["requester"] not in cookie  # the cookie names the key's row, never the key
    page = client.get("/dashboard/requests")
    assert page.status_code == 200 and "DSR-A-0001" in page.text
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_an_open_redirect_is_refused(world) -> None:  # type: ignore[no-untyped-def]
    r = _sign_in(_fresh(world), world["a"].keys["auditor"], "//evil.example/x")
    assert r.status_code == 303 and r.headers["location"] == "/dashboard/requests"


def test_bad_key_and_wrong_scope_are_refused(world) -> None:  # type: ignore[no-untyped-def]
    client = _fresh(world)
    bad = _sign_in(client, "rff_000000000000_notarealsecretatall")
    assert bad.status_code == 401 and "malformed, unknown or revoked" in bad.text
    assert SESSION_COOKIE not in bad.headers.get("set-cookie", "")
    operator = _sign_in(client, world["a"].keys["operator"])
    assert operator.status_code == 403 and "'auditor' or 'requester'" in html.unescape(operator.text)
    assert client.get("/dashboard/requests").status_code == 303  # still signed out


def test_sign_in_without_csrf_token_is_403(world) -> None:  # type: ignore[no-untyped-def]
    client = _fresh(world)
    client.get("/dashboard/sign-in")  # has the CSRF cookie, but the form field is left out
    r = client.post("/dashboard/sign-in", data={"api_key": world["a"].keys["requester"]})
    assert r.status_code == 403 and "CSRF" in r.text and SESSION_COOKIE not in r.headers.get("set-cookie", "")
    other = _fresh(world)  # a token, but no cookie it belongs to (a cross-site form)
    token = _TOKEN.search(client.get("/dashboard/sign-in").text).group(1)  # type: ignore[union-attr]
    assert other.post("/dashboard/sign-in", data={"api_key": world["a"].keys["requester"],
                                                  "csrf_token": token}).status_code == 403
    assert CSRF_COOKIE in client.cookies


def test_sign_out_needs_its_csrf_token(world) -> None:  # type: ignore[no-untyped-def]
    client = _signed_in(world)
    page = client.get("/dashboard/requests")
    refused = client.post("/dashboard/sign-out", data={})
    assert refused.status_code == 403
    assert client.get("/dashboard/requests").status_code == 200  # still signed in
    token = _TOKEN.search(page.text).group(1)  # type: ignore[union-attr]
    out = client.post("/dashboard/sign-out", data={"csrf_token": token})
    assert out.status_code == 303 and out.headers["location"] == "/dashboard/sign-in"
    assert client.get("/dashboard/requests").status_code == 303


def test_tampered_and_expired_cookies_are_refused(world, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    client = _signed_in(world)
    value = client.cookies[SESSION_COOKIE]
    tampered = value[:-2] + ("AA" if not value.endswith("AA") else "BB")
    client.cookies.set(SESSION_COOKIE, tampered, path="/dashboard")
    assert client.get("/dashboard/requests").status_code == 303

    codec: SessionCodec = world["client"].app.state.rff_dashboard
    from sqlalchemy import select

    from service.db import session_scope
    from service.models import ApiKey  # the requester key's row

    with session_scope(world["settings"]) as s:
        key_id = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == world["a"].id,
                                                   ApiKey.name == "requester")).scalar_one()
    with monkeypatch.context() as m:
        m.setattr(itsdangerous.timed.time, "time", lambda: time.time_ns() / 1e9 - codec.max_age_s - 60)
        old = codec.issue(key_id)
    expired = _fresh(world)
    expired.cookies.set(SESSION_COOKIE, old, path="/dashboard")
    assert expired.get("/dashboard/requests").status_code == 303
    fresh = _fresh(world)
    fresh.cookies.set(SESSION_COOKIE, codec.issue(key_id), path="/dashboard")
    assert fresh.get("/dashboard/requests").status_code == 200


def test_revoking_the_key_ends_its_sessions(world) -> None:  # type: ignore[no-untyped-def]
    client, _ = make_client(world["settings"])
    t = make_tenant(world["settings"])
    session = _fresh(world)
    assert _sign_in(session, t.keys["auditor"]).status_code == 303
    assert session.get("/dashboard/audit").status_code == 200
    keys = client.get("/v1/api-keys", headers=t.headers()).json()["items"]
    auditor = next(k for k in keys if k["scopes"] == ["auditor"])
    assert client.delete(f"/v1/api-keys/{auditor['id']}", headers=t.headers()).status_code in (200, 204)
    assert session.get("/dashboard/audit").status_code == 303


def test_another_tenants_objects_are_not_found(world) -> None:  # type: ignore[no-untyped-def]
    b = _signed_in(world, "b", "auditor")
    for path in (f"/dashboard/requests/{world['request_id']}", f"/dashboard/requests/{world['request_id']}/certificate",
                 f"/dashboard/models/{world['model_id']}", f"/dashboard/jobs/{world['job_id']}/plots/membership.png"):
        r = b.get(path)
        assert r.status_code == 404, (path, r.status_code)
        assert r.headers["content-type"].startswith("text/html") and "Not found" in r.text
    assert b.get(f"/dashboard/api/requests/{world['request_id']}").status_code == 404
    listing = b.get("/dashboard/requests")
    assert "DSR-B-0001" in listing.text and "DSR-A-0001" not in listing.text
    assert "DSR-A-0001" not in b.get("/dashboard/requests", params={"q": "arm-1/run-2"}).text
    where = b.get("/dashboard/trajectories", params={"id": "arm-1/run-2"})
    assert where.status_code == 404  # A's trajectory IDs are unknown to B


def test_request_list_search_filters_and_days_left(world) -> None:  # type: ignore[no-untyped-def]
    a = _signed_in(world)
    by_trajectory = a.get("/dashboard/requests", params={"q": "arm-1/run-2"})
    assert "DSR-A-0001" in by_trajectory.text
    assert "DSR-A-0001" in a.get("/dashboard/requests", params={"q": "DSR-A-0001"}).text
    assert "DSR-A-0001" not in a.get("/dashboard/requests", params={"q": "arm-1/run-3"}).text
    pending = a.get("/dashboard/requests", params={"status": "pending"})
    assert "DSR-A-0001" in pending.text
    assert "DSR-A-0001" not in a.get("/dashboard/requests", params={"status": "completed"}).text
    assert "DSR-A-0001" not in a.get("/dashboard/requests", params={"received_to": "2001-01-01"}).text
    assert "DSR-A-0001" in a.get("/dashboard/requests", params={"received_from": "2001-01-01"}).text
    assert "DSR-A-0001" not in a.get("/dashboard/requests", params={"overdue": "1"}).text
    # a fresh request has a month: the days left are in words, whatever the colour
    assert re.search(r'deadline-ok">\d+ days left<', pending.text)
    assert a.get("/dashboard/requests", params={"status": "nonsense"}).status_code == 422


def test_request_page_and_polled_json_with_etag(world) -> None:  # type: ignore[no-untyped-def]
    a = _signed_in(world)
    page = a.get(f"/dashboard/requests/{world['request_id']}")
    assert page.status_code == 200
    assert "DSR-A-0001" in page.text and "arm-1/run-2" in page.text and world["job_id"][:8] in page.text
    assert f'data-poll-url="/dashboard/api/requests/{world["request_id"]}"' in page.text
    assert "needs a key with the auditor scope" in page.text  # the requester sees no event history
    polled = a.get(f"/dashboard/api/requests/{world['request_id']}")
    assert polled.status_code == 200 and polled.json()["jobs"][0]["id"] == world["job_id"]
    again = a.get(f"/dashboard/api/requests/{world['request_id']}", headers={"If-None-Match": polled.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    auditor = _signed_in(world, "a", "auditor")
    assert "deletion_request.received" in auditor.get(f"/dashboard/requests/{world['request_id']}").text


def test_scope_pages_and_other_pages_render(world) -> None:  # type: ignore[no-untyped-def]
    requester = _signed_in(world)
    audit = requester.get("/dashboard/audit")
    assert audit.status_code == 403 and "'auditor' scope" in html.unescape(audit.text)
    auditor = _signed_in(world, "a", "auditor")
    audit = auditor.get("/dashboard/audit")
    assert audit.status_code == 200 and "Chain verified" in audit.text
    assert "Checkpoint signature verified" in audit.text
    models = auditor.get("/dashboard/models")
    assert models.status_code == 200 and "arm-policy" in models.text
    model = auditor.get(f"/dashboard/models/{world['model_id']}")
    assert model.status_code == 200 and "<svg" in model.text and "production" in model.text
    where = auditor.get("/dashboard/trajectories", params={"id": "arm-1/run-1"})
    assert where.status_code == 200 and "fleet" in where.text and "is still stored" in where.text
    cert = auditor.get(f"/dashboard/requests/{world['request_id']}/certificate")
    assert cert.status_code == 404 and "No certificate has been issued yet" in cert.text
    assert auditor.get("/dashboard/no-such-page").status_code == 404
    assert auditor.get("/dashboard/static/dashboard.css").status_code == 200


@pytest.mark.parametrize(("opendsr", "days_left", "overdue", "expected"), [
    ("in_progress", 20, False, ("ok", "20 days left")),
    ("pending", 9, False, ("amber", "9 days left — soon")),
    ("in_progress", 4, False, ("red", "4 days left — urgent")),
    ("in_progress", 1, False, ("red", "1 day left — urgent")),
    ("in_progress", 0, True, ("overdue", "OVERDUE")),
    ("in_progress", -3, True, ("overdue", "OVERDUE by 3 days")),
    ("completed", None, False, ("closed", "completed")),
])
def test_days_left_has_a_class_and_words(opendsr, days_left, overdue, expected) -> None:  # type: ignore[no-untyped-def]
    from datetime import UTC, datetime
    from types import SimpleNamespace

    from service.dashboard.render import deadline

    out = SimpleNamespace(opendsr_status=opendsr, due_at=datetime.now(UTC), days_left=days_left, overdue=overdue)
    assert deadline(out) == expected  # type: ignore[arg-type]


def test_evidence_pictures_are_served_from_the_artifact_store(world) -> None:  # type: ignore[no-untyped-def]
    """A finished job whose result names plots shows them as images, read through ``service.evidence.read_plot``
    from the artifact store; a named plot whose blob is not a stored PNG, and a name that is no plot, answer 404;
    a job without plots says so."""
    import io

    from matplotlib.figure import Figure
    from sqlalchemy import update

    from service.db import session_scope
    from service.models import Job
    from service.storage import ArtifactStore

    t = make_tenant(world["settings"])
    client, _ = make_client(world["settings"])
    tmp = world["settings"].data_dir
    upload_npz(client, t, tmp, "plots", ["p-1", "p-2", "p-3"])
    jobs = []
    for trajectory in ("p-1", "p-2"):
        r = client.post("/v1/deletion-requests", headers=t.headers("requester"),
                        json={"trajectory_ids": [trajectory], "reason": "r", "external_id": f"DSR-{trajectory}"})
        assert r.status_code == 202, r.text
        jobs.append((r.json()["request_id"], r.json()["jobs"][0]["id"]))
    figure = Figure(figsize=(2, 1))
    figure.add_subplot().plot([0, 1], [0, 1])
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    png = buffer.getvalue()
    digest = ArtifactStore.from_settings(world["settings"]).put_png(png)
    verdict = {"membership": {"verdict": "forgotten", "label": "forgotten (indistinguishable from never seen)",
                              "reason": "r", "test": {"auc": 0.52, "low": 0.44, "high": 0.58, "margin": 0.1,
                                                      "alpha": 0.05, "se": 0.03, "n": 12, "n_holdout": 30,
                                                      "expected_power": 0.7}}}
    (request_id, job_id), (bare_request_id, bare_job_id) = jobs
    with session_scope(world["settings"]) as s:
        s.execute(update(Job).where(Job.id == job_id).values(
            status="succeeded", phase="completed", progress=1.0,
            result={"verdict": verdict, "plots": {"membership": digest, "returns": "1" * 64}}))
        s.execute(update(Job).where(Job.id == bare_job_id).values(
            status="succeeded", phase="completed", progress=1.0, result={"verdict": verdict}))

    session = _fresh(world)
    assert _sign_in(session, t.keys["requester"]).status_code == 303
    pictured = session.get(f"/dashboard/requests/{request_id}")
    assert "forgotten (indistinguishable from never seen)" in pictured.text and "[0.44, 0.58]" in pictured.text
    assert f'src="/dashboard/jobs/{job_id}/plots/membership.png"' in pictured.text
    assert 'alt="membership evidence plot' in pictured.text
    image = session.get(f"/dashboard/jobs/{job_id}/plots/membership.png")
    assert image.status_code == 200 and image.headers["content-type"] == "image/png" and image.content == png
    assert session.get(f"/dashboard/jobs/{job_id}/plots/returns.png").status_code == 404  # named, not stored
    assert session.get(f"/dashboard/jobs/{job_id}/plots/secret.png").status_code == 404  # not a plot name
    bare = session.get(f"/dashboard/requests/{bare_request_id}")
    assert "plots/membership.png" not in bare.text and "No evidence pictures" in bare.text
    other = make_tenant(world["settings"])  # another tenant's picture is not found
    stranger = _fresh(world)
    assert _sign_in(stranger, other.keys["requester"]).status_code == 303
    assert stranger.get(f"/dashboard/jobs/{job_id}/plots/membership.png").status_code == 404


def test_the_request_list_is_paginated(world) -> None:  # type: ignore[no-untyped-def]
    """55 requests: 50 on the first page, newest first, and a next page with the other 5 that keeps the filters."""
    from datetime import timedelta

    from sqlalchemy import select

    from service.db import session_scope
    from service.models import ApiKey, DeletionRequest, utcnow

    t = make_tenant(world["settings"])
    now = utcnow()
    with session_scope(world["settings"]) as s:
        key_id = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == t.id)).scalars().first()
        for i in range(55):
            s.add(DeletionRequest(tenant_id=t.id, api_key_id=key_id, reason="r", method="rff", num_trajectories=1,
                                  external_id=f"PAGE-{i:02d}", created_at=now - timedelta(minutes=55 - i),
                                  received_at=now - timedelta(minutes=55 - i), due_at=now + timedelta(days=30)))
    client = _fresh(world)
    assert _sign_in(client, t.keys["auditor"]).status_code == 303
    first = client.get("/dashboard/requests", params={"received_from": "2001-01-01"})
    ids = re.findall(r">(PAGE-\d\d)</a>", first.text)
    assert len(ids) == 50 and ids[0] == "PAGE-54" and ids[-1] == "PAGE-05"
    link = re.search(r'<a href="([^"]+)" rel="next">', first.text)
    assert link is not None and "received_from=2001-01-01" in html.unescape(link.group(1))
    second = client.get(html.unescape(link.group(1)))
    assert re.findall(r">(PAGE-\d\d)</a>", second.text) == [f"PAGE-{i:02d}" for i in range(4, -1, -1)]
    assert 'rel="next"' not in second.text and "First page" in second.text
