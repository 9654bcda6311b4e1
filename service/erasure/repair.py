"""Repairing forked dataset lineages (``rff-service repair-lineage``): one line per dataset again.

Releases before the single-line rule let each model's unlearning job derive its dataset's next version from its
own base, so two models on one version forked the line (``1 → 2 = 1 − a`` for one model, ``1 → 3 = 1 − b`` for the
other). Membership by version number is wrong on such a tree: version 3 "lacks" ``a`` by number although its
bundle holds it, a row could be erased (raw ID nulled) while a model's live version still held it, and the next
job of such a model failed writing its results.

The repair trusts the bundles, which are what the models were trained on. For each dataset whose versions fork
(a parent that is not the previous version) or whose numbers disagree with a live version's bundle:

1. the *consumers* — the newest version of every model trained on the dataset — and the content of their dataset
   versions (read from the bundles; a consumer whose data was purged cannot be repaired: the dataset is skipped,
   the operator must retrain that model);
2. a new line appended after the newest version: the union ``U`` of the consumers' contents, then the consumers'
   contents that nest inside it (largest first), then their intersection ``L``; each new version is rebuilt from
   the consumers' bundles and checked against the rows' content hashes;
3. each consumer moves to the smallest new version that holds all it holds. A model whose content does not nest
   with the others' sits on a version that holds *more* than it was trained on — the safe direction: a request
   for such an ID is accepted and its job unlearns it (again), never the reverse;
4. the rows follow the new line: a trajectory some consumer holds is live with its raw ID (restored from the
   bundle if an earlier purge had erased it wrongly) and leaves the line at the first new version without it;
   one no consumer holds is erased; pending jobs follow their model;
5. the old versions' bundles, which no consumer needs any more, are purged, their blobs deleted after the commit;
   a forked old version is re-parented onto the version before it, so the whole history reads as one line (its
   original parent stays in the ``lineage.repaired`` event, ``reparented``).

Datasets with a running job are skipped (run the command again once it is done). Everything a dataset's repair
changes is one transaction and one ``lineage.repaired`` audit event (keyed hashes only). ``--dry-run`` reports
what would be done and writes nothing.
"""

from __future__ import annotations

import itertools
import json
import logging
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from rff_core.data import TrajectoryDataset
from service.audit_log import append_event
from service.db import session_scope
from service.lineage import (
    drain_blob_deletions,
    is_member,
    materialize_dataset_version,
    newest_versions_subquery,
    referenced_blobs,
    schedule_blob_deletions,
    version_numbers,
)
from service.models import (
    Dataset,
    DatasetVersion,
    Job,
    JobStatus,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    utcnow,
)
from service.security import trajectory_key
from service.settings import Settings
from service.storage import ArtifactStore

__all__ = ["DatasetRepair", "repair_lineage"]

log = logging.getLogger(__name__)

ACTOR = "repair-lineage"


@dataclass
class DatasetRepair:
    """What the repair found and did for one dataset (``status``: ``repaired``, ``would-repair``, ``skipped``)."""

    dataset_id: str
    status: str
    reason: str = ""
    forked_versions: list[int] = field(default_factory=list)
    """Version numbers whose parent is not the previous version."""
    mismatched_versions: list[int] = field(default_factory=list)
    """Live versions whose membership by number disagreed with their bundle."""
    new_versions: list[dict[str, Any]] = field(default_factory=list)
    repointed: list[dict[str, Any]] = field(default_factory=list)
    restored_keys: list[str] = field(default_factory=list)
    """Rows an earlier purge had erased although a model still held them: live again."""
    erased_keys: list[str] = field(default_factory=list)
    purged_versions: list[int] = field(default_factory=list)
    reparented: list[dict[str, Any]] = field(default_factory=list)
    """Old versions put back on the line: ``{"version", "parent_version_id_was", "parent_version_id"}``."""
    blobs_deleted: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _ids(store: ArtifactStore, version: DatasetVersion) -> set[str]:
    with materialize_dataset_version(store, version) as directory:
        return set(TrajectoryDataset.load(directory).ids)


def _problems(session: Session, store: ArtifactStore, settings: Settings, versions: list[DatasetVersion]
              ) -> tuple[list[int], list[int]]:
    forked = [v.version for prev, v in itertools.pairwise(versions) if v.parent_version_id != prev.id]
    numbers = version_numbers(session, versions[0].dataset_id)
    rows = list(session.execute(select(Trajectory).where(Trajectory.dataset_id == versions[0].dataset_id)).scalars())
    mismatched = []
    for v in versions:
        if v.bundle is None:
            continue
        held = {trajectory_key(settings.secret_key, v.dataset_id, i) for i in _ids(store, v)}
        by_number = {t.id_key for t in rows if is_member(t, v, numbers)}
        if held != by_number:
            mismatched.append(v.version)
    return forked, mismatched


def _chain(contents: list[frozenset[str]]) -> list[frozenset[str]]:
    """``U``, the contents nesting inside it (largest first), ``L`` (see the module docstring)."""
    union = frozenset().union(*contents)
    chain = [union]
    for content in sorted(set(contents), key=lambda c: (-len(c), sorted(c))):
        if content < chain[-1]:
            chain.append(content)
    inter = frozenset.intersection(*contents)
    if chain[-1] != inter:
        chain.append(inter)
    return chain


def _repair_dataset(session: Session, store: ArtifactStore, settings: Settings, dataset: Dataset, *,
                    dry_run: bool) -> tuple[DatasetRepair, list[str]]:
    versions = list(session.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset.id)
                                    .order_by(DatasetVersion.version)).scalars())
    report = DatasetRepair(dataset.id, "ok")
    if not versions:
        return report, []
    report.forked_versions, report.mismatched_versions = _problems(session, store, settings, versions)
    if not report.forked_versions and not report.mismatched_versions:
        return report, []
    ids = [v.id for v in versions]
    running = session.execute(select(Job.id).where(Job.dataset_version_id.in_(ids),
                                                   Job.status == JobStatus.RUNNING)).scalars().first()
    if running is not None:
        report.status, report.reason = "skipped", f"job {running} is running on the dataset; run the repair again"
        return report, []
    newest = newest_versions_subquery()
    consumers = list(session.execute(select(ModelVersion).join(
        newest, (ModelVersion.model_id == newest.c.model_id) & (ModelVersion.version == newest.c.v)).where(
        ModelVersion.dataset_version_id.in_(ids)).order_by(ModelVersion.model_id)).scalars())
    by_id = {v.id: v for v in versions}
    purged = [c for c in consumers if by_id[c.dataset_version_id].bundle is None]
    if purged:
        report.status = "skipped"
        report.reason = (f"model version(s) {', '.join(c.id for c in purged)} are trained on purged dataset "
                         "versions; retrain them, then run the repair again")
        return report, []
    if not consumers:
        report.status, report.reason = "skipped", "no model is trained on the dataset"
        return report, []
    loaded: dict[str, TrajectoryDataset] = {}
    with tempfile.TemporaryDirectory(dir=store.root / "tmp") as tmp:
        for dv_id in dict.fromkeys(c.dataset_version_id for c in consumers):
            directory = store.materialize(by_id[dv_id].bundle or {}, Path(tmp) / dv_id)
            loaded[dv_id] = TrajectoryDataset.load(directory)
        content = {dv_id: frozenset(data.ids) for dv_id, data in loaded.items()}
        chain = _chain(list(content.values()))
        target = {c.id: max((k for k, s in enumerate(chain) if content[c.dataset_version_id] <= s))
                  for c in consumers}
        report.status = "would-repair" if dry_run else "repaired"
        start = versions[-1].version + 1
        report.new_versions = [{"version": start + k, "num_trajectories": len(s)} for k, s in enumerate(chain)]
        report.repointed = [{"model_id": c.model_id, "model_version_id": c.id,
                             "from_version": by_id[c.dataset_version_id].version, "to_version": start + target[c.id],
                             "exact": content[c.dataset_version_id] == chain[target[c.id]]} for c in consumers]
        secret = settings.secret_key
        rows = list(session.execute(select(Trajectory).where(Trajectory.dataset_id == dataset.id)
                                    .order_by(Trajectory.position)).scalars())
        key_to_id = {trajectory_key(secret, dataset.id, i): i for i in chain[0]}
        report.restored_keys = sorted(t.id_key for t in rows
                                      if t.id_key in key_to_id and t.status != TrajectoryStatus.ACTIVE)
        report.erased_keys = sorted(t.id_key for t in rows
                                    if t.id_key not in key_to_id and t.status == TrajectoryStatus.ACTIVE)
        report.purged_versions = [v.version for v in versions if v.bundle is not None]
        if dry_run:
            return report, []

        # The union, rebuilt from the consumers' bundles in dataset order and checked against the rows.
        episodes = {}
        hashes = {t.id_key: t.content_sha256 for t in rows}
        for data in loaded.values():
            for traj_id in data.ids:
                episodes.setdefault(traj_id, data.episode(traj_id))
                if data.content_hash(traj_id) != hashes.get(trajectory_key(secret, dataset.id, traj_id)):
                    raise RuntimeError(f"dataset {dataset.id}: a bundle's trajectory does not match its row's "
                                       "content hash; not repairing")
        first = next(iter(loaded.values()))
        order = [key_to_id[t.id_key] for t in rows if t.id_key in key_to_id]
        union = TrajectoryDataset.from_episodes(first.name, first.env_id, [episodes[i] for i in order],
                                                metadata=first.metadata)
        new_rows: list[DatasetVersion] = []
        parent = versions[-1]
        for k, members in enumerate(chain):
            data = union.without([i for i in union.ids if i not in members])
            native = data.save(Path(tmp) / f"new-{k}")
            bundle = store.put_bundle(native)
            row = DatasetVersion(tenant_id=dataset.tenant_id, dataset_id=dataset.id, version=start + k,
                                 parent_version_id=parent.id, source_format="repair", bundle=bundle,
                                 fingerprint=data.fingerprint(), env_id=data.env_id,
                                 num_trajectories=data.num_trajectories, num_transitions=data.num_transitions)
            session.add(row)
            session.flush()
            append_event(session, tenant_id=dataset.tenant_id, event_type="dataset.version_created", actor=ACTOR,
                         payload={"dataset_id": dataset.id, "dataset_version_id": row.id, "version": row.version,
                                  "parent_version_id": parent.id, "fingerprint": row.fingerprint,
                                  "num_trajectories": row.num_trajectories,
                                  "num_transitions": row.num_transitions, "bundle": bundle})
            new_rows.append(row)
            parent = row
            report.new_versions[k]["dataset_version_id"] = row.id

    now = utcnow()
    for t in rows:
        traj_id = key_to_id.get(t.id_key)
        if traj_id is None:
            if t.deleted_in_version_id is None:
                t.deleted_in_version_id, t.deleted_at = new_rows[0].id, now
            t.status, t.external_id = TrajectoryStatus.DELETED, None
            continue
        leaves = next((new_rows[k] for k, members in enumerate(chain) if traj_id not in members), None)
        t.status, t.external_id = TrajectoryStatus.ACTIVE, traj_id
        t.deleted_in_version_id = None if leaves is None else leaves.id
        t.deleted_at = None if leaves is None else (t.deleted_at or now)
    for c in consumers:
        c.dataset_version_id = new_rows[target[c.id]].id
    moved = {c.model_id: c.dataset_version_id for c in consumers}
    for job in session.execute(select(Job).where(Job.dataset_version_id.in_(ids),
                                                 Job.status == JobStatus.PENDING)).scalars():
        if job.model_id in moved:
            job.dataset_version_id = moved[job.model_id]
    for prev, v in itertools.pairwise(versions):
        if v.parent_version_id != prev.id:
            report.reparented.append({"version": v.version, "parent_version_id_was": v.parent_version_id,
                                      "parent_version_id": prev.id})
            v.parent_version_id = prev.id
    candidates: set[str] = set()
    for v in versions:
        if v.bundle is not None:
            candidates.update(v.bundle.values())
            v.bundle, v.purged_at = None, now
    session.flush()
    doomed = sorted(candidates - referenced_blobs(session))
    report.blobs_deleted = len(doomed)
    schedule_blob_deletions(session, doomed, job_id=None)
    append_event(session, tenant_id=dataset.tenant_id, event_type="lineage.repaired", actor=ACTOR,
                 trajectory_keys=sorted(set(report.restored_keys) | set(report.erased_keys)),
                 payload={k: v for k, v in report.as_dict().items() if k not in ("status", "reason")})
    numbers = version_numbers(session, dataset.id)
    assert sorted(numbers.values()) == list(range(1, len(numbers) + 1))
    return report, doomed


def repair_lineage(settings: Settings, *, dry_run: bool = False) -> list[DatasetRepair]:
    """Check every dataset and repair the forked ones (see the module docstring); one transaction per dataset."""
    store = ArtifactStore(settings.resolved_artifact_root)
    with session_scope(settings) as session:
        dataset_ids = list(session.execute(select(Dataset.id).order_by(Dataset.created_at, Dataset.id)).scalars())
    reports = []
    for dataset_id in dataset_ids:
        with session_scope(settings) as session:
            session.execute(select(Dataset.id).where(Dataset.id == dataset_id).with_for_update())
            dataset = session.get(Dataset, dataset_id)
            assert dataset is not None
            report, doomed = _repair_dataset(session, store, settings, dataset, dry_run=dry_run)
            if dry_run:
                session.rollback()
        if doomed:
            with session_scope(settings) as session:
                drain_blob_deletions(session, store)
        if report.status != "ok":
            log.info("repair-lineage: %s", json.dumps(report.as_dict()))
        reports.append(report)
    return reports
