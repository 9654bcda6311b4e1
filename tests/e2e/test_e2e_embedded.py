"""The embedded default end to end, as a user runs it: ``rff serve`` (API + prefork worker + beat, SQLite and
the serverless broker under a temporary data dir), ``rff create-key``, then only HTTP: upload a dataset, train a
model (a job), POST a deletion request with an Idempotency-Key, poll the job, read the certificate, check the
audit chain, and see the forgotten ID answer 410."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest
import rfc8785
from service_support import cheetah_dataset, free_port

from rff_core.data.formats import to_npz
from service.ledger.certificate import verify_document
from service.ledger.signed_note import Verifier
from service.serve import stop_process_groups, wait_ready

ROOT = Path(__file__).resolve().parents[2]



def _poll(client: httpx.Client, location: str, timeout_s: float = 240) -> dict:
    deadline, seen = time.monotonic() + timeout_s, []
    while time.monotonic() < deadline:
        job = client.get(location).json()
        seen.append((job["status"], job["phase"], job["progress"]))
        if job["status"] in ("succeeded", "failed", "cancelled"):
            job["_seen"] = seen
            return job
        time.sleep(0.3)
    pytest.fail(f"job {location} did not finish; last states {seen[-5:]}")


@pytest.fixture
def served(tmp_path: Path):  # type: ignore[no-untyped-def]
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({"RFF_DATA_DIR": str(tmp_path / "svc"), "RFF_ENV": "development", "RFF_WORKER_THREADS": "1",
                "RFF_DEVICE": "cpu", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
                "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2"})
    proc = subprocess.Popen([sys.executable, "-m", "service.serve", "serve", "--port", str(port)], cwd=ROOT, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            try:
                wait_ready(f"http://127.0.0.1:{port}", proc, 90)
            except RuntimeError as exc:
                log = proc.stderr.read().decode()[-3000:] if proc.poll() is not None else ""  # type: ignore[union-attr]
                pytest.fail(f"rff serve did not become ready: {exc}\n{log}")
            key = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "e2e"], cwd=ROOT,
                                 env=env, check=True, capture_output=True, text=True).stdout.split()[-1]
            client.headers["Authorization"] = f"Bearer {key}"
            yield client
    finally:
        stop_process_groups([proc], 60.0)


def test_embedded_service_end_to_end(served: httpx.Client, tmp_path: Path) -> None:
    client = served
    npz = to_npz(cheetah_dataset("operator-7", 1, name="teleop"), tmp_path / "teleop.npz")
    with open(npz, "rb") as fh:
        r = client.post("/v1/datasets", data={"format": "npz", "name": "teleop"},
                        files={"file": ("teleop.npz", fh, "application/octet-stream")})
    assert r.status_code == 201, r.text
    dataset = r.json()
    version_id = dataset["latest_version"]["id"]
    model = client.post("/v1/models", json={"name": "arm-policy"}).json()
    r = client.post(f"/v1/models/{model['id']}/train",
                    json={"dataset_version_id": version_id, "steps": 6,
                          "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
    assert r.status_code == 202 and r.headers["location"].startswith("/v1/jobs/")
    trained = _poll(client, r.headers["location"])
    assert trained["status"] == "succeeded", trained.get("error")
    before = client.get(f"/v1/models/{model['id']}/versions").json()["items"]
    assert [v["version"] for v in before] == [1]

    forget = ["operator-7/run-2", "operator-7/run-5"]
    body = {"trajectory_ids": forget, "reason": "GDPR Art. 17: operator 7 withdrew consent",
            "method_config": {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16, "tau_batches": 1,
                              "td_warmup_steps": 2}}
    idem = {"Idempotency-Key": str(uuid.uuid4())}
    r = client.post("/v1/deletion-requests", json=body, headers=idem)
    assert r.status_code == 202, r.text
    accepted = r.json()
    replay = client.post("/v1/deletion-requests", json=body, headers=idem)
    assert replay.status_code == 202 and replay.json() == accepted and replay.headers["location"] == \
        r.headers["location"]
    job = _poll(client, r.headers["location"])
    assert job["status"] == "succeeded", job.get("error")
    assert job["progress"] == 1.0 and any(s == "running" for s, _, _ in job["_seen"])
    # where the job's time went, phase by phase, adding up to its run time
    phases_s = job["timings"]["phases_s"]
    assert {"materializing", "loading", "unlearning", "writing-results"} <= set(phases_s)
    assert sum(phases_s.values()) == pytest.approx(job["timings"]["run_s"], abs=0.5)

    cert = client.get(f"/v1/deletion-requests/{accepted['request_id']}/certificate").json()
    assert cert["complete"] is True and len(cert["certificates"]) == 1
    c = cert["certificates"][0]
    assert hashlib.sha256(rfc8785.dumps(c["body"])).hexdigest() == c["body_sha256"]  # RFC 8785 canonical form
    # the verifiable certificate checks offline against the key the service publishes
    key = Verifier.parse(client.get("/.well-known/rff-log-key").text)
    report = verify_document(client.get(c["verifiable"]).json(), key)
    assert report.ok, report.lines()
    assert "operator-7" not in json.dumps(c["body"])  # keyed hashes only, never the raw IDs
    verify = client.get("/v1/audit/verify").json()
    assert verify["ok"] is True and verify["head_seq"] >= c["audit_seq"]

    versions = client.get(f"/v1/models/{model['id']}/versions").json()["items"]
    assert sorted(v["version"] for v in versions) == [1, 2]
    gone = client.get(f"/v1/datasets/{dataset['id']}/trajectories/{forget[0]}")
    assert gone.status_code == 410 and gone.headers["content-type"].startswith("application/problem+json")
    again = client.post("/v1/deletion-requests", json=body, headers={"Idempotency-Key": str(uuid.uuid4())})
    assert again.status_code == 409 and again.headers["content-type"].startswith("application/problem+json")
