"""Audits of unlearning: did a model forget D_f while keeping D_r?

* :class:`TrajAuditor` — the reference TrajAuditor (anchors §2.5): shadow agents fine-tuned on D_r
  (:class:`ShadowSet`, saved once per model version and dataset, refused for any other), windowed
  discounted sums of Q as trajectory features, W1 distances and the reference's Grubbs-like outlier test.
  It reads the critic (its features are Q values), which the judged methods also edit.
* :class:`PolicyMembershipAuditor` — reads only the policy: the actor's per-trajectory denoising loss,
  calibrated on the dataset's held-out trajectories (non-members) and a sample of D_r (members).

Both return frozen reports whose ``to_dict()`` ``json.dumps`` accepts (non-finite numbers become null).
Shared primitives: :mod:`~rff_core.audit.stats` (outlier test, W1, AUC, thresholds),
:mod:`~rff_core.audit.draws` (named random streams, fixed samples), :mod:`~rff_core.audit.fingerprint`.
"""

from rff_core.audit.draws import sample_ids, stream_generator, stream_seed
from rff_core.audit.fingerprint import POLICY_MODULES, agent_fingerprint, policy_fingerprint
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

__all__ = [
    "POLICY_AUDIT_READS",
    "POLICY_MODULES",
    "SHADOW_SET_FORMAT",
    "ActionMode",
    "MembershipScore",
    "NullReference",
    "PolicyAuditConfig",
    "PolicyAuditReport",
    "PolicyMembershipAuditor",
    "ShadowConfig",
    "ShadowMismatchError",
    "ShadowSet",
    "TrajAuditReport",
    "TrajAuditor",
    "TrajAuditorConfig",
    "TrajectoryVerdict",
    "ValuePairing",
    "agent_fingerprint",
    "balanced_accuracy_threshold",
    "decide",
    "grubbs_critical_value",
    "grubbs_statistic",
    "mann_whitney_auc",
    "null_reference",
    "pairing_values",
    "perturbation",
    "policy_actions",
    "policy_fingerprint",
    "positive_rate",
    "quantile_threshold",
    "sample_ids",
    "stream_generator",
    "stream_seed",
    "to_jsonable",
    "wasserstein_1",
    "windowed_discounted_sums",
]
