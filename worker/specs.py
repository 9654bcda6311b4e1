"""What a job row asks for, read from ``Job.config`` and checked before any work (no torch here).

``unlearn`` jobs (``Job.method`` names the unlearning method) accept either form:

* the method config itself, e.g. ``{"steps": 75}`` (what a deletion request's ``method_config`` is), or
* ``{"method_config": {...}, "seed": 0, "audit": true, "audit_overrides": {...}, "eval_episodes": 0}``, where
  every key but ``method_config`` is optional; ``audit_overrides`` are ``rff_core.jobs.DEFAULT_AUDIT`` entries.

The structured form is recognised by its ``method_config`` key (no method has a field of that name). What a job
does not say comes from the deployment's settings: ``eval_episodes``, and the audit's ``trajauditor``,
``shadow_count``, ``shadow_steps``, ``shadow_data``, ``membership``, ``reference_count`` and ``reference_steps``
(``RFF_AUDIT_*``), and the utility gate's ``utility_share`` (``RFF_UTILITY_SHARE``), so operators size the
per-request evidence in one place; train jobs and reference follow-ups build the reference set those settings
describe (:func:`reference_options`) and, with ``shadow_data=version``, TrajAuditor's shadows beside it
(:func:`version_shadow_options`).

``train`` jobs: ``{"steps": 1000, "seed": 0, "holdout": 0.1, "holdout_strategy": "stratified", "holdout_seed": 0,
"agent_overrides": {...}, "eval_episodes": 0}``,
``steps`` required (no evaluation unless ``eval_episodes`` says so). Unknown keys are refused with the list of
valid ones, so a typo fails the job at once instead of being silently ignored. The method config's own fields
are checked by rff_core (the job fails with its message).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from rff_core.data.dataset import HOLDOUT_STRATEGIES
from service.settings import Settings

__all__ = ["JobConfigError", "TrainOptions", "UnlearnOptions", "reference_job_options", "reference_options",
           "train_options", "unlearn_options", "version_shadow_options"]

_UNLEARN_KEYS = ("method_config", "seed", "audit", "audit_overrides", "eval_episodes")
_TRAIN_KEYS = ("steps", "seed", "holdout", "holdout_strategy", "holdout_seed", "agent_overrides", "eval_episodes")


class JobConfigError(ValueError):
    """The job's config is malformed; the message names the field."""


@dataclass(frozen=True)
class UnlearnOptions:
    method_config: dict[str, Any]
    seed: int = 0
    audit: bool = True
    audit_overrides: dict[str, Any] = field(default_factory=dict)
    eval_episodes: int = 0


@dataclass(frozen=True)
class TrainOptions:
    steps: int
    seed: int = 0
    holdout: float = 0.1
    holdout_strategy: str = "stratified"
    holdout_seed: int = 0
    agent_overrides: dict[str, Any] = field(default_factory=dict)
    eval_episodes: int = 0


def _int(config: Mapping[str, Any], key: str, default: int, *, minimum: int) -> int:
    value = config.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise JobConfigError(f"job config field {key!r} must be an integer >= {minimum}, got {value!r}")
    return value


def _mapping(config: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = config.get(key, {})
    if not isinstance(value, Mapping):
        raise JobConfigError(f"job config field {key!r} must be an object, got {type(value).__name__}")
    return dict(value)


def _check_keys(config: Mapping[str, Any], valid: tuple[str, ...], kind: str) -> None:
    unknown = sorted(set(config) - set(valid))
    if unknown:
        raise JobConfigError(f"unknown {kind} job config field(s): {', '.join(unknown)}; valid: {', '.join(valid)}")


def _audit_defaults(settings: Settings) -> dict[str, Any]:
    return {"trajauditor": settings.audit_trajauditor, "shadow_count": settings.audit_shadow_count,
            "shadow_steps": settings.audit_shadow_steps, "trajauditor_shadow_data": settings.audit_shadow_data,
            "membership": settings.audit_membership,
            "reference_count": settings.audit_reference_count, "reference_steps": settings.audit_reference_steps,
            "utility_share": settings.utility_share}


def reference_options(settings: Settings) -> dict[str, int] | None:
    """The reference set a train job builds for its version (None when the membership audit is off)."""
    if not settings.audit_membership:
        return None
    return {"count": settings.audit_reference_count, "steps": settings.audit_reference_steps}


def reference_job_options(config: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """A ``references`` job's config split into the reference set's fields and TrajAuditor's version shadows
    (``config["shadows"]``, :func:`version_shadow_options`; None when the job builds none)."""
    references = dict(config)
    shadows = references.pop("shadows", None)
    return references, (dict(shadows) if shadows is not None else None)


def version_shadow_options(settings: Settings) -> dict[str, int] | None:
    """TrajAuditor's shadows built with a version's reference set (None: each request trains its own — TrajAuditor
    off, shadows on each request's D_r, or no reference set to store them with)."""
    if not (settings.audit_trajauditor and settings.audit_shadow_data == "version" and settings.audit_membership):
        return None
    return {"count": settings.audit_shadow_count, "steps": settings.audit_shadow_steps}


def unlearn_options(config: Mapping[str, Any] | None, settings: Settings) -> UnlearnOptions:
    config = dict(config or {})
    if "method_config" not in config:
        return UnlearnOptions(method_config=config, audit_overrides=_audit_defaults(settings),
                              eval_episodes=settings.eval_episodes)
    _check_keys(config, _UNLEARN_KEYS, "unlearn")
    audit = config.get("audit", True)
    if not isinstance(audit, bool):
        raise JobConfigError(f"job config field 'audit' must be true or false, got {audit!r}")
    return UnlearnOptions(method_config=_mapping(config, "method_config"), seed=_int(config, "seed", 0, minimum=0),
                          audit=audit, audit_overrides={**_audit_defaults(settings),
                                                        **_mapping(config, "audit_overrides")},
                          eval_episodes=_int(config, "eval_episodes", settings.eval_episodes, minimum=0))


def train_options(config: Mapping[str, Any] | None) -> TrainOptions:
    config = dict(config or {})
    _check_keys(config, _TRAIN_KEYS, "train")
    if "steps" not in config:
        raise JobConfigError("train job config needs 'steps' (gradient steps, an integer >= 1)")
    holdout = config.get("holdout", 0.1)
    if isinstance(holdout, bool) or not isinstance(holdout, int | float) or not 0.0 <= float(holdout) < 1.0:
        raise JobConfigError(f"job config field 'holdout' must be a fraction in [0, 1), got {holdout!r}")
    strategy = config.get("holdout_strategy", "stratified")
    if strategy not in HOLDOUT_STRATEGIES:
        raise JobConfigError(f"job config field 'holdout_strategy' must be one of {', '.join(HOLDOUT_STRATEGIES)}, "
                             f"got {strategy!r}")
    return TrainOptions(steps=_int(config, "steps", 1, minimum=1), seed=_int(config, "seed", 0, minimum=0),
                        holdout=float(holdout), holdout_strategy=strategy,
                        holdout_seed=_int(config, "holdout_seed", 0, minimum=0),
                        agent_overrides=_mapping(config, "agent_overrides"),
                        eval_episodes=_int(config, "eval_episodes", 0, minimum=0))
