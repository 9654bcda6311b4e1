"""Helpers of the worker tests: tiny data, a tiny trained checkpoint, seeded rows, and a real Celery worker.

The worker is a subprocess — ``celery -A worker.app worker --pool prefork --concurrency 1`` — configured only
through ``RFF_*`` environment variables derived from the test's :class:`Settings` (its PostgreSQL database,
Redis db 15, its artifact root), started in its own process group so a test can SIGKILL exactly the processes
it started. Rows are written directly (the API has its own tests); jobs are enqueued with
:func:`service.queue.enqueue_job`, as the API does.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import func, select

from rff_core.data import Episode, TrajectoryDataset
from service.db import session_scope
from service.lineage import register_dataset_version, register_model_version
from service.models import (
    ApiKey,
    Dataset,
    DeletionRequest,
    DeletionRequestTrajectory,
    Job,
    Model,
    Tenant,
    Trajectory,
    utcnow,
)
from service.settings import Settings
from service.storage import ArtifactStore

ROOT = Path(__file__).resolve().parents[2]
OBS_DIM, ACT_DIM = 3, 2
N_TRAJECTORIES, LENGTH = 12, 6
IDS = tuple(f"traj-{i:02d}" for i in range(N_TRAJECTORIES))
HOLDOUT = 0.25  # the last 3 trajectories (traj-09..11) are held out of training
TINY_AGENT = {"hidden_dim": 16, "batch_size": 16}
TINY_RFF = {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 32, "tau_batches": 1, "td_warmup_steps": 2}
TINY_AUDIT = {"shadow_count": 1, "shadow_steps": 2}
WORKER_TIMEOUT_S = 90.0

T = TypeVar("T")


def tiny_dataset(seed: int = 0, *, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> TrajectoryDataset:
    """Twelve 6-step trajectories ``traj-00`` … ``traj-11`` (HalfCheetah's dims, 17/6, when a test rolls out)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for traj_id in IDS:
        obs = rng.standard_normal((LENGTH + 1, obs_dim)).astype(np.float32)
        timeouts = np.zeros(LENGTH, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (LENGTH, act_dim)).astype(np.float32),
                                rewards=rng.standard_normal(LENGTH).astype(np.float32), next_observations=obs[1:],
                                terminals=np.zeros(LENGTH, dtype=bool), timeouts=timeouts, id=traj_id))
    return TrajectoryDataset.from_episodes("toy", "HalfCheetah-v5", episodes)


@dataclass(frozen=True)
class TrainedCheckpoint:
    path: Path
    holdout_ids: tuple[str, ...]
    config: dict[str, Any]


@functools.lru_cache(maxsize=1)
def trained_checkpoint() -> TrainedCheckpoint:
    """A tiny agent trained once per test session (in this process: it is not a Celery parent)."""
    from rff_core.jobs import TrainJobSpec, train_job

    root = Path(tempfile.mkdtemp(prefix="rff-worker-tests-"))
    atexit.register(shutil.rmtree, root, True)
    tiny_dataset().save(root / "dataset")
    out = train_job(TrainJobSpec(dataset_dir=root / "dataset", out_dir=root / "train", steps=4, device="cpu",
                                 holdout=HOLDOUT, holdout_strategy="tail",  # the tests name the last three
                                 agent_overrides=TINY_AGENT, threads=1))
    return TrainedCheckpoint(out.checkpoint_dir, out.holdout_ids, out.config)


@dataclass(frozen=True)
class Seeded:
    tenant_id: str
    api_key_id: str
    dataset_id: str
    dataset_version_id: str
    model_id: str
    model_version_id: str | None
    holdout_ids: tuple[str, ...]


def worker_settings(base: Settings, **overrides: Any) -> Settings:
    """The test's settings with worker-friendly defaults: short lease, one torch thread, CPU, tiny audits and no
    evaluation rollouts unless a job asks."""
    values = {"lease_s": 6, "worker_threads": 1, "device": "cpu", "enqueue_grace_s": 30, "sweep_interval_s": 30,
              "max_attempts": 3, "eval_episodes": 0, "audit_shadow_count": TINY_AUDIT["shadow_count"],
              "audit_shadow_steps": TINY_AUDIT["shadow_steps"], "audit_reference_count": 4,
              "audit_reference_steps": 2, **overrides}
    return base.model_copy(update=values)


def seed(settings: Settings, *, with_model_version: bool = True, data: TrajectoryDataset | None = None) -> Seeded:
    """Tenant, API key, dataset (version 1: :func:`tiny_dataset`), model and — unless told otherwise — its
    version 1 from :func:`trained_checkpoint`, registered through ``service.lineage`` as the API would."""
    store = ArtifactStore.from_settings(settings)
    trained = trained_checkpoint() if with_model_version else None
    with session_scope(settings) as s:
        tenant = Tenant(name=f"acme-{uuid.uuid4().hex[:6]}")
        s.add(tenant)
        s.flush()
        key = ApiKey(tenant_id=tenant.id, name="tests", prefix=uuid.uuid4().hex[:12], key_hash="0" * 64,
                     scopes=["requester", "operator"])
        dataset = Dataset(tenant_id=tenant.id, name="toy")
        model = Model(tenant_id=tenant.id, name="cheetah")
        s.add_all([key, dataset, model])
        s.flush()
        actor = f"key:{key.id}"
        dv = register_dataset_version(s, store, settings, tenant_id=tenant.id, dataset=dataset,
                                      data=data if data is not None else tiny_dataset(),
                                      source_format="native", parent=None, job_id=None, actor=actor)
        mv_id = None
        if trained is not None:
            mv = register_model_version(s, store, settings, tenant_id=tenant.id, model=model,
                                        checkpoint_dir=trained.path, parent=None, dataset_version=dv, method="train",
                                        config={"agent": trained.config}, holdout_ids=trained.holdout_ids,
                                        job_id=None, actor=actor)
            mv_id = mv.id
        return Seeded(tenant.id, key.id, dataset.id, dv.id, model.id, mv_id,
                      trained.holdout_ids if trained else ())


def unlearn_config(method_config: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    return {"method_config": dict(TINY_RFF if method_config is None else method_config),
            "audit_overrides": dict(TINY_AUDIT), **extra}


def add_unlearn_job(settings: Settings, seeded: Seeded, ids: Iterable[str], *, config: dict[str, Any] | None = None,
                    method: str = "rff", reason: str = "GDPR Art. 17 request",
                    enqueued: bool = True) -> tuple[str, str]:
    """A deletion request naming ``ids`` and its pending job (as the API writes them); returns (request, job)."""
    ids = list(ids)
    config = config or unlearn_config()
    method_config = config.get("method_config", config)
    with session_scope(settings) as s:
        rows = s.execute(select(Trajectory).where(Trajectory.dataset_id == seeded.dataset_id,
                                                  Trajectory.external_id.in_(ids))).scalars().all()
        assert len(rows) == len(ids), f"unknown test trajectories: {set(ids) - {r.external_id for r in rows}}"
        request = DeletionRequest(tenant_id=seeded.tenant_id, api_key_id=seeded.api_key_id, reason=reason,
                                  model_id=seeded.model_id, method=method,
                                  method_config=method_config,
                                  num_trajectories=len(ids))
        s.add(request)
        s.flush()
        s.add_all([DeletionRequestTrajectory(request_id=request.id, trajectory_id=r.id) for r in rows])
        job = Job(tenant_id=seeded.tenant_id, kind="unlearn", deletion_request_id=request.id,
                  model_id=seeded.model_id, method=method, config=config,
                  enqueued_at=utcnow() if enqueued else None)
        s.add(job)
        s.flush()
        return request.id, job.id


def add_train_job(settings: Settings, seeded: Seeded, config: dict[str, Any]) -> str:
    with session_scope(settings) as s:
        job = Job(tenant_id=seeded.tenant_id, kind="train", model_id=seeded.model_id,
                  dataset_version_id=seeded.dataset_version_id, method="train", config=config, enqueued_at=utcnow())
        s.add(job)
        s.flush()
        return job.id


def job_row(settings: Settings, job_id: str) -> Job:
    with session_scope(settings) as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def count(settings: Settings, model: type, *where: Any) -> int:
    with session_scope(settings) as s:
        return int(s.execute(select(func.count()).select_from(model).where(*where)).scalar_one())


def store_blobs(settings: Settings) -> set[str]:
    root = settings.resolved_artifact_root / "sha256"
    return {p.name for p in root.glob("*/*") if p.is_file()}


def wait_for(predicate: Callable[[], T], *, timeout: float = WORKER_TIMEOUT_S, interval: float = 0.1,
             what: str = "condition", on_timeout: Callable[[], str] | None = None) -> T:
    """Poll ``predicate`` until it returns something truthy; fail naming ``what`` (and the worker log) if it never
    does."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            extra = on_timeout() if on_timeout else ""
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{extra}")
        time.sleep(interval)


def wait_finished(settings: Settings, job_id: str, worker: WorkerProcess, timeout: float = WORKER_TIMEOUT_S) -> Job:
    return wait_for(lambda: (j := job_row(settings, job_id)).status in ("succeeded", "failed", "cancelled") and j,
                    timeout=timeout, what=f"job {job_id} to finish", on_timeout=worker.log_tail)


def settings_env(settings: Settings) -> dict[str, str]:
    """``RFF_*`` variables that reproduce ``settings`` in another process."""
    env = {}
    for name in Settings.model_fields:
        value = getattr(settings, name)
        if value is not None:
            env[f"RFF_{name.upper()}"] = str(value)
    return env


class WorkerProcess:
    """A real ``celery worker`` subprocess (prefork, concurrency 1) on both queues; optional embedded beat."""

    def __init__(self, settings: Settings, log_dir: Path, *, name: str = "w", beat: bool = False,
                 env: dict[str, str] | None = None) -> None:
        self.settings = settings
        self.extra_env = dict(env or {})
        """More environment for the worker (e.g. a test hook such as ``RFF_TEST_PAUSE_AFTER_COMMIT``)."""
        self.name = f"{name}-{uuid.uuid4().hex[:6]}"
        self.log_path = log_dir / f"worker-{self.name}.log"
        self.beat = beat
        self.schedule_path = log_dir / f"beat-{self.name}"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, *, wait_ready: bool = True) -> WorkerProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
        env.update(settings_env(self.settings), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1",
                   **self.extra_env)
        queues = f"{self.settings.long_queue},{self.settings.short_queue}"
        cmd = [sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency",
               "1", "-Q", queues, "-n", f"{self.name}@%h", "--loglevel", "INFO", "--without-gossip",
               "--without-mingle", "--without-heartbeat"]
        if self.beat:
            cmd += ["--beat", "--schedule", str(self.schedule_path)]
        log = open(self.log_path, "ab")  # noqa: SIM115 - the child keeps writing after this call returns
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        log.close()
        if wait_ready:
            wait_for(lambda: " ready." in self.log() or self.proc.poll() is not None, timeout=WORKER_TIMEOUT_S,
                     what=f"worker {self.name} to be ready", on_timeout=self.log_tail)
            assert self.proc.poll() is None, f"worker exited with {self.proc.returncode}\n{self.log_tail()}"
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_tail(self, n: int = 60) -> str:
        return "worker log:\n" + "\n".join(self.log().splitlines()[-n:])

    def task_results(self, task: str = "rff.run_job") -> list[str]:
        """The return values the worker logged for ``task`` (one line per finished delivery)."""
        return re.findall(rf"Task {re.escape(task)}\[[^\]]+\] succeeded in [0-9.]+s: (.*)", self.log())

    def kill(self) -> None:
        """SIGKILL the worker's whole process group (parent, pool children, beat): a crash, nothing cleaned up."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        """Warm shutdown (SIGTERM to the parent), then SIGKILL for whatever of the group is left."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=20)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self.proc.poll() is None:
            self.proc.wait(timeout=30)
