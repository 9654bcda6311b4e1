"""Dashboard polling: ``--clients`` clients each polling one job's status (``GET /v1/jobs/{id}``) every
``--period`` seconds against ONE API process, with and without ``If-None-Match``.

1. A fresh PostgreSQL database is migrated and seeded as in ``benchmarks/api_load.py`` (a tenant, a dataset, a
   model version), plus one job per client in a dashboard's mix (``--running`` running, the rest split between
   pending and succeeded) and ``--keys`` API keys the clients share round-robin (default 4, as four dashboard
   back ends: 25 polls a second per key, inside the default rate limit of 100/second;3000/minute, which still
   counts every poll in Redis). With one key per client, every poll of a key comes ``--period`` = 2 s after its
   last, just as the API's 2 s auth cache (``RFF_AUTH_CACHE_S``) forgets it: every poll is a key lookup. While
   the load runs, a thread writes the running jobs' progress and ETA every 0.5 s, as the worker's progress
   recorder does (``worker/progress.py``'s throttle): those jobs have a new representation (and ETag) on every
   poll, the others none.
2. For each variant, a fresh API server as deployed (``rff-service api --workers 1``: one uvicorn process, its audit
   chainer in the same process) on PostgreSQL with the broker and the rate-limit counters on Redis:

   * ``plain``: every poll without ``If-None-Match`` (every answer a 200 with the body: the baseline);
   * ``conditional``: each client sends back the ETag of the last 200 it got (a 304 while the job did not change);
   * ``conditional-nolimit``: the same with ``RFF_RATE_LIMIT_ENABLED=false`` (what the per-key counting costs).

   Each client starts at a random phase of the period (seeded), polls for ``--warmup`` seconds whose figures are
   kept apart, then for ``--seconds``; it waits for each answer before its next poll (a client behind schedule
   polls again at once). Latency is measured by the client from the send to the whole answer; the API's CPU is
   ``utime + stime`` of the server process (``/proc/<pid>/stat``) over the measured window, divided by the polls
   answered in it (the latencies are those polls' too). "kept up" says whether the server answered at least 95 %
   of the offered rate (clients ÷ period) in the window. The clients (one asyncio loop, a hand-written HTTP/1.1
   keep-alive connection each: httpx took a millisecond of CPU per request) share the machine's cores with the
   server, PostgreSQL and Redis.
3. ``--rounds`` interleaved rounds of every variant (the order reversed on odd rounds): the table gives each
   variant's median round (by CPU per poll) and the range of CPU per poll over the rounds, and its ratios against
   ``plain`` in the same round.

Prints a table and writes ``benchmarks/results/poll_load.json``.

    python benchmarks/poll_load.py [--clients 200] [--period 2] [--seconds 60] [--warmup 5] [--running 20]
                                   [--keys 4] [--rounds 1] [--variants plain,conditional,conditional-nolimit]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import random
import shutil
import sys
import tempfile
import threading
import time
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.api_load import PG_ADMIN, SECRET, _admin, _env, _free_port, _start_api, _stop, _vacuum, seed  # noqa: E402
from rff_core.reporting import format_table, write_json  # noqa: E402

REDIS_URL = os.environ.get("RFF_BENCH_REDIS_URL", "redis://127.0.0.1:6379/13")
VARIANTS = {"plain": (False, True), "conditional": (True, True), "conditional-nolimit": (True, False)}
"""name: (send If-None-Match, rate limiter on)."""
PROGRESS_INTERVAL_S = 0.5
"""How often the running jobs' progress is written (worker.progress.ProgressRecorder's throttle)."""


def _jobs_and_keys(settings: Any, clients: int, running: int, keys_n: int) -> tuple[list[str], list[str], list[str]]:
    """One job (running, pending or succeeded) per client and ``keys_n`` requester keys, client ``i`` using key
    ``i mod keys_n``; (job IDs, each client's key, running job IDs)."""
    from service.auth import create_api_key
    from service.db import session_scope
    from service.models import Job, JobStatus, Model, ModelVersion, utcnow

    now = utcnow()
    job_ids, keys, running_ids = [], [], []
    with session_scope(settings) as s:
        mv = s.query(ModelVersion).first()
        model = s.get(Model, mv.model_id)
        for i in range(clients):
            status = (JobStatus.RUNNING if i < running else
                      JobStatus.PENDING if i % 2 else JobStatus.SUCCEEDED)
            job = Job(tenant_id=model.tenant_id, kind="unlearn", model_id=model.id, base_version_id=mv.id,
                      dataset_version_id=mv.dataset_version_id, method="rff", config={"steps": 100},
                      status=status, created_at=now - timedelta(seconds=600 - i), enqueued_at=now)
            if status == JobStatus.RUNNING:
                job.phase, job.progress, job.eta_s, job.started_at, job.attempts = "unlearning", 0.1, 300.0, now, 1
            elif status == JobStatus.SUCCEEDED:
                job.phase, job.progress, job.eta_s, job.attempts = "done", 1.0, 0.0, 1
                job.started_at, job.finished_at = now - timedelta(seconds=300), now - timedelta(seconds=60)
                job.result = {"gradient_steps": 100, "phases": [{"phase": "unlearning", "at_s": 0.0,
                                                                 "progress": 0.02}]}
            s.add(job)
            s.flush()
            job_ids.append(job.id)
            if status == JobStatus.RUNNING:
                running_ids.append(job.id)
            if i < keys_n:
                _, key = create_api_key(s, settings, tenant_id=model.tenant_id, name=f"dashboard-{i}",
                                        scopes=["requester"], actor="bench")
                keys.append(key)
    return job_ids, [keys[i % keys_n] for i in range(clients)], running_ids


class ProgressWriter(threading.Thread):
    """Moves the running jobs' progress and ETA every :data:`PROGRESS_INTERVAL_S`, in one statement."""

    def __init__(self, settings: Any, job_ids: list[str]) -> None:
        super().__init__(daemon=True, name="progress-writer")
        self.settings, self.job_ids = settings, job_ids
        self.stop = threading.Event()
        self.writes = 0

    def run(self) -> None:
        from sqlalchemy import update

        from service.db import session_scope
        from service.models import Job

        while self.job_ids and not self.stop.wait(PROGRESS_INTERVAL_S):
            with session_scope(self.settings) as s:
                s.execute(update(Job).where(Job.id.in_(self.job_ids))
                          .values(progress=Job.progress + 0.0001, eta_s=Job.eta_s - 0.5))
            self.writes += 1


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


async def _request(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                   head: bytes) -> tuple[int, bytes | None, int]:
    """One HTTP/1.1 keep-alive exchange; (status, ETag, body bytes). A hand-written client: httpx spent about a
    millisecond of CPU per request, on the cores the server needs."""
    writer.write(head)
    lines = (await reader.readuntil(b"\r\n\r\n")).split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    length, etag = 0, None
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length":
            length = int(value)
        elif name == b"etag":
            etag = value.strip()
    if length:
        await reader.readexactly(length)
    return status, etag, length


async def _poll(port: int, pid: int, keys: list[str], job_ids: list[str], *, period_s: float, warmup_s: float,
                seconds: float, conditional: bool, seed_: int) -> dict[str, Any]:
    rng = random.Random(seed_)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    measure_from, stop = t0 + warmup_s, t0 + warmup_s + seconds
    answers: list[tuple[float, float, int, int]] = []  # (answered at, latency ms, status, body bytes)
    cpu: dict[str, float] = {}

    async def window() -> None:
        await asyncio.sleep(measure_from - loop.time())
        cpu["start"], cpu["from"] = _cpu_s(pid), time.perf_counter()
        await asyncio.sleep(stop - loop.time())
        cpu["end"], cpu["to"] = _cpu_s(pid), time.perf_counter()

    async def client(i: int) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        head = (f"GET /v1/jobs/{job_ids[i]} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                f"Authorization: Bearer {keys[i]}\r\n").encode()
        etag: bytes | None = None
        due = t0 + rng.uniform(0, period_s)
        try:
            # One request at a time per client, as a dashboard waits for its answer: a client behind schedule
            # sends its next poll at once, and none is sent after the window.
            while due < stop and loop.time() < stop:
                await asyncio.sleep(max(0.0, due - loop.time()))
                condition = b"If-None-Match: " + etag + b"\r\n" if conditional and etag else b""
                t = time.perf_counter()
                status, tag, length = await _request(reader, writer, head + condition + b"\r\n")
                done = time.perf_counter()
                if status == 200:
                    etag = tag
                answers.append((done, (done - t) * 1e3, status, length))
                due += period_s
        finally:
            writer.close()

    clients = [asyncio.ensure_future(client(i)) for i in range(len(keys))]
    await window()
    # Answers still owed at the window's end are waited for a little, then given up (counted as unanswered).
    _, late = await asyncio.wait(clients, timeout=10.0)
    for task in late:
        task.cancel()
    await asyncio.gather(*clients, return_exceptions=True)
    inside = [a for a in answers if cpu["from"] <= a[0] <= cpu["to"]]
    polls = len(inside)
    arr = np.array([a[1] for a in inside])
    statuses: dict[str, int] = {}
    for a in inside:
        statuses[str(a[2])] = statuses.get(str(a[2]), 0) + 1
    cpu_s = cpu["end"] - cpu["start"]
    wall_s = cpu["to"] - cpu["from"]
    offered = len(keys) / period_s
    return {"polls": polls, "warmup_polls": sum(a[0] < cpu["from"] for a in answers),
            "unanswered_at_end": len(late), "offered_polls_per_s": offered, "polls_per_s": polls / wall_s,
            "kept_up": polls / wall_s >= 0.95 * offered, "statuses": dict(sorted(statuses.items())),
            "share_304": statuses.get("304", 0) / polls, "p50_ms": float(np.percentile(arr, 50)),
            "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max()),
            "api_cpu_s": cpu_s, "api_cpu_ms_per_poll": 1e3 * cpu_s / polls, "api_cores_busy": cpu_s / wall_s,
            "body_bytes_per_poll": sum(a[3] for a in inside) / polls}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--period", type=float, default=2.0, help="seconds between one client's polls")
    parser.add_argument("--seconds", type=float, default=60.0, help="measured seconds per variant and round")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds of polling before each measured window")
    parser.add_argument("--running", type=int, default=20, help="jobs whose progress moves during the load")
    parser.add_argument("--keys", type=int, default=4,
                        help="API keys the clients share round-robin (4: 25 polls/s per key, within the default rate "
                             "limit; one per client makes every poll miss the 2 s auth cache)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "poll_load.json"))
    args = parser.parse_args()
    variants = args.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown or "plain" not in variants:
        raise SystemExit(f"--variants: one or more of {', '.join(VARIANTS)}, plain included")

    import redis

    from service.settings import Settings

    work = Path(tempfile.mkdtemp(prefix="rff-poll-load-"))
    dbname = f"rff_bench_{uuid.uuid4().hex[:8]}"
    _admin(f'CREATE DATABASE "{dbname}"')
    db_url = PG_ADMIN.rsplit("/", 1)[0] + "/" + dbname
    redis.Redis.from_url(REDIS_URL).flushdb()
    results: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                           "loadavg_at_start": os.getloadavg()},
                               "settings": vars(args), "rounds": []}
    writer: ProgressWriter | None = None
    try:
        env = _env(db_url, REDIS_URL, work / "svc")
        settings = Settings(env="test", database_url=db_url, broker_url=REDIS_URL, data_dir=work / "svc",
                            artifact_root=work / "svc" / "artifacts", secret_key=SECRET)
        from service.serve import migrate

        migrate(settings)
        seed(settings, 50, work)
        job_ids, keys, running_ids = _jobs_and_keys(settings, args.clients, args.running, args.keys)
        writer = ProgressWriter(settings, running_ids)
        writer.start()
        for round_index in range(args.rounds):
            order = variants if round_index % 2 == 0 else list(reversed(variants))
            rows: dict[str, Any] = {}
            for name in order:
                conditional, limiter = VARIANTS[name]
                _vacuum(db_url)
                port = _free_port()
                api = _start_api({**env, "RFF_RATE_LIMIT_ENABLED": "true" if limiter else "false"}, port, 1)
                try:
                    row = asyncio.run(_poll(port, api.pid, keys, job_ids, period_s=args.period,
                                            warmup_s=args.warmup, seconds=args.seconds, conditional=conditional,
                                            seed_=round_index))
                finally:
                    _stop(api)
                row.update(variant=name, if_none_match=conditional, rate_limiter=limiter,
                           loadavg_after=os.getloadavg()[0])
                rows[name] = row
                print(f"round {round_index + 1} {name}: {row['polls']} polls, p99 {row['p99_ms']:.1f} ms, "
                      f"304 {row['share_304']:.1%}, {row['api_cpu_ms_per_poll']:.3f} ms CPU/poll", flush=True)
            for row in rows.values():
                row["cpu_vs_plain"] = row["api_cpu_ms_per_poll"] / rows["plain"]["api_cpu_ms_per_poll"]
                row["p99_vs_plain"] = row["p99_ms"] / rows["plain"]["p99_ms"]
            results["rounds"].append(rows)
        results["progress_writes"] = writer.writes
    finally:
        if writer is not None:
            writer.stop.set()
            writer.join(5)
        from service.db import dispose_engines

        dispose_engines()
        _admin(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)')
        shutil.rmtree(work, ignore_errors=True)

    median: dict[str, Any] = {}
    table = []
    for name in variants:
        runs = sorted((r[name] for r in results["rounds"]), key=lambda r: r["api_cpu_ms_per_poll"])
        best = median[name] = runs[(len(runs) - 1) // 2]
        table.append({"variant": name, "If-None-Match": best["if_none_match"], "rate limiter": best["rate_limiter"],
                      "polls/s": f"{best['polls_per_s']:.1f}", "kept up": best["kept_up"],
                      "p50 ms": f"{best['p50_ms']:.1f}",
                      "p99 ms": f"{best['p99_ms']:.1f}", "answered 304": f"{best['share_304']:.1%}",
                      "API CPU ms/poll": f"{best['api_cpu_ms_per_poll']:.3f}",
                      "rounds' CPU ms/poll": "–".join(f"{runs[k]['api_cpu_ms_per_poll']:.3f}" for k in (0, -1)),
                      "vs plain (CPU)": f"{best['cpu_vs_plain']:.2f}×",
                      "API cores busy": f"{best['api_cores_busy']:.2f}",
                      "body B/poll": f"{best['body_bytes_per_poll']:.0f}",
                      "non-200/304": sum(v for k, v in best["statuses"].items() if k not in ("200", "304"))})
    results["median"] = median
    print(format_table(table, title=f"{args.clients} clients polling GET /v1/jobs/{{id}} every {args.period:g} s, one "
                                    f"API process (PostgreSQL + Redis), {args.running} jobs running, {args.keys} keys; "
                                    f"median of {args.rounds} round(s) of {args.seconds:g} s"))
    write_json(Path(args.out), results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
