"""The verifiable certificate: a deletion certificate with everything needed to check it offline.

A document (``GET /v1/certificates/{id}``; ``rff verify-certificate`` checks it)::

    {
      "format":             "rff-verifiable-certificate/1",
      "certificate":        body (worker.certificate: what was erased, how, with what evidence),
      "certificate_sha256": hex SHA-256( JCS(body) ),
      "audit_entry":        the entry of the body's unlearning.completed event (service.ledger.tree.ENTRY_FIELDS),
      "leaf_index":         entry.seq − 1,
      "tree_size":          the size of the checkpoint's tree,
      "inclusion_proof":    [ base64 hash, … ]   RFC 9162 PATH(leaf_index, D[tree_size]),
      "checkpoint":         the C2SP signed note of (origin, tree_size, root) (service.ledger.checkpoint),
      "log_public_key":     the signer's verifier key (information only: check against a key you trust)
    }

What :func:`verify_document` checks, each check named in its report (the parts a tamperer could change):

    part                   passes when
    document               the format is known and every field has its type
    certificate_hash       SHA-256(JCS(certificate)) = certificate_sha256
    audit_entry            the entry's chain hash recomputes (service.audit_log.event_hash) and
                           leaf_index = seq − 1
    entry_binding          the entry is this certificate's unlearning.completed event (purge.completed for a
                           purge certificate, kind "purge"): its payload's
                           certificate_sha256 and certificate_id, its tenant and job are the certificate's
    checkpoint_signature   the checkpoint is signed by the trusted key (and, if asked, of the expected origin)
    inclusion_proof        tree_size is the checkpoint's, and the proof leads from
                           leaf_hash(JCS(audit_entry)) at leaf_index to the checkpoint's root
    consistency            (with an earlier checkpoint and a consistency proof) the earlier one, signed by the
                           same key, is a prefix of this one: the log was only appended to since

Certificates of format /1 (before the log committed to the body's hash) fail ``entry_binding``, saying so.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import rfc8785
from sqlalchemy.orm import Session

from service.audit_log import event_hash
from service.ledger import merkle
from service.ledger.checkpoint import Checkpoint, open_checkpoint
from service.ledger.signed_note import NoteError, Signer, Verifier
from service.ledger.tree import ENTRY_FIELDS, SqlNodes, audit_entry, entry_leaf, tree_size
from service.models import AuditEvent, Certificate

__all__ = ["DOCUMENT_FORMAT", "PARTS", "CertificateReport", "Check", "certificate_document", "completion_event",
           "consistency_document", "signed_checkpoint", "verify_document"]

DOCUMENT_FORMAT = "rff-verifiable-certificate/1"
PARTS = ("document", "certificate_hash", "audit_entry", "entry_binding", "checkpoint_signature", "inclusion_proof",
         "consistency")


def _b64(digests: Sequence[bytes]) -> list[str]:
    return [base64.b64encode(d).decode() for d in digests]


def signed_checkpoint(session: Session, signer: Signer, origin: str, size: int | None = None) -> tuple[str, int]:
    """The signed checkpoint of the stored tree at ``size`` (None: its current size), and that size."""
    size = tree_size(session) if size is None else size
    return Checkpoint(origin, size, merkle.root(SqlNodes(session), size)).sign(signer), size


def certificate_document(session: Session, certificate: Certificate, signer: Signer, origin: str) -> dict[str, Any]:
    """The verifiable document of a stored certificate, proven against the tree's current size."""
    event = session.get(AuditEvent, certificate.audit_seq)
    if event is None or event.hash != certificate.audit_hash:
        raise RuntimeError(f"certificate {certificate.id}'s audit event {certificate.audit_seq} is missing or altered")
    note, size = signed_checkpoint(session, signer, origin)
    return {
        "format": DOCUMENT_FORMAT,
        "certificate": certificate.body,
        "certificate_sha256": certificate.body_sha256,
        "audit_entry": audit_entry(event),
        "leaf_index": event.seq - 1,
        "tree_size": size,
        "inclusion_proof": _b64(merkle.inclusion_proof(SqlNodes(session), event.seq - 1, size)),
        "checkpoint": note,
        "log_public_key": str(signer.verifier),
    }


def consistency_document(session: Session, first: int, second: int) -> dict[str, Any]:
    """PROOF(first, D[second]) of the stored tree (sizes checked by the caller)."""
    return {"first": first, "second": second,
            "proof": _b64(merkle.consistency_proof(SqlNodes(session), first, second))}


@dataclass(frozen=True)
class Check:
    part: str
    ok: bool
    detail: str


@dataclass
class CertificateReport:
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)

    @property
    def failed(self) -> list[str]:
        """The parts that failed, in the order checked."""
        return [c.part for c in self.checks if not c.ok]

    def add(self, part: str, ok: bool, detail: str) -> bool:
        self.checks.append(Check(part, ok, detail))
        return ok

    def lines(self) -> list[str]:
        return [f"{'ok  ' if c.ok else 'FAIL'} {c.part}: {c.detail}" for c in self.checks]


def _digests(value: Any, what: str) -> list[bytes]:
    if not isinstance(value, list):
        raise ValueError(f"{what} is not a list of base64 hashes")
    out = []
    for item in value:
        try:
            digest = base64.b64decode(item, validate=True)
        except (binascii.Error, ValueError, TypeError) as exc:
            raise ValueError(f"{what} holds a value that is not base64") from exc
        if len(digest) != 32:
            raise ValueError(f"{what} holds a hash that is not 32 bytes")
        out.append(digest)
    return out


def _jcs_sha256(value: Any) -> str | None:
    try:
        return hashlib.sha256(rfc8785.dumps(value)).hexdigest()
    except rfc8785.CanonicalizationError:
        return None


def _shape(doc: Any) -> str | None:
    """Why ``doc`` is not a well-formed document, or None."""
    if not isinstance(doc, Mapping):
        return "the document is not a JSON object"
    if doc.get("format") != DOCUMENT_FORMAT:
        return f"unknown document format {doc.get('format')!r} (this verifier reads {DOCUMENT_FORMAT})"
    types = {"certificate": Mapping, "certificate_sha256": str, "audit_entry": Mapping, "leaf_index": int,
             "tree_size": int, "inclusion_proof": list, "checkpoint": str}
    for name, kind in types.items():
        if not isinstance(doc.get(name), kind) or isinstance(doc.get(name), bool):
            return f"the document's {name!r} is missing or not a {kind.__name__}"
    missing = [f for f in ENTRY_FIELDS if f not in doc["audit_entry"]]
    if missing:
        return f"the audit entry lacks {', '.join(missing)}"
    return None


def _check_entry(report: CertificateReport, doc: Mapping[str, Any]) -> None:
    entry = doc["audit_entry"]
    try:
        recomputed = event_hash(dict(entry))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        report.add("audit_entry", False, f"the entry's chain hash cannot be recomputed: {exc}")
        return
    if recomputed != entry["hash"]:
        report.add("audit_entry", False, f"the entry of event {entry['seq']} does not match its chain hash: the entry "
                                         "was altered")
    elif doc["leaf_index"] != entry["seq"] - 1:
        report.add("audit_entry", False, f"leaf_index {doc['leaf_index']} is not event {entry['seq']}'s leaf "
                                         f"({entry['seq'] - 1})")
    else:
        report.add("audit_entry", True, f"event {entry['seq']} ({entry['event_type']}) matches its chain hash")


def completion_event(body: Mapping[str, Any]) -> str:
    """The audit event that commits to a certificate body: ``purge.completed`` for a purge certificate (raw data
    erased with no model behind it, ``kind`` = ``purge``), else ``unlearning.completed``. Both the body's kind
    (under ``certificate_sha256``) and the entry's type (under its chain hash) are covered, so neither can be
    swapped alone."""
    return "purge.completed" if body.get("kind") == "purge" else "unlearning.completed"


def _check_binding(report: CertificateReport, doc: Mapping[str, Any]) -> None:
    body, entry = doc["certificate"], doc["audit_entry"]
    payload = entry.get("payload") if isinstance(entry.get("payload"), Mapping) else {}
    if "certificate_sha256" not in payload:
        report.add("entry_binding", False, "the audit entry does not commit to a certificate hash (a certificate of "
                                           "format /1, issued before the log recorded it)")
        return
    wrong = [name for name, ok in (
        ("payload.certificate_sha256", payload.get("certificate_sha256") == doc["certificate_sha256"]),
        ("payload.certificate_id", payload.get("certificate_id") == body.get("certificate_id")),
        ("event_type", entry.get("event_type") == completion_event(body)),
        ("tenant_id", entry.get("tenant_id") == body.get("tenant_id")),
        ("job_id", entry.get("job_id") == (body.get("job") or {}).get("id"))) if not ok]
    if wrong:
        report.add("entry_binding", False, f"the audit entry is not this certificate's event ({', '.join(wrong)} "
                                           "differ)")
    else:
        report.add("entry_binding", True, "the audit entry records this certificate's hash")


def _verify_note(report: CertificateReport, part: str, note: str, verifier: Verifier,
                 origin: str | None) -> Checkpoint | None:
    try:
        checkpoint = open_checkpoint(note, verifier, origin=origin)
    except NoteError as exc:
        report.add(part, False, str(exc))
        return None
    report.add(part, True, f"signed by {verifier.name}+{verifier.key_id.hex()}: {checkpoint.origin}, tree size "
                           f"{checkpoint.size}")
    return checkpoint


def verify_document(doc: Any, verifier: Verifier, *, origin: str | None = None, earlier_checkpoint: str | None = None,
                    consistency: Mapping[str, Any] | None = None) -> CertificateReport:
    """Check a document offline (see the module docstring); with ``earlier_checkpoint`` (a note signed by the same
    key, e.g. one saved from an earlier certificate) and ``consistency`` (``GET /v1/audit/consistency`` between
    the two sizes), also that the log only grew between them."""
    report = CertificateReport()
    problem = _shape(doc)
    if problem is None:
        try:
            proof = _digests(doc["inclusion_proof"], "inclusion_proof")
        except ValueError as exc:
            problem = str(exc)
    if problem is not None:
        report.add("document", False, problem)
        return report
    report.add("document", True, DOCUMENT_FORMAT)
    digest = _jcs_sha256(doc["certificate"])
    if digest is None:
        report.add("certificate_hash", False, "the certificate holds values RFC 8785 cannot encode (NaN, integers "
                                              "beyond 2^53)")
    else:
        report.add("certificate_hash", digest == doc["certificate_sha256"],
                   f"SHA-256(JCS(certificate)) = {digest}" if digest == doc["certificate_sha256"] else
                   f"SHA-256(JCS(certificate)) is {digest}, not the stated {doc['certificate_sha256']}: the "
                   "certificate was altered")
    _check_entry(report, doc)
    _check_binding(report, doc)
    checkpoint = _verify_note(report, "checkpoint_signature", doc["checkpoint"], verifier, origin)
    if checkpoint is None:
        report.add("inclusion_proof", False, "not checked: no trusted checkpoint to check it against")
    elif checkpoint.size != doc["tree_size"]:
        report.add("inclusion_proof", False, f"the proof is for a tree of size {doc['tree_size']}, the checkpoint's "
                                             f"is {checkpoint.size}")
    else:
        try:
            leaf = merkle.leaf_hash(entry_leaf(doc["audit_entry"]))
            merkle.verify_inclusion(doc["leaf_index"], doc["tree_size"], leaf, proof, checkpoint.root)
        except (merkle.ProofError, rfc8785.CanonicalizationError) as exc:
            report.add("inclusion_proof", False, f"{exc}: the entry or the proof was altered")
        else:
            report.add("inclusion_proof", True, f"leaf {doc['leaf_index']} is in the checkpoint's tree of size "
                                                f"{checkpoint.size}")
    if earlier_checkpoint is not None and checkpoint is not None:
        _check_consistency(report, checkpoint, earlier_checkpoint, consistency or {}, verifier, origin)
    return report


def _check_consistency(report: CertificateReport, current: Checkpoint, earlier_note: str,
                       consistency: Mapping[str, Any], verifier: Verifier, origin: str | None) -> None:
    earlier = _verify_note(CertificateReport(), "consistency", earlier_note, verifier, origin)
    if earlier is None:
        report.add("consistency", False, "the earlier checkpoint is not signed by the trusted key")
        return
    small, large = sorted((earlier, current), key=lambda c: c.size)
    try:
        if (consistency.get("first"), consistency.get("second")) != (small.size, large.size) and small.size != \
                large.size:
            raise merkle.ProofError(f"the consistency proof is for sizes {consistency.get('first')} → "
                                    f"{consistency.get('second')}, not {small.size} → {large.size}")
        path = _digests(consistency.get("proof", []), "the consistency proof")
        merkle.verify_consistency(small.size, large.size, small.root, large.root, path)
    except (merkle.ProofError, ValueError) as exc:
        report.add("consistency", False, str(exc))
    else:
        report.add("consistency", True, f"the tree of size {small.size} is a prefix of the tree of size {large.size}")
