"""``rff service-demo`` (what ``make demo`` runs): the whole story through the embedded service, as a client.

1. start ``rff serve`` (SQLite + serverless broker under ``<out>/service``, a fresh state each run);
2. create a tenant and an admin API key;
3. collect the ``small`` HalfCheetah medium-expert behaviour data (cached in ``<out>/data``), upload it as NPZ;
4. train a small Diffusion-QL model through the API (a job), polling it with a progress display;
5. POST a deletion request for three trajectory IDs (with an Idempotency-Key), poll the unlearning job;
6. print the deletion certificate (before/after weights, auditor results, returns) and the audit-chain check;
7. sign in to the dashboard (``/dashboard``) with an auditor+requester key and find the request there; print the one
   command that serves the demo's state again, the dashboard's URL and that key.

Only HTTP is used after step 2 (``httpx``); the client process, not the API, imports torch to collect the data.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

from service.children import spawn, stop_process_groups
from service.serve import wait_ready

__all__ = ["certificate_rows", "run_service_demo"]


def _check(response: httpx.Response, *expected: int) -> dict[str, Any]:
    if response.status_code not in expected:
        raise RuntimeError(f"{response.request.method} {response.request.url.path} → {response.status_code}: "
                           f"{response.text[:2000]}")
    return response.json() if response.content else {}


def _poll(client: httpx.Client, location: str, label: str) -> dict[str, Any]:
    last = ""
    while True:
        job = _check(client.get(location), 200)
        pct = 100.0 * float(job.get("progress") or 0.0)
        eta = job.get("eta_s")
        bar = "#" * int(pct / 4)
        line = (f"\r  {label:<10} [{bar:<25}] {pct:5.1f}%  {job.get('status', '?'):<9} "
                f"{(job.get('phase') or ''):<12} ETA {'—' if eta is None else f'{eta:5.0f}s'}")
        if line != last:
            print(line, end="", flush=True)
            last = line
        if job.get("status") in ("succeeded", "failed", "cancelled"):
            print()
            if job["status"] != "succeeded":
                raise RuntimeError(f"{label} job ended {job['status']}: {json.dumps(job.get('error'))}")
            return job
        time.sleep(1.0)


def _raise_exit(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def _table(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def certificate_rows(certificate: dict[str, Any], verify: dict[str, Any],
                     forgotten_now: str) -> list[tuple[str, str]]:
    """The certificate's evidence (one entry of ``GET …/certificate``) as (label, value) rows for the terminal."""
    body = certificate["body"]
    audits = {(a["auditor"], a["subject"]): a for a in body.get("auditors", [])}
    returns = {e["subject"]: e for e in body.get("evaluations", [])}

    def rate(auditor: str, subject: str) -> str:
        a = audits.get((auditor, subject))
        return "—" if a is None or a.get("positive_rate") is None else f"{100 * a['positive_rate']:.0f}%"

    def ret(subject: str) -> str:
        e = returns.get(subject)
        return "—" if e is None else f"{e['mean_return']:.0f} (normalised {e['mean_normalized']:.1f})"

    model, data, unl = body["model"], body["dataset"], body["unlearning"]
    membership = (body.get("verdict") or {}).get("membership") or {}
    utility = (body.get("verdict") or {}).get("utility") or {}
    return [
        ("request", f"{body['deletion_request']['id']}: {body['deletion_request']['reason']}"),
        ("trajectories", f"{len(body['trajectories']['erased_by_this_job'])} erased (keyed hashes only)"),
        ("method", f"{body['method']['name']}, {unl['gradient_steps']} gradient steps, {unl['wall_time_s']:.1f} s, "
                   f"{len(unl['adjustments'])} stabiliser adjustments"),
        ("model version", f"v{model['before']['version']} {model['before']['weights_sha256'][:16]}… → "
                          f"v{model['after']['version']} {model['after']['weights_sha256'][:16]}…"),
        ("dataset version", f"v{data['before']['version']} ({data['before']['num_trajectories']} traj.) → "
                            f"v{data['after']['version']} ({data['after']['num_trajectories']} traj.)"),
        ("TrajAuditor on D_f", f"{rate('trajauditor', 'before')} → {rate('trajauditor', 'after')} positive"),
        ("policy audit on D_f", f"{rate('policy_membership', 'before')} → {rate('policy_membership', 'after')} "
                                "positive"),
        ("return", f"{ret('before')} → {ret('after')}"),
        ("verdict", f"{membership.get('label', 'not audited')}"
                    + (f" — {membership['reason']}" if membership.get("reason") else "")),
        ("utility gate", str(utility.get("status", "not evaluated")) if utility else "not evaluated"),
        ("chain position", f"event {certificate['audit_seq']}, hash {certificate['audit_hash'][:16]}…"),
        ("forgotten ID now", forgotten_now),
        ("audit chain", f"{'intact' if verify.get('ok') else 'BROKEN'}, {verify.get('checked')} events, head "
                        f"{str(verify.get('head_hash'))[:16]}…"),
    ]


def run_service_demo(out: Path, *, port: int = 8765, train_steps: int = 3000, forget: int = 3) -> int:
    from rff_core.collect import collect_dataset
    from rff_core.data.formats import to_npz

    t_start = time.perf_counter()
    out = Path(out)
    state = out / "service"
    if state.exists():
        shutil.rmtree(state)  # a fresh service each run; the behaviour data below is cached
    env = {**os.environ, "RFF_DATA_DIR": str(state.resolve()), "RFF_ENV": "development"}
    # the membership audit's 8 reference agents at 200 steps each, not the default 1000: the demo stays in minutes
    env.setdefault("RFF_AUDIT_REFERENCE_STEPS", "200")
    for name in ("RFF_DATABASE_URL", "RFF_BROKER_URL", "RFF_ARTIFACT_ROOT"):
        env.pop(name, None)  # the demo is the embedded default
    timings: dict[str, float] = {}

    print(f"[1/6] starting the embedded service on 127.0.0.1:{port} (state in {state})")
    # The service stops with the demo however the demo ends: SIGTERM/SIGHUP unwind through the `finally` below
    # (a graceful stop), and if the demo is killed outright the kernel sends `rff serve` SIGTERM (its own graceful
    # stop of the API and the worker: service.children).
    previous = {s: signal.signal(s, _raise_exit) for s in (signal.SIGTERM, signal.SIGHUP)}
    proc = spawn([sys.executable, "-m", "service.serve", "serve", "--port", str(port)], env=env)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            wait_ready(f"http://127.0.0.1:{port}", proc, 120)
            print("[2/6] creating a tenant and an admin API key")
            key = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "demo"], env=env,
                                 check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
            client.headers["Authorization"] = f"Bearer {key}"
            dashboard_key = subprocess.run(
                [sys.executable, "-m", "service.serve", "create-key", "--tenant", "demo", "--scopes",
                 "auditor,requester"], env=env, check=True, capture_output=True, text=True).stdout.split()[-1]

            t = time.perf_counter()
            print("[3/6] behaviour data: SAC on HalfCheetah, 'small' profile (cached), uploaded as NPZ")
            # Both cores: the service is idle while the client collects (≈ 1.35× the SAC steps/s of one thread).
            dataset = collect_dataset("halfcheetah", "small", out_dir=out / "data", seed=0, kind="medium-expert",
                                      threads=min(2, os.cpu_count() or 1))
            npz = to_npz(dataset, out / "upload.npz", overwrite=True)
            with open(npz, "rb") as fh:
                ds = _check(client.post("/v1/datasets", data={"format": "npz", "name": "halfcheetah-demo"},
                                        files={"file": ("upload.npz", fh, "application/octet-stream")}), 201)
            version_id = ds["versions"][0]["id"] if "versions" in ds else ds["latest_version"]["id"]
            print(f"      dataset {ds['id']}: {dataset.num_trajectories} trajectories, "
                  f"{dataset.num_transitions} transitions")
            timings["data_s"] = time.perf_counter() - t

            t = time.perf_counter()
            print(f"[4/6] training a Diffusion-QL model through the API ({train_steps} gradient steps)")
            model = _check(client.post("/v1/models", json={"name": "cheetah-policy"}), 201)
            resp = client.post(f"/v1/models/{model['id']}/train",
                               json={"dataset_version_id": version_id, "steps": train_steps, "seed": 0})
            _check(resp, 202)
            train = _poll(client, resp.headers["Location"], "training")
            timings["train_s"] = time.perf_counter() - t

            ids = [row["trajectory_id"] for row in _check(client.get(
                f"/v1/datasets/{ds['id']}/trajectories", params={"page_size": forget}), 200)["items"]]
            t = time.perf_counter()
            print(f"[5/6] deletion request for {', '.join(ids)} (method rff)")
            body = {"trajectory_ids": ids, "reason": "GDPR Art. 17 request from the data subject (demo)",
                    "external_id": DEMO_EXTERNAL_ID}
            idem = str(uuid.uuid4())
            resp = client.post("/v1/deletion-requests", json=body, headers={"Idempotency-Key": idem})
            accepted = _check(resp, 202)
            replay = client.post("/v1/deletion-requests", json=body, headers={"Idempotency-Key": idem})
            assert replay.json() == accepted, "an idempotent replay must return the stored answer"
            job = _poll(client, resp.headers["Location"], "unlearning")
            timings["unlearn_s"] = time.perf_counter() - t

            print("[6/6] certificate and audit verification")
            cert = _check(client.get(f"/v1/deletion-requests/{accepted['request_id']}/certificate"), 200)
            verify = _check(client.get("/v1/audit/verify"), 200)
            after = client.get(f"/v1/datasets/{ds['id']}/trajectories/{ids[0]}")
            dashboard = dashboard_check(f"http://127.0.0.1:{port}", dashboard_key, DEMO_EXTERNAL_ID)
    finally:
        stop_process_groups([proc], 60.0)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    timings["total_s"] = time.perf_counter() - t_start
    body = cert["certificates"][0]["body"]
    print(f"\nDeletion certificate {body['certificate_id']} ({body['format']}; full JSON in "
          f"{out / 'service_demo_results.json'})")
    rows = certificate_rows(cert["certificates"][0], verify, f"{after.status_code} {after.json().get('title', '')}")
    rows += [("train job", f"{train['id']} ({train.get('attempts', 1)} attempt)"),
             ("unlearning job", f"{job['id']} ({job.get('attempts', 1)} attempt)"),
             ("timings (s)", ", ".join(f"{k.removesuffix('_s')} {v:.0f}" for k, v in timings.items()))]
    print(_table(rows))
    (out / "service_demo_results.json").write_text(json.dumps({"certificate": cert, "verify": verify,
                                                               "timings": timings}, indent=2, sort_keys=True))
    rff = Path(sys.executable).with_name("rff")
    command = f"RFF_DATA_DIR={state.resolve()} {rff if rff.exists() else 'rff'} serve --port {port}"
    print(f"\nDashboard ({dashboard}). Serve the demo's state again with:\n\n  {command}\n\nthen open "
          f"http://127.0.0.1:{port}/dashboard and sign in with the key\n\n  {dashboard_key}\n")
    return 0 if verify.get("ok") else 1


DEMO_EXTERNAL_ID = "DSR-DEMO-0001"


def dashboard_check(base_url: str, key: str, external_id: str) -> str:
    """Sign in to the dashboard as a browser would (the form's CSRF token, the session cookie) and find the
    request by its external ID on the Requests page; a short description of what was seen."""
    import re

    with httpx.Client(base_url=base_url, timeout=30, follow_redirects=True) as browser:
        form = browser.get("/dashboard/sign-in")
        token = re.search(r'name="csrf_token" value="([^"]+)"', form.text)
        if form.status_code != 200 or token is None:
            raise RuntimeError(f"GET /dashboard/sign-in → {form.status_code}")
        signed = browser.post("/dashboard/sign-in", data={"api_key": key, "csrf_token": token.group(1)})
        listing = browser.get("/dashboard/requests", params={"q": external_id})
        row = re.search(r'<a href="/dashboard/requests/[^"]+">' + re.escape(external_id) + "</a>", listing.text)
        if signed.status_code != 200 or row is None:
            raise RuntimeError(f"the dashboard did not list request {external_id} ({listing.status_code})")
        return f"signed in, request {external_id} listed"
