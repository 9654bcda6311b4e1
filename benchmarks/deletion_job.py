"""Where a deletion job's time goes, end to end through the embedded service, and how honest its ETA is.

Starts ``rff serve`` (the embedded default: SQLite, serverless broker, one prefork worker) with the deployment's
default audit and evaluation settings, then only HTTP, as a user would:

1. upload a fixed dataset (``--trajectories`` × ``--length`` steps of HalfCheetah's shape, seeded) and train a
   model on it (``--train-steps``): the freshly trained version;
2. the **first** deletion request on that version (``--forget`` trajectories); its result enqueues the
   **reference-set follow-up** (a ``references`` job that builds the membership audit's reference set of the
   version the request produced, ``worker.references``), which is followed to its end and reported in a column of
   its own; then a **later** request on the produced version, sent after the follow-up finished (so it only
   scores, and reuses the first request's "after" evaluation as its "before"): each job's phases
   (``timings.phases_s``), total run time and request-to-certificate time;
3. while each job runs, its ``eta_s`` is polled; the ETA error at 25 / 50 / 75 % of the job's run time is
   ``|eta − actual remaining| / actual remaining``.

Goals (the speed issue): first request ≤ 60 s, later request ≤ 20 s on 2 cores; ETA within 30 %. Prints the phase
table, writes ``benchmarks/results/deletion_job.json``.

    python benchmarks/deletion_job.py [--train-steps 2000] [--forget 2] [--eval-episodes N] [--reference-count K]
        [--reference-steps S] [--threads T]
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from rff_core.data import Episode, TrajectoryDataset
from rff_core.data.formats import to_npz
from rff_core.reporting import format_table, write_json
from service.serve import stop_process_groups, wait_ready

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "deletion_job.json"
STATE_DIM, ACTION_DIM = 17, 6


def fixed_dataset(trajectories: int, length: int) -> TrajectoryDataset:
    rng = np.random.default_rng(2026)
    episodes = []
    for k in range(trajectories):
        obs = rng.standard_normal((length + 1, STATE_DIM)).astype(np.float32)
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append(Episode(
            observations=obs[:-1], actions=np.tanh(rng.standard_normal((length, ACTION_DIM))).astype(np.float32),
            rewards=rng.standard_normal(length).astype(np.float32), next_observations=obs[1:],
            terminals=np.zeros(length, dtype=bool), timeouts=timeouts, id=f"driver-{k:03d}",
            source="sac-medium" if k % 2 else "sac-expert"))
    return TrajectoryDataset.from_episodes("bench-fleet", "HalfCheetah-v5", episodes)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _follow(client: httpx.Client, location: str, timeout_s: float) -> dict[str, Any]:
    """Poll a job to its end, recording (seconds since the first poll, status, progress, eta_s)."""
    t0, samples = time.monotonic(), []
    while time.monotonic() - t0 < timeout_s:
        job = client.get(location).json()
        samples.append((time.monotonic() - t0, job["status"], job["progress"], job["eta_s"]))
        if job["status"] in ("succeeded", "failed", "cancelled"):
            job["_samples"] = samples
            job["_observed_s"] = time.monotonic() - t0
            return job
        time.sleep(0.25)
    raise RuntimeError(f"job {location} did not finish within {timeout_s} s")


def eta_errors(samples: list[tuple[float, str, float, float | None]]) -> dict[str, float | None]:
    """ETA error at 25/50/75 % of the running time seen by the poller."""
    running = [(t, eta) for t, status, _, eta in samples if status == "running"]
    end = samples[-1][0]
    if not running:
        return {"25%": None, "50%": None, "75%": None}
    start = running[0][0]
    out: dict[str, float | None] = {}
    for share in (0.25, 0.5, 0.75):
        target = start + share * (end - start)
        t, eta = min(running, key=lambda r: abs(r[0] - target))
        remaining = end - t
        out[f"{int(share * 100)}%"] = None if eta is None or remaining <= 0 else round(abs(eta - remaining) /
                                                                                         remaining, 3)
    return out


def _evaluations(client: httpx.Client, job: dict[str, Any]) -> dict[str, str]:
    """Per subject of a deletion job's certificate: episodes, mean return with its 95 % interval, reused or not."""
    certificate = (job.get("links") or {}).get("certificate")
    if not certificate:
        return {}
    out = {}
    for row in (client.get(certificate).json().get("certificates") or [{}])[0].get("body", {}).get("evaluations", []):
        ci = row.get("ci95_mean_return")
        interval = f" [{ci[0]:.0f}, {ci[1]:.0f}]" if ci else ""
        out[row["subject"]] = (f"{row.get('episodes')} ep, {row.get('mean_return', float('nan')):.0f}{interval}"
                               + (", reused" if row.get("reused") else ""))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trajectories", type=int, default=60)
    parser.add_argument("--length", type=int, default=500)
    parser.add_argument("--train-steps", type=int, default=2000)
    parser.add_argument("--forget", type=int, default=2, help="trajectories named by each deletion request")
    parser.add_argument("--eval-episodes", type=int, default=None, help="RFF_EVAL_EPISODES (default: the setting's)")
    parser.add_argument("--reference-count", type=int, default=None,
                        help="RFF_AUDIT_REFERENCE_COUNT (default: the setting's, 8)")
    parser.add_argument("--reference-steps", type=int, default=None,
                        help="RFF_AUDIT_REFERENCE_STEPS (default: the setting's, 1000)")
    parser.add_argument("--threads", type=int, default=None,
                        help="RFF_WORKER_THREADS (default: the setting's, torch's own choice)")
    parser.add_argument("--timeout", type=float, default=1800)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="rff-deletion-bench-"))
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({"RFF_DATA_DIR": str(work / "svc"), "RFF_ENV": "development", "RFF_DEVICE": "cpu"})
    for name, value in (("RFF_EVAL_EPISODES", args.eval_episodes), ("RFF_AUDIT_REFERENCE_COUNT", args.reference_count),
                        ("RFF_AUDIT_REFERENCE_STEPS", args.reference_steps), ("RFF_WORKER_THREADS", args.threads)):
        if value is not None:
            env[name] = str(value)
    proc = subprocess.Popen([sys.executable, "-m", "service.serve", "serve", "--port", str(port)], cwd=ROOT,
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows, runs = [], {}
    try:
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, proc, 120)
        key = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "bench"], cwd=ROOT,
                             env=env, check=True, capture_output=True, text=True).stdout.split()[-1]
        with httpx.Client(base_url=base, timeout=60, headers={"Authorization": f"Bearer {key}"}) as client:
            data = fixed_dataset(args.trajectories, args.length)
            npz = to_npz(data, work / "fleet.npz")
            with open(npz, "rb") as fh:
                r = client.post("/v1/datasets", data={"format": "npz", "name": "fleet", "env_id": "HalfCheetah-v5"},
                                files={"file": ("fleet.npz", fh, "application/octet-stream")})
            r.raise_for_status()
            version_id = r.json()["latest_version"]["id"]
            model = client.post("/v1/models", json={"name": "fleet-policy"}).json()
            r = client.post(f"/v1/models/{model['id']}/train",
                            json={"dataset_version_id": version_id, "steps": args.train_steps})
            r.raise_for_status()
            runs["train"] = _follow(client, r.headers["location"], args.timeout)
            ids = iter(data.ids)
            for label in ("first request", "later request"):
                forget = [next(ids) for _ in range(args.forget)]
                t0 = time.monotonic()
                r = client.post("/v1/deletion-requests", json={"trajectory_ids": forget, "reason": "benchmark"},
                                headers={"Idempotency-Key": str(uuid.uuid4())})
                r.raise_for_status()
                job = _follow(client, r.headers["location"], args.timeout)
                job["_request_to_done_s"] = time.monotonic() - t0
                job["_evaluations"] = _evaluations(client, job)
                runs[label] = job
                follow_up = (job.get("result") or {}).get("reference_job_id")
                if label == "first request" and follow_up:
                    # the produced version's reference set, built after the request; the later request waits
                    # for it to finish so that it measures a request that only scores
                    t1 = time.monotonic()
                    built = _follow(client, f"/v1/jobs/{follow_up}", args.timeout)
                    built["_request_to_done_s"] = time.monotonic() - t1
                    runs["reference follow-up"] = built
    finally:
        stop_process_groups([proc], 60.0)

    phases = []
    for job in runs.values():
        for name in (job["timings"].get("phases_s") or {}):
            if name not in phases:
                phases.append(name)
    for name in phases:
        rows.append({"phase": name, **{label: (job["timings"].get("phases_s") or {}).get(name)
                                       for label, job in runs.items()}})
    rows.append({"phase": "run (s)", **{label: job["timings"]["run_s"] for label, job in runs.items()}})
    rows.append({"phase": "request → done (s)", **{label: round(job.get("_request_to_done_s", 0.0), 1) or None
                                                   for label, job in runs.items()}})
    evaluations = {label: job.get("_evaluations", {}) for label, job in runs.items()}
    for subject in ("before", "after"):
        rows.append({"phase": f"evaluation {subject}", **{label: evaluations[label].get(subject)
                                                         for label in runs}})
    errors = {label: eta_errors(job["_samples"]) for label, job in runs.items()}
    for share in ("25%", "50%", "75%"):
        rows.append({"phase": f"ETA error at {share}", **{label: errors[label][share] for label in runs}})
    print(format_table(rows, title=f"deletion job phases (s), embedded service, {os.cpu_count()} cores"))
    write_json(OUT, {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]), "machine": platform.processor() or
        platform.machine(), "cores": os.cpu_count(), "args": vars(args),
        "jobs": {label: {"status": job["status"], "timings": job["timings"], "eta_errors": errors[label],
                         "request_to_done_s": job.get("_request_to_done_s"), "evaluations": evaluations[label],
                         "reference_set": (job.get("result") or {}).get("reference_set")
                         or ((job.get("result") or {}).get("verdict") or {}).get("reference_set"),
                         "result_keys": sorted((job.get("result") or {}).keys())} for label, job in runs.items()},
        "goals": {"first_request_s": 60, "later_request_s": 20, "eta_error": 0.3},
    })
    print(f"wrote {OUT}")
    return 0 if all(job["status"] == "succeeded" for job in runs.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
