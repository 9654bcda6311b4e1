"""Models sharing one dataset, unlearned in every order: every sequence of three requests, each per-model or
"forget everywhere", over two and over three models (up to renaming the models, which start identical), on
PostgreSQL and on SQLite, through the real API (intake) and real jobs (the worker's
runner, in this process: claim → rff_core → result transaction).

After every request the test checks what is true on disk against what the SQL log says: each model's live version
points at a dataset version whose bundle holds exactly what a reference model of the rules predicts (never a
trajectory forgotten on that model), the log's membership of that version (by number) equals the bundle's content,
the dataset's versions form one line, no job fails, and a row is erased only when no model's live version holds it.
At the end, a per-model request is accepted for every ID some model still holds (and refused for the others), and
"forget everywhere" leaves no model holding anything that was asked for.

Reference model (service.lineage's docstring): ``line`` is the newest version's content; a job on model ``m``
forgetting ``x`` sets ``line := line − x`` and ``holds[m] := line`` (its new version sits on the line's head, so it
also unlearns what left the line since its old version — the catch-up).
"""

from __future__ import annotations

import itertools
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_support import PG_ADMIN_URL, REDIS_URL, migrate
from sqlalchemy import create_engine, func, select, text
from worker_harness import IDS, tiny_dataset, trained_checkpoint, worker_settings

from service.api.app import create_app
from service.auth import bootstrap
from service.db import dispose_engines, session_scope
from service.lineage import (
    dataset_version_members,
    materialize_dataset_version,
    newest_model_version,
    purge_trajectories,
    register_dataset_version,
    register_model_version,
)
from service.models import ApiKey, Dataset, DatasetVersion, Job, JobStatus, Model, Trajectory, TrajectoryStatus
from service.security import trajectory_key
from service.settings import Settings
from service.storage import ArtifactStore
from worker.runner import run_job

POOL = IDS[:3]  # one fresh trajectory per step (a, b, c)
ALL = "all"
SECRET = "test-secret-key-of-sufficient-length-000"
FAST = {"method_config": {"steps": 1}, "audit": False}  # a real unlearning run (finetune), no audit


def _cases(models: int, steps: int) -> list[tuple[int, tuple[Any, ...]]]:
    """Every sequence of ``steps`` requests, each to one of the ``models`` or to all, up to renaming the models
    (they start identical — one checkpoint, one dataset version — so ``(1, 0, all)`` is ``(0, 1, all)``): model
    ``k`` is asked for only after models ``0 … k−1`` were."""
    out = []
    for seq in itertools.product([*range(models), ALL], repeat=steps):
        named = [t for t in seq if t != ALL]
        if all(t <= max(named[:i], default=-1) + 1 for i, t in enumerate(named)):
            out.append((models, seq))
    return out


CASES = _cases(2, 3) + _cases(3, 3)


@pytest.fixture(scope="module")
def pg_db(pg_template: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Settings]:
    """One PostgreSQL database for the module (each case works in a tenant of its own: cheaper on a busy machine
    than a database per case)."""
    name = f"rff_lin_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{pg_template}"'))
        # Many small transactions per case; their durability is not what this module tests.
        conn.execute(text(f'ALTER DATABASE "{name}" SET synchronous_commit = off'))
    root = tmp_path_factory.mktemp("pg")
    try:
        yield Settings(env="test", data_dir=root / "svc", database_url=PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name,
                       broker_url=REDIS_URL, artifact_root=root / "artifacts", secret_key=SECRET)
    finally:
        dispose_engines()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="module")
def sqlite_db(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Settings]:
    """One migrated SQLite database (the embedded default) for the module."""
    settings = Settings(env="test", data_dir=tmp_path_factory.mktemp("sqlite") / "svc", secret_key=SECRET)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate(settings.resolved_database_url)
    yield settings
    dispose_engines()


_clients: dict[str, Any] = {}


def _client(settings: Settings) -> Any:
    """One API (TestClient) per database; nothing is enqueued (the test runs the jobs itself)."""
    import warnings

    if settings.resolved_database_url not in _clients:
        with warnings.catch_warnings():
            from starlette.exceptions import StarletteDeprecationWarning

            warnings.simplefilter("ignore", StarletteDeprecationWarning)
            from fastapi.testclient import TestClient

        _clients[settings.resolved_database_url] = TestClient(
            create_app(settings, enqueue=lambda _s, _j: None), raise_server_exceptions=False)
    return _clients[settings.resolved_database_url]


class World:
    """A fresh tenant whose ``n`` models are all trained on version 1 of one dataset, with the API in front."""

    def __init__(self, base: Settings, n: int) -> None:
        self.settings = worker_settings(base, eval_episodes=0)
        self.store = ArtifactStore(self.settings.resolved_artifact_root)
        key = bootstrap(self.settings, f"t-{uuid.uuid4().hex[:8]}")
        trained = trained_checkpoint()
        with session_scope(self.settings) as s:
            tenant_id = s.execute(select(ApiKey.tenant_id).where(ApiKey.prefix == key.split("_")[1])).scalar_one()
            dataset = Dataset(tenant_id=tenant_id, name="toy")
            s.add(dataset)
            s.flush()
            dv = register_dataset_version(s, self.store, self.settings, tenant_id=tenant_id, dataset=dataset,
                                          data=tiny_dataset(), source_format="native", parent=None, job_id=None,
                                          actor="test")
            self.model_ids = []
            for i in range(n):
                model = Model(tenant_id=tenant_id, name=f"m{i}")
                s.add(model)
                s.flush()
                register_model_version(s, self.store, self.settings, tenant_id=tenant_id, model=model,
                                       checkpoint_dir=trained.path, parent=None, dataset_version=dv, method="train",
                                       config={"agent": trained.config}, holdout_ids=trained.holdout_ids,
                                       job_id=None, actor="test")
                self.model_ids.append(model.id)
            self.dataset_id = dataset.id
        self.tenant_id = tenant_id
        self.client = _client(base)
        self.headers = {"Authorization": f"Bearer {key}"}
        self.holds = {m: set(IDS) for m in self.model_ids}
        self.line = set(IDS)

    def request(self, ids: list[str], model: str | None) -> Any:
        body: dict[str, Any] = {"trajectory_ids": ids, "reason": "GDPR Art. 17", "method": "finetune",
                                "method_config": FAST}
        if model is not None:
            body["model_id"] = model
        return self.client.post("/v1/deletion-requests", json=body, headers=self.headers)

    def run_pending(self) -> None:
        """Run every pending job to the end, oldest first, as the worker would; none may fail. A job that defers
        (it waits for its base version's reference-set follow-up) is retried after the others ran."""
        deferred: set[str] = set()
        while True:
            with session_scope(self.settings) as s:
                job = s.execute(select(Job).where(Job.tenant_id == self.tenant_id, Job.status == JobStatus.PENDING,
                                                  Job.merged_into_job_id.is_(None),
                                                  Job.id.not_in(list(deferred) or [""]))
                                .order_by(Job.created_at, Job.id).limit(1)).scalar_one_or_none()
                job_id = None if job is None else job.id
            if job_id is None:
                assert not deferred, f"jobs still waiting with nothing left to run: {deferred}"
                break
            outcome = run_job(self.settings, job_id)
            if outcome.action == "defer":
                deferred.add(job_id)
                continue
            assert outcome.action in ("succeeded", "completed"), outcome
            deferred.clear()
        with session_scope(self.settings) as s:
            failed = s.execute(select(Job.id, Job.error).where(Job.tenant_id == self.tenant_id,
                                                               Job.status == JobStatus.FAILED)).all()
            assert failed == [], failed

    def expect_job(self, model: str, forget: str) -> None:
        if forget in self.holds[model]:
            self.line.discard(forget)
            self.holds[model] = set(self.line)

    def content(self, dv: DatasetVersion) -> set[str]:
        from rff_core.data import TrajectoryDataset

        with materialize_dataset_version(self.store, dv) as d:
            return set(TrajectoryDataset.load(d).ids)

    def check(self) -> None:
        """What the bundles hold == the reference model == the log's membership; one line; erasure only when
        no model's live version holds a row."""
        secret = self.settings.secret_key
        with session_scope(self.settings) as s:
            versions = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == self.dataset_id)
                                 .order_by(DatasetVersion.version)).scalars().all()
            assert [v.version for v in versions] == list(range(1, len(versions) + 1))
            for older, newer in itertools.pairwise(versions):
                assert newer.parent_version_id == older.id, "the dataset's versions fork"
            held_anywhere: set[str] = set()
            for model_id in self.model_ids:
                dv = s.get(DatasetVersion, newest_model_version(s, model_id).dataset_version_id)
                actual = self.content(dv)
                assert actual == self.holds[model_id], (model_id, sorted(actual), sorted(self.holds[model_id]))
                keys = {t.id_key for t in dataset_version_members(s, dv)}
                assert keys == {trajectory_key(secret, self.dataset_id, i) for i in actual}
                held_anywhere |= actual
            assert self.content(versions[-1]) == self.line
            for row in s.execute(select(Trajectory).where(Trajectory.dataset_id == self.dataset_id)).scalars():
                key_of = {trajectory_key(secret, self.dataset_id, i): i for i in IDS}
                traj = key_of[row.id_key]
                if traj in held_anywhere:
                    assert row.status == TrajectoryStatus.ACTIVE and row.external_id == traj
                else:
                    assert row.status == TrajectoryStatus.DELETED and row.external_id is None


def _interleave(base: Settings, n: int, sequence: tuple[Any, ...]) -> None:
    world = World(base, n)
    for step, target in enumerate(sequence):
        traj = POOL[step]
        if target == ALL:
            holders = [m for m in world.model_ids if traj in world.holds[m]]
            r = world.request([traj], None)
            assert r.status_code == 202, r.text
            assert sorted(j["model_id"] for j in r.json()["jobs"]) == sorted(holders)
            world.run_pending()
            for m in holders:
                world.expect_job(m, traj)
        else:
            model = world.model_ids[target]
            r = world.request([traj], model)
            assert r.status_code == 202, r.text
            world.run_pending()
            world.expect_job(model, traj)
        world.check()
    # Every ID still held by some model is accepted for that model (and only there); IDs no model holds any more
    # are refused as erased.
    used = POOL[:len(sequence)]
    for traj in used:
        for model in world.model_ids:
            r = world.request([traj], model)
            if traj in world.holds[model]:
                assert r.status_code == 202, (traj, model, r.text)
            elif any(traj in h for h in world.holds.values()):
                assert r.status_code == 422 and r.json()["type"].endswith("no-model-holds-trajectories"), r.text
            else:
                assert r.status_code == 409 and r.json()["type"].endswith("already-deleted"), r.text
    still = [t for t in used if any(t in h for h in world.holds.values())]
    if still:
        r = world.request(still, None)
        assert r.status_code == 202, r.text
    world.run_pending()
    for model in world.model_ids:
        for traj in still:
            world.expect_job(model, traj)
    world.check()
    assert not any(set(used) & h for h in world.holds.values())


@pytest.mark.parametrize(("models", "sequence"), CASES, ids=[f"{n}m-{'-'.join(map(str, s))}" for n, s in CASES])
def test_interleavings_postgresql(pg_db: Settings, models: int, sequence: tuple[Any, ...]) -> None:
    _interleave(pg_db, models, sequence)


@pytest.mark.parametrize(("models", "sequence"), CASES, ids=[f"{n}m-{'-'.join(map(str, s))}" for n, s in CASES])
def test_interleavings_sqlite(sqlite_db: Settings, models: int, sequence: tuple[Any, ...]) -> None:
    _interleave(sqlite_db, models, sequence)


def test_the_reported_fork(pg_db: Settings) -> None:
    """The issue's repro: M1, M2 on one version; forget ``a`` on M2 only, ``b`` on M1 only, ``c`` everywhere. No
    job fails, and ``a`` — which M1's live version still holds — is accepted for M1, then gone everywhere."""
    a, b, c = POOL
    world = World(pg_db, 2)
    m1, m2 = world.model_ids
    for ids, model in (([a], m2), ([b], m1), ([c], None)):
        assert world.request(ids, model).status_code == 202
        world.run_pending()
    world.holds = {m1: set(IDS) - {a, b, c}, m2: set(IDS) - {a, b, c}}
    world.line = set(IDS) - {a, b, c}
    world.check()  # M1's "b" job caught up on "a": M1 no longer holds it, and its data is purged
    r = world.request([a], m1)
    assert r.status_code == 409, r.text


def _fork_like_older_releases(world: World, tmp: Path) -> tuple[str, str]:
    """The state the per-model derivation left: ``a`` forgotten on M2 only (version 2 = 1 − a), then ``b`` on M1
    only, derived from M1's own base (version 3 = 1 − b, parent 1), and the purge that followed it (version 1
    gone, ``a``'s row erased although version 3 — M1's live data — still holds it)."""
    a, b, _ = POOL
    m1, m2 = world.model_ids
    trained = trained_checkpoint()
    s_ = world.settings
    with session_scope(s_) as s:
        dataset = s.get(Dataset, world.dataset_id)
        v1 = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset.id)).scalar_one()
        rows = {t.external_id: t for t in s.execute(select(Trajectory).where(
            Trajectory.dataset_id == dataset.id)).scalars()}
        v2 = register_dataset_version(s, world.store, s_, tenant_id=world.tenant_id, dataset=dataset,
                                      data=tiny_dataset().without([a]), source_format="native", parent=v1,
                                      job_id=None, actor="old-release")
        m2v2 = register_model_version(s, world.store, s_, tenant_id=world.tenant_id, model=s.get(Model, m2),
                                      checkpoint_dir=trained.path, parent=newest_model_version(s, m2),
                                      dataset_version=v2, method="finetune", config={}, holdout_ids=(),
                                      job_id=None, actor="old-release")
        purge_trajectories(s, world.store, s_, tenant_id=world.tenant_id, dataset=dataset, trajectories=[rows[a]],
                           new_version=v2, request_id=None, job_id=None, actor="old-release")
        data3 = tiny_dataset().without([b])
        v3 = DatasetVersion(tenant_id=world.tenant_id, dataset_id=dataset.id, version=3, parent_version_id=v1.id,
                            source_format="native", bundle=world.store.put_bundle(data3.save(tmp / "v3")),
                            fingerprint=data3.fingerprint(), env_id=data3.env_id,
                            num_trajectories=data3.num_trajectories, num_transitions=data3.num_transitions)
        s.add(v3)
        s.flush()
        register_model_version(s, world.store, s_, tenant_id=world.tenant_id, model=s.get(Model, m1),
                               checkpoint_dir=trained.path, parent=newest_model_version(s, m1), dataset_version=v3,
                               method="finetune", config={}, holdout_ids=(), job_id=None, actor="old-release")
        purge_trajectories(s, world.store, s_, tenant_id=world.tenant_id, dataset=dataset, trajectories=[rows[b]],
                           new_version=v3, request_id=None, job_id=None, actor="old-release")
        assert v1.bundle is None and rows[a].status == TrajectoryStatus.DELETED  # the reported damage
        return m2v2.id, v3.id


def test_repair_lineage_rebuilds_one_line_from_a_fork(pg_settings: Settings, tmp_path: Path) -> None:
    import json
    import os
    import subprocess
    import sys

    from worker_harness import ROOT, settings_env

    from service.erasure.repair import repair_lineage

    a, b, c = POOL
    world = World(pg_settings, 2)  # a database of its own: the command checks every dataset in it
    m1, m2 = world.model_ids
    _fork_like_older_releases(world, tmp_path)

    (dry,) = repair_lineage(world.settings, dry_run=True)
    assert dry.status == "would-repair" and dry.forked_versions == [3]
    with session_scope(world.settings) as s:  # the dry run wrote nothing
        assert s.execute(select(func.count()).select_from(DatasetVersion).where(
            DatasetVersion.dataset_id == world.dataset_id)).scalar_one() == 3

    env = {**{k: v for k, v in os.environ.items() if not k.startswith("RFF_")},
           **settings_env(world.settings)}
    run = subprocess.run([sys.executable, "-m", "service.serve", "repair-lineage"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    (report,) = json.loads(run.stdout[:run.stdout.rindex("]") + 1])
    assert report["status"] == "repaired" and report["forked_versions"] == [3]
    assert [v["version"] for v in report["new_versions"]] == [4, 5, 6]
    key_a = trajectory_key(world.settings.secret_key, world.dataset_id, a)
    assert report["restored_keys"] == [key_a]  # M1 still held it: live again, with its raw ID
    assert report["purged_versions"] == [2, 3]

    # The reference model now follows the repaired line: one model sits exactly on its content, the other on
    # the union (it is told it holds more than it does — the safe direction).
    exact = {r["model_id"]: r["exact"] for r in report["repointed"]}
    assert sorted(exact.values()) == [False, True]
    real = {m1: set(IDS) - {b}, m2: set(IDS) - {a}}
    world.holds = {m: (real[m] if exact[m] else set(IDS)) for m in (m1, m2)}
    world.line = set(IDS) - {a, b}
    world.check()
    assert [r.status for r in repair_lineage(world.settings)] == ["ok"]  # nothing left to repair

    # The continuation works now: "c" everywhere, then "a" on M1 (which really holds it) — no job fails.
    assert world.request([c], None).status_code == 202
    world.run_pending()
    for m in (m1, m2):
        world.expect_job(m, c)
    world.check()
    for traj in (a, b):
        held_by = [m for m in (m1, m2) if traj in world.holds[m]]
        for m in held_by:
            assert world.request([traj], m).status_code == 202
    world.run_pending()
    world.holds = {m: set(world.line) for m in (m1, m2)}
    world.check()
    assert world.request([a], m1).status_code == 409 and world.request([b], m2).status_code == 409


def test_a_run_whose_line_moved_meanwhile_is_requeued_then_catches_up(sqlite_db: Settings) -> None:
    """M1's job is claimed on version 1; while it computes, M2's job drops ``b`` (which M1 holds) from the line.
    M1's result cannot sit on the new head without unlearning ``b``: it writes nothing and is requeued; its next
    run catches up on ``b``."""
    from worker.claim import claim_job
    from worker.runner import run_claimed

    a, b, _ = POOL
    world = World(sqlite_db, 2)
    m1, m2 = world.model_ids
    first = world.request([a], m1).json()["jobs"][0]["id"]
    second = world.request([b], m2).json()["jobs"][0]["id"]
    claim = claim_job(world.settings, first, "test-owner")
    assert claim.action == "run" and claim.plan is not None and set(claim.plan.forget_ids) == {a}
    assert run_job(world.settings, second).action == "succeeded"
    world.expect_job(m2, b)
    outcome = run_claimed(world.settings, claim.plan)
    assert outcome.action == "requeued" and "left the line" in outcome.reason, outcome
    with session_scope(world.settings) as s:
        # pending again, and the rebase did not use up one of its attempts (only crashes count)
        assert s.get(Job, first).status == JobStatus.PENDING and s.get(Job, first).attempts == 0
    world.check()  # nothing of the stale run was written
    world.run_pending()
    world.expect_job(m1, a)
    assert b not in world.holds[m1]
    world.check()
