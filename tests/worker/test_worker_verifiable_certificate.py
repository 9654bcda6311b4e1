"""A certificate from a real worker run (PostgreSQL + Redis + a prefork Celery worker), fetched through the API as
its verifiable document, checked offline: by ``docs/verify_certificate_standalone.py`` in a subprocess that may
import only the standard library and ``cryptography``, by ``rff-service verify-certificate``, and — tampered
with part by part, or re-issued from a rewritten log — refused by both, naming the part that failed."""

from __future__ import annotations

import base64
import copy
import hashlib
import json
import shutil
import subprocess
import sys
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
import rfc8785
from fastapi.testclient import TestClient
from service_support import REDIS_URL, TINY_REFERENCES, _admin_execute, _pg_url
from worker_harness import WorkerProcess, add_unlearn_job, seed, wait_finished, worker_settings

from service import serve
from service.api.app import create_app
from service.audit_log import GENESIS, event_hash
from service.auth import create_api_key
from service.db import dispose_engines, session_scope
from service.ledger import merkle
from service.ledger.certificate import verify_document
from service.ledger.checkpoint import Checkpoint
from service.ledger.keys import log_signer
from service.ledger.signed_note import Signer, Verifier
from service.queue import enqueue_job
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
STANDALONE = ROOT / "docs" / "verify_certificate_standalone.py"

# Runs the standalone verifier with every import outside the standard library and cryptography refused.
_ONLY_STDLIB_AND_CRYPTOGRAPHY = """
import runpy, sys
allowed = set(sys.stdlib_module_names) | {"cryptography", "_cffi_backend", "cffi", "pycparser"}
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] not in allowed:
            raise ImportError(f"the standalone verifier imported {name!r}")
        return None
sys.meta_path.insert(0, Refuse())
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.fixture(scope="module")
def issued(pg_template: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One unlearning job run by a real worker; its certificate's verifiable document, the log's key, an earlier
    checkpoint and the API client."""
    tmp = tmp_path_factory.mktemp("verifiable")
    name = f"rff_cert_{uuid.uuid4().hex[:10]}"
    _admin_execute(f'CREATE DATABASE "{name}" TEMPLATE "{pg_template}"')
    redis.Redis.from_url(REDIS_URL).flushdb()
    worker = None
    try:
        base = Settings(env="test", data_dir=tmp / "svc", database_url=_pg_url(name), broker_url=REDIS_URL,
                        artifact_root=tmp / "artifacts", secret_key="test-secret-key-of-sufficient-length-000",
                        **TINY_REFERENCES)
        settings = worker_settings(base)
        seeded = seed(settings)
        with session_scope(settings) as s:
            _, auditor = create_api_key(s, settings, tenant_id=seeded.tenant_id, name="auditor", scopes=["auditor"],
                                        actor="test")
        client = TestClient(create_app(settings, enqueue=lambda *_: None), raise_server_exceptions=False)
        headers = {"Authorization": f"Bearer {auditor}"}
        earlier = client.get("/v1/audit/checkpoint", headers=headers)
        assert earlier.status_code == 200, earlier.text
        request_id, job_id = add_unlearn_job(settings, seeded, ["traj-01", "traj-04"])
        worker = WorkerProcess(settings, tmp).start()
        enqueue_job(settings, job_id)
        job = wait_finished(settings, job_id, worker)
        assert job.status == "succeeded", (job.error, worker.log_tail())
        listing = client.get(f"/v1/deletion-requests/{request_id}/certificate", headers=headers).json()
        url = listing["certificates"][0]["verifiable"]
        r = client.get(url, headers=headers)
        assert r.status_code == 200, r.text
        key = client.get("/.well-known/rff-log-key").text.strip()
        early_size = int(earlier.text.split("\n")[1])
        consistency = client.get("/v1/audit/consistency", params={"first": early_size}, headers=headers).json()
        events = client.get("/v1/audit-events?page_size=500", headers=headers).json()["items"]
        yield {"doc": r.json(), "key": key, "verifier": Verifier.parse(key), "earlier": earlier.text,
               "consistency": consistency, "events": events, "signer": log_signer(settings), "tmp": tmp,
               "listing": listing}
    finally:
        if worker is not None:
            worker.stop()
        dispose_engines()
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        redis.Redis.from_url(REDIS_URL).flushdb()


def _standalone(tmp: Path, doc: dict[str, Any], key: str, *extra: str) -> subprocess.CompletedProcess[str]:
    """The standalone script, copied away from the repository, run isolated (no PYTHONPATH, no user site)."""
    work = tmp / f"standalone-{uuid.uuid4().hex[:6]}"
    work.mkdir()
    script = work / STANDALONE.name
    shutil.copy(STANDALONE, script)
    (work / "cert.json").write_text(json.dumps(doc))
    (work / "key.txt").write_text(key + "\n")
    return subprocess.run([sys.executable, "-I", "-c", _ONLY_STDLIB_AND_CRYPTOGRAPHY, str(script), "cert.json",
                           "--public-key", "key.txt", *extra], cwd=work, capture_output=True, text=True,
                          timeout=60)


def test_a_real_certificate_verifies_offline_with_only_the_standard_library_and_cryptography(issued) -> None:  # type: ignore[no-untyped-def]
    doc = issued["doc"]
    body = doc["certificate"]
    assert body["format"] == "rff-deletion-certificate/2"
    assert doc["certificate_sha256"] == issued["listing"]["certificates"][0]["body_sha256"]
    assert doc["audit_entry"]["payload"]["certificate_sha256"] == doc["certificate_sha256"]
    assert doc["log_public_key"] == issued["key"]
    tmp = issued["tmp"]
    (tmp / "earlier.txt").write_text(issued["earlier"])
    (tmp / "consistency.json").write_text(json.dumps(issued["consistency"]))
    done = _standalone(tmp, doc, issued["key"], "--earlier-checkpoint", str(tmp / "earlier.txt"),
                       "--consistency-proof", str(tmp / "consistency.json"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "certificate verified" in done.stdout
    for part in ("certificate_hash", "audit_entry", "entry_binding", "checkpoint_signature", "inclusion_proof",
                 "consistency"):
        assert f"ok   {part}" in done.stdout, done.stdout
    # the service's own verifier agrees, and so does the command
    report = verify_document(doc, issued["verifier"], earlier_checkpoint=issued["earlier"],
                             consistency=issued["consistency"])
    assert report.ok, report.lines()
    (tmp / "cert.json").write_text(json.dumps(doc))
    assert serve.main(["verify-certificate", str(tmp / "cert.json"), "--public-key", issued["key"]]) == 0


def _flip_b64(value: str) -> str:
    raw = bytearray(base64.b64decode(value))
    raw[-1] ^= 1
    return base64.b64encode(bytes(raw)).decode()


def _resign_entry(doc: dict[str, Any]) -> None:
    """What someone who edits the entry and recomputes its (unkeyed) chain hash would do."""
    doc["audit_entry"]["hash"] = event_hash(doc["audit_entry"])


def _edit_evidence(doc: dict[str, Any]) -> None:
    doc["certificate"]["trajectories"]["erased_by_this_job"] = doc["certificate"]["trajectories"][
        "erased_by_this_job"][:1]


def _edit_evidence_and_its_hash(doc: dict[str, Any]) -> None:
    _edit_evidence(doc)
    doc["certificate_sha256"] = hashlib.sha256(rfc8785.dumps(doc["certificate"])).hexdigest()


def _edit_entry(doc: dict[str, Any]) -> None:
    doc["audit_entry"]["payload"]["erased_count"] = 1


def _edit_entry_and_its_hash(doc: dict[str, Any]) -> None:
    _edit_entry(doc)
    _resign_entry(doc)


def _edit_proof(doc: dict[str, Any]) -> None:
    doc["inclusion_proof"][0] = _flip_b64(doc["inclusion_proof"][0])


def _edit_signature(doc: dict[str, Any]) -> None:
    text, _, sig = doc["checkpoint"].rpartition(" ")
    doc["checkpoint"] = f"{text} {_flip_b64(sig.strip())}\n"


def _edit_checkpoint_root(doc: dict[str, Any]) -> None:
    lines = doc["checkpoint"].split("\n")
    lines[2] = _flip_b64(lines[2])
    doc["checkpoint"] = "\n".join(lines)


TAMPERED: dict[str, tuple[Callable[[dict[str, Any]], None], list[str]]] = {
    "evidence in the certificate": (_edit_evidence, ["certificate_hash"]),
    "evidence and the stated hash": (_edit_evidence_and_its_hash, ["entry_binding"]),
    "the audit entry": (_edit_entry, ["audit_entry", "inclusion_proof"]),
    "the audit entry and its chain hash": (_edit_entry_and_its_hash, ["inclusion_proof"]),
    "a hash of the inclusion proof": (_edit_proof, ["inclusion_proof"]),
    "the checkpoint's signature": (_edit_signature, ["checkpoint_signature", "inclusion_proof"]),
    "the checkpoint's root": (_edit_checkpoint_root, ["checkpoint_signature", "inclusion_proof"]),
}


@pytest.mark.parametrize("what", list(TAMPERED))
def test_each_tampered_part_is_named(issued, what: str) -> None:  # type: ignore[no-untyped-def]
    edit, failed = TAMPERED[what]
    doc = copy.deepcopy(issued["doc"])
    edit(doc)
    report = verify_document(doc, issued["verifier"])
    assert report.failed == failed, report.lines()
    done = _standalone(issued["tmp"], doc, issued["key"])
    assert done.returncode == 1 and f"{', '.join(failed)} failed" in done.stdout, done.stdout + done.stderr
    path = issued["tmp"] / f"tampered-{uuid.uuid4().hex[:6]}.json"
    path.write_text(json.dumps(doc))
    assert serve.main(["verify-certificate", str(path), "--public-key", issued["key"]]) == 1


def _rewritten_log(issued: dict[str, Any], signer: Signer) -> tuple[dict[str, Any], merkle.MemoryNodes]:
    """The log as someone holding the database would rewrite it: the first event changed, every chain hash after it
    recomputed, the tree rebuilt, a new checkpoint signed by ``signer``; the certificate re-issued from it."""
    events = copy.deepcopy(issued["events"])
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    events[0]["actor"] = "key:someone-else"
    prev = GENESIS
    for e in events:
        e["prev_hash"] = prev
        e["hash"] = prev = event_hash(e)
    doc = copy.deepcopy(issued["doc"])
    size = doc["tree_size"]
    tree = merkle.MemoryNodes(rfc8785.dumps(e) for e in events[:size])
    seq = doc["audit_entry"]["seq"]
    doc["audit_entry"] = events[seq - 1]
    doc["inclusion_proof"] = [base64.b64encode(p).decode() for p in merkle.inclusion_proof(tree, seq - 1, size)]
    origin = issued["doc"]["checkpoint"].split("\n", 1)[0]
    doc["checkpoint"] = Checkpoint(origin, size, merkle.root(tree, size)).sign(signer)
    return doc, tree


def test_a_rewritten_log_signed_by_another_key_is_refused(issued) -> None:  # type: ignore[no-untyped-def]
    attacker = Signer.generate(issued["verifier"].name)  # the log's name, another key
    doc, _ = _rewritten_log(issued, attacker)
    assert verify_document(doc, attacker.verifier).ok  # internally consistent: only the key gives it away
    report = verify_document(doc, issued["verifier"])
    assert report.failed == ["checkpoint_signature", "inclusion_proof"]
    assert "is not signed by" in report.checks[4].detail
    done = _standalone(issued["tmp"], doc, issued["key"])
    assert done.returncode == 1 and "no signature of" in done.stdout


def test_a_rewritten_log_signed_with_the_real_key_fails_against_an_earlier_checkpoint(issued) -> None:  # type: ignore[no-untyped-def]
    """Whoever holds the signing key can sign a rewritten log; a verifier who kept an earlier checkpoint catches it:
    no consistency proof leads from that checkpoint's root to the new one."""
    doc, tree = _rewritten_log(issued, issued["signer"])
    assert verify_document(doc, issued["verifier"]).ok  # alone, it verifies: the key signs what it is given
    early_size = issued["consistency"]["first"]
    forged = {"first": early_size, "second": doc["tree_size"],
              "proof": [base64.b64encode(p).decode() for p in merkle.consistency_proof(tree, early_size,
                                                                                       doc["tree_size"])]}
    for proof in (forged, issued["consistency"]):  # the forger's proof, or the genuine one: neither fits
        report = verify_document(doc, issued["verifier"], earlier_checkpoint=issued["earlier"], consistency=proof)
        assert report.failed == ["consistency"], report.lines()
        assert "does not reproduce the root" in report.checks[-1].detail
    tmp = issued["tmp"]
    (tmp / "earlier.txt").write_text(issued["earlier"])
    (tmp / "forged.json").write_text(json.dumps(forged))
    done = _standalone(tmp, doc, issued["key"], "--earlier-checkpoint", str(tmp / "earlier.txt"),
                       "--consistency-proof", str(tmp / "forged.json"))
    assert done.returncode == 1 and "consistency failed" in done.stdout, done.stdout
