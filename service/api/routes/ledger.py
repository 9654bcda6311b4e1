"""The verifiable audit log: the signing key, signed checkpoints, inclusion and consistency proofs, and
certificates that verify offline (:mod:`service.ledger`).

``GET /.well-known/rff-log-key`` serves the checkpoint-signing key's verifier key to anyone: it is public, and a
verifier should pin it once (out of band, or from here on first use) rather than trust each certificate's copy.
The rest is auditor scope. A checkpoint states the size of the deployment's one log, which holds every tenant's
events: an auditor of one tenant learns how many events the deployment has logged (each certificate's
``audit_seq`` already tells it), never their contents — inclusion proofs are hashes of subtrees, and
``/v1/audit-events/{seq}/inclusion-proof`` answers only for the caller's own events.

Checkpoints carry no timestamp, so the checkpoint of a given size is always the same note; ``?tree_size=`` asks
for an earlier one (to compare with a saved checkpoint, with a consistency proof between the two sizes).
"""

from __future__ import annotations

import base64
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import PlainTextResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.common import get_owned, problems
from service.api.deps import Auditor, SessionDep, StateDep
from service.api.schemas import ConsistencyProofOut, InclusionProofOut
from service.audit_chainer import chain_all
from service.ledger import merkle
from service.ledger.certificate import certificate_document, consistency_document, signed_checkpoint
from service.ledger.keys import log_signer
from service.ledger.tree import SqlNodes, audit_entry, sync_tree, tree_size
from service.models import AuditEvent, Certificate
from service.problems import ProblemError
from service.settings import Settings

__all__ = ["WELL_KNOWN_KEY", "router", "well_known_router"]

WELL_KNOWN_KEY = "/.well-known/rff-log-key"

router = APIRouter(prefix="/v1", tags=["audit"])
well_known_router = APIRouter(tags=["audit"])

_NOTE = {200: {"content": {"text/plain": {}}, "description": "A C2SP signed note."}}


def _current_size(settings: Settings, session: Session) -> int:
    """The tree's size once every committed event is chained and in the tree."""
    chain_all(settings)
    if sync_tree(session):  # only after an upgrade from a release without the tree
        session.commit()
    return tree_size(session)


def _size_param(value: int | None, current: int, name: str) -> int:
    if value is None:
        return current
    if not 0 <= value <= current:
        raise ProblemError(400, "tree-size-out-of-range",
                           f"{name}={value} is outside the audit log's tree, which has {current} leaves.",
                           tree_size=current)
    return value


@well_known_router.get(WELL_KNOWN_KEY, response_class=PlainTextResponse, operation_id="getLogKey",
                       summary="The verifier key of the audit log's checkpoints (C2SP signed-note, Ed25519; public)",
                       responses={200: {"content": {"text/plain": {}}, "description": "name+keyid+base64 key"}})
def log_key(state: StateDep) -> PlainTextResponse:
    return PlainTextResponse(f"{log_signer(state.settings).verifier}\n")


@router.get("/audit/checkpoint", operation_id="getAuditCheckpoint",
            summary="The audit log's signed checkpoint (C2SP tlog-checkpoint; auditor scope)",
            responses={**_NOTE, **problems(400, 401, 403)})
def checkpoint(principal: Auditor, session: SessionDep, state: StateDep,
               tree_size_: Annotated[int | None, Query(alias="tree_size", ge=0, le=2**62,
                                                       description="An earlier size (default: the current one).")]
               = None) -> PlainTextResponse:
    size = _size_param(tree_size_, _current_size(state.settings, session), "tree_size")
    note, _ = signed_checkpoint(session, log_signer(state.settings), state.settings.log_origin, size)
    return PlainTextResponse(note)


@router.get("/audit/consistency", response_model=ConsistencyProofOut, operation_id="getAuditConsistencyProof",
            summary="RFC 9162 consistency proof between two tree sizes (auditor scope)",
            responses=problems(400, 401, 403))
def consistency(principal: Auditor, session: SessionDep, state: StateDep,
                first: Annotated[int, Query(ge=0, le=2**62, description="The earlier tree size.")],
                second: Annotated[int | None, Query(ge=0, le=2**62,
                                                    description="The later size (default: the current one).")]
                = None) -> ConsistencyProofOut:
    current = _current_size(state.settings, session)
    second = _size_param(second, current, "second")
    first = _size_param(first, current, "first")
    if first > second:
        raise ProblemError(400, "tree-size-out-of-range", f"first={first} is larger than second={second}.",
                           tree_size=current)
    return ConsistencyProofOut(**consistency_document(session, first, second))


@router.get("/audit-events/{seq}/inclusion-proof", response_model=InclusionProofOut,
            operation_id="getAuditInclusionProof",
            summary="RFC 9162 inclusion proof of one of the tenant's audit events (auditor scope)",
            responses=problems(400, 401, 403, 404))
def inclusion(seq: int, principal: Auditor, session: SessionDep, state: StateDep,
              tree_size_: Annotated[int | None, Query(alias="tree_size", ge=1, le=2**62,
                                                      description="The tree to prove it in (default: the current "
                                                                  "one).")] = None) -> InclusionProofOut:
    current = _current_size(state.settings, session)
    # seq is a BIGINT: a number past its range names no event (and must not reach the database as one)
    event = None if not 1 <= seq < 2**63 else session.execute(select(AuditEvent).where(
        AuditEvent.seq == seq, AuditEvent.tenant_id == principal.tenant_id)).scalar_one_or_none()
    if event is None:
        raise ProblemError(404, "not-found", f"No audit event with seq {seq} exists.", resource="audit event",
                           id=str(seq))
    size = _size_param(tree_size_, current, "tree_size")
    if size < seq:
        raise ProblemError(400, "tree-size-out-of-range", f"event {seq} is not in the tree of size {size}.",
                           tree_size=current)
    proof = merkle.inclusion_proof(SqlNodes(session), seq - 1, size)
    return InclusionProofOut(leaf_index=seq - 1, tree_size=size, entry=audit_entry(event),
                             proof=[base64.b64encode(p).decode() for p in proof])


@router.get("/certificates/{certificate_id}", operation_id="getVerifiableCertificate",
            summary="A deletion certificate with its audit entry, inclusion proof and signed checkpoint, to verify "
                    "offline with 'rff verify-certificate' (auditor scope)",
            responses={200: {"description": "The verifiable certificate (service.ledger.certificate)."},
                       **problems(401, 403, 404)})
def verifiable_certificate(certificate_id: str, principal: Auditor, session: SessionDep,
                           state: StateDep) -> dict[str, Any]:
    certificate = get_owned(session, Certificate, certificate_id, principal.tenant_id, "certificate")
    _current_size(state.settings, session)
    return certificate_document(session, certificate, log_signer(state.settings), state.settings.log_origin)
