"""The certificate verifier on documents built here from the published formats (the real worker's certificate is
tests/worker/test_worker_verifiable_certificate.py): a valid one passes, malformed or hostile ones are reported as
the failing part — never an exception — and the command's exit codes."""

from __future__ import annotations

import base64
import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import pytest
import rfc8785

from service import serve
from service.audit_log import GENESIS, event_hash
from service.ledger import merkle
from service.ledger.certificate import DOCUMENT_FORMAT, verify_document
from service.ledger.checkpoint import Checkpoint
from service.ledger.signed_note import Signer

ORIGIN = "test.example/audit-log"
SIGNER = Signer.generate(ORIGIN)


def _entry(seq: int, prev: str, **fields: Any) -> dict[str, Any]:
    entry = {"seq": seq, "id": f"e{seq}", "tenant_id": "t1", "created_at": "2026-12-22T08:00:00.000000+00:00",
             "event_type": "test.event", "actor": "test", "model_id": None, "model_version_id": None,
             "request_id": None, "job_id": None, "trajectory_keys": [], "payload": {"i": seq, "x": 1e-7},
             "prev_hash": prev, **fields}
    entry["hash"] = event_hash(entry)
    return entry


def document(kind: str | None = None, event_type: str = "unlearning.completed") -> dict[str, Any]:
    """A five-event log whose fourth event (``event_type``) certifies a body (of ``kind``, when given)."""
    body = {"format": "rff-deletion-certificate/2", "certificate_id": "c1", "tenant_id": "t1", "job": {"id": "j1"},
            "auditors": [{"auc": 1.0, "positive_rate": 0.25}], "tiny": 1e-9, **({"kind": kind} if kind else {})}
    digest = hashlib.sha256(rfc8785.dumps(body)).hexdigest()
    entries, prev = [], GENESIS
    for seq in range(1, 6):
        extra = {"event_type": event_type, "job_id": "j1",
                 "payload": {"certificate_id": "c1", "certificate_sha256": digest}} if seq == 4 else {}
        entries.append(_entry(seq, prev, **extra))
        prev = entries[-1]["hash"]
    tree = merkle.MemoryNodes(rfc8785.dumps(e) for e in entries)
    return {"format": DOCUMENT_FORMAT, "certificate": body, "certificate_sha256": digest, "audit_entry": entries[3],
            "leaf_index": 3, "tree_size": 5,
            "inclusion_proof": [base64.b64encode(p).decode() for p in merkle.inclusion_proof(tree, 3, 5)],
            "checkpoint": Checkpoint(ORIGIN, 5, merkle.root(tree, 5)).sign(SIGNER),
            "log_public_key": str(SIGNER.verifier)}


def test_a_document_built_from_the_formats_verifies() -> None:
    report = verify_document(document(), SIGNER.verifier, origin=ORIGIN)
    assert report.ok, report.lines()
    assert [c.part for c in report.checks] == ["document", "certificate_hash", "audit_entry", "entry_binding",
                                               "checkpoint_signature", "inclusion_proof"]
    assert verify_document(document(), SIGNER.verifier, origin="another.example/log").failed == [
        "checkpoint_signature", "inclusion_proof"]


def _set(path: str, value: Any) -> dict[str, Any]:
    doc = document()
    *parents, last = path.split(".")
    target = doc
    for name in parents:
        target = target[name]
    target[last] = value
    return doc


@pytest.mark.parametrize("doc, failed, says", [
    ([1, 2], ["document"], "not a JSON object"),
    (_set("format", "rff-verifiable-certificate/9"), ["document"], "unknown document format"),
    (_set("leaf_index", "3"), ["document"], "'leaf_index'"),
    (_set("inclusion_proof", ["not base64!"]), ["document"], "not base64"),
    (_set("inclusion_proof", [base64.b64encode(b"short").decode()]), ["document"], "not 32 bytes"),
    (_set("certificate.tiny", float("nan")), ["certificate_hash"], "cannot encode"),
    (_set("audit_entry.payload.n", 2**60), ["audit_entry", "inclusion_proof"], None),
    (_set("leaf_index", 2), ["audit_entry", "inclusion_proof"], "is not event 4's leaf"),
    (_set("tree_size", 6), ["inclusion_proof"], "the checkpoint's is 5"),
    (_set("audit_entry.payload", {"certificate_id": "c1"}), ["audit_entry", "entry_binding", "inclusion_proof"],
     "format /1"),
])
def test_malformed_and_hostile_documents_name_the_part(doc: Any, failed: list[str], says: str | None) -> None:
    report = verify_document(doc, SIGNER.verifier)
    assert report.failed == failed, report.lines()
    if says is not None:
        assert any(says in c.detail for c in report.checks if not c.ok), report.lines()


@pytest.mark.parametrize("kind, event_type, ok", [
    ("purge", "purge.completed", True),  # raw data purged with no model behind it (worker.purge)
    ("purge", "unlearning.completed", False),
    (None, "purge.completed", False),
])
def test_the_entry_must_be_the_event_of_the_certificates_kind(kind: str | None, event_type: str, ok: bool) -> None:
    report = verify_document(document(kind, event_type), SIGNER.verifier)
    assert report.failed == ([] if ok else ["entry_binding"]), report.lines()


def test_consistency_needs_the_proof_for_the_two_sizes() -> None:
    doc = document()
    early = Checkpoint(ORIGIN, 5, base64.b64decode(doc["checkpoint"].split("\n")[2])).sign(SIGNER)
    same = verify_document(doc, SIGNER.verifier, earlier_checkpoint=early, consistency={"proof": []})
    assert same.ok, same.lines()  # the same size and root: nothing to prove
    other_key = Checkpoint(ORIGIN, 5, bytes(32)).sign(Signer.generate(ORIGIN))
    report = verify_document(doc, SIGNER.verifier, earlier_checkpoint=other_key, consistency={"proof": []})
    assert report.failed == ["consistency"] and "not signed by the trusted key" in report.checks[-1].detail
    fork = Checkpoint(ORIGIN, 5, bytes(32)).sign(SIGNER)  # the same size signed with another root: a fork
    report = verify_document(doc, SIGNER.verifier, earlier_checkpoint=fork, consistency={"proof": []})
    assert report.failed == ["consistency"] and "different roots" in report.checks[-1].detail


def test_the_command_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cert = tmp_path / "cert.json"
    cert.write_text(json.dumps(document()))
    key = tmp_path / "log.key"
    key.write_text(f"{SIGNER.verifier}\n")
    assert serve.main(["verify-certificate", str(cert), "--public-key", str(key)]) == 0
    assert "certificate verified" in capsys.readouterr().out
    bad = copy.deepcopy(document())
    bad["certificate"]["tiny"] = 2e-9
    cert.write_text(json.dumps(bad))
    assert serve.main(["verify-certificate", str(cert), "--public-key", str(SIGNER.verifier)]) == 1
    assert "certificate_hash failed" in capsys.readouterr().err
    assert serve.main(["verify-certificate", str(tmp_path / "missing.json"), "--public-key", str(key)]) == 2
    key.write_text("not a key\n")
    assert serve.main(["verify-certificate", str(cert), "--public-key", str(key)]) == 2
