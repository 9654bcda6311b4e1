"""Signed status callbacks (service.notify) against the real PostgreSQL and a real HTTP receiver on 127.0.0.1:
the event is written with the status change, signed with the Standard Webhooks scheme (verified here with the
``standardwebhooks`` package), retried with back-off under one webhook-id, logged per attempt in the API and in
/metrics; destinations that could reach internal hosts are refused at registration and again at send time."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select
from standardwebhooks import Webhook
from test_api_support import add_model, make_client, make_tenant, module_database, upload_npz
from webhook_receiver import receiver

from service.db import session_scope
from service.models import ApiKey, DeletionRequest, Job, Tenant, WebhookDelivery, WebhookEndpoint, WebhookEvent, utcnow
from service.notify import destinations
from service.notify.destinations import RefusedDestination
from service.notify.dispatch import dispatch_due
from service.notify.outbox import request_changed, requests_changed
from service.notify.signing import request_secret
from service.problems import PROBLEM_JSON
from service.settings import Settings

IDS = ["a/0", "a/1", "a/2", "a/3"]


@pytest.fixture(scope="module")
def db(pg_template, tmp_path_factory):  # type: ignore[no-untyped-def]
    with module_database(pg_template, tmp_path_factory.mktemp("webhooks")) as settings:
        yield settings


def _dev(settings: Settings, **extra: Any) -> Settings:
    """Development mode: http:// and 127.0.0.1 are accepted (the receiver), fast retries."""
    return settings.model_copy(update={"webhooks_development": True, "webhook_backoff_base_s": 2.0,
                                       "webhook_timeout_s": 5.0, **extra})


def _env(settings: Settings, tmp_path):  # type: ignore[no-untyped-def]
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", IDS)
    add_model(settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    return client, tenant


def _request(client, tenant, urls: list[str]):  # type: ignore[no-untyped-def]
    return client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                       json={"trajectory_ids": ["a/1"], "reason": "GDPR Art. 17", "status_callback_urls": urls})


class _Clock:
    def __init__(self) -> None:
        self.now = utcnow()

    def __call__(self) -> datetime:
        return self.now


def test_cancelled_request_calls_back_signed_and_verifiable(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = _dev(db)
    client, tenant = _env(settings, tmp_path)
    with receiver() as rec:
        r = _request(client, tenant, [rec.url])
        assert r.status_code == 202, r.text
        secret = r.json()["status_callback_secret"]
        assert secret.startswith("whsec_")
        request_id, job_id = r.json()["request_id"], r.json()["jobs"][0]["id"]
        with session_scope(settings) as s:  # nothing to announce yet: the request is pending
            assert s.query(WebhookEvent).filter_by(request_id=request_id).count() == 0
        assert client.delete(f"/v1/jobs/{job_id}", headers=tenant.headers("requester")).status_code == 200
        with session_scope(settings) as s:  # written by the cancellation's own transaction
            event = s.execute(select(WebhookEvent).where(WebhookEvent.request_id == request_id)).scalar_one()
            assert event.status == "cancelled"
        report = dispatch_due(settings)
        got = rec.snapshot()
    assert len(report.delivered) == 1 and len(got) == 1
    payload = Webhook(secret).verify(got[0].body, got[0].headers)
    assert payload["type"] == "deletion_request.status_changed"
    assert payload["data"]["request_id"] == request_id
    assert payload["data"]["status"] == "cancelled" and payload["data"]["previous_status"] == "pending"
    assert got[0].headers["webhook-id"] == event.id and got[0].path == "/hooks/rff"
    with pytest.raises(Exception, match="signature"):  # another request's secret does not verify it
        Webhook(_request(client, tenant, [rec.url]).json()["status_callback_secret"]).verify(got[0].body,
                                                                                             got[0].headers)
    shown = client.get(f"/v1/deletion-requests/{request_id}", headers=tenant.headers("auditor")).json()
    assert shown["status_callback_urls"] == [rec.url] and shown["status"] == "cancelled"
    log = client.get(shown["links"]["deliveries"], headers=tenant.headers("auditor")).json()
    (delivery,) = log["deliveries"]
    assert delivery["webhook_id"] == event.id and delivery["status"] == "delivered"
    assert [(a["attempt"], a["outcome"], a["status_code"]) for a in delivery["attempt_log"]] == [(1, "delivered",
                                                                                                   200)]


def test_receiver_failing_twice_gets_the_same_webhook_id_three_times(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = _dev(db)
    client, tenant = _env(settings, tmp_path)
    clock = _Clock()
    with receiver([503, 500]) as rec:
        r = _request(client, tenant, [rec.url])
        request_id, job_id = r.json()["request_id"], r.json()["jobs"][0]["id"]
        client.delete(f"/v1/jobs/{job_id}", headers=tenant.headers("requester"))
        clock.now = utcnow()
        waits = []
        for _ in range(3):
            before = clock.now
            dispatch_due(settings, clock=clock)
            assert dispatch_due(settings, clock=clock).as_dict()["counts"]["retry"] == 0  # not due again yet
            with session_scope(settings) as s:
                d = s.execute(select(WebhookDelivery).where(WebhookDelivery.request_id == request_id)).scalar_one()
                if d.next_attempt_at is not None:
                    waits.append((d.next_attempt_at - before).total_seconds())
                    clock.now = d.next_attempt_at + timedelta(milliseconds=1)
        got = rec.snapshot()
    assert len(got) == 3
    assert len({g.headers["webhook-id"] for g in got}) == 1
    secret = r.json()["status_callback_secret"]
    for g in got:  # each attempt is signed afresh, and verifies
        assert Webhook(secret).verify(g.body, g.headers)["data"]["status"] == "cancelled"
    assert got[0].body == got[1].body == got[2].body
    # back-off with equal jitter: d_1 = 2 s, d_2 = 4 s; the wait is within [d/2, d]
    assert 1.0 <= waits[0] <= 2.0 and 2.0 <= waits[1] <= 4.0
    log = client.get(f"/v1/deletion-requests/{request_id}/deliveries", headers=tenant.headers("requester")).json()
    (delivery,) = log["deliveries"]
    assert delivery["attempts"] == 3 and delivery["status"] == "delivered"
    assert [(a["attempt"], a["outcome"], a["status_code"]) for a in delivery["attempt_log"]] == [
        (1, "retry", 503), (2, "retry", 500), (3, "delivered", 200)]
    assert delivery["attempt_log"][0]["error"] == "HTTP 503" and delivery["attempt_log"][0]["next_attempt_at"]
    metrics = client.get("/metrics").text
    series = 'rff_webhook_attempts_total{outcome="retry"}'
    retried = next(line for line in metrics.splitlines() if line.startswith(series))
    assert float(retried.split()[-1]) >= 2


def test_attempts_run_out_as_failed(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = _dev(db, webhook_max_attempts=2)
    client, tenant = _env(settings, tmp_path)
    clock = _Clock()
    with receiver([500, 500, 500]) as rec:
        r = _request(client, tenant, [rec.url])
        client.delete(f"/v1/jobs/{r.json()['jobs'][0]['id']}", headers=tenant.headers("requester"))
        clock.now = utcnow()
        dispatch_due(settings, clock=clock)
        clock.now += timedelta(seconds=60)
        report = dispatch_due(settings, clock=clock)
        assert len(rec.snapshot()) == 2
    assert len(report.failed) == 1
    (delivery,) = client.get(f"/v1/deletion-requests/{r.json()['request_id']}/deliveries",
                             headers=tenant.headers("requester")).json()["deliveries"]
    assert delivery["status"] == "failed" and delivery["next_attempt_at"] is None
    assert [a["outcome"] for a in delivery["attempt_log"]] == ["retry", "failed"]


@pytest.mark.parametrize(("url", "reason"), [
    ("http://hooks.example.com/x", "only https://"),
    ("https://10.0.0.1/x", "private"),
    ("https://127.0.0.1/x", "loopback"),
    ("https://169.254.169.254/latest/meta-data", "link-local"),
    ("https://[::ffff:127.0.0.1]/x", "loopback"),
    ("https://localhost/x", "resolves to"),
    ("https://user:pw@hooks.example.com/x", "user name"),
])
def test_request_with_internal_destination_is_refused_before_anything_is_written(
        db: Settings, tmp_path, url: str, reason: str) -> None:  # type: ignore[no-untyped-def]
    client, tenant = _env(db, tmp_path)  # env "test": not development mode
    r = _request(client, tenant, ["https://93.184.215.14/fine", url])  # a public literal: no DNS here
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    problem = r.json()
    assert problem["type"].endswith("/callback-destination-refused")
    assert problem["url"] == url and reason in problem["reason"] and url in problem["detail"]
    assert problem["errors"][0]["pointer"] == "#/status_callback_urls/1"
    with session_scope(db) as s:
        assert s.query(DeletionRequest).filter_by(tenant_id=tenant.id).count() == 0


def test_allow_list_and_endpoint_registration(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = db.model_copy(update={"webhook_allowed_hosts": "hooks.example.com, *.partner.example"})
    client, tenant = _env(settings, tmp_path)
    r = _request(client, tenant, ["https://other.example.org/x"])
    assert r.status_code == 422 and "allow-list" in r.json()["reason"]
    r = client.post("/v1/webhook-endpoints", headers=tenant.headers("operator"),
                    json={"url": "https://127.0.0.1/hook"})
    assert r.status_code == 422 and r.json()["errors"][0]["pointer"] == "#/url"
    assert client.post("/v1/webhook-endpoints", headers=tenant.headers("requester"),
                       json={"url": "https://hooks.example.com/x"}).status_code == 403
    with pytest.raises(RefusedDestination, match="allow-list"):
        destinations.parse("https://partner.example/x", settings)  # '*.partner.example' needs a subdomain
    assert destinations.parse("https://a.partner.example:8443/x?y=1#z", settings).target == "/x?y=1"


def test_resolved_names_are_checked_and_the_checked_address_is_used() -> None:
    settings = Settings(env="test", secret_key="x" * 40)
    public = destinations.parse("https://hooks.example.com/x", settings)
    with pytest.raises(RefusedDestination, match=r"resolves to 10\.1\.2\.3, which is private"):
        destinations.resolve_checked(public, settings, lambda host, port: ["93.184.215.14", "10.1.2.3"])
    with pytest.raises(RefusedDestination, match="shared"):
        destinations.resolve_checked(public, settings, lambda host, port: ["100.64.0.7"])
    with pytest.raises(RefusedDestination, match="multicast"):
        destinations.parse("https://224.0.0.1/x", settings)
    with pytest.raises(RefusedDestination, match="loopback"):  # 6to4 around 127.0.0.1
        destinations.parse("https://[2002:7f00:1::]/x", settings)
    assert destinations.resolve_checked(public, settings, lambda host, port: ["93.184.215.14"]) == ["93.184.215.14"]
    dev = settings.model_copy(update={"webhooks_development": True})
    assert destinations.check("http://127.0.0.1:9/x", dev)[1] == ["127.0.0.1"]
    with pytest.raises(ValueError, match="production"):
        Settings(env="production", secret_key="y" * 40, webhooks_development=True)
    assert Settings(env="development").webhook_development_mode  # the embedded default
    assert not Settings(env="production", secret_key="y" * 40).webhook_development_mode


def test_send_time_guard_refuses_and_pins_the_checked_address(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = _dev(db)
    client, tenant = _env(settings, tmp_path)
    with receiver() as rec:
        created = client.post("/v1/webhook-endpoints", headers=tenant.headers("operator"),
                              json={"url": rec.url, "description": "compliance"})
        assert created.status_code == 201, created.text
        endpoint = created.json()
        assert endpoint["secret"].startswith("whsec_")
        shown = client.get(f"/v1/webhook-endpoints/{endpoint['id']}", headers=tenant.headers("operator")).json()
        assert "secret" not in shown and shown["url"] == rec.url
        # The registered host now names something else (as a rebinding DNS would): the send checks again.
        with session_scope(settings) as s:
            s.get(WebhookEndpoint, endpoint["id"]).url = f"http://hooks.example.test:{rec.port}/pinned"
        r = _request(client, tenant, [])
        client.delete(f"/v1/jobs/{r.json()['jobs'][0]['id']}", headers=tenant.headers("requester"))
        outside_dev = settings.model_copy(update={"webhooks_development": False})
        report = dispatch_due(outside_dev, resolve=lambda host, port: ["127.0.0.1"])
        assert report.retry and rec.snapshot() == []  # refused: nothing reached the receiver
        with session_scope(settings) as s:
            d = s.execute(select(WebhookDelivery).where(WebhookDelivery.endpoint_id == endpoint["id"])).scalar_one()
            assert "destination refused" in d.last_error and "http://" in d.last_error
            d.next_attempt_at = utcnow()
        calls: list[tuple[str, int]] = []

        def resolve(host: str, port: int) -> list[str]:
            calls.append((host, port))
            return ["127.0.0.1"]

        assert dispatch_due(settings, resolve=resolve).delivered
        got = rec.snapshot()
    assert calls == [("hooks.example.test", rec.port)]  # resolved once, and that address was the one connected to
    assert got[0].path == "/pinned" and got[0].headers["host"] == f"hooks.example.test:{rec.port}"
    assert Webhook(endpoint["secret"]).verify(got[0].body, got[0].headers)["data"]["status"] == "cancelled"
    # deleting the endpoint: later events are not addressed to it
    assert client.delete(f"/v1/webhook-endpoints/{endpoint['id']}",
                         headers=tenant.headers("operator")).json()["deleted_at"]
    r = _request(client, tenant, [])
    client.delete(f"/v1/jobs/{r.json()['jobs'][0]['id']}", headers=tenant.headers("requester"))
    with session_scope(settings) as s:
        assert s.query(WebhookEvent).filter_by(request_id=r.json()["request_id"]).count() == 0
    listed = client.get("/v1/webhook-endpoints", headers=tenant.headers("operator")).json()["items"]
    assert [e["id"] for e in listed] == [endpoint["id"]]
    body = json.loads(got[0].body)
    assert set(body) == {"type", "timestamp", "data"} and "a/1" not in got[0].body.decode()


def test_embedded_default_sqlite_outbox_and_dispatch(sqlite_settings: Settings) -> None:
    settings = _dev(sqlite_settings)
    with receiver([500]) as rec:
        with session_scope(settings) as s:
            tenant = Tenant(name="embedded")
            s.add(tenant)
            s.flush()
            key = ApiKey(tenant_id=tenant.id, name="k", prefix="p" * 12, key_hash="0" * 64, scopes=["requester"])
            s.add(key)
            s.flush()
            request = DeletionRequest(tenant_id=tenant.id, api_key_id=key.id, reason="r", method="rff",
                                      num_trajectories=1, status_callback_urls=[rec.url])
            s.add(request)
            s.flush()
            jobs = [Job(tenant_id=tenant.id, kind="unlearn", deletion_request_id=request.id, method="rff")
                    for _ in range(2)]
            s.add_all(jobs)
            s.flush()
            request_id, job_ids = request.id, [j.id for j in jobs]
        for job_id, status, expected in ((job_ids[0], "succeeded", "running"),
                                         (job_ids[1], "succeeded", "succeeded")):
            with session_scope(settings) as s:
                job = s.get(Job, job_id)
                job.status = status
                request_changed(job)
            with session_scope(settings) as s:
                newest = s.execute(select(WebhookEvent.status).where(WebhookEvent.request_id == request_id)
                                   .order_by(WebhookEvent.created_at.desc()).limit(1)).scalar_one()
                assert newest == expected
        clock = _Clock()
        clock.now = utcnow()
        dispatch_due(settings, clock=clock)
        clock.now += timedelta(seconds=10)
        dispatch_due(settings, clock=clock)
        got = rec.snapshot()
    secret = request_secret(settings, request_id)
    assert sorted(Webhook(secret).verify(g.body, g.headers)["data"]["status"] for g in got) == [
        "running", "running", "succeeded"]  # the first delivery failed once and was retried


def _certificates(directory: Path, name: str) -> tuple[Path, Path, Path]:
    """A private CA and a server certificate for ``name`` signed by it: (CA file, certificate, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    def subject(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    start = datetime.now(UTC) - timedelta(days=1)
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(subject("rff test CA")).issuer_name(subject("rff test CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(start + timedelta(days=2))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    leaf = (x509.CertificateBuilder().subject_name(subject(name)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(start + timedelta(days=2))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    paths = (directory / "ca.pem", directory / "server.pem", directory / "server.key")
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(leaf.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return paths


def test_https_to_the_checked_address_verifies_the_certificate_of_the_urls_host(db: Settings, tmp_path) -> None:  # type: ignore[no-untyped-def]
    ca, cert, key = _certificates(tmp_path, "hooks.example.test")
    settings = _dev(db, webhook_ca_bundle=ca)
    _client, tenant = _env(settings, tmp_path)
    with receiver(tls=(cert, key)) as rec:
        with session_scope(settings) as s:  # registered by hand: no DNS on this machine names hooks.example.test
            key_id = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == tenant.id)).scalars().first()
            good, bad = (DeletionRequest(tenant_id=tenant.id, api_key_id=key_id, reason="r", method="rff",
                                         num_trajectories=1, status_callback_urls=[url])
                         for url in (f"https://hooks.example.test:{rec.port}/tls",
                                     f"https://other.example.test:{rec.port}/tls"))
            s.add_all([good, bad])
            s.flush()
            s.add_all([Job(tenant_id=tenant.id, kind="unlearn", deletion_request_id=r.id, method="rff",
                           status="cancelled") for r in (good, bad)])
            s.flush()
            requests_changed(s, [good.id, bad.id])
            good_id, bad_id = good.id, bad.id
        report = dispatch_due(settings, resolve=lambda host, port: ["127.0.0.1"])
        got = rec.snapshot()
    assert len(report.delivered) == 1 and len(report.retry) == 1
    assert len(got) == 1 and got[0].headers["host"] == f"hooks.example.test:{rec.port}"
    assert Webhook(request_secret(settings, good_id)).verify(got[0].body, got[0].headers)["data"]["request_id"] == \
        good_id
    with session_scope(settings) as s:  # the certificate names hooks.example.test, not other.example.test
        failed = s.execute(select(WebhookDelivery).where(WebhookDelivery.request_id == bad_id)).scalar_one()
        assert "certificate" in failed.last_error.lower() or "ssl" in failed.last_error.lower(), failed.last_error
