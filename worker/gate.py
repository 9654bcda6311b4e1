"""The utility gate a finished unlearning run must pass before its model version goes live (issue 15, item 4).

Two comparisons, each :func:`rff_core.audit.verdict.utility_gate` (per-episode returns, normalised where the
suite defines it, Welch interval at level 1 − 2α; ``utility_loss`` ⇔ upper bound of μ_after − s·μ_before < 0):

* **against the base** — the run's own before/after evaluations (``eval_episodes`` rollouts of the base and of
  the new weights, same seeds): the loss this one request caused;
* **against the original** — the evaluation recorded for the lineage's *original* version (the root of the
  parent chain: the trained or uploaded version every later one descends from), when one is recorded
  (``Evaluation`` rows of that version: its train job's, else the earliest request's ``before``): the loss
  accumulated over every request so far. Without it, each of many small requests passes the base gate while the
  model decays (the issue's repro: six 1 % requests took the normalised return from 23.4 to 1.2, each passing).
  When the base *is* the original, the base gate already is this comparison and the second one is skipped.

The run is **held** when either says ``utility_loss``; ``uncertain`` and ``insufficient_data`` do not hold a run
(the gate holds on evidence of a loss, not on missing evidence; both are shown with their numbers). The share s is
the deployment's ``RFF_UTILITY_SHARE`` (default 0.9) unless the job's ``audit_overrides.utility_share`` says
otherwise, α the verdict's (``verdict_alpha``, 0.05).

The reference stays the original even after a person accepted a loss: an accepted version is not a new baseline,
so every later request whose result is below s × the original's return is held again and a person sees it (the
gate applies to every later request on a version, accepted ones included). This asks a person more often after
an acceptance; it is the only rule under which losses cannot accumulate without anyone deciding on them.

No torch here: the verdict module is imported inside :func:`judge`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.models import Evaluation, Job, ModelVersion

__all__ = ["GateDecision", "judge", "original_evaluation", "original_version"]


@dataclass(frozen=True)
class GateDecision:
    """Whether the run is held, and the numbers behind it (``to_dict`` goes into job results and certificates)."""

    hold: bool
    share: float
    alpha: float
    base: dict[str, Any] | None
    original: dict[str, Any] | None

    @property
    def reasons(self) -> list[str]:
        return [name for name, gate in (("base", self.base), ("original", self.original))
                if gate is not None and gate.get("flag")]

    def to_dict(self) -> dict[str, Any]:
        return {"status": "utility_loss" if self.hold else "passed", "hold": self.hold, "share": self.share,
                "alpha": self.alpha, "flagged_against": self.reasons, "base": self.base, "original": self.original}


def original_version(session: Session, version: ModelVersion) -> ModelVersion:
    """The root of ``version``'s parent chain."""
    current, seen = version, {version.id}
    while current.parent_version_id is not None and current.parent_version_id not in seen:
        parent = session.get(ModelVersion, current.parent_version_id)
        if parent is None:
            break
        seen.add(parent.id)
        current = parent
    return current


def original_evaluation(session: Session, original: ModelVersion) -> Evaluation | None:
    """The evaluation recorded for ``original``: its own train job's, else the earliest job's (by creation)."""
    rows = list(session.execute(select(Evaluation, Job.created_at).join(Job, Job.id == Evaluation.job_id).where(
        Evaluation.model_version_id == original.id).order_by(Job.created_at, Evaluation.id)).all())
    if not rows:
        return None
    own = [e for e, _ in rows if e.job_id == original.created_by_job_id]
    return own[0] if own else rows[0][0]


def judge(session: Session, base: ModelVersion, evaluations: Sequence[Mapping[str, Any]], *, share: float,
          alpha: float | None = None) -> GateDecision:
    """The gate on a run from ``base`` whose before/after evaluations are ``evaluations`` (module docstring);
    ``alpha`` None: the verdict's default."""
    from rff_core.audit.verdict import VerdictConfig, utility_from_metrics

    config = VerdictConfig(utility_share=share) if alpha is None else VerdictConfig(alpha=float(alpha),
                                                                                   utility_share=share)
    alpha = config.alpha
    by_subject = {str(e["subject"]): e["metrics"] for e in evaluations}
    after = by_subject.get("after")
    base_gate = utility_from_metrics(by_subject.get("before"), after, config)
    if base_gate is not None:
        base_gate = {**base_gate, "reference": "base", "version_id": base.id, "version": base.version}
    root = original_version(session, base)
    original_gate = None
    if root.id != base.id:
        recorded = original_evaluation(session, root)
        gate = None if recorded is None else utility_from_metrics(recorded.metrics, after, config)
        if gate is not None and recorded is not None:
            original_gate = {**gate, "reference": "original", "version_id": root.id, "version": root.version,
                             "evaluation_job_id": recorded.job_id}
    hold = any(g is not None and g.get("flag") for g in (base_gate, original_gate))
    return GateDecision(hold=hold, share=share, alpha=alpha, base=base_gate, original=original_gate)
