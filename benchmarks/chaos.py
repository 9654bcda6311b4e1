"""Fault injection against the production shape: does any deletion job get lost or run twice?

Starts, on this machine, what docker-compose.yml runs: a fresh PostgreSQL database (``rff-service migrate``), a
Redis of its own (no persistence: a restart loses every queued message, the worst case), the API
(``python -m service.api_server``), two long-queue Celery workers (prefork, concurrency 1, ``-Q rff.long``) and a
short-queue worker with the sweeper's beat, each a process group of its own, with tiny audit/evaluation budgets and
a short lease / sweep interval so that killed jobs are recovered within seconds. Then only HTTP, as a client would:

1. ``rff-service create-key``; upload an NPZ of HalfCheetah's shape (``--trajectories`` × ``--length`` steps);
   train ``--models`` models on it (two by default; 6 steps, hidden 16);
2. ``--requests`` deletion requests (one distinct trajectory each, an ``Idempotency-Key`` each; ``--model-share``
   of them, every other one by default, name a model, alternating, the rest "everywhere"), paced over
   ``--burst-s`` seconds by a few client threads that retry connection errors and 5xx with the same key and body;
3. meanwhile a fault thread SIGKILLs a long worker's process group ``--kills`` times (alternating workers, a fresh
   worker started at once each time) and kill -9's Redis ``--redis-restarts`` times (restarted on the same port);
4. waits (at most ``--settle-s``) until every job is finished, then counts from the database and the API: requests
   accepted vs rows, jobs lost (unfinished, or succeeded with no certificate), jobs duplicated (several
   certificates per (request, model), a job completed twice, two versions with one parent = a forked lineage,
   duplicate version numbers), failed jobs and their errors, trajectories not 410 after their job, and the audit
   chain (``/v1/audit/verify`` and ``rff-service verify-audit``).

Prints a table and writes ``benchmarks/results/chaos.json`` (command, counts, fault timeline, wall times). Stops
everything it started however it ends, and drops its database.

    python benchmarks/chaos.py [--requests 200] [--kills 10] [--redis-restarts 2] [--burst-s 180]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg

from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.formats import to_npz
from rff_core.reporting import format_table, write_json
from service.children import stop_process_groups
from service.serve import wait_ready

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "chaos.json"
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
TINY_RFF = {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16, "tau_batches": 1, "td_warmup_steps": 2}
FINISHED = ("succeeded", "failed", "cancelled")


def fleet(trajectories: int, length: int) -> TrajectoryDataset:
    rng = np.random.default_rng(16)
    episodes = []
    for k in range(trajectories):
        obs = rng.standard_normal((length + 1, 17)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(observations=obs[:-1], actions=rng.uniform(-1, 1, (length, 6)).astype(np.float32),
                                rewards=rng.standard_normal(length).astype(np.float32), next_observations=obs[1:],
                                terminals=np.zeros(length, dtype=bool), timeouts=timeouts, id=f"fleet/run-{k:03d}"))
    return TrajectoryDataset.from_episodes("chaos", "HalfCheetah-v5", episodes)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    """Every process this run starts (each in its own session / process group), and the fault timeline."""

    def __init__(self, work: Path, env: dict[str, str], redis_port: int, t0: float) -> None:
        self.work, self.env, self.redis_port, self.t0 = work, env, redis_port, t0
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.redis: subprocess.Popen[bytes] | None = None
        self.api: subprocess.Popen[bytes] | None = None
        self.short: subprocess.Popen[bytes] | None = None
        self.long: dict[int, subprocess.Popen[bytes]] = {}
        self.generation = {0: 0, 1: 0}
        self.everything: list[subprocess.Popen[bytes]] = []
        self.timeline: list[dict[str, Any]] = []
        self.lock = threading.Lock()

    def at(self) -> float:
        return round(time.monotonic() - self.t0, 1)

    def _spawn(self, name: str, cmd: list[str]) -> subprocess.Popen[bytes]:
        with (self.logs / f"{name}.log").open("ab") as fh:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        with self.lock:
            self.everything.append(proc)
        return proc

    def start_redis(self) -> None:
        self.redis = self._spawn("redis", ["redis-server", "--port", str(self.redis_port), "--bind", "127.0.0.1",
                                           "--save", "", "--appendonly", "no", "--dir", str(self.work)])
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.redis_port), 0.5):
                return
            time.sleep(0.1)
        raise RuntimeError("redis-server did not start")

    def start_api(self, port: int) -> None:
        self.api = self._spawn("api", [sys.executable, "-m", "service.api_server", "--host", "127.0.0.1", "--port",
                                       str(port), "--workers", "1", "--log-level", "warning"])

    def start_short(self) -> None:
        self.short = self._spawn("worker-short", [
            sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency", "1",
            "-Q", "rff.short", "--beat", "--schedule", str(self.work / "celerybeat-schedule"), "--loglevel", "INFO",
            "-n", "chaos-short@%h"])

    def start_long(self, slot: int) -> None:
        gen = self.generation[slot]
        self.long[slot] = self._spawn(f"worker-long{slot}", [
            sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency", "1",
            "-Q", "rff.long", "--loglevel", "INFO", "-n", f"chaos-long{slot}-g{gen}@%h"])

    def kill_long(self, slot: int, running: list[dict[str, Any]]) -> None:
        proc = self.long[slot]
        alive = proc.poll() is None
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        self.timeline.append({"t_s": self.at(), "fault": "SIGKILL worker process group", "worker":
                              f"long{slot}-g{self.generation[slot]}", "pid": proc.pid, "was_alive": alive,
                              "jobs_running_then": running})
        self.generation[slot] += 1
        self.start_long(slot)

    def restart_redis(self, down_s: float) -> None:
        assert self.redis is not None
        self.redis.kill()  # SIGKILL: no shutdown save (none configured anyway); every queued message is gone
        self.redis.wait(timeout=30)
        t_kill = self.at()
        time.sleep(down_s)
        self.start_redis()
        self.timeline.append({"t_s": t_kill, "fault": "kill -9 redis-server, restart on the same port",
                              "down_s": round(self.at() - t_kill, 1)})

    def stop_all(self) -> None:
        with self.lock:
            procs = [p for p in self.everything if p.poll() is None]
        stop_process_groups(procs, 20.0)
        for p in procs:  # whatever survived the graceful stop
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)


def sql(url: str, query: str, *params: Any) -> list[tuple[Any, ...]]:
    with psycopg.connect(url, autocommit=True) as conn:
        cur = conn.execute(query, params or None)
        return cur.fetchall() if cur.description is not None else []


def running_jobs(url: str) -> list[dict[str, Any]]:
    rows = sql(url, "SELECT id, lease_owner, phase, attempts FROM jobs WHERE status = 'running'")
    return [{"job_id": r[0], "lease_owner": r[1], "phase": r[2], "attempts": r[3]} for r in rows]


def poll_job(client: httpx.Client, location: str, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    job: dict[str, Any] = {}
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.TransportError):
            job = client.get(location).json()
            if job.get("status") in FINISHED:
                return job
        time.sleep(0.5)
    raise RuntimeError(f"job {location} did not finish in {timeout_s:.0f} s: {job}")


def send_with_retry(client: httpx.Client, body: dict[str, Any], key: str, deadline: float) -> dict[str, Any]:
    """POST one deletion request until it gets a 2xx/4xx answer (not 409 in-flight), retrying with the same key."""
    tries, errors = 0, []
    while True:
        tries += 1
        try:
            r = client.post("/v1/deletion-requests", json=body, headers={"Idempotency-Key": key})
            if r.status_code < 500 and r.status_code != 409:
                out = r.json()
                return {"status": r.status_code, "tries": tries, "errors": errors,
                        "request_id": out.get("request_id"),
                        "jobs": [j.get("id") for j in out.get("jobs") or []]}
            errors.append(f"{r.status_code}: {r.text[:200]}")
        except httpx.TransportError as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
        if time.monotonic() > deadline:
            return {"status": None, "tries": tries, "errors": errors, "request_id": None}
        time.sleep(min(0.5 * tries, 3.0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--trajectories", type=int, default=240)
    parser.add_argument("--length", type=int, default=8)
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--redis-restarts", type=int, default=2)
    parser.add_argument("--burst-s", type=float, default=180.0, help="the requests are paced over this long")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--settle-s", type=float, default=480.0, help="at most this long for every job to finish")
    parser.add_argument("--lease-s", type=int, default=10)
    parser.add_argument("--models", type=int, default=2, help="models trained on the one dataset version")
    parser.add_argument("--model-share", type=float, default=0.5,
                        help="share of the requests that name a model (alternating); the rest are 'everywhere'")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--keep", action="store_true", help="keep the temp dir (logs) and the database")
    args = parser.parse_args()
    assert args.requests <= args.trajectories - 20, "each request names a distinct trajectory; keep some"

    t0 = time.monotonic()
    walls: dict[str, float] = {}
    work = Path(tempfile.mkdtemp(prefix="rff-chaos-"))
    db = f"chaos_{uuid.uuid4().hex[:10]}"
    db_url = f"postgresql://postgres@127.0.0.1:5432/{db}"
    redis_port, api_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({
        "PYTHONPATH": f"{ROOT}{os.pathsep}{env['PYTHONPATH']}" if env.get("PYTHONPATH") else str(ROOT),
        "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
        "RFF_ENV": "production", "RFF_SECRET_KEY": secrets.token_urlsafe(36),
        "RFF_DATABASE_URL": f"postgresql+psycopg://postgres@127.0.0.1:5432/{db}",
        "RFF_BROKER_URL": f"redis://127.0.0.1:{redis_port}/0",
        "RFF_DATA_DIR": str(work / "data"), "RFF_ARTIFACT_ROOT": str(work / "artifacts"),
        "RFF_SCRATCH_DIR": str(work / "scratch"),
        "RFF_DEVICE": "cpu", "RFF_WORKER_THREADS": "1", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
        "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2",
        "RFF_LEASE_S": str(args.lease_s), "RFF_SWEEP_INTERVAL_S": "3", "RFF_ENQUEUE_GRACE_S": "20",
        "RFF_ENQUEUE_BACKOFF_S": "1", "RFF_MAX_ATTEMPTS": "3"})
    rig = Rig(work, env, redis_port, t0)
    sql(PG_ADMIN, f'CREATE DATABASE "{db}"')
    replies: list[dict[str, Any]] = []
    report: dict[str, Any] = {}
    code = 1
    try:
        rig.start_redis()
        subprocess.run([sys.executable, "-m", "service.serve", "migrate"], cwd=ROOT, env=env, check=True,
                       capture_output=True, timeout=300)
        key = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "chaos"], cwd=ROOT,
                             env=env, check=True, capture_output=True, text=True, timeout=120).stdout.split()[-1]
        rig.start_api(api_port)
        rig.start_short()
        for slot in (0, 1):
            rig.start_long(slot)
        base = f"http://127.0.0.1:{api_port}"
        assert rig.api is not None
        wait_ready(base, rig.api, 180)
        walls["start_s"] = rig.at()
        print(f"[{rig.at()}] API ready on {base}, database {db}, redis :{redis_port}, logs in {rig.logs}", flush=True)

        headers = {"Authorization": f"Bearer {key}"}
        with httpx.Client(base_url=base, timeout=60, headers=headers) as client:
            data = fleet(args.trajectories, args.length)
            npz = to_npz(data, work / "fleet.npz")
            with open(npz, "rb") as fh:
                r = client.post("/v1/datasets", data={"format": "npz", "name": "fleet", "env_id": "HalfCheetah-v5"},
                                files={"file": ("fleet.npz", fh, "application/octet-stream")})
            r.raise_for_status()
            dataset = r.json()
            version_id = dataset["latest_version"]["id"]
            models, trains = [], []
            for name in (f"policy-{i}" for i in range(args.models)):
                model = client.post("/v1/models", json={"name": name})
                model.raise_for_status()
                models.append(model.json()["id"])
                r = client.post(f"/v1/models/{models[-1]}/train", json={
                    "dataset_version_id": version_id, "steps": 6,
                    "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
                r.raise_for_status()
                trains.append(r.headers["location"])
            trained = [poll_job(client, loc, 600) for loc in trains]
            if any(j["status"] != "succeeded" for j in trained):
                raise RuntimeError(f"training failed: {[j.get('error') for j in trained]}")
            walls["trained_s"] = rig.at()
            print(f"[{rig.at()}] trained {models}", flush=True)

        # The requests: request k names trajectory k; a --model-share of them name a model (alternating), the rest none.
        plan = []
        for k in range(args.requests):
            body: dict[str, Any] = {"trajectory_ids": [data.ids[k]], "reason": f"chaos request {k}",
                                    "method_config": TINY_RFF}
            named = int((k + 1) * args.model_share) - int(k * args.model_share)  # spread evenly over the run
            if named:
                body["model_id"] = models[int(k * args.model_share) % len(models)]
            plan.append((k, body, str(uuid.uuid4())))
        burst_start = time.monotonic()
        stop_faults = threading.Event()
        fault_errors: list[str] = []

        def faults() -> None:
            # kills spread over the burst and the backlog after it; the Redis restarts at 1/3 and 2/3 of the burst
            horizon = args.burst_s + 60.0
            events = [(horizon * (i + 0.5) / args.kills, "kill", i % 2) for i in range(args.kills)]
            events += [(args.burst_s * (i + 1) / (args.redis_restarts + 1) + 2.0, "redis", 0)
                       for i in range(args.redis_restarts)]
            for when, what, slot in sorted(events):
                while time.monotonic() - burst_start < when:
                    if stop_faults.wait(0.2):
                        return
                try:
                    if what == "kill":
                        rig.kill_long(slot, running_jobs(db_url))
                    else:
                        rig.restart_redis(2.0)
                    print(f"[{rig.at()}] fault: {rig.timeline[-1]['fault']}", flush=True)
                except Exception as exc:  # recorded, the run goes on
                    fault_errors.append(f"{what} at {when:.0f}s: {exc!r}")

        def client_thread(share: list[tuple[int, dict[str, Any], str]]) -> None:
            with httpx.Client(base_url=base, timeout=30, headers=headers) as c:
                for k, body, idem in share:
                    due = burst_start + args.burst_s * k / args.requests
                    time.sleep(max(0.0, due - time.monotonic()))
                    t = time.monotonic()
                    reply = send_with_retry(c, body, idem, time.monotonic() + 300)
                    reply.update({"k": k, "sent_at_s": round(t - t0, 2), "latency_s": round(time.monotonic() - t, 3),
                                  "model_id": body.get("model_id")})
                    with rig.lock:
                        replies.append(reply)

        fault_thread = threading.Thread(target=faults, daemon=True)
        fault_thread.start()
        clients = [threading.Thread(target=client_thread, args=(plan[i::args.clients],), daemon=True)
                   for i in range(args.clients)]
        for t in clients:
            t.start()
        for t in clients:
            t.join()
        walls["burst_s"] = round(time.monotonic() - burst_start, 1)
        print(f"[{rig.at()}] {len(replies)} requests answered", flush=True)
        fault_thread.join()  # the last kills come up to a minute after the burst
        walls["faults_done_s"] = rig.at()

        # Settle: every job of the run finished (a killed job comes back through lease expiry → sweeper).
        settle_deadline = time.monotonic() + args.settle_s
        open_jobs: list[tuple[Any, ...]] = []
        while time.monotonic() < settle_deadline:
            open_jobs = sql(db_url, "SELECT id, status, phase, attempts FROM jobs WHERE status NOT IN "
                                    "('succeeded', 'failed', 'cancelled')")
            if not open_jobs:
                break
            time.sleep(2.0)
        walls["settled_s"] = rig.at()
        print(f"[{rig.at()}] settled: {len(open_jobs)} jobs unfinished", flush=True)
        # the outbox drains into the chain (the API supervisor and the sweeper chain it)
        for _ in range(60):
            if not sql(db_url, "SELECT 1 FROM audit_outbox LIMIT 1"):
                break
            time.sleep(1.0)
        report = count(db_url, base, headers, replies, data.ids[:args.requests], dataset["id"], env)
        report["unfinished_jobs"] = [{"id": r[0], "status": r[1], "phase": r[2], "attempts": r[3]}
                                     for r in open_jobs]
        report["fault_errors"] = fault_errors
        code = 0 if report["verdict"]["ok"] else 1
    finally:
        walls["total_s"] = rig.at()
        rig.stop_all()
        if not args.keep:
            with contextlib.suppress(Exception):
                sql(PG_ADMIN, f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
            shutil.rmtree(work, ignore_errors=True)

    table = [{"figure": k, "value": v} for k, v in report.get("counts", {}).items()]
    print(format_table(table, title=f"chaos run: {args.requests} requests, {args.kills} worker SIGKILLs, "
                                    f"{args.redis_restarts} Redis restarts ({os.cpu_count()} cores)"))
    write_json(args.out, {
        "command": " ".join(["python", "benchmarks/chaos.py", *sys.argv[1:]]),
        "machine": platform.processor() or platform.machine(), "cores": os.cpu_count(), "args": vars(args),
        "settings": {k: v for k, v in env.items() if k.startswith("RFF_") and "SECRET" not in k
                     and k not in ("RFF_DATABASE_URL", "RFF_DATA_DIR", "RFF_ARTIFACT_ROOT", "RFF_SCRATCH_DIR")},
        "shape": "PostgreSQL + own Redis (no persistence) + API (1 process) + 2 long workers + 1 short worker "
                 "with beat, separate process groups",
        "walls_s": walls, **report, "fault_timeline": rig.timeline,
        "client_retries": sorted(({"k": r["k"], "tries": r["tries"], "status": r["status"],
                                   "errors": r["errors"][:3]} for r in replies if r["tries"] > 1),
                                 key=lambda r: r["k"]),
    })
    print(f"wrote {args.out}")
    return code


def count(db_url: str, base: str, headers: dict[str, str], replies: list[dict[str, Any]], forgotten: list[str],
          dataset_id: str, env: dict[str, str]) -> dict[str, Any]:
    accepted = [r for r in replies if r["status"] == 202]
    request_ids = {r["request_id"] for r in accepted}
    db_requests = sql(db_url, "SELECT count(*) FROM deletion_requests")[0][0]
    jobs = sql(db_url, "SELECT id, deletion_request_id, model_id, status, attempts, merged_into_job_id, error "
                       "FROM jobs WHERE kind = 'unlearn'")
    certs = sql(db_url, "SELECT c.deletion_request_id, j.model_id, c.job_id FROM certificates c "
                        "JOIN jobs j ON j.id = c.job_id")
    cert_jobs = {c[2] for c in certs}
    per_req_model: dict[tuple[str, str], int] = {}
    for req, model, _ in certs:
        per_req_model[(req, model)] = per_req_model.get((req, model), 0) + 1
    jobs_by_request: dict[str, list[tuple[Any, ...]]] = {}
    for j in jobs:
        jobs_by_request.setdefault(j[1], []).append(j)
    lost = []
    for req in sorted(request_ids):
        rows = jobs_by_request.get(req, [])
        if not rows:
            lost.append({"request_id": req, "why": "no job"})
        for j in rows:
            if j[3] not in FINISHED:
                lost.append({"request_id": req, "job_id": j[0], "why": f"job {j[3]}"})
            elif j[3] == "succeeded" and j[0] not in cert_jobs:
                lost.append({"request_id": req, "job_id": j[0], "why": "succeeded without a certificate"})
    completions = sql(db_url, "SELECT job_id, count(*) FROM audit_events WHERE event_type = "
                              "'unlearning.completed' GROUP BY job_id HAVING count(*) > 1")
    versions_by_job = sql(db_url, "SELECT created_by_job_id, count(*) FROM model_versions WHERE created_by_job_id "
                                  "IS NOT NULL GROUP BY created_by_job_id HAVING count(*) > 1")
    forks = sql(db_url, "SELECT model_id, parent_version_id, count(*) FROM model_versions WHERE parent_version_id "
                        "IS NOT NULL GROUP BY model_id, parent_version_id HAVING count(*) > 1")
    dup_versions = sql(db_url, "SELECT model_id, version, count(*) FROM model_versions GROUP BY model_id, version "
                               "HAVING count(*) > 1")
    dataset_forks = sql(db_url, "SELECT parent_version_id, count(*) FROM dataset_versions WHERE parent_version_id "
                                "IS NOT NULL GROUP BY parent_version_id HAVING count(*) > 1")
    lineage = {m: v for m, v in sql(db_url, "SELECT model_id, count(*) FROM model_versions GROUP BY model_id")}
    failed = [{"job_id": j[0], "request_id": j[1], "attempts": j[4], "error": j[6]} for j in jobs if j[3] == "failed"]
    deleted = sql(db_url, "SELECT count(*) FROM trajectories WHERE status = 'deleted'")[0][0]
    requeues = sql(db_url, "SELECT event_type || ': ' || coalesce(payload->>'reason', '?'), count(*) FROM "
                           "audit_events WHERE event_type IN ('job.recovered', 'job.requeued') GROUP BY 1")
    attempts = sql(db_url, "SELECT attempts, count(*) FROM jobs WHERE kind = 'unlearn' GROUP BY attempts "
                           "ORDER BY attempts")
    with httpx.Client(base_url=base, timeout=60, headers=headers) as client:
        verify = client.get("/v1/audit/verify").json()
        not_gone = [t for t in forgotten if client.get(f"/v1/datasets/{dataset_id}/trajectories/{t}").status_code
                    != 410]
        incomplete = []
        for req in sorted(request_ids):
            cert = client.get(f"/v1/deletion-requests/{req}/certificate")
            if cert.status_code != 200 or cert.json().get("complete") is not True:
                incomplete.append({"request_id": req, "status": cert.status_code, "body": cert.text[:300]})
    cli = subprocess.run([sys.executable, "-m", "service.serve", "verify-audit"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    try:
        cli_out: Any = json.loads(cli.stdout)
    except json.JSONDecodeError:
        cli_out = cli.stdout[-2000:] + cli.stderr[-2000:]
    duplicated = (sum(1 for n in per_req_model.values() if n > 1) + len(completions) + len(versions_by_job)
                  + len(forks) + len(dup_versions) + len(dataset_forks))
    counts = {
        "requests sent": len(replies),
        "requests accepted (202)": len(accepted),
        "requests not accepted": len(replies) - len(accepted),
        "distinct request ids": len(request_ids),
        "deletion_requests rows": db_requests,
        "unlearn jobs": len(jobs),
        "jobs succeeded": sum(1 for j in jobs if j[3] == "succeeded"),
        "jobs merged into another run": sum(1 for j in jobs if j[5] is not None),
        "jobs failed": len(failed),
        "jobs unfinished": sum(1 for j in jobs if j[3] not in FINISHED),
        "jobs with attempts > 1": sum(n for a, n in attempts if a > 1),
        "certificates": len(certs),
        "jobs lost": len(lost),
        "requests with incomplete certificate": len(incomplete),
        "(request, model) with > 1 certificate": sum(1 for n in per_req_model.values() if n > 1),
        "jobs completed twice (audit)": len(completions),
        "jobs with > 1 model version": len(versions_by_job),
        "forked model lineages": len(forks),
        "duplicate model version numbers": len(dup_versions),
        "forked dataset lineages": len(dataset_forks),
        "jobs duplicated (sum)": duplicated,
        "trajectories deleted": deleted,
        "forgotten IDs not 410": len(not_gone),
        "model versions per model": ", ".join(str(v) for v in lineage.values()),
        "audit chain ok (API)": verify.get("ok"),
        "audit chain ok (verify-audit)": cli.returncode == 0,
    }
    ok = (not lost and duplicated == 0 and not failed and not incomplete and not not_gone and verify.get("ok")
          and cli.returncode == 0 and db_requests == len(request_ids) == len(replies))
    return {"counts": counts, "verdict": {"ok": bool(ok)}, "lost": lost, "failed_jobs": failed,
            "incomplete_certificates": incomplete, "not_410": not_gone,
            "duplicates": {"certificates": [list(k) for k, n in per_req_model.items() if n > 1],
                           "completed_twice": [list(r) for r in completions],
                           "versions_by_job": [list(r) for r in versions_by_job], "forks": [list(r) for r in forks],
                           "dup_versions": [list(r) for r in dup_versions],
                           "dataset_forks": [list(r) for r in dataset_forks]},
            "failed_by_error": _by_error(failed), "recoveries_by_reason": dict(requeues),
            "attempts_histogram": {str(a): n for a, n in attempts},
            "audit_verify_api": verify, "audit_verify_cli": cli_out,
            "request_latency_s": _quantiles([r["latency_s"] for r in accepted])}


def _by_error(failed: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for f in failed:
        err = f["error"] or {}
        label = f"{err.get('exception') or err.get('type')}: {str(err.get('detail'))[:60]}"
        out[label] = out.get(label, 0) + 1
    return out


def _quantiles(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(xs)
    return {"p50": round(float(np.quantile(a, 0.5)), 3), "p99": round(float(np.quantile(a, 0.99)), 3),
            "max": round(float(a.max()), 3)}


if __name__ == "__main__":
    raise SystemExit(main())
