"""The dashboard's cost: how long the Requests page takes with 1000 requests in the tenant, and how much API CPU one
open request page costs per minute while it polls as ``dashboard.js`` does.

1. A fresh PostgreSQL database is migrated and seeded as in ``benchmarks/api_load.py`` (a tenant, a dataset, a model
   version), then ``--requests`` deletion requests (default 1000) with one job each, received over the last 60 days
   (so their deadlines spread over ok / amber / red / overdue), in a mix of statuses (a tenth running, a third
   pending, the rest succeeded with a verdict), each naming one trajectory.
2. One API server as deployed (``rff-service api --workers 1``) on PostgreSQL with the broker and the rate-limit
   counters on Redis. A client signs in through the form (CSRF token, session cookie) and then:

   * **page loads**: ``--loads`` sequential GETs of ``/dashboard/requests`` (its first page: 50 of the requests,
     newest first), of the same page searched by one external ID, by one trajectory ID, and filtered by status
     ``in_progress``: the time from the send to the whole HTML (the server's render: a browser adds its paint, and
     fetches the CSS and JS once, then from its cache);
   * **one open dashboard**: for ``--seconds`` the request page's poll of ``/dashboard/api/requests/{id}`` every
     ``dashboard_poll_s`` (2 s) with ``If-None-Match``, as the script does, on (a) a request whose job is running
     and moves (a thread writes its progress every 0.5 s, as the worker does: a new ETag on nearly every poll) and
     (b) a pending one (unchanged: 304s). The API's CPU is ``utime + stime`` of its process tree over the window
     minus the same window with no client (its audit chainer and timers), per minute.

Prints a table and writes ``benchmarks/results/dashboard_load.json``. Figures, not thresholds: nothing here fails
on a number.

    python benchmarks/dashboard_load.py [--requests 1000] [--loads 30] [--seconds 60]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import statistics
import sys
import tempfile
import time
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.api_load import (  # noqa: E402
    PG_ADMIN,
    SECRET,
    _admin,
    _env,
    _free_port,
    _process_tree,
    _start_api,
    _stop,
    _vacuum,
    seed,
)
from benchmarks.poll_load import ProgressWriter  # noqa: E402
from rff_core.reporting import format_table, write_json  # noqa: E402

REDIS_URL = os.environ.get("RFF_BENCH_REDIS_URL", "redis://127.0.0.1:6379/13")


def _seed_requests(settings: Any, n: int) -> dict[str, Any]:
    """``n`` requests, one job each; returns a running request, a pending one, a searchable external ID and
    trajectory ID, and a key of auditor + requester scope."""
    from sqlalchemy import select

    from service.auth import create_api_key
    from service.db import session_scope
    from service.erasure.deadlines import due_at
    from service.models import (
        DeletionRequest,
        DeletionRequestTrajectory,
        Job,
        JobStatus,
        Model,
        ModelVersion,
        Trajectory,
        utcnow,
    )

    now = utcnow()
    out: dict[str, Any] = {}
    with session_scope(settings) as s:
        mv = s.execute(select(ModelVersion)).scalars().first()
        model = s.get(Model, mv.model_id)
        tenant_id = model.tenant_id
        row, key = create_api_key(s, settings, tenant_id=tenant_id, name="dashboard", scopes=["auditor", "requester"],
                                  actor="bench")
        out["key"] = key
        trajectories = list(s.execute(select(Trajectory).where(Trajectory.tenant_id == tenant_id)).scalars())
        for i in range(n):
            received = now - timedelta(days=60 * (n - i) / n)
            request = DeletionRequest(tenant_id=tenant_id, api_key_id=row.id, reason="bench", method="rff",
                                      num_trajectories=1, model_id=model.id, external_id=f"DSR-BENCH-{i:05d}",
                                      created_at=received, received_at=received, due_at=due_at(received, None))
            s.add(request)
            s.flush()
            traj = trajectories[i % len(trajectories)]
            s.add(DeletionRequestTrajectory(request_id=request.id, trajectory_id=traj.id))
            status = (JobStatus.RUNNING if i % 10 == 0 else JobStatus.PENDING if i % 3 == 0 else JobStatus.SUCCEEDED)
            job = Job(tenant_id=tenant_id, kind="unlearn", deletion_request_id=request.id, model_id=model.id,
                      base_version_id=mv.id, dataset_version_id=mv.dataset_version_id, method="rff",
                      config={"steps": 100}, status=status, created_at=received, enqueued_at=received)
            if status == JobStatus.RUNNING:
                job.phase, job.progress, job.eta_s, job.started_at, job.attempts = "unlearning", 0.1, 300.0, now, 1
            elif status == JobStatus.PENDING:
                out["pending"] = request.id
            else:
                job.phase, job.progress, job.attempts = "completed", 1.0, 1
                job.started_at, job.finished_at = received, received + timedelta(minutes=5)
                job.result = {"gradient_steps": 100, "verdict": {"membership": {
                    "verdict": "forgotten", "label": "forgotten (indistinguishable from never seen)",
                    "reason": "bench", "test": {"auc": 0.51, "low": 0.45, "high": 0.57, "margin": 0.1,
                                                "alpha": 0.05, "se": 0.03, "n": 1, "n_holdout": 40,
                                                "expected_power": 0.8}}}}
            s.add(job)
            if status == JobStatus.RUNNING:
                s.flush()  # its ID
                out["running"] = (request.id, job.id)
        out["external_id"] = f"DSR-BENCH-{n // 2:05d}"
        out["trajectory_id"] = trajectories[(n // 2) % len(trajectories)].external_id
    return out


def _cpu_s(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _sign_in(client: Any, key: str) -> None:
    form = client.get("/dashboard/sign-in")
    token = re.search(r'name="csrf_token" value="([^"]+)"', form.text).group(1)  # type: ignore[union-attr]
    r = client.post("/dashboard/sign-in", data={"api_key": key, "csrf_token": token})
    assert r.status_code == 303, r.text


def _loads(client: Any, path: str, params: dict[str, str], n: int, expect: str | None) -> dict[str, float]:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        r = client.get(path, params=params)
        times.append(1000 * (time.perf_counter() - t))
        assert r.status_code == 200, (path, r.status_code, r.text[:500])
        if expect is not None:
            assert expect in r.text, (path, params)
    times.sort()
    return {"p50_ms": statistics.median(times), "p95_ms": times[min(len(times) - 1, round(0.95 * len(times)) - 1)],
            "min_ms": times[0], "bytes": len(r.content)}


def _open_dashboard(client: Any | None, api_pid: int, request_id: str | None, seconds: float,
                    period_s: float) -> dict[str, float]:
    """One open request page for ``seconds`` (None: no client, the idle baseline): API CPU and what it answered."""
    pids = _process_tree(api_pid)
    cpu0, t0 = _cpu_s(pids), time.monotonic()
    polls = not_modified = 0
    etag: str | None = None
    next_at = t0
    while time.monotonic() - t0 < seconds:
        if client is not None and request_id is not None:
            r = client.get(f"/dashboard/api/requests/{request_id}",
                           headers={"If-None-Match": etag} if etag else {})
            polls += 1
            if r.status_code == 304:
                not_modified += 1
            else:
                assert r.status_code == 200, r.text
                etag = r.headers.get("etag")
        next_at += period_s
        time.sleep(max(0.0, next_at - time.monotonic()))
    elapsed = time.monotonic() - t0
    return {"cpu_s": _cpu_s(pids) - cpu0, "elapsed_s": elapsed, "polls": polls, "not_modified": not_modified}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=1000)
    parser.add_argument("--loads", type=int, default=30, help="GETs of each page variant")
    parser.add_argument("--seconds", type=float, default=60.0, help="measured seconds of each open-dashboard case")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "dashboard_load.json"))
    args = parser.parse_args()

    import httpx
    import redis

    from service.settings import Settings

    work = Path(tempfile.mkdtemp(prefix="rff-dashboard-load-"))
    dbname = f"rff_bench_{uuid.uuid4().hex[:8]}"
    _admin(f'CREATE DATABASE "{dbname}"')
    db_url = PG_ADMIN.rsplit("/", 1)[0] + "/" + dbname
    redis.Redis.from_url(REDIS_URL).flushdb()
    settings = Settings(env="test", database_url=db_url, broker_url=REDIS_URL, data_dir=work / "svc",
                        artifact_root=work / "svc" / "artifacts", secret_key=SECRET)
    results: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                           "loadavg_at_start": os.getloadavg()},
                               "settings": {**vars(args), "dashboard_poll_s": settings.dashboard_poll_s}}
    writer: ProgressWriter | None = None
    api = None
    try:
        from service.serve import migrate

        migrate(settings)
        seed(settings, 200, work)
        world = _seed_requests(settings, args.requests)
        _vacuum(db_url)
        port = _free_port()
        api = _start_api(_env(db_url, REDIS_URL, work / "svc"), port, 1)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            _sign_in(client, world["key"])
            for _ in range(3):  # warm: imports, template compilation, connection pool
                client.get("/dashboard/requests")
            pages = {
                "first page (50 of all)": ({}, None),
                "search by external ID": ({"q": world["external_id"]}, world["external_id"]),
                "search by trajectory ID": ({"q": world["trajectory_id"]}, None),
                "status in_progress": ({"status": "in_progress"}, None),
            }
            results["page_loads"] = {name: _loads(client, "/dashboard/requests", params, args.loads, expect)
                                     for name, (params, expect) in pages.items()}
            running_request, running_job = world["running"]
            results["request_page"] = _loads(client, f"/dashboard/requests/{running_request}", {}, args.loads, None)
            period = settings.dashboard_poll_s
            idle = _open_dashboard(None, api.pid, None, args.seconds, period)
            writer = ProgressWriter(settings, [running_job])  # the worker's progress writes, every 0.5 s
            writer.start()
            moving = _open_dashboard(client, api.pid, running_request, args.seconds, period)
            writer.stop.set()
            writer.join(5)
            unchanged = _open_dashboard(client, api.pid, world["pending"], args.seconds, period)
        idle_per_min = 60 * idle["cpu_s"] / idle["elapsed_s"]
        results["idle"] = {**idle, "cpu_ms_per_min": 1000 * idle_per_min}
        for name, case in (("running job (new ETag nearly every poll)", moving),
                           ("pending job (unchanged: 304s)", unchanged)):
            per_min = 60 * case["cpu_s"] / case["elapsed_s"] - idle_per_min
            results.setdefault("open_dashboard", {})[name] = {
                **case, "api_cpu_ms_per_min": 1000 * per_min, "share_of_one_core": per_min / 60,
                "share_304": case["not_modified"] / max(1, case["polls"]),
                "cpu_ms_per_poll": 1000 * per_min * case["elapsed_s"] / 60 / max(1, case["polls"])}
    finally:
        if writer is not None:
            writer.stop.set()
        if api is not None:
            _stop(api)
        from service.db import dispose_engines

        dispose_engines()
        _admin(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)')
        shutil.rmtree(work, ignore_errors=True)

    n = args.requests
    table = [{"what": f"Requests page, {name} ({n} requests)", "p50 ms": f"{row['p50_ms']:.1f}",
              "p95 ms": f"{row['p95_ms']:.1f}", "HTML KiB": f"{row['bytes'] / 1024:.0f}"}
             for name, row in results["page_loads"].items()]
    rp = results["request_page"]
    table.append({"what": "A request page (running job)", "p50 ms": f"{rp['p50_ms']:.1f}",
                  "p95 ms": f"{rp['p95_ms']:.1f}", "HTML KiB": f"{rp['bytes'] / 1024:.0f}"})
    print(format_table(table, title=f"Dashboard page loads (server time to the whole HTML, {args.loads} GETs each)"))
    rows = [{"open request page": name, "polls": row["polls"], "304 share": f"{row['share_304']:.0%}",
             "API CPU ms / min": f"{row['api_cpu_ms_per_min']:.0f}",
             "share of one core": f"{row['share_of_one_core']:.2%}",
             "CPU ms / poll": f"{row['cpu_ms_per_poll']:.2f}"}
            for name, row in results["open_dashboard"].items()]
    print(format_table(rows, title=f"One open dashboard polling every {settings.dashboard_poll_s:g} s "
                                   f"({args.seconds:g} s each; idle API {results['idle']['cpu_ms_per_min']:.0f} ms/min "
                                   "subtracted)"))
    write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
