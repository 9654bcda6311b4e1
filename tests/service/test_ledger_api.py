"""The verifiable audit log through the API, on the real PostgreSQL (and SQLite for the embedded default): the
events list carries every field the hash covers (the chain and the Merkle root are recomputed from its output
alone), signed checkpoints, consistency and inclusion proofs, the tree's append-only guard and its rebuild after
an upgrade, and the signing key's settings."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import stat

import pytest
import rfc8785
from fastapi.testclient import TestClient
from sqlalchemy import text
from test_api_support import add_model, make_client, make_tenant, upload_npz

from service.api.app import create_app
from service.audit_log import append_event
from service.db import session_scope
from service.ledger import keys, merkle
from service.ledger.checkpoint import open_checkpoint
from service.ledger.keys import DEV_KEY_FILE, LogKeyError, log_signer
from service.ledger.signed_note import Signer, Verifier
from service.ledger.tree import tree_size
from service.settings import Settings


@pytest.fixture
def env(pg_settings, tmp_path):  # type: ignore[no-untyped-def]
    client, _ = make_client(pg_settings)
    tenant = make_tenant(pg_settings)
    ds = upload_npz(client, tenant, tmp_path, "ds", ["t1", "t2", "t3"])
    add_model(pg_settings, tenant, "m", ds["latest_version"]["id"], tmp_path)
    r = client.post("/v1/deletion-requests", headers=tenant.headers("requester"),
                    json={"trajectory_ids": ["t2"], "reason": "r"})
    assert r.status_code == 202, r.text
    return {"client": client, "tenant": tenant, "settings": pg_settings}


def _all_events(env) -> list[dict]:  # type: ignore[no-untyped-def]
    r = env["client"].get("/v1/audit-events?page_size=500", headers=env["tenant"].headers("auditor"))
    assert r.status_code == 200, r.text
    return r.json()["items"]


def _verifier(env) -> Verifier:  # type: ignore[no-untyped-def]
    r = env["client"].get("/.well-known/rff-log-key")  # public: no key
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return Verifier.parse(r.text)


def _checkpoint(env, **params) -> str:  # type: ignore[no-untyped-def]
    r = env["client"].get("/v1/audit/checkpoint", params=params, headers=env["tenant"].headers("auditor"))
    assert r.status_code == 200, r.text
    return r.text


def test_audit_events_carry_every_field_the_hash_covers(env) -> None:  # type: ignore[no-untyped-def]
    """The chain and the tree recompute from the API's output alone (hashlib and json, not the service's code)."""
    events = _all_events(env)
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))  # one tenant: the whole log
    prev = "0" * 64
    for e in events:
        assert e["tenant_id"] == env["tenant"].id
        fields = {k: v for k, v in e.items() if k not in ("prev_hash", "hash")}
        digest = hashlib.sha256(json.dumps(fields, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
                                .encode() + prev.encode()).hexdigest()
        assert e["prev_hash"] == prev and digest == e["hash"], f"event {e['seq']} does not recompute"
        prev = e["hash"]
    # and the Merkle root of their RFC 8785 leaves is the signed checkpoint's
    cp = open_checkpoint(_checkpoint(env), _verifier(env), origin=env["settings"].log_origin)
    assert cp.size == len(events)
    assert cp.root == merkle.root(merkle.MemoryNodes(rfc8785.dumps(e) for e in events), len(events))


def test_checkpoints_consistency_and_inclusion_proofs(env) -> None:  # type: ignore[no-untyped-def]
    client, h = env["client"], env["tenant"].headers("auditor")
    verifier = _verifier(env)
    assert client.get("/v1/audit/checkpoint").status_code == 401
    assert client.get("/v1/audit/checkpoint", headers=env["tenant"].headers("requester")).status_code == 403
    early_note = _checkpoint(env)
    early = open_checkpoint(early_note, verifier)
    r = client.post("/v1/deletion-requests", headers=env["tenant"].headers("requester"),
                    json={"trajectory_ids": ["t3"], "reason": "second"})
    assert r.status_code == 202
    late = open_checkpoint(_checkpoint(env), verifier)
    assert late.size > early.size
    assert _checkpoint(env, tree_size=early.size) == early_note  # a size's checkpoint is always the same note
    proof = client.get("/v1/audit/consistency", params={"first": early.size, "second": late.size}, headers=h).json()
    assert (proof["first"], proof["second"]) == (early.size, late.size)
    merkle.verify_consistency(early.size, late.size, early.root, late.root,
                              [base64.b64decode(p) for p in proof["proof"]])
    default = client.get("/v1/audit/consistency", params={"first": early.size}, headers=h).json()
    assert default == proof  # second defaults to the current size
    # one of the tenant's events, proven into the latest tree
    seq = _all_events(env)[-1]["seq"]
    inc = client.get(f"/v1/audit-events/{seq}/inclusion-proof", headers=h).json()
    assert inc["leaf_index"] == seq - 1 and inc["tree_size"] == late.size
    merkle.verify_inclusion(seq - 1, late.size, merkle.leaf_hash(rfc8785.dumps(inc["entry"])),
                            [base64.b64decode(p) for p in inc["proof"]], late.root)
    # sizes outside the tree are problems, another tenant's event is not found
    for params in ({"first": late.size + 1}, {"first": 3, "second": 2}):
        bad = client.get("/v1/audit/consistency", params=params, headers=h)
        assert bad.status_code == 400 and bad.json()["type"].endswith("/tree-size-out-of-range")
        assert bad.headers["content-type"].startswith("application/problem+json")
    other = make_tenant(env["settings"])
    assert client.get(f"/v1/audit-events/{seq}/inclusion-proof",
                      headers=other.headers("auditor")).status_code == 404
    too_small = client.get(f"/v1/audit-events/{seq}/inclusion-proof", params={"tree_size": seq - 1}, headers=h)
    assert too_small.status_code == 400
    for absent in (0, -1, 2**63, 21415795141723037624172544):  # past BIGINT: a 404, not a database error
        gone = client.get(f"/v1/audit-events/{absent}/inclusion-proof", headers=h)
        assert gone.status_code == 404 and gone.json()["type"].endswith("/not-found")


def test_the_tree_is_append_only_and_rebuilt_after_an_upgrade(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    settings = sqlite_settings
    client, _ = make_client(settings)
    tenant = make_tenant(settings)
    with session_scope(settings) as s:
        for i in range(11):
            append_event(s, tenant_id=tenant.id, event_type="test.event", actor="test", payload={"i": i, "x": 0.1})
    env = {"client": client, "tenant": tenant, "settings": settings}
    before = open_checkpoint(_checkpoint(env), _verifier(env))
    with session_scope(settings) as s, pytest.raises(Exception, match="append-only"):
        s.execute(text("UPDATE audit_tree_nodes SET hash = '00' WHERE level = 0"))
    # a database from before the tree: events and no nodes (the guard lifted to simulate it)
    with session_scope(settings) as s:
        s.execute(text("DROP TRIGGER audit_tree_nodes_no_delete"))
        s.execute(text("DELETE FROM audit_tree_nodes"))
        assert tree_size(s) == 0
    assert open_checkpoint(_checkpoint(env), _verifier(env)) == before  # the leaves recomputed from the events
    with session_scope(settings) as s:  # and appending goes on from the rebuilt tree
        append_event(s, tenant_id=tenant.id, event_type="test.event", actor="test", payload={"i": 11})
    events = _all_events(env)
    after = open_checkpoint(_checkpoint(env), _verifier(env))
    assert after.size == before.size + 1 == len(events)
    assert after.root == merkle.root(merkle.MemoryNodes(rfc8785.dumps(e) for e in events), len(events))


def test_payloads_the_leaf_cannot_encode_are_refused_at_append(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    tenant = make_tenant(sqlite_settings)
    with session_scope(sqlite_settings) as s, pytest.raises(Exception, match="safe integer"):
        append_event(s, tenant_id=tenant.id, event_type="test.event", actor="test", payload={"n": 2**60})


def test_signing_key_from_settings_and_refusals(tmp_path) -> None:  # type: ignore[no-untyped-def]
    keys._cache.clear()
    base = {"_env_file": None, "secret_key": "s" * 40, "data_dir": tmp_path / "svc"}
    with pytest.raises(LogKeyError, match="is required in production"):
        create_app(Settings(env="production", **base))
    signer = Signer.generate("rff.example/audit-log")
    given = Settings(env="production", log_signing_key=signer.private_key_string(), **base)
    assert log_signer(given).verifier == signer.verifier
    key_file = tmp_path / "log.key"
    key_file.write_text(signer.private_key_string() + "\n")
    from_file = Settings(env="production", log_signing_key_file=key_file, **base)
    assert log_signer(from_file).verifier == signer.verifier
    with pytest.raises(LogKeyError, match="not a usable"):
        log_signer(Settings(env="production", log_signing_key="PRIVATE+KEY+changethis", **base))
    with pytest.raises(LogKeyError, match="is not RFF_LOG_PUBLIC_KEY"):
        log_signer(Settings(env="production", log_signing_key=signer.private_key_string(),
                            log_public_key=str(Signer.generate("rff.example/audit-log").verifier), **base))
    # the embedded default: generated once, kept (0600), the same key after a restart
    dev = Settings(env="development", log_origin="dev.example/log", **base)
    first = log_signer(dev).verifier
    path = tmp_path / "svc" / DEV_KEY_FILE
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and first.name == "dev.example/log"
    keys._cache.clear()
    assert log_signer(dev).verifier == first
    served = TestClient(create_app(dev, enqueue=lambda *_: None)).get("/.well-known/rff-log-key")  # no lifespan
    assert served.text == f"{first}\n"
