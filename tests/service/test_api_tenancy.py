"""Tenant isolation: tenant B gets 404 (never 403) on every one of tenant A's objects, cannot name A's
trajectory IDs (they are unknown to B), and sees none of A's rows in listings or the audit log."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz

from service.audit_log import append_event
from service.db import session_scope
from service.models import ApiKey, Certificate


@pytest.fixture(scope="module")
def world(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    """Tenant A with a dataset, a model, a deletion request (job + certificate); tenant B with nothing."""
    tmp = tmp_path_factory.mktemp("tenancy")
    with module_database(pg_template, tmp) as settings:
        client, _ = make_client(settings)
        a, b = make_tenant(settings, "tenant-a"), make_tenant(settings, "tenant-b")
        ds = upload_npz(client, a, tmp, "shared-name", ["secret-1", "secret-2"])
        model_id, version_id = add_model(settings, a, "shared-name", ds["latest_version"]["id"], tmp)
        r = client.post("/v1/deletion-requests", headers=a.headers("requester"),
                        json={"trajectory_ids": ["secret-1"], "reason": "r"})
        assert r.status_code == 202, r.text
        request_id, job_id = r.json()["request_id"], r.json()["jobs"][0]["id"]
        with session_scope(settings) as s:
            event = append_event(s, tenant_id=a.id, event_type="certificate.issued", actor="test", job_id=job_id,
                                 request_id=request_id)
            s.add(Certificate(tenant_id=a.id, deletion_request_id=request_id, job_id=job_id, body={},
                              body_sha256="0" * 64, audit_seq=event.seq, audit_hash=event.hash))
        with session_scope(settings) as s:
            a_key = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == a.id)).scalars().first()
        yield {"client": client, "a": a, "b": b, "ds": ds, "model_id": model_id, "version_id": version_id,
               "request_id": request_id, "job_id": job_id, "a_key": a_key, "tmp": tmp}


@pytest.mark.parametrize("path", [
    "/v1/datasets/{ds}", "/v1/datasets/{ds}/trajectories", "/v1/datasets/{ds}/trajectories/secret-2",
    "/v1/models/{model}", "/v1/models/{model}/versions", "/v1/models/{model}/aliases",
    "/v1/model-versions/{version}", "/v1/jobs/{job}", "/v1/deletion-requests/{request}",
    "/v1/deletion-requests/{request}/certificate",
])
def test_other_tenants_objects_are_404(world, path) -> None:  # type: ignore[no-untyped-def]
    url = path.format(ds=world["ds"]["id"], model=world["model_id"], version=world["version_id"],
                      job=world["job_id"], request=world["request_id"])
    assert world["client"].get(url, headers=world["a"].headers()).status_code == 200  # the owner sees it
    r = world["client"].get(url, headers=world["b"].headers())
    assert r.status_code == 404 and r.json()["type"] == "/problems/not-found"
    assert "secret" not in r.text or url.endswith("secret-2")  # nothing of A's leaks into the problem


@pytest.mark.parametrize(("method", "path", "json"), [
    ("DELETE", "/v1/jobs/{job}", None),
    ("DELETE", "/v1/api-keys/{key}", None),
    ("POST", "/v1/models/{model}/train", {"dataset_version_id": "{dv}", "steps": 5}),
    ("PUT", "/v1/models/{model}/aliases/production", {"version_id": "{version}"}),
])
def test_other_tenants_objects_cannot_be_changed(world, method, path, json) -> None:  # type: ignore[no-untyped-def]
    fmt = {"job": world["job_id"], "key": world["a_key"], "model": world["model_id"],
           "dv": world["ds"]["latest_version"]["id"], "version": world["version_id"]}
    body = None if json is None else {k: v.format(**fmt) if isinstance(v, str) else v for k, v in json.items()}
    r = world["client"].request(method, path.format(**fmt), headers=world["b"].headers(), json=body)
    assert r.status_code == 404, r.text
    job = world["client"].get(f"/v1/jobs/{world['job_id']}", headers=world["a"].headers()).json()
    assert job["status"] == "pending"


def test_other_tenants_trajectory_ids_are_unknown(world) -> None:  # type: ignore[no-untyped-def]
    r = world["client"].post("/v1/deletion-requests", headers=world["b"].headers("requester"),
                             json={"trajectory_ids": ["secret-2"], "reason": "r"})
    assert r.status_code == 422 and r.json()["unknown_ids"] == ["secret-2"]
    r = world["client"].post("/v1/deletion-requests", headers=world["b"].headers("requester"),
                             json={"trajectory_ids": ["secret-2"], "reason": "r", "model_id": world["model_id"]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "model_id"
    r = world["client"].post("/v1/deletion-requests", headers=world["b"].headers("requester"),
                             json={"trajectory_ids": ["secret-2"], "reason": "r", "dataset_id": world["ds"]["id"]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "dataset_id"


def test_listings_and_audit_log_hold_only_the_callers_rows(world, tmp_path) -> None:  # type: ignore[no-untyped-def]
    client, b = world["client"], world["b"]
    # B may reuse A's names: names are unique per tenant only
    own = upload_npz(client, b, tmp_path, "shared-name", ["b-1"])
    for path in ("/v1/datasets", "/v1/models", "/v1/jobs", "/v1/deletion-requests", "/v1/api-keys"):
        items = client.get(path, headers=b.headers()).json()["items"]
        ids = {i["id"] for i in items}
        assert not ids & {world["ds"]["id"], world["model_id"], world["job_id"], world["request_id"],
                          world["a_key"]}, path
    assert [d["id"] for d in client.get("/v1/datasets", headers=b.headers()).json()["items"]] == [own["id"]]
    events = client.get("/v1/audit-events?page_size=500", headers=b.headers("auditor")).json()["items"]
    assert events and all(e["request_id"] != world["request_id"] for e in events)
    by_traj = client.get("/v1/audit-events?trajectory_id=secret-1", headers=b.headers("auditor")).json()
    assert by_traj["items"] == []
    a_events = client.get("/v1/audit-events?trajectory_id=secret-1", headers=world["a"].headers("auditor")).json()
    assert [e["event_type"] for e in a_events["items"]] == ["deletion_request.received"]
