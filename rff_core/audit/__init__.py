"""Audits of unlearning: did a model forget D_f while keeping D_r?

* :class:`TrajAuditor` — the reference TrajAuditor (anchors §2.5): shadow agents fine-tuned on D_r
  (:class:`ShadowSet`, saved once per model version and dataset, refused for any other), windowed
  discounted sums of Q as trajectory features, W1 distances and the reference's Grubbs-like outlier test.
  It reads the critic (its features are Q values), which the judged methods also edit.
* :class:`PolicyMembershipAuditor` — reads only the policy: the actor's per-trajectory denoising loss,
  calibrated on the dataset's held-out trajectories (non-members) and a sample of D_r (members).
* :class:`MembershipAuditor` — the calibrated per-trajectory audit (LiRA / U-LiRA): likelihood ratios of the
  actor's and critic's scores against a :class:`ReferenceSet` of agents trained from scratch on random halves of
  the data (built once per model version), AUC and TPR at low FPR with bootstrap intervals (``membership.py``).
* :mod:`~rff_core.audit.verdict` — the certificate's verdict: an equivalence test of D_f against held-out data
  after unlearning, gated by the power measured before; the controls; behaviour and utility rules.

Both return frozen reports whose ``to_dict()`` ``json.dumps`` accepts (non-finite numbers become null).
Shared primitives: :mod:`~rff_core.audit.stats` (outlier test, W1, AUC, thresholds),
:mod:`~rff_core.audit.intervals` (DeLong, bootstrap, TPR at FPR, Welch),
:mod:`~rff_core.audit.draws` (named random streams, fixed samples), :mod:`~rff_core.audit.fingerprint`.
"""

from rff_core.audit.draws import sample_ids, stream_generator, stream_seed
from rff_core.audit.fingerprint import POLICY_MODULES, agent_fingerprint, policy_fingerprint
from rff_core.audit.membership import (
    MembershipAuditConfig,
    MembershipAuditor,
    MembershipReport,
    ReferenceConfig,
    ReferenceMismatchError,
    ReferenceSet,
    ScoreConfig,
)
from rff_core.audit.policy_membership import (
    POLICY_AUDIT_READS,
    MembershipScore,
    PolicyAuditConfig,
    PolicyAuditReport,
    PolicyMembershipAuditor,
)
from rff_core.audit.report import positive_rate, to_jsonable
from rff_core.audit.shadows import SHADOW_SET_FORMAT, ShadowConfig, ShadowMismatchError, ShadowSet
from rff_core.audit.stats import (
    balanced_accuracy_threshold,
    grubbs_critical_value,
    grubbs_statistic,
    mann_whitney_auc,
    quantile_threshold,
    wasserstein_1,
)
from rff_core.audit.trajauditor import (
    NullReference,
    TrajAuditor,
    TrajAuditorConfig,
    TrajAuditReport,
    TrajectoryVerdict,
    decide,
    null_reference,
)
from rff_core.audit.value_features import (
    ActionMode,
    ValuePairing,
    pairing_values,
    perturbation,
    policy_actions,
    windowed_discounted_sums,
)
from rff_core.audit.verdict import (
    VerdictConfig,
    behaviour_verdict,
    membership_verdict,
    negative_control,
    positive_control,
    power_control,
    utility_gate,
    verdict_from_reports,
)

__all__ = [
    "POLICY_AUDIT_READS",
    "POLICY_MODULES",
    "SHADOW_SET_FORMAT",
    "ActionMode",
    "MembershipAuditConfig",
    "MembershipAuditor",
    "MembershipReport",
    "MembershipScore",
    "NullReference",
    "PolicyAuditConfig",
    "PolicyAuditReport",
    "PolicyMembershipAuditor",
    "ReferenceConfig",
    "ReferenceMismatchError",
    "ReferenceSet",
    "ScoreConfig",
    "ShadowConfig",
    "ShadowMismatchError",
    "ShadowSet",
    "TrajAuditReport",
    "TrajAuditor",
    "TrajAuditorConfig",
    "TrajectoryVerdict",
    "ValuePairing",
    "VerdictConfig",
    "agent_fingerprint",
    "balanced_accuracy_threshold",
    "behaviour_verdict",
    "decide",
    "grubbs_critical_value",
    "grubbs_statistic",
    "mann_whitney_auc",
    "membership_verdict",
    "negative_control",
    "null_reference",
    "pairing_values",
    "perturbation",
    "policy_actions",
    "policy_fingerprint",
    "positive_control",
    "positive_rate",
    "power_control",
    "quantile_threshold",
    "sample_ids",
    "stream_generator",
    "stream_seed",
    "to_jsonable",
    "utility_gate",
    "verdict_from_reports",
    "wasserstein_1",
    "windowed_discounted_sums",
]
