"""Helpers of the API tests (no tests here): an app with a recording enqueue, tenants with one key per scope,
tiny NPZ datasets built with rff_core.data, and torch-free checkpoints (safetensors via numpy) for model versions.

Nothing consumes the jobs these tests create: the worker's own tests run them.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import tarfile
import uuid
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import save_file
from service_support import PG_ADMIN_URL, REDIS_URL
from sqlalchemy import create_engine, select, text

from rff_core.data import Episode, TrajectoryDataset, to_npz
from service import lineage
from service.api.app import create_app
from service.auth import bootstrap, create_api_key
from service.batching import BatchRunner
from service.db import dispose_engines, session_scope
from service.models import (
    ApiKey,
    DatasetVersion,
    DeletionRequest,
    Job,
    Model,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    utcnow,
)
from service.settings import Settings
from service.storage import ArtifactStore

with warnings.catch_warnings():
    # Starlette's TestClient asks for httpx2, which is not installable here; httpx works and is what we have.
    from starlette.exceptions import StarletteDeprecationWarning

    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

OBS_DIM, ACT_DIM = 3, 2


@dataclass
class Recorder:
    """Stands in for the Celery producer: records the job IDs the API would send."""

    fail: bool = False
    intake: BatchRunner[Any, Any] | None = None
    """The app's intake (set by :func:`make_client`): it sends a batch's jobs after answering."""
    _sent: list[str] = field(default_factory=list)

    def __call__(self, settings: Settings, job_id: str) -> None:
        if self.fail:
            raise ConnectionError("broker down (test)")
        self._sent.append(job_id)

    @property
    def sent(self) -> list[str]:
        """The job IDs sent, once the intake has handled every request made so far."""
        if self.intake is not None:
            assert self.intake.wait_idle(30), "the intake did not finish its requests"
        return list(self._sent)


@dataclass
class Tenant:
    id: str
    keys: dict[str, str]

    def headers(self, scope: str = "admin") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[scope]}"}


def make_client(settings: Settings, recorder: Recorder | None = None) -> tuple[TestClient, Recorder]:
    recorder = recorder or Recorder()
    app = create_app(settings, enqueue=recorder)
    recorder.intake = app.state.rff.intake
    return TestClient(app, raise_server_exceptions=False), recorder


def make_tenant(settings: Settings, name: str | None = None) -> Tenant:
    """A tenant (a fresh name unless given) with an admin key (through bootstrap) and one key per other scope.

    Tests sharing a module database each make their own tenant: the API's tenant isolation keeps them apart.
    """
    admin = bootstrap(settings, name or f"tenant-{uuid.uuid4().hex[:8]}")
    keys = {"admin": admin}
    with session_scope(settings) as s:
        tenant_id = s.execute(select(ApiKey.tenant_id).where(ApiKey.prefix == admin.split("_")[1])).scalar_one()
        for scope in ("requester", "operator", "auditor"):
            _, keys[scope] = create_api_key(s, settings, tenant_id=tenant_id, name=scope, scopes=[scope],
                                            actor="test")
    return Tenant(tenant_id, keys)


def make_dataset(ids: list[str], *, name: str = "ds", tasks: list[int] | None = None, seed: int = 0,
                 env_id: str = "HalfCheetah-v5") -> TrajectoryDataset:
    """Consistent episodes with the given IDs (lengths 2, 3, 4, ...)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for k, traj_id in enumerate(ids):
        length = 2 + k % 4
        obs = rng.standard_normal((length + 1, OBS_DIM)).astype(np.float32)
        term = np.zeros(length, bool)
        term[-1] = True
        episodes.append(Episode(obs[:-1], rng.uniform(-1, 1, (length, ACT_DIM)).astype(np.float32),
                                rng.standard_normal(length).astype(np.float32), obs[1:], term, np.zeros(length, bool),
                                id=traj_id, task=None if tasks is None else tasks[k], source="test"))
    return TrajectoryDataset.from_episodes(name, env_id, episodes)


def npz_bytes(tmp_path: Path, ids: list[str], **kwargs: Any) -> bytes:
    stem = hashlib.sha256("\x00".join(ids).encode()).hexdigest()[:12]
    path = to_npz(make_dataset(ids, **kwargs), tmp_path / f"upload-{stem}.npz", overwrite=True)
    return path.read_bytes()


def upload_npz(client: TestClient, tenant: Tenant, tmp_path: Path, name: str, ids: list[str],
               **kwargs: Any) -> dict[str, Any]:
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": name},
                    files={"file": ("whatever.npz", npz_bytes(tmp_path, ids, name=name, **kwargs))})
    assert r.status_code == 201, r.text
    return r.json()


def write_checkpoint(directory: Path, *, seed: int = 0, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> Path:
    """A checkpoint directory with the layout of rff_core.agents.checkpoint, built without torch."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    save_file({"actor.w": rng.standard_normal((4, obs_dim)).astype(np.float32)},
              str(directory / "weights.safetensors"), metadata={"format": "rff-diffusion-ql/1"})
    save_file({"rng.actor": np.zeros(4, np.uint8)}, str(directory / "training.safetensors"),
              metadata={"format": "rff-diffusion-ql/1"})
    sha = {n: hashlib.sha256((directory / n).read_bytes()).hexdigest()
           for n in ("weights.safetensors", "training.safetensors")}
    # The dimensions under the names DiffusionQLConfig.to_dict() writes (test_api_models checks them against a
    # checkpoint `rff train` wrote).
    state = {"format": "rff-diffusion-ql/1", "config": {"state_dim": obs_dim, "action_dim": act_dim}, "seed": seed,
             "step": 10, "sha256": sha}
    (directory / "state.json").write_text(json.dumps(state))
    return directory


def checkpoint_archive(directory: Path, kind: str = "zip") -> bytes:
    buf = io.BytesIO()
    if kind == "zip":
        with zipfile.ZipFile(buf, "w") as zf:
            for p in sorted(directory.iterdir()):
                zf.write(p, f"checkpoint/{p.name}")
    else:
        with tarfile.open(fileobj=buf, mode="w") as tf:
            for p in sorted(directory.iterdir()):
                tf.add(p, f"checkpoint/{p.name}")
    return buf.getvalue()


def add_model(settings: Settings, tenant: Tenant, name: str, dataset_version_id: str, tmp_path: Path,
              seed: int = 0) -> tuple[str, str]:
    """A model with one version trained on the dataset version (registered through lineage); (model, version)."""
    store = ArtifactStore(settings.resolved_artifact_root)
    with session_scope(settings) as s:
        model = Model(tenant_id=tenant.id, name=name)
        s.add(model)
        s.flush()
        dv = s.get(DatasetVersion, dataset_version_id)
        ckpt = write_checkpoint(tmp_path / f"ckpt-{name}-{seed}", seed=seed)
        version = lineage.register_model_version(s, store, settings, tenant_id=tenant.id, model=model,
                                                 checkpoint_dir=ckpt, parent=None, dataset_version=dv,
                                                 method="train", config={"agent": {}}, holdout_ids=(), job_id=None,
                                                 actor="test")
        return model.id, version.id


def model_version(settings: Settings, version_id: str) -> ModelVersion:
    with session_scope(settings) as s:
        row = s.get(ModelVersion, version_id)
        assert row is not None
        s.expunge(row)
        return row


@contextlib.contextmanager
def module_database(template: str, data_dir: Path) -> Iterator[Settings]:
    """Settings on a database of its own, copied from the migrated template, for a group of tests that only add
    rows of their own (cheaper than one database per test on a busy machine); dropped afterwards."""
    name = f"rff_api_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{template}"'))
        url = PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name
        yield Settings(env="test", data_dir=data_dir / "svc", database_url=url, broker_url=REDIS_URL,
                       artifact_root=data_dir / "artifacts", secret_key="test-secret-key-of-sufficient-length-000")
    finally:
        dispose_engines()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def mark_deleted(settings: Settings, dataset_id: str, external_ids: list[str], tenant_id: str) -> tuple[str, int]:
    """Erase trajectories the way a finished job records it (request → job → next dataset version → rows
    deleted, raw IDs nulled), without running one. Returns (request ID, new dataset version number)."""
    with session_scope(settings) as s:
        rows = s.execute(select(Trajectory).where(Trajectory.dataset_id == dataset_id,
                                                  Trajectory.external_id.in_(external_ids))).scalars().all()
        assert len(rows) == len(external_ids)
        newest = s.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset_id).order_by(
            DatasetVersion.version.desc()).limit(1)).scalar_one()
        key_id = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == tenant_id)).scalars().first()
        request = DeletionRequest(tenant_id=tenant_id, api_key_id=key_id, reason="gdpr", method="rff",
                                  num_trajectories=len(rows))
        s.add(request)
        s.flush()
        job = Job(tenant_id=tenant_id, kind="unlearn", deletion_request_id=request.id, method="rff",
                  status="succeeded")
        s.add(job)
        s.flush()
        child = DatasetVersion(tenant_id=tenant_id, dataset_id=dataset_id, version=newest.version + 1,
                               parent_version_id=newest.id, source_format="native", bundle={}, fingerprint="f" * 64,
                               env_id=newest.env_id, num_trajectories=newest.num_trajectories - len(rows),
                               num_transitions=newest.num_transitions - sum(r.length for r in rows),
                               created_by_job_id=job.id)
        s.add(child)
        s.flush()
        for row in rows:
            row.status, row.external_id, row.deleted_in_version_id, row.deleted_at = (
                TrajectoryStatus.DELETED, None, child.id, utcnow())
        return request.id, child.version

ROOT = Path(__file__).resolve().parents[2]
