"""The deletion certificate's body: a self-contained JSON statement an auditor can check offline.

The body states what was erased (trajectory IDs as keyed hashes only), from which model (versions and weights
SHA-256 before and after), which dataset versions (before, after, and the purged ones), how (method and resolved
config, gradient steps) and with what evidence (a per-layer Fisher summary, auditor results before and after,
evaluation returns, the verdict)::

    body_sha256 = SHA-256( JCS(body) )      (RFC 8785: a verifier in any language recomputes it)

The job's ``unlearning.completed`` audit event carries ``certificate_sha256 = body_sha256`` in its payload, so the
log commits to the body; the verifiable document (:mod:`service.ledger.certificate`) adds that event, its
inclusion proof and a signed checkpoint. The body is normalised through canonical JSON before it is hashed and
stored, so the stored body re-hashes to exactly that value.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from datetime import datetime
from typing import Any

import rfc8785

from service.security import canonical_json

__all__ = ["CERTIFICATE_FORMAT", "auditor_summary", "body_sha256", "certificate_head", "evaluation_summary",
           "fisher_summary", "normalise"]

CERTIFICATE_FORMAT = "rff-deletion-certificate/2"
"""/2: the body is hashed as RFC 8785 JSON and the audit event commits to that hash (/1: Python's sorted JSON,
and the body named the event)."""

_EVAL_KEYS = ("suite", "episodes", "mean_return", "std_return", "mean_normalized", "ci95_mean_return",
              "ci95_mean_normalized", "reused", "evaluated_by_job_id")


def certificate_head(certificate_id: str, issued_at: datetime, job: Any, request: Any | None, *, run_job_id: str,
                     merged_into_job_id: str | None) -> dict[str, Any]:
    """The fields every certificate body opens with (unlearning and purge alike): its identity, the tenant, the
    deletion request it answers (None for an operator's purge) and the job that did the work."""
    return {
        "format": CERTIFICATE_FORMAT,
        "certificate_id": certificate_id,
        "issued_at": issued_at.isoformat(),
        "tenant_id": job.tenant_id,
        "deletion_request": None if request is None else {
            "id": request.id, "reason": request.reason, "selector": request.selector,
            "created_at": request.created_at.isoformat()},
        "job": {"id": job.id, "run_job_id": run_job_id, "merged_into_job_id": merged_into_job_id,
                "attempts": job.attempts},
    }


def normalise(value: Any) -> Any:
    """``value`` as the database will give it back: canonical JSON round trip (sorted keys, no NaN)."""
    return json.loads(canonical_json(value))


def body_sha256(body: Mapping[str, Any]) -> str:
    """SHA-256 of the body's RFC 8785 canonical form, hex."""
    return hashlib.sha256(rfc8785.dumps(dict(body))).hexdigest()


def fisher_summary(layers: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per layer: scalars kept, nested statistics reduced to their mean, lists (top-k) dropped."""
    out = []
    for row in layers:
        stats = row.get("stats", {})
        summary: dict[str, Any] = {}
        for key, value in stats.items():
            if isinstance(value, Mapping):
                if "mean" in value:
                    summary[f"{key}_mean"] = value["mean"]
            elif isinstance(value, int | float | str | bool) or value is None:
                summary[key] = value
        out.append({"layer": str(row.get("layer")), **summary})
    return out


def auditor_summary(audits: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per audit: who judged what, the rate / AUC, and (TrajAuditor) the decision rule and critical value used."""
    out = []
    for a in audits:
        row = {"auditor": a.get("auditor"), "subject": a.get("subject"), "positive_rate": a.get("positive_rate"),
               "auc": a.get("auc")}
        report = a.get("report") or {}
        if report.get("decision_rule") is not None:
            row["decision_rule"] = report["decision_rule"]
        if report.get("shadows") is not None:  # what TrajAuditor's shadows were fine-tuned on, and by whom
            row["shadows"] = {k: report["shadows"].get(k) for k in ("data", "built_in_this_job")}
        out.append(row)
    return out


def evaluation_summary(evaluations: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [{"subject": e.get("subject"), **{k: (e.get("metrics") or {}).get(k) for k in _EVAL_KEYS}}
            for e in evaluations]
