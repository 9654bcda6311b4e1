"""The production shape across machines: the API and two workers as three separate **hosts** — each in its own
Linux network namespace (veth pairs on a private test subnet, created here and removed afterwards even on
failure), its own UTS namespace (its own hostname) and its own mount namespace in which only its own local
scratch directory exists (the other hosts' scratch directories are hidden under an empty tmpfs) — sharing
nothing but PostgreSQL, Redis and an S3 server (moto) that run in a fourth "storage" namespace, reached over the
network. The pytest process reaches the subnet through one more veth pair, as an operator's client would.

HTTP only from the client: two NPZ uploads (the API writes the bundles to S3), two training jobs, then two rounds
of deletion requests, one per model, sent together so both workers take one each. Asserts that every job
succeeded, that both workers ran unlearning jobs (the ``lease_owner`` of the job rows names the host), that the
purged blobs left the object store and every live row's blobs are in it, that no host kept a file in its
scratch, and that no host could see another's. Needs root (namespaces, mounts); prints the run's figures.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from service_support import (
    S3_KEY,
    S3_REGION,
    S3_SECRET,
    cheetah_dataset,
    create_bucket,
    migrate,
    moto_s3_server,
)

from rff_core.data.formats import to_npz
from service.ledger.signed_note import Signer

ROOT = Path(__file__).resolve().parents[2]
HOSTS = ("api", "w1", "w2")
SECRET = "two-host-test-secret-key-of-sufficient-length"
JOB_TIMEOUT_S = 300.0
PG_PORT, REDIS_PORT, S3_PORT, API_PORT = 5432, 6379, 9000, 8000
_TAG = re.compile(r"^rffh(\d+)-")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                       reason="network and mount namespaces need root and iproute2"),
]


def _sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, check=check, capture_output=True, text=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _remove_stale_namespaces() -> None:
    """Namespaces an earlier run of this test left behind (its pytest process is gone)."""
    for line in _sh("ip", "netns", "list").stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        if (m := _TAG.match(name)) and not _alive(int(m.group(1))):
            _delete_namespace(name)


def _delete_namespace(name: str) -> None:
    pids = _sh("ip", "netns", "pids", name, check=False).stdout.split()
    for pid in pids:  # only processes inside a namespace this test created
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    _sh("ip", "netns", "del", name, check=False)


def _free_subnet() -> str:
    """A 10.a.b.0/24 that no interface or route of this machine uses."""
    used = _sh("ip", "-4", "addr").stdout + _sh("ip", "-4", "route").stdout
    rng = random.Random(os.getpid())
    for _ in range(200):
        prefix = f"10.{rng.randrange(64, 250)}.{rng.randrange(1, 250)}"
        if f"{prefix}." not in used:
            return prefix
    raise RuntimeError("no free 10.x.y.0/24 for the test network")


class Lab:
    """The namespaces, the bridge in the storage namespace, and one veth pair per host plus one for this
    process. Every process started through it is tracked and killed (its process group) on :meth:`close`."""

    def __init__(self, base: Path) -> None:
        self.pid = os.getpid()
        self.prefix = _free_subnet()
        self.base = base
        self.scratch = base / "scratch"  # the one path every host sees, bound to its own directory
        self.hidden = base / "hosts"  # the real per-host directories, hidden inside every host
        self.namespaces: list[str] = []
        self.procs: list[subprocess.Popen[bytes]] = []
        self.cleanup_dirs: list[Path] = []
        self.root_link = f"rh{self.pid}c"

    def ns(self, host: str) -> str:
        return f"rffh{self.pid}-{host}"

    def addr(self, host: str) -> str:
        return f"{self.prefix}." + {"svc": "1", "api": "2", "w1": "3", "w2": "4", "client": "254"}[host]

    def real_scratch(self, host: str) -> Path:
        return self.hidden / host

    def up(self) -> Lab:
        svc = self.ns("svc")
        for host in ("svc", *HOSTS):
            _sh("ip", "netns", "add", self.ns(host))
            self.namespaces.append(self.ns(host))
            _sh("ip", "-n", self.ns(host), "link", "set", "lo", "up")
        _sh("ip", "-n", svc, "link", "add", "br0", "type", "bridge")
        _sh("ip", "-n", svc, "addr", "add", f"{self.addr('svc')}/24", "dev", "br0")
        _sh("ip", "-n", svc, "link", "set", "br0", "up")
        for i, host in enumerate((*HOSTS, "client")):
            end, peer = f"rh{self.pid}{i}", f"rh{self.pid}{i}p"
            if host == "client":
                end = self.root_link
            _sh("ip", "link", "add", end, "type", "veth", "peer", "name", peer)
            _sh("ip", "link", "set", peer, "netns", svc)
            _sh("ip", "-n", svc, "link", "set", peer, "master", "br0", "up")
            if host != "client":
                _sh("ip", "link", "set", end, "netns", self.ns(host))
            where = [] if host == "client" else ["-n", self.ns(host)]
            _sh("ip", *where, "addr", "add", f"{self.addr(host)}/24", "dev", end)
            _sh("ip", *where, "link", "set", end, "up")
        self.scratch.mkdir(parents=True)
        for host in HOSTS:
            self.real_scratch(host).mkdir(parents=True)
        return self

    def host_argv(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run as ``host``: its network namespace, its own hostname, and a mount namespace in which
        :attr:`scratch` is its own directory and the others' are hidden."""
        script = ('set -e; mount --bind "$1" "$2"; mount -t tmpfs -o size=1m,mode=0755 rff-hidden "$3"; '
                  'echo "$4" > /proc/sys/kernel/hostname; shift 4; exec "$@"')
        return ["ip", "netns", "exec", self.ns(host), "unshare", "--mount", "--uts", "--propagation", "private",
                "--", "sh", "-c", script, "sh", str(self.real_scratch(host)), str(self.scratch), str(self.hidden),
                f"rff-{host}-{self.pid}", *argv]

    def start(self, argv: list[str], *, log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        with open(log, "ab") as out:
            proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 20
        for proc in reversed(self.procs):
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
        for name in reversed(self.namespaces):
            _delete_namespace(name)
        _sh("ip", "link", "del", self.root_link, check=False)  # gone with its peer already, normally
        for path in self.cleanup_dirs:
            shutil.rmtree(path, ignore_errors=True)


def _initdb() -> tuple[str, str]:
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    initdb = candidates[-1] if candidates else shutil.which("initdb")
    if initdb is None:
        pytest.fail("PostgreSQL's initdb is required for the two-host test")
    return initdb, str(Path(initdb).with_name("postgres"))


@contextlib.contextmanager
def _lab(tmp_path: Path) -> Iterator[Lab]:
    _remove_stale_namespaces()
    lab = Lab(tmp_path / "lab")
    try:
        lab.up()
        yield lab
    finally:
        lab.close()


def _wait(predicate, what: str, timeout: float, logs: list[Path] = ()):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(Exception):
            if value := predicate():
                return value
        if time.monotonic() > deadline:
            tails = "\n".join(f"--- {p.name}\n" + "\n".join(p.read_text(errors="replace").splitlines()[-40:])
                              for p in logs if p.exists())
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")
        time.sleep(0.3)


def _start_storage(lab: Lab, logs: Path) -> dict[str, str]:
    """PostgreSQL (a throwaway cluster), Redis and the S3 server, all listening on the storage address only."""
    svc, addr = lab.ns("svc"), lab.addr("svc")
    initdb, postgres = _initdb()
    pgdata = Path(tempfile.mkdtemp(prefix="rff-two-hosts-pg-"))  # postgres must traverse it: not under tmp_path
    lab.cleanup_dirs.append(pgdata)
    shutil.chown(pgdata, "postgres", "postgres")
    subprocess.run(["runuser", "-u", "postgres", "--", initdb, "-D", str(pgdata / "data"), "-A", "trust",
                    "-U", "postgres", "--no-sync"], check=True, capture_output=True)
    with open(pgdata / "data" / "pg_hba.conf", "a") as hba:
        hba.write(f"host all all {lab.prefix}.0/24 trust\n")
    lab.start(["ip", "netns", "exec", svc, "runuser", "-u", "postgres", "--", postgres, "-D", str(pgdata / "data"),
               "-c", f"listen_addresses={addr}", "-c", f"port={PG_PORT}", "-c",
               f"unix_socket_directories={pgdata}", "-c", "fsync=off", "-c", "max_connections=200"],
              log=logs / "postgres.log")
    lab.start(["ip", "netns", "exec", svc, "redis-server", "--bind", addr, "--port", str(REDIS_PORT),
               "--save", "", "--appendonly", "no", "--protected-mode", "no", "--dir", str(pgdata)],
              log=logs / "redis.log")
    import psycopg
    import redis

    def create_database() -> bool:
        with psycopg.connect(f"host={addr} port={PG_PORT} user=postgres dbname=postgres", autocommit=True,
                             connect_timeout=2) as conn:
            if conn.execute("SELECT 1 FROM pg_database WHERE datname = 'rff'").fetchone() is None:
                conn.execute("CREATE DATABASE rff")
        return True

    _wait(create_database, "PostgreSQL in the storage namespace", 60, [logs / "postgres.log"])
    _wait(lambda: redis.Redis(host=addr, port=REDIS_PORT, socket_timeout=2).ping(), "Redis", 30,
          [logs / "redis.log"])
    return {"db": f"postgresql+psycopg://postgres@{addr}:{PG_PORT}/rff", "redis": f"redis://{addr}:{REDIS_PORT}/0"}



def _bundle_digests(db_url: str) -> set[str]:
    """Every blob a dataset or model version row references now."""
    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from service.models import DatasetVersion, ModelVersion

    engine = create_engine(db_url)
    try:
        with Session(engine) as s:
            bundles = [*s.execute(select(DatasetVersion.bundle)).scalars(),
                       *s.execute(select(ModelVersion.bundle)).scalars()]
    finally:
        engine.dispose()
    return {d for b in bundles if b for d in b.values()}


def _poll(client: httpx.Client, location: str, logs: list[Path]) -> dict:
    def done() -> dict | None:
        job = client.get(location).json()
        return job if job["status"] in ("succeeded", "failed", "cancelled") else None

    return _wait(done, f"job {location}", JOB_TIMEOUT_S, logs)  # type: ignore[no-any-return]


def _open_follow_ups(db_url: str) -> int:
    """Reference-set follow-ups not yet finished."""
    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from service.models import Job

    engine = create_engine(db_url)
    try:
        with Session(engine) as s:
            return len(s.execute(select(Job.id).where(Job.kind == "references",
                                                      Job.status.in_(("pending", "running")))).all())
    finally:
        engine.dispose()


def test_api_and_two_workers_on_separate_hosts_share_only_the_network_services(tmp_path: Path) -> None:
    started = time.monotonic()
    logs = tmp_path / "logs"
    logs.mkdir()
    with _lab(tmp_path) as lab:
        storage = _start_storage(lab, logs)
        with moto_s3_server(lab.addr("svc"), S3_PORT, wrap=["ip", "netns", "exec", lab.ns("svc")],
                            log_path=logs / "moto.log") as endpoint:
            _run(lab, storage, endpoint, logs, started)
    assert not [n for n in _sh("ip", "netns", "list").stdout.split() if n.startswith(f"rffh{os.getpid()}-")]


def _run(lab: Lab, storage: dict[str, str], endpoint: str, logs: Path, started: float) -> None:
    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from service.auth import bootstrap
    from service.models import DatasetVersion, Job
    from service.settings import Settings
    from service.storage import ArtifactStore

    bucket = f"rff-{uuid.uuid4().hex[:10]}"
    create_bucket(endpoint, bucket)
    migrate(storage["db"])
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_") and "proxy" not in k.lower()}
    env.update({
        "RFF_ENV": "production", "RFF_SECRET_KEY": SECRET, "RFF_DATABASE_URL": storage["db"],
        "RFF_LOG_SIGNING_KEY": Signer.generate("two-hosts.test/audit-log").private_key_string(),
        "RFF_BROKER_URL": storage["redis"], "RFF_ARTIFACT_URL": f"s3://{bucket}/artifacts",
        "RFF_ARTIFACT_S3_ENDPOINT_URL": endpoint, "RFF_ARTIFACT_S3_ACCESS_KEY_ID": S3_KEY,
        "RFF_ARTIFACT_S3_SECRET_ACCESS_KEY": S3_SECRET, "RFF_ARTIFACT_S3_REGION": S3_REGION,
        "RFF_SCRATCH_DIR": str(lab.scratch), "RFF_DATA_DIR": str(lab.scratch / "data"),
        "RFF_WORKER_THREADS": "1", "RFF_DEVICE": "cpu", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
        "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2",
        "RFF_LEASE_S": "60", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1"})
    settings = Settings(_env_file=None, **{k[4:].lower(): v for k, v in env.items()  # type: ignore[arg-type]
                                           if k.startswith("RFF_")})
    key = bootstrap(settings, "two-hosts")

    # each host sees its own scratch and nothing of the others'
    for host in HOSTS:
        out = subprocess.run(lab.host_argv(host, ["sh", "-c", f'cat /proc/sys/kernel/hostname; ls -A "{lab.hidden}"; '
                                                              f'echo {host} > "{lab.scratch}/whoami"']),
                             check=True, capture_output=True, text=True).stdout.split()
        assert out == [f"rff-{host}-{lab.pid}"], out  # the hostname, and an empty listing of the hidden dirs
        assert (lab.real_scratch(host) / "whoami").read_text().strip() == host
        (lab.real_scratch(host) / "whoami").unlink()

    py = sys.executable
    api = lab.start(lab.host_argv("api", [py, "-m", "service.api_server", "--host", lab.addr("api"), "--port",
                                          str(API_PORT), "--workers", "1"]), log=logs / "api.log", env=env)
    workers = {}
    for host in ("w1", "w2"):
        workers[host] = lab.start(lab.host_argv(host, [
            py, "-m", "celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency", "1", "-Q",
            f"{settings.long_queue},{settings.short_queue}", "-n", f"{host}@%h", "--loglevel", "INFO",
            "--without-gossip", "--without-mingle", "--without-heartbeat"]), log=logs / f"{host}.log", env=env)
    all_logs = [logs / n for n in ("api.log", "w1.log", "w2.log", "moto.log")]
    base = f"http://{lab.addr('api')}:{API_PORT}"
    with httpx.Client(base_url=base, timeout=30, trust_env=False,
                      headers={"Authorization": f"Bearer {key}"}) as client:
        _wait(lambda: api.poll() is None and client.get("/readyz").status_code == 200, "the API host", 120,
              all_logs)
        for host in workers:
            _wait(lambda h=host: " ready." in (logs / f"{h}.log").read_text(), f"worker {host}", 120, all_logs)
        for proc in (api, *workers.values()):
            assert proc.poll() is None, "a host process exited"

        datasets, models, train_jobs = {}, {}, []
        for name, seed in (("alpha", 1), ("beta", 2)):
            npz = to_npz(cheetah_dataset(name, seed), lab.base / f"{name}.npz")
            with open(npz, "rb") as fh:
                r = client.post("/v1/datasets", data={"format": "npz", "name": name},
                                files={"file": (f"{name}.npz", fh, "application/octet-stream")})
            assert r.status_code == 201, r.text
            datasets[name] = r.json()
            models[name] = client.post("/v1/models", json={"name": f"{name}-policy"}).json()
        for name in datasets:
            r = client.post(f"/v1/models/{models[name]['id']}/train",
                            json={"dataset_version_id": datasets[name]["latest_version"]["id"], "steps": 6,
                                  "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
            assert r.status_code == 202, r.text
            train_jobs.append(r.headers["location"])
        for location in train_jobs:
            job = _poll(client, location, all_logs)
            assert job["status"] == "succeeded", job.get("error")
        trained_at = time.monotonic()
        before = _bundle_digests(storage["db"])

        deletion_jobs, requests = [], []
        method_config = {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16, "tau_batches": 1,
                         "td_warmup_steps": 2}
        for k in (2, 5):  # two rounds; in each, one request per model, sent together
            round_jobs = []
            for name in datasets:
                r = client.post("/v1/deletion-requests", headers={"Idempotency-Key": str(uuid.uuid4())},
                                json={"trajectory_ids": [f"{name}/run-{k}"], "model_id": models[name]["id"],
                                      "reason": "GDPR Art. 17", "method_config": method_config})
                assert r.status_code == 202, r.text
                round_jobs.append(r.headers["location"])
                requests.append((name, k, r.json()["request_id"]))
            for location in round_jobs:
                job = _poll(client, location, all_logs)
                assert job["status"] == "succeeded", job.get("error")
            deletion_jobs += round_jobs
        deleted_at = time.monotonic()

        for name, k, request_id in requests:
            cert = client.get(f"/v1/deletion-requests/{request_id}/certificate").json()
            assert cert["complete"] is True, cert
            gone = client.get(f"/v1/datasets/{datasets[name]['id']}/trajectories/{name}/run-{k}")
            assert gone.status_code == 410, gone.text
        assert client.get("/v1/audit/verify").json()["ok"] is True
        # the newest versions' reference-set follow-ups run after their requests ended: let the workers finish them
        _wait(lambda: _open_follow_ups(storage["db"]) == 0, "the reference-set follow-ups", JOB_TIMEOUT_S, all_logs)

    engine = create_engine(storage["db"])
    try:
        with Session(engine) as s:
            jobs = s.execute(select(Job)).scalars().all()
            purged_versions = s.execute(select(DatasetVersion).where(DatasetVersion.purged_at.is_not(None))
                                        ).scalars().all()
    finally:
        engine.dispose()
    referenced = _bundle_digests(storage["db"])
    # every job succeeded; a reference-set follow-up may instead have been superseded by the next request
    assert all(j.status == "succeeded" or (j.kind == "references" and j.phase == "superseded") for j in jobs), [
        (j.id, j.kind, j.status, j.phase, j.error, j.base_version_id, j.attempts)
        for j in sorted(jobs, key=lambda j: j.created_at)]
    host_of = {j.id: (j.lease_owner or "").split(":")[0] for j in jobs}
    by_kind: dict[str, dict[str, int]] = {}
    for j in jobs:
        by_kind.setdefault(j.kind, {}).setdefault(host_of[j.id], 0)
        by_kind[j.kind][host_of[j.id]] += 1
    worker_hosts = {f"rff-{h}-{lab.pid}" for h in ("w1", "w2")}
    assert set(by_kind["unlearn"]) == worker_hosts, by_kind  # both workers ran deletion jobs
    assert sum(by_kind["unlearn"].values()) == 4 and sum(by_kind["train"].values()) == 2

    store = ArtifactStore.from_settings(settings.model_copy(update={"scratch_dir": lab.base / "client-scratch"}))
    in_store = {d for d, _ in store.blobs()}
    assert referenced <= in_store  # every live version's blobs are in the object store
    assert not (before - referenced) & in_store  # what the deletions purged is gone from it
    assert before - referenced  # and they did purge something
    assert purged_versions and all(v.bundle is None for v in purged_versions)
    for host in HOSTS:  # nothing of a job, an upload or a bundle stayed on any host
        leftovers = [p for p in lab.real_scratch(host).rglob("*") if p.is_file()]
        assert leftovers == [], (host, leftovers)
        assert not (lab.real_scratch(host) / "sha256").exists()
        assert (lab.real_scratch(host) / "tmp").is_dir()  # the store's scratch was this host's own directory
    figures = {"jobs": {k: dict(v) for k, v in by_kind.items()}, "deletion_requests": len(requests),
               "blobs_in_store": len(in_store), "referenced_blobs": len(referenced),
               "train_phase_s": round(trained_at - started, 1), "deletion_phase_s": round(deleted_at - trained_at, 1),
               "wall_s": round(time.monotonic() - started, 1)}
    print("two-host run:", json.dumps(figures, sort_keys=True))
