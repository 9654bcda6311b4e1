"""The audit API: events filtered by model, request and trajectory (matched by keyed hash, never the raw ID),
paginated by seq; chain verification reporting the first tampered row."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from sqlalchemy import text
from test_api_support import add_model, make_client, make_tenant, upload_npz

from service.audit_log import TENANT_BREAK_REASON, verify_chain
from service.db import session_scope
from service.security import trajectory_key


@pytest.fixture
def env(pg_settings, tmp_path):  # type: ignore[no-untyped-def]
    """Own database: the tamper test edits the (global) chain."""
    client, _ = make_client(pg_settings)
    tenant = make_tenant(pg_settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["t1", "t2", "t3"])
    model_id, _ = add_model(pg_settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                    json={"trajectory_ids": ["t2"], "reason": "r"})
    assert r.status_code == 202
    return {"client": client, "tenant": tenant, "settings": pg_settings, "ds": ds, "model_id": model_id,
            "request_id": r.json()["request_id"], "job_id": r.json()["jobs"][0]["id"]}


def _events(env, query: str = "") -> list[dict]:  # type: ignore[no-untyped-def]
    r = env["client"].get(f"/v1/audit-events{query}", headers=env["tenant"].headers("auditor"))
    assert r.status_code == 200, r.text
    return r.json()["items"]


def test_filters(env) -> None:  # type: ignore[no-untyped-def]
    everything = _events(env, "?page_size=500")
    assert [e["seq"] for e in everything] == sorted(e["seq"] for e in everything)
    by_request = _events(env, f"?request_id={env['request_id']}")
    assert [e["event_type"] for e in by_request] == ["deletion_request.received", "job.created"]
    by_model = {e["event_type"] for e in _events(env, f"?model_id={env['model_id']}")}
    assert {"model.version_created", "model.alias_moved", "job.created"} <= by_model
    by_traj = _events(env, "?trajectory_id=t2")
    key = trajectory_key(env["settings"].secret_key, env["ds"]["id"], "t2")
    assert [e["event_type"] for e in by_traj] == ["deletion_request.received"] and by_traj[0]["trajectory_keys"] == [
        key]
    assert _events(env, "?trajectory_id=t1") == []  # never named in any event
    assert [e["job_id"] for e in _events(env, "?event_type=job.created")] == [env["job_id"]]


def test_pagination_by_seq(env) -> None:  # type: ignore[no-untyped-def]
    h = env["tenant"].headers("auditor")
    seen, token = [], ""
    while True:
        page = env["client"].get(f"/v1/audit-events?page_size=2&page_token={token}", headers=h).json()
        seen += [e["seq"] for e in page["items"]]
        token = page["next_page_token"]
        if not token:
            break
    assert seen == [e["seq"] for e in _events(env, "?page_size=500")] and len(seen) > 4


def test_verify_reports_the_first_bad_row(env) -> None:  # type: ignore[no-untyped-def]
    h = env["tenant"].headers("auditor")
    ok = env["client"].get("/v1/audit/verify", headers=h).json()
    assert ok["ok"] is True and ok["first_bad_seq"] is None and ok["checked"] == ok["head_seq"] > 0
    target = _events(env, f"?request_id={env['request_id']}")[0]["seq"]
    with session_scope(env["settings"]) as s:  # an attacker with the owner's rights switches the trigger off
        s.execute(text("ALTER TABLE audit_events DISABLE TRIGGER audit_events_append_only"))
        s.execute(text("UPDATE audit_events SET actor = 'key:someone-else' WHERE seq = :seq"), {"seq": target})
        s.execute(text("ALTER TABLE audit_events ENABLE TRIGGER audit_events_append_only"))
    bad = env["client"].get("/v1/audit/verify", headers=h).json()
    assert bad["ok"] is False and bad["first_bad_seq"] == target
    assert bad["reason"] == f"row {target}: contents do not match its hash"


def test_verify_shows_each_tenant_only_its_share(env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Two tenants on one chain: each sees its own newest event as the head and its own event count, never the
    global head; a break in the other tenant's events is reported as a break, without its place. The
    deployment's operator sees the global figures with ``rff-service verify-audit``."""
    client, settings, a = env["client"], env["settings"], env["tenant"]
    b = make_tenant(settings)  # B's events come after all of A's so far
    upload_npz(client, a, tmp_path, "more", ["u1"])  # …and A's newest is after B's
    with session_scope(settings) as s:
        glob = verify_chain(s)
    assert glob.ok
    own = {t.id: _events({**env, "tenant": t}, "?page_size=500") for t in (a, b)}
    for tenant in (a, b):
        for scope in ("auditor", "admin"):
            view = client.get("/v1/audit/verify", headers=tenant.headers(scope)).json()
            newest = own[tenant.id][-1]
            assert view == {"ok": True, "checked": len(own[tenant.id]), "head_seq": newest["seq"],
                            "head_hash": newest["hash"], "first_bad_seq": None, "reason": None, "pending": 0,
                            "scope": "tenant"}
    b_view = client.get("/v1/audit/verify", headers=b.headers("auditor")).json()
    assert b_view["head_seq"] < glob.head_seq and glob.head_hash not in json.dumps(b_view)
    assert b_view["checked"] < glob.checked

    target = own[a.id][0]["seq"]  # tamper with one of A's events
    with session_scope(settings) as s:
        s.execute(text("ALTER TABLE audit_events DISABLE TRIGGER audit_events_append_only"))
        s.execute(text("UPDATE audit_events SET actor = 'key:someone-else' WHERE seq = :seq"), {"seq": target})
        s.execute(text("ALTER TABLE audit_events ENABLE TRIGGER audit_events_append_only"))
    seen_by_b = client.get("/v1/audit/verify", headers=b.headers("auditor")).json()
    assert seen_by_b["ok"] is False and seen_by_b["first_bad_seq"] is None
    assert seen_by_b["reason"] == TENANT_BREAK_REASON and seen_by_b["checked"] == 0  # B's events all follow it
    seen_by_a = client.get("/v1/audit/verify", headers=a.headers("auditor")).json()
    assert seen_by_a["ok"] is False and seen_by_a["first_bad_seq"] == target
    assert seen_by_a["checked"] == len([e for e in own[a.id] if e["seq"] < target])

    env_vars = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env_vars.update(RFF_DATABASE_URL=settings.resolved_database_url, RFF_ENV="development",
                    RFF_SECRET_KEY=settings.secret_key, RFF_DATA_DIR=str(settings.data_dir))
    cli = subprocess.run([sys.executable, "-m", "service.serve", "verify-audit"], env=env_vars, capture_output=True,
                         text=True, timeout=120)
    assert cli.returncode == 1, cli.stderr
    report = json.loads(cli.stdout)
    assert report["scope"] == "global" and report["first_bad_seq"] == target and report["head_seq"] == glob.head_seq
