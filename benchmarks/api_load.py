"""API load: deletion-request POSTs per second and latency against PostgreSQL + Redis, enqueue-to-start latency
on Redis and on the embedded broker, and the API process's resident memory.

1. A fresh PostgreSQL database is migrated and seeded through ``service.lineage`` (a tenant, a requester key, a
   dataset of ``--trajectories`` short trajectories, one model version trained on it).
2. For 1 and 2 API server processes, run as deployed (``rff-service api``, :mod:`service.api_server`: each process
   on its own ``SO_REUSEPORT`` listener, their connections rebalanced to an even split), and for 2 also under
   uvicorn's own ``--workers`` model (``--listener shared``: one socket for all, the baseline; the "vs shared"
   column is the median over the rounds of each round's ratio): ``wrk`` (C, from Debian's package; a Python
   asyncio client is the fallback, and the table says which) POSTs ``/v1/deletion-requests`` naming one random
   trajectory each, with a unique ``Idempotency-Key``, for ``--seconds`` over ``--connections`` connections (each
   count of a list in turn), after ``--warmup`` seconds of the same load whose figures are kept apart (a fresh
   server's first requests compile statements, prepare them on new database connections and fill caches:
   measured cold, they alone were the p99.9 and the maximum, 250–350 ms, of a 10 s run); halfway through, the
   connections each server process holds are counted ("conns/process"). Every POST does the full work:
   auth (cached for ``RFF_AUTH_CACHE_S``), the key's rate-limit count in Redis (its limit raised above the load),
   idempotency claim, keyed-hash lookup, lineage query, request + job rows and audit events (to the outbox; each
   API process's chainer moves them into the hash chain, and the run checks that none is left behind), commit,
   enqueue to Redis. Requests are taken in batches by each API process's intake threads (``service.api.intake``).
   Nothing consumes the queue during the load. Before each run of the API the database is vacuumed and analyzed,
   as autovacuum keeps a production server: where it is off (this machine's PostgreSQL), every round would
   otherwise run on the dead rows the rounds before it left (the outbox's chained rows, the idempotency keys'
   superseded versions).
   The same load against ``benchmarks/api_floor_app.py`` (the same route and body schema under the same server,
   doing no work) gives the framework floor on this machine: the table reports each run as a fraction of it.
   With ``--baseline-ref REV``, each process count also runs the API of git revision ``REV`` (checked out in a
   temporary worktree; it must share this tree's migrations), and the "vs REV" column is this tree's throughput
   over its, the median of the rounds' ratios: the same machine and database, minutes apart, in every round.
   The floor and every configuration run in ``--rounds`` interleaved rounds (floor, 1, 2, 2 shared, floor, …):
   this machine's speed drifts by a third over minutes, and interleaving puts every configuration under each phase
   of it. The first API run on a fresh database is much the slowest, whichever code runs first (PostgreSQL spent
   0.8–1.4 ms of CPU per request in it against 0.23–0.29 in the runs after). The cause is PostgreSQL's plan cache:
   each connection plans the foreign-key check on ``deletion_requests`` (from ``jobs`` and
   ``deletion_request_trajectories``) once, while the table is still nearly empty, as a sequential scan, and keeps
   that plan while the table grows: in one such 10 s run 24 638 sequential scans of it read 155 million rows. Only an
   ANALYZE of the grown table replaces the plan; this machine's PostgreSQL runs without autovacuum, whose ANALYZE
   passes would (the vacuum before each run does it here, so every later connection plans an index scan). So one
   run of the first configuration goes before the rounds, its figures kept apart (``first_run`` in the JSON); and on
   every other round the configurations of one process count run in reverse order, so that none is always first
   after the floor. The table gives each configuration's median round (with its latencies and its own round's
   floor) and the range over the rounds; the JSON keeps every round, each run with its ``run_position`` after the floor.
3. Resident memory of every API process after the load (``VmRSS``), and whether libtorch is mapped.
4. Enqueue-to-start: a real worker (``celery -A worker.app worker``) on Redis and on the embedded
   ``sqla+sqlite`` broker; ``--samples`` jobs are enqueued one at a time and the latency is the job row's
   ``started_at − enqueued_at``.

The load generator shares the machine's cores with the server, so figures on 2 cores are lower bounds.
Goals (issue 4): ≥ 1000 req/s, p99 < 50 ms, API RSS ≤ 200 MB. Prints a table; writes
``benchmarks/results/api_load.json``.

    python benchmarks/api_load.py [--seconds 10] [--warmup 3] [--connections 32[,16,...]] [--samples 10] [--rounds 3]
                                  [--baseline-ref REV]
                                  [--workers 1,2] [--listeners reuseport,shared]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import create_engine, text

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rff_core.data import Episode, TrajectoryDataset  # noqa: E402
from rff_core.reporting import format_table, write_json  # noqa: E402
from service.api_server import listening_sockets, server_processes, sockets_by_process  # noqa: E402
from service.serve import stop_process_groups, wait_ready  # noqa: E402

PG_ADMIN = os.environ.get("RFF_BENCH_PG_ADMIN_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("RFF_BENCH_REDIS_URL", "redis://127.0.0.1:6379/14")
SECRET = "benchmark-secret-key-of-sufficient-length"
UNREACHED_RATE_LIMIT = "1000000/second"
"""The API key's rate limit under the load: every request still counted in Redis, none refused."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _admin(sql: str, url: str = PG_ADMIN) -> None:
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(sql))
    engine.dispose()


def _vacuum(db_url: str) -> None:
    """What autovacuum does for a production server between loads: dead rows removed, statistics fresh."""
    _admin("VACUUM (ANALYZE)", db_url)


def _dataset(n: int) -> TrajectoryDataset:
    rng = np.random.default_rng(0)
    eps = []
    for k in range(n):
        obs = rng.normal(size=(6, 17)).astype(np.float32)
        timeouts = np.zeros(5, dtype=bool)
        timeouts[-1] = True
        eps.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (5, 6)).astype(np.float32),
                           rewards=np.ones(5, np.float32), next_observations=obs[1:],
                           terminals=np.zeros(5, dtype=bool), timeouts=timeouts, id=f"driver-{k:06d}"))
    return TrajectoryDataset.from_episodes("bench", "HalfCheetah-v5", eps)


def _fake_checkpoint(root: Path) -> Path:
    """A structurally valid checkpoint (validated without torch); no worker consumes the load's jobs."""
    import hashlib
    import struct

    root.mkdir(parents=True)
    sha = {}
    for name in ("weights.safetensors", "training.safetensors"):
        header = json.dumps({"__metadata__": {"bench": name}}).encode()
        data = struct.pack("<Q", len(header)) + header
        (root / name).write_bytes(data)
        sha[name] = hashlib.sha256(data).hexdigest()
    (root / "state.json").write_text(json.dumps({"format": "rff-diffusion-ql/1", "step": 1, "sha256": sha,
                                                 "config": {"obs_dim": 17, "act_dim": 6}}))
    return root


def _env(db_url: str, broker: str, data_dir: Path) -> dict[str, str]:
    return {**os.environ, "RFF_ENV": "test", "RFF_DATABASE_URL": db_url, "RFF_BROKER_URL": broker,
            "RFF_DATA_DIR": str(data_dir), "RFF_ARTIFACT_ROOT": str(data_dir / "artifacts"), "RFF_SECRET_KEY": SECRET}


def seed(settings: Any, n_traj: int, work: Path) -> tuple[str, list[str]]:
    from service import lineage
    from service.auth import bootstrap
    from service.db import session_scope
    from service.models import Dataset, Model, Tenant
    from service.storage import ArtifactStore

    key = bootstrap(settings, "bench", scopes=("admin",))
    store = ArtifactStore(settings.resolved_artifact_root)
    data = _dataset(n_traj)
    with session_scope(settings) as s:
        tenant = s.query(Tenant).filter_by(name="bench").one()
        ds = Dataset(tenant_id=tenant.id, name="bench")
        s.add(ds)
        s.flush()
        dv = lineage.register_dataset_version(s, store, settings, tenant_id=tenant.id, dataset=ds, data=data,
                                              source_format="npz", parent=None, job_id=None, actor="bench")
        model = Model(tenant_id=tenant.id, name="bench-model")
        s.add(model)
        s.flush()
        lineage.register_model_version(s, store, settings, tenant_id=tenant.id, model=model,
                                       checkpoint_dir=_fake_checkpoint(work / "ckpt"), parent=None,
                                       dataset_version=dv, method="train", config={}, holdout_ids=(), job_id=None,
                                       actor="bench")
    return key, list(data.ids)


def _audit_check(settings: Any, verify: bool = False) -> dict[str, Any]:
    """After an API run: every accepted request's received event is chained and none is left in the outbox; with
    ``verify``, the whole chain is recomputed too (once, after the last run: it grows with every run, and
    recomputing it after each took minutes by the last rounds)."""
    from sqlalchemy import func, select

    from service.audit_log import pending_count, verify_chain
    from service.db import session_scope
    from service.models import AuditEvent, DeletionRequest

    with session_scope(settings) as s:
        requests = s.execute(select(func.count()).select_from(DeletionRequest)).scalar_one()
        received = s.execute(select(func.count()).select_from(AuditEvent).where(
            AuditEvent.event_type == "deletion_request.received")).scalar_one()
        left = pending_count(s)
        chain = verify_chain(s) if verify else None
    if received != requests or left or (chain is not None and not chain.ok):
        raise RuntimeError(f"audit log incomplete after the load: {requests} requests, {received} received events "
                           f"chained, {left} left in the outbox"
                           + ("" if chain is None else f", chain ok: {chain.ok} ({chain.reason})"))
    out: dict[str, Any] = {"requests_in_db": requests, "outbox_left": left}
    if chain is not None:
        out.update(audit_chain_ok=chain.ok, audit_events_checked=chain.checked)
    return out


def _migration_files(tree: Path) -> list[str]:
    """The Alembic revision files of a checkout (under service/migrations, or migrations/ before they moved)."""
    versions = next((d for d in (tree / "service" / "migrations" / "versions", tree / "migrations" / "versions")
                     if d.is_dir()), tree / "service" / "migrations" / "versions")
    return sorted(p.name for p in versions.glob("*.py"))


def _worktree(ref: str, work: Path) -> Path:
    """``ref`` checked out (detached) in a temporary git worktree, for a baseline run of older code against the
    same database: it must share this tree's migrations (the schema is migrated once, by this tree)."""
    path = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), ref], check=True,
                   capture_output=True, text=True)
    theirs, ours = _migration_files(path), _migration_files(ROOT)
    if theirs != ours:
        _remove_worktree(path)
        raise SystemExit(f"--baseline-ref {ref}: its migrations differ from this tree's; it cannot share the database")
    return path


def _remove_worktree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)


def _start_api(env: dict[str, str], port: int, workers: int, listener: str = "reuseport",
               root: Path = ROOT) -> subprocess.Popen[bytes]:
    """The API as deployed (``rff-service api``, from the tree at ``root``), once every one of its processes listens
    and it answers."""
    proc = subprocess.Popen([sys.executable, "-m", "service.api_server", "--host", "127.0.0.1", "--port", str(port),
                             "--workers", str(workers), "--listener", listener, "--log-level", "warning",
                             "--no-access-log"], env={**env, "PYTHONPATH": str(root)}, cwd=root,
                            start_new_session=True)
    listeners = workers if listener == "reuseport" and workers > 1 else 1
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc, 60)
        deadline = time.monotonic() + 60
        while listening_sockets(port) < listeners:  # /readyz answered by one process; wrk must meet them all
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"{listeners} listeners did not come up on port {port}")
            time.sleep(0.1)
    except RuntimeError:
        stop_process_groups([proc], 5.0)
        raise
    return proc


def _start_floor(env: dict[str, str], port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "benchmarks.api_floor_app:app", "--host", "127.0.0.1",
                             "--port", str(port), "--log-level", "warning", "--no-access-log"],
                            env={**env, "PYTHONPATH": str(ROOT)}, cwd=ROOT, start_new_session=True)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc, 60, path="/docs")
    except RuntimeError:
        stop_process_groups([proc], 5.0)
        raise
    return proc


def _stop(proc: subprocess.Popen[bytes]) -> None:
    stop_process_groups([proc], 20.0)


def _process_tree(pid: int) -> list[int]:
    out = [pid]
    for child in Path("/proc").iterdir():
        if child.name.isdigit():
            try:
                fields = (child / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out += _process_tree(int(child.name))
    return out


def _rss_mb(pid: int) -> tuple[float, bool]:
    status = Path(f"/proc/{pid}/status").read_text()
    rss = int(re.search(r"VmRSS:\s+(\d+)", status).group(1)) / 1024  # type: ignore[union-attr]
    torch_mapped = "libtorch" in Path(f"/proc/{pid}/maps").read_text()
    return rss, torch_mapped


_WRK_LUA = """
local ids = {%s}
local counter = 0
local threads = 0
-- setup() runs in the main state once per thread: give each thread its own tag under the run's own nonce
-- (math.random is not seeded per thread, so random tags would collide and turn requests into idempotency
-- conflicts).
function setup(thread)
  threads = threads + 1
  thread:set("thread_tag", "%s-t" .. threads)
end
request = function()
  counter = counter + 1
  local id = ids[math.random(1, #ids)]
  local body = '{"trajectory_ids": ["' .. id .. '"], "reason": "benchmark erasure request"}'
  local headers = {["Content-Type"] = "application/json", ["Authorization"] = "Bearer %s",
                   ["Idempotency-Key"] = thread_tag .. "-" .. counter}
  return wrk.format("POST", "/v1/deletion-requests", headers, body)
end
"""


def _wrk(port: int, key: str, ids: list[str], seconds: int, connections: int, work: Path) -> dict[str, Any]:
    script = work / "post.lua"
    script.write_text(_WRK_LUA % (", ".join(f'"{i}"' for i in ids[:2000]), uuid.uuid4().hex, key))
    out = subprocess.run(["wrk", "-t2", f"-c{connections}", f"-d{seconds}s", "--latency", "-s", str(script),
                          f"http://127.0.0.1:{port}"], capture_output=True, text=True, check=True).stdout

    def ms(label: str) -> float:
        m = re.search(rf"^\s*{label}%?\s+([\d.]+)(us|ms|s)\s*$", out, re.M)
        if m is None:
            raise RuntimeError(f"cannot read {label} from wrk output:\n{out}")
        return float(m.group(1)) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[m.group(2)]

    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {"generator": "wrk", "requests_per_s": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),  # type: ignore[union-attr]
            "p50_ms": ms("50"), "p99_ms": ms("99"), "non_2xx": int(non2xx.group(1)) if non2xx else 0,
            "raw": out}


async def _python_load(port: int, key: str, ids: list[str], seconds: int, connections: int) -> dict[str, Any]:
    import httpx

    latencies: list[float] = []
    errors = 0
    stop = time.perf_counter() + seconds
    rng = np.random.default_rng(0)

    async def one(client: httpx.AsyncClient) -> None:
        nonlocal errors
        while time.perf_counter() < stop:
            body = {"trajectory_ids": [ids[int(rng.integers(len(ids)))]], "reason": "benchmark erasure request"}
            t = time.perf_counter()
            r = await client.post("/v1/deletion-requests", json=body, headers={"Idempotency-Key": str(uuid.uuid4())})
            latencies.append((time.perf_counter() - t) * 1e3)
            errors += r.status_code != 202

    limits = httpx.Limits(max_connections=connections)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", limits=limits,
                                 headers={"Authorization": f"Bearer {key}"}, timeout=30) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(one(client) for _ in range(connections)))
        wall = time.perf_counter() - t0
    arr = np.array(latencies)
    return {"generator": "python-httpx", "requests_per_s": len(arr) / wall, "p50_ms": float(np.percentile(arr, 50)),
            "p99_ms": float(np.percentile(arr, 99)), "non_2xx": errors}


def _generate(port: int, key: str, ids: list[str], seconds: int, connections: int, work: Path) -> dict[str, Any]:
    """The POST load: wrk when installed, else the asyncio client (the table says which)."""
    if shutil.which("wrk"):
        return _wrk(port, key, ids, seconds, connections, work)
    return asyncio.run(_python_load(port, key, ids, seconds, connections))


def _load(port: int, key: str, ids: list[str], seconds: int, connections: int, work: Path, warmup_s: int,
          servers: list[int] | None = None) -> dict[str, Any]:
    """``warmup_s`` of load (its figures kept under ``warmup``, apart), then the measured ``seconds``. With
    ``servers`` (the server processes' pids), how many of the connections each holds halfway through the
    measured run, fewest first."""
    warmup = None
    if warmup_s > 0:
        warmup = _generate(port, key, ids, warmup_s, connections, work)
        warmup.pop("raw", None)
    held: dict[int, int] = {}
    if servers:
        timer = threading.Timer(seconds / 2, lambda: held.update(sockets_by_process(port, servers)))
        timer.start()
    out = _generate(port, key, ids, seconds, connections, work)
    out.pop("raw", None)
    if servers:
        timer.join()
        out["connections_per_process"] = sorted(held.values())
    if warmup is not None:
        out["warmup"] = warmup
    return out


def _cancel_pending_jobs(settings: Any) -> None:
    """Cancel the load's jobs (nothing consumed them): left pending, the worker's sweeper would re-send tens of
    thousands of them ahead of the enqueue-to-start samples."""
    from sqlalchemy import update

    from service.db import session_scope
    from service.models import Job, JobStatus

    with session_scope(settings) as s:
        s.execute(update(Job).where(Job.status == JobStatus.PENDING).values(status=JobStatus.CANCELLED))


def _enqueue_to_start(env: dict[str, str], settings: Any, samples: int, work: Path) -> dict[str, Any]:
    """Latency from enqueue to the worker's claim, with real train jobs on a 2-step tiny agent."""
    from service.db import session_scope
    from service.models import Job, Model, ModelVersion, utcnow
    from service.queue import enqueue_job

    worker = subprocess.Popen([sys.executable, "-m", "celery", "-A", "worker.app", "--quiet", "worker", "--pool",
                               "prefork", "--concurrency", "1", "-Q", f"{settings.long_queue},{settings.short_queue}",
                               "--loglevel", "WARNING", "--hostname", f"bench-{uuid.uuid4().hex[:6]}@%h"],
                              env=env, cwd=ROOT, start_new_session=True)
    try:
        with session_scope(settings) as s:
            mv = s.query(ModelVersion).first()
            model = s.get(Model, mv.model_id)
            tenant_id, model_id, dv_id = model.tenant_id, model.id, mv.dataset_version_id
        latencies = []
        time.sleep(5.0)  # let the worker connect before the first sample
        for _ in range(samples):
            with session_scope(settings) as s:
                job = Job(tenant_id=tenant_id, kind="train", model_id=model_id, dataset_version_id=dv_id,
                          method="train", config={"steps": 1, "seed": 0, "agent_overrides": {"hidden_dim": 8,
                                                                                             "batch_size": 8}},
                          enqueued_at=utcnow())
                s.add(job)
                s.flush()
                job_id = job.id
            enqueue_job(settings, job_id)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                with session_scope(settings) as s:
                    job = s.get(Job, job_id)
                    if job.started_at is not None and job.status in ("succeeded", "failed"):
                        latencies.append((job.started_at - job.enqueued_at).total_seconds() * 1e3)
                        break
                time.sleep(0.05)
            else:
                raise RuntimeError(f"job {job_id} did not finish")
        arr = np.array(latencies)
        return {"samples": samples, "p50_ms": float(np.median(arr)), "max_ms": float(arr.max()),
                "mean_ms": float(arr.mean())}
    finally:
        _stop(worker)


def _median_round(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the median throughput (its own latencies), with every run's figures under ``rounds``."""
    ordered = sorted(runs, key=lambda r: r["requests_per_s"])
    return {**ordered[(len(ordered) - 1) // 2], "rounds": runs}


def _configurations(workers: str, listeners: str, baseline_ref: str | None) -> list[tuple[int, str, str]]:
    """(server processes, listener, code) to run: one process has one listener; several run with each of
    ``listeners``; with ``baseline_ref``, each process count also runs that revision's code (its own listener).
    ``code`` is ``HEAD`` (this tree) or the ref."""
    out: list[tuple[int, str, str]] = []
    for w in (int(x) for x in workers.split(",")):
        out += [(w, "reuseport", "HEAD")] if w == 1 else [(w, listener, "HEAD") for listener in listeners.split(",")]
        if baseline_ref:
            out.append((w, "reuseport", baseline_ref))
    return out


def _run_order(configs: list[tuple[int, str, str]], round_index: int) -> list[int]:
    """The indices of ``configs`` in the order round ``round_index`` runs them: as listed, except that on odd
    rounds those of each process count go in reverse."""
    order = list(range(len(configs)))
    if round_index % 2 == 0:
        return order
    out: list[int] = []
    for workers in dict.fromkeys(c[0] for c in configs):
        out += reversed([i for i in order if configs[i][0] == workers])
    return out


def _median_ratio(runs: list[dict[str, Any]], bases: list[dict[str, Any]]) -> tuple[float, list[float]]:
    """The median over the rounds of each round's throughput ratio (the two ran back to back), and the ratios."""
    ratios = sorted(a["requests_per_s"] / b["requests_per_s"] for a, b in zip(runs, bases, strict=True))
    return ratios[(len(ratios) - 1) // 2], ratios


def _paired_ratios(load: list[dict[str, Any]], is_base: Callable[[dict[str, Any]], bool], name: str) -> None:
    """Each of this tree's SO_REUSEPORT configurations' throughput over the base's (``is_base``) with the same
    processes and connections, round by round (the two ran in the same round), as the median of the rounds' ratios
    (``name``) and the ratios (``name_rounds``)."""
    bases = {(r["uvicorn_workers"], r["connections"]): r for r in load if is_base(r)}
    for r in load:
        base = bases.get((r["uvicorn_workers"], r["connections"]))
        if base is not None and r["code"] == "HEAD" and r["listener"] == "reuseport":
            r[name], r[f"{name}_rounds"] = _median_ratio(r["rounds"], base["rounds"])


def _spread(run: dict[str, Any]) -> str:
    values = sorted(r["requests_per_s"] for r in run["rounds"])
    return f"{values[0]:.0f}–{values[-1]:.0f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3, help="seconds of load before each measured run (reported "
                                                                "apart in the JSON)")
    parser.add_argument("--connections", default="32", help="wrk connections (a comma-separated list: each)")
    parser.add_argument("--trajectories", type=int, default=5000)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--workers", default="1,2", help="API server processes (a comma-separated list: each)")
    parser.add_argument("--listeners", default="reuseport,shared",
                        help="for several processes: reuseport (rff-service api's own listener per process) and/or "
                             "shared (uvicorn's one socket for all, the baseline)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of every configuration")
    parser.add_argument("--baseline-ref", default=None,
                        help="a git revision whose API also runs, from a temporary worktree, with each process count "
                             "(its own listener): the 'vs ref' column is this tree's throughput over its, per round")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "api_load.json"))
    args = parser.parse_args()

    import redis

    from service.settings import Settings

    results: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                               "settings": vars(args), "load": [], "enqueue_to_start": {}}
    work = Path(tempfile.mkdtemp(prefix="rff-api-load-"))
    dbname = f"rff_bench_{uuid.uuid4().hex[:8]}"
    _admin(f'CREATE DATABASE "{dbname}"')
    db_url = PG_ADMIN.rsplit("/", 1)[0] + "/" + dbname
    redis.Redis.from_url(REDIS_URL).flushdb()
    try:
        # One key sends the whole load: its rate limit is raised above it (still counted in Redis on every request).
        env = {**_env(db_url, REDIS_URL, work / "svc"), "RFF_RATE_LIMIT": UNREACHED_RATE_LIMIT}
        settings = Settings(env="test", database_url=db_url, broker_url=REDIS_URL, data_dir=work / "svc",
                            artifact_root=work / "svc" / "artifacts", secret_key=SECRET)
        from service.serve import migrate

        migrate(settings)
        key, ids = seed(settings, args.trajectories, work)
        configs = _configurations(args.workers, args.listeners, args.baseline_ref)
        roots = {"HEAD": ROOT}
        if args.baseline_ref:
            roots[args.baseline_ref] = _worktree(args.baseline_ref, work)
        connections = [int(c) for c in args.connections.split(",")]

        def run(config: tuple[int, str, str], conns: int) -> dict[str, Any]:
            workers, listener, code = config
            _vacuum(db_url)
            port = _free_port()
            api = _start_api(env, port, workers, listener, roots[code])
            try:
                # One process serves alone; several are the supervisor's spawned children.
                servers = server_processes(api.pid) or [api.pid]
                row = _load(port, key, ids, args.seconds, conns, work, args.warmup, servers)
                mem = [_rss_mb(p) for p in _process_tree(api.pid)]
                row.update({"uvicorn_workers": workers, "listener": listener, "code": code, "connections": conns,
                            "rss_mb_per_process": [round(m, 1) for m, _ in mem],
                            "rss_mb_max": max(m for m, _ in mem), "torch_loaded": any(t for _, t in mem)})
            finally:
                _stop(api)
            row.update(_audit_check(settings))
            return row

        # Kept apart: the first API run on a fresh database was much the slowest (see the module docstring).
        results["first_run"] = run(configs[0], connections[0])
        rounds: list[dict[str, Any]] = []
        for round_index in range(args.rounds):  # interleaved: a drift of the machine's speed hits every configuration
            round_floor: list[dict[str, Any]] = []
            round_rows: list[dict[str, Any] | None] = [None] * (len(configs) * len(connections))
            for c, conns in enumerate(connections):
                port = _free_port()
                floor_api = _start_floor(env, port)
                try:
                    floor = _load(port, key, ids, args.seconds, conns, work, args.warmup)
                    floor["connections"] = conns
                finally:
                    _stop(floor_api)
                round_floor.append(floor)
                for position, index in enumerate(_run_order(configs, round_index)):
                    row = run(configs[index], conns)
                    row.update(run_position=position, of_floor=row["requests_per_s"] / floor["requests_per_s"])
                    round_rows[c * len(configs) + index] = row
            rounds.append({"framework_floor": round_floor, "load": round_rows})
        results["framework_floor"] = [_median_round([r["framework_floor"][i] for r in rounds])
                                      for i in range(len(connections))]
        results["load"] = [_median_round([r["load"][i] for r in rounds]) for i in range(len(rounds[0]["load"]))]
        # Against uvicorn's shared socket (several processes only), and against the baseline revision.
        _paired_ratios(results["load"], lambda r: r["listener"] == "shared", "vs_shared")
        if args.baseline_ref:
            _paired_ratios(results["load"], lambda r: r["code"] == args.baseline_ref, "vs_ref")
        results["audit_chain"] = _audit_check(settings, verify=True)
        _cancel_pending_jobs(settings)
        redis.Redis.from_url(REDIS_URL).flushdb()
        results["enqueue_to_start"]["redis"] = _enqueue_to_start(env, settings, args.samples, work)
        emb_dir = work / "embedded"
        emb_dir.mkdir(parents=True, exist_ok=True)
        emb = Settings(env="test", data_dir=emb_dir, database_url=db_url, secret_key=SECRET,
                       artifact_root=work / "svc" / "artifacts")
        emb_env = {**env, "RFF_DATA_DIR": str(emb_dir)}
        emb_env.pop("RFF_BROKER_URL")
        results["enqueue_to_start"]["embedded_sqla"] = _enqueue_to_start(emb_env, emb, args.samples, work)
    finally:
        from service.db import dispose_engines

        dispose_engines()
        _admin(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)')
        if args.baseline_ref and (work / "baseline").exists():
            _remove_worktree(work / "baseline")
        shutil.rmtree(work, ignore_errors=True)

    ref = args.baseline_ref
    rows = [{"connections": r["connections"], "API processes": r["uvicorn_workers"],
             "listener": r["listener"] if r["uvicorn_workers"] > 1 else "", "code": r["code"],
             "generator": r["generator"],
             "req/s": f"{r['requests_per_s']:.0f}", "rounds' req/s": _spread(r), "p50 ms": f"{r['p50_ms']:.1f}",
             "p99 ms": f"{r['p99_ms']:.1f}", "vs shared": f"{r['vs_shared']:.2f}×" if "vs_shared" in r else "",
             **({f"vs {ref}": f"{r['vs_ref']:.2f}×" if "vs_ref" in r else ""} if ref else {}),
             "conns/process": "/".join(map(str, r["connections_per_process"])),
             "non-2xx": r["non_2xx"], "API RSS max MB": f"{r['rss_mb_max']:.0f}", "torch": r["torch_loaded"],
             "of floor": f"{r['of_floor']:.1%}"}
            for r in results["load"]]
    for f in results["framework_floor"]:
        rows.append({"connections": f["connections"], "API processes": "1 (floor: no work)", "listener": "",
                     "code": "", "generator": f["generator"], "req/s": f"{f['requests_per_s']:.0f}",
                     "rounds' req/s": _spread(f), "p50 ms": f"{f['p50_ms']:.1f}", "p99 ms": f"{f['p99_ms']:.1f}",
                     "vs shared": "", **({f"vs {ref}": ""} if ref else {}), "conns/process": "",
                     "non-2xx": f["non_2xx"], "API RSS max MB": "", "torch": "", "of floor": "100%"})
    chain = results["audit_chain"]
    print(format_table(rows, title=f"POST /v1/deletion-requests (PostgreSQL + Redis), median of {args.rounds} "
                                   "interleaved rounds"))
    print(f"audit chain after every run: {chain['requests_in_db']} requests, all chained, "
          f"{chain['audit_events_checked']} events verified: {'ok' if chain['audit_chain_ok'] else 'BAD'}")
    e = results["enqueue_to_start"]
    print(format_table([{"broker": k, "p50 ms": f"{v['p50_ms']:.0f}", "max ms": f"{v['max_ms']:.0f}",
                         "samples": v["samples"]} for k, v in e.items()], title="enqueue → start"))
    write_json(Path(args.out), results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
