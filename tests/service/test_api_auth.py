"""Authentication and scopes: 401 for missing/bad/revoked keys, 403 for missing scopes, admin key management,
and the idempotent bootstrap."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from test_api_support import make_client, make_tenant, module_database

from service.auth import bootstrap
from service.db import session_scope
from service.models import ApiKey, AuditEvent, Tenant
from service.problems import PROBLEM_JSON
from service.security import generate_api_key, hash_api_key


@pytest.fixture(scope="module")
def env(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    """One database for the tests that only read, or add rows of their own."""
    with module_database(pg_template, tmp_path_factory.mktemp("auth")) as settings:
        client, _ = make_client(settings)
        yield client, make_tenant(settings)


@pytest.fixture
def fresh(pg_settings):  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    return client, make_tenant(pg_settings)


def _problem(r, status: int) -> dict:  # type: ignore[no-untyped-def]
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert body["status"] == status and body["instance"] and body["title"] and body["detail"]
    return body


@pytest.mark.parametrize(("headers", "detail"), [
    ({}, "No API key"),
    ({"Authorization": "Basic dXNlcjpwYXNz"}, "Bearer scheme"),
    ({"Authorization": "Bearer not-a-key"}, "malformed, unknown or revoked"),
    ({"X-API-Key": "rff_0123456789ab_" + "x" * 40}, "malformed, unknown or revoked"),
], ids=["missing", "basic-scheme", "malformed", "unknown"])
def test_bad_credentials_are_401_problems(env, headers, detail) -> None:  # type: ignore[no-untyped-def]
    client, _ = env
    body = _problem(client.get("/v1/jobs", headers=headers), 401)
    assert detail in body["detail"]
    assert body["type"] == "/problems/unauthenticated"


def test_wrong_secret_with_a_real_prefix_is_401(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant = env
    prefix = tenant.keys["requester"].split("_")[1]
    forged = f"rff_{prefix}_{'y' * 43}"
    _problem(client.get("/v1/jobs", headers={"Authorization": f"Bearer {forged}"}), 401)
    assert client.get("/v1/jobs", headers=tenant.headers("requester")).status_code == 200


def test_401_carries_a_bearer_challenge(env) -> None:  # type: ignore[no-untyped-def]
    client, _ = env
    r = client.get("/v1/jobs")
    assert r.headers["www-authenticate"].startswith("Bearer")


def test_x_api_key_header_is_accepted(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant = env
    r = client.get("/v1/jobs", headers={"X-API-Key": tenant.keys["auditor"]})
    assert r.status_code == 200 and r.json() == {"items": [], "next_page_token": ""}


@pytest.mark.parametrize("scheme", ["Bearer", "bearer", "BEARER"])
def test_the_bearer_scheme_is_case_insensitive_and_wins_over_x_api_key(env, scheme: str) -> None:  # type: ignore[no-untyped-def]
    client, tenant = env
    r = client.get("/v1/jobs", headers={"Authorization": f"{scheme} {tenant.keys['auditor']}", "X-API-Key": "bad"})
    assert r.status_code == 200


def test_a_non_bearer_authorization_falls_back_to_x_api_key(env) -> None:  # type: ignore[no-untyped-def]
    client, tenant = env
    r = client.get("/v1/jobs", headers={"Authorization": "Basic dXNlcjpwYXNz", "X-API-Key": tenant.keys["auditor"]})
    assert r.status_code == 200


@pytest.mark.parametrize(("scope", "method", "path", "allowed"), [
    ("requester", "GET", "/v1/audit-events", False),
    ("operator", "GET", "/v1/audit/verify", False),
    ("auditor", "GET", "/v1/audit/verify", True),
    ("admin", "GET", "/v1/audit/verify", True),
    ("auditor", "POST", "/v1/api-keys", False),
    ("operator", "POST", "/v1/api-keys", False),
    ("requester", "POST", "/v1/models", False),
    ("operator", "POST", "/v1/models", True),
    ("admin", "POST", "/v1/models", True),
    ("operator", "POST", "/v1/deletion-requests", False),
    ("auditor", "POST", "/v1/deletion-requests", False),
], ids=lambda v: str(v))
def test_scopes(env, scope, method, path, allowed) -> None:  # type: ignore[no-untyped-def]
    client, tenant = env
    bodies = {"/v1/api-keys": {"name": "k", "scopes": ["requester"]}, "/v1/models": {"name": f"m-{scope}"},
              "/v1/deletion-requests": {"trajectory_ids": ["x"], "reason": "r"}}
    r = client.request(method, path, headers=tenant.headers(scope), json=bodies.get(path))
    if allowed:
        assert r.status_code in (200, 201), r.text
    else:
        body = _problem(r, 403)
        assert body["type"] == "/problems/forbidden"
        assert "admin" in body["required_scopes"]
        assert scope in body["detail"]  # names the scopes the key has


def test_admin_creates_lists_and_revokes_keys(fresh, pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, tenant = fresh
    r = client.post("/v1/api-keys", headers=tenant.headers(), json={"name": "ci", "scopes": ["requester", "auditor"]})
    assert r.status_code == 201, r.text
    created = r.json()
    assert r.headers["location"] == f"/v1/api-keys/{created['id']}"
    assert created["key"].startswith(f"rff_{created['prefix']}_") and created["scopes"] == ["auditor", "requester"]
    new = {"Authorization": f"Bearer {created['key']}"}
    assert client.get("/v1/audit/verify", headers=new).status_code == 200
    assert client.post("/v1/models", headers=new, json={"name": "m"}).status_code == 403

    listed = client.get("/v1/api-keys", headers=tenant.headers()).json()["items"]
    assert created["id"] in [k["id"] for k in listed]
    assert all("key" not in k and "key_hash" not in k for k in listed)  # the secret is shown once only
    with session_scope(pg_settings) as s:
        row = s.get(ApiKey, created["id"])
        assert row.key_hash == hash_api_key(pg_settings.secret_key, created["key"]) and created["key"] not in str(
            row.__dict__)

    r = client.delete(f"/v1/api-keys/{created['id']}", headers=tenant.headers())
    assert r.status_code == 200 and r.json()["revoked_at"]
    assert _problem(client.get("/v1/jobs", headers=new), 401)["detail"].endswith("revoked.")
    with session_scope(pg_settings) as s:
        types = s.execute(select(AuditEvent.event_type).where(AuditEvent.tenant_id == tenant.id)).scalars().all()
    assert "api_key.created" in types and "api_key.revoked" in types


def test_key_creation_validates_scopes_and_refuses_self_revocation(fresh, pg_settings) -> None:  # type: ignore[no-untyped-def]
    client, tenant = fresh
    body = _problem(client.post("/v1/api-keys", headers=tenant.headers(), json={"name": "x", "scopes": ["root"]}), 422)
    assert body["errors"][0]["location"] == ["body", "scopes", 0]
    body = _problem(client.post("/v1/api-keys", headers=tenant.headers(), json={"name": "x", "scopes": []}), 422)
    assert body["errors"][0]["field"] == "scopes"
    with session_scope(pg_settings) as s:
        own = s.execute(select(ApiKey.id).where(ApiKey.prefix == tenant.keys["admin"].split("_")[1])).scalar_one()
    assert _problem(client.delete(f"/v1/api-keys/{own}", headers=tenant.headers()), 409)["detail"].startswith(
        "An API key cannot revoke itself")


def test_bootstrap_is_idempotent_with_a_given_key(pg_settings) -> None:  # type: ignore[no-untyped-def]
    key, _ = generate_api_key()
    assert bootstrap(pg_settings, "init", key) == key
    assert bootstrap(pg_settings, "init", key) == key
    with session_scope(pg_settings) as s:
        assert s.execute(select(Tenant).where(Tenant.name == "init")).scalars().all().__len__() == 1
        rows = s.execute(select(ApiKey)).scalars().all()
        assert len(rows) == 1 and rows[0].scopes == ["admin"]
    client, _ = make_client(pg_settings)
    assert client.get("/v1/api-keys", headers={"Authorization": f"Bearer {key}"}).status_code == 200
    # without a key each call mints a new one for the same tenant
    other = bootstrap(pg_settings, "init")
    assert other != key
    with session_scope(pg_settings) as s:
        assert len(s.execute(select(ApiKey)).scalars().all()) == 2
        assert len(s.execute(select(Tenant)).scalars().all()) == 1


def test_bootstrap_refuses_malformed_and_foreign_keys(pg_settings) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="must look like"):
        bootstrap(pg_settings, "t1", "plain-password")
    key, prefix = generate_api_key()
    bootstrap(pg_settings, "t1", key)
    with pytest.raises(ValueError, match="not this tenant's bootstrap key"):
        bootstrap(pg_settings, "t2", key)
    with pytest.raises(ValueError, match="not this tenant's bootstrap key"):
        bootstrap(pg_settings, "t1", f"rff_{prefix}_{'z' * 43}")
    with pytest.raises(ValueError, match="unknown scope"):
        bootstrap(pg_settings, "t3", scopes=("superuser",))
