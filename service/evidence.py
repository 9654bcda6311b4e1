"""The evidence plots of a job, as the API and the dashboard read them.

An unlearning job's worker renders the run's evidence as PNG images (:mod:`rff_core.evidence_plots`: names in
:data:`PLOT_NAMES`) and stores them in the content-addressed artifact store; the job's result names them,
``result["plots"] = {name: sha256}``. This module is the one reader: it resolves a (tenant, job, name) to the
image's bytes, never another tenant's, and checks on the way out that the blob still hashes to its name and is a
PNG (:meth:`service.storage.ArtifactStore.read_png`). It does not draw (that needs matplotlib and the run's
numbers, which the worker has): a job without a plot has no plot here.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.models import Job
from service.storage import ArtifactError, ArtifactStore

__all__ = ["PLOT_NAMES", "plot_digests", "plot_links", "read_plot"]

log = logging.getLogger(__name__)

PLOT_NAMES = ("membership", "returns", "fisher", "visitation")
"""The evidence plots a job may have (the same names as ``rff_core.evidence_plots.PLOT_NAMES``, which the
service does not import: that module needs matplotlib)."""


def plot_digests(result: dict[str, Any] | None) -> dict[str, str]:
    """``{name: sha256}`` of the known plots a job result names, in :data:`PLOT_NAMES` order."""
    plots = (result or {}).get("plots")
    if not isinstance(plots, dict):
        return {}
    return {name: str(plots[name]) for name in PLOT_NAMES if isinstance(plots.get(name), str)}


def plot_links(job: Job) -> dict[str, str]:
    """``{name: URL}`` of the job's plots (``GET /v1/jobs/{id}/plots/{name}.png``)."""
    return {name: f"/v1/jobs/{job.id}/plots/{name}.png" for name in plot_digests(job.result)}


def read_plot(session: Session, tenant_id: str, job_id: str, name: str, *,
              store: ArtifactStore | None = None) -> bytes | None:
    """The PNG bytes of evidence plot ``name`` of the tenant's job ``job_id``; None when the job is not the
    tenant's (or does not exist), the name is unknown, the job has no such plot, or its blob is gone or no
    longer a valid PNG (logged). ``store`` defaults to the store of the settings the session was made from."""
    if name not in PLOT_NAMES:
        return None
    result = session.execute(select(Job.result).where(Job.id == job_id, Job.tenant_id == tenant_id)).scalar()
    digest = plot_digests(result).get(name)
    if digest is None:
        return None
    if store is None:
        settings = session.info.get("settings")
        if settings is None:
            raise ValueError("read_plot needs a store, or a session from service.db (whose info names the settings)")
        store = ArtifactStore.from_settings(settings)
    try:
        return store.read_png(digest)
    except ArtifactError:
        log.exception("job %s: evidence plot %r (%s) cannot be read", job_id, name, digest)
        return None
