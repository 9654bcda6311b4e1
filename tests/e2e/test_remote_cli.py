"""``rff remote`` against the embedded service (``rff serve`` in a subprocess): the README's "Command-line
client" block run verbatim by bash (only RFF_URL / RFF_API_KEY come from the test; it ends with an export of the
dataset whose purged trajectories must be absent), a 422 problem printed as
``title: detail`` with its type, conditional GETs answered 304, and a certificate fetched by the client that the
offline verifier accepts and a tampered copy of which it refuses."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from service_support import cheetah_dataset, free_port

from rff_core.data.formats import from_npz, to_npz
from service.remote import Remote
from service.serve import stop_process_groups, wait_ready

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def readme_block() -> str:
    """The second fenced bash block of the README's "Command-line client" section (the first sets RFF_URL)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Command-line client\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2 and "rff remote" in blocks[1]
    return blocks[1]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A running ``rff serve`` (embedded default), its URL and an admin key, and an ``rff`` on PATH that runs
    this checkout's CLI with the test's interpreter."""
    tmp = tmp_path_factory.mktemp("remote")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({"RFF_DATA_DIR": str(tmp / "svc"), "RFF_ENV": "development", "RFF_WORKER_THREADS": "1",
                "RFF_DEVICE": "cpu", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
                "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2"})
    proc = subprocess.Popen([sys.executable, "-m", "service.serve", "serve", "--port", str(port)], cwd=ROOT, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}"
        try:
            wait_ready(url, proc, 90)
        except RuntimeError as exc:
            log = proc.stderr.read().decode()[-3000:] if proc.poll() is not None else ""  # type: ignore[union-attr]
            pytest.fail(f"rff serve did not become ready: {exc}\n{log}")
        key = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", "cli"], cwd=ROOT,
                             env=env, check=True, capture_output=True, text=True).stdout.split()[-1]
        bin_dir = tmp / "bin"
        bin_dir.mkdir()
        (bin_dir / "rff").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m rff_core.cli "$@"\n')
        (bin_dir / "rff").chmod(0o755)
        client_env = {k: v for k, v in env.items() if k != "RFF_DATA_DIR"}
        client_env.update({"RFF_URL": url, "RFF_API_KEY": key, "PATH": f"{bin_dir}{os.pathsep}{env['PATH']}",
                           "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])})
        yield {"url": url, "key": key, "env": client_env}
    finally:
        stop_process_groups([proc], 60.0)


def _rff(service: dict, *argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["rff", "remote", *argv], cwd=cwd, env=service["env"], capture_output=True, text=True,
                          timeout=300)


def test_readme_commands_run_verbatim(service: dict, tmp_path: Path) -> None:
    to_npz(cheetah_dataset("operator-7", 1, name="teleop"), tmp_path / "teleop.npz")
    block = readme_block()
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=service["env"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"stdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    out = run.stdout
    assert re.search(r"dataset \S+ teleop version 1", out)
    assert "request " in out and re.search(r"^request \S+ succeeded$", out, flags=re.M), out
    assert "certificate verified" in out
    # status --watch drew its progress line and ended at the final status
    assert re.search(r"succeeded\s+\[#{24}\] 100\.0%", run.stderr) and "succeeded after" in run.stderr
    # the certificate the client wrote is the verifiable document, and the whereabouts show the ID gone
    doc = json.loads((tmp_path / "cert.json").read_text())
    assert doc["certificate"]["kind"] == "purge" and doc["checkpoint"] and doc["audit_entry"]["event_type"] == \
        "purge.completed"
    where = json.loads(out[out.rindex("\n{"):out.rindex("\ndataset ")])
    assert "operator-7/run-2" in json.dumps(where)
    # the export after the request: the dataset's line without the two purged trajectories, readable by rff_core
    # and the upload alike
    assert re.search(r"^dataset \S+ version 2 \(10 trajectories\) exported to teleop-now\.npz", out, flags=re.M), out
    now = from_npz(tmp_path / "teleop-now.npz")
    original = cheetah_dataset("operator-7", 1, name="teleop")
    assert list(now.ids) == [i for i in original.ids if i not in ("operator-7/run-2", "operator-7/run-5")]
    assert now.content_hashes() == {k: v for k, v in original.content_hashes().items() if k in now.ids}

    # the standard-library-and-cryptography verifier (docs/) agrees, isolated from this checkout
    alone = subprocess.run([sys.executable, "-I", str(ROOT / "docs" / "verify_certificate_standalone.py"), "cert.json",
                            "--public-key", "log.pub"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert alone.returncode == 0, alone.stdout + alone.stderr

    # a tampered copy of that certificate is refused by the same offline verifier, naming the broken part
    tampered = tmp_path / "tampered.json"
    text = (tmp_path / "cert.json").read_text()
    bad = json.loads(text)
    _flip_first_hash(bad)
    tampered.write_text(json.dumps(bad))
    refused = _rff(service, "verify-certificate", str(tampered), "--public-key", "log.pub", cwd=tmp_path)
    assert refused.returncode == 1 and "NOT verified" in refused.stderr, refused.stdout + refused.stderr

    # the same Idempotency-Key (the README's) returns the same request, not a second one
    again = _rff(service, "request", "operator-7/run-2", "operator-7/run-5", "--reason",
                 "GDPR Art. 17: operator 7 withdrew consent", "--idempotency-key", "consent-2026-001", "--quiet",
                 cwd=tmp_path)
    first_id = re.search(r"^request (\S+) succeeded$", out, flags=re.M).group(1)  # type: ignore[union-attr]
    assert again.returncode == 0 and again.stdout.strip() == first_id, again.stderr


def _flip_first_hash(doc: object) -> bool:
    """Change one hex digit of the first 64-hex-digit string found (depth first); True when one was changed."""
    if isinstance(doc, dict):
        items = list(doc.items())
    elif isinstance(doc, list):
        items = list(enumerate(doc))
    else:
        return False
    for k, v in items:
        if isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v):
            doc[k] = ("1" if v[0] != "1" else "2") + v[1:]  # type: ignore[index]
            return True
        if _flip_first_hash(v):
            return True
    return False


def test_refused_call_prints_the_problem(service: dict, tmp_path: Path) -> None:
    to_npz(cheetah_dataset("op-9", 2, name="other"), tmp_path / "other.npz")
    run = _rff(service, "datasets", "upload", "other.npz", "--name", "other", "--env-id", "marsrover", cwd=tmp_path)
    assert run.returncode == 1
    first, second = run.stderr.strip().splitlines()[:2]
    assert re.fullmatch(r"rff remote: [^:]+: env_id 'marsrover' is not a known environment.*", first), run.stderr
    assert re.fullmatch(r"\s*\[type \S*unknown-environment, HTTP 422\]", second), run.stderr
    assert "Traceback" not in run.stderr

    blank = _rff(service, "request", "op-9/run-1", "--reason", "  ", cwd=tmp_path)
    assert blank.returncode == 1, blank.stderr
    assert re.search(r"HTTP 422\]\n\s+- reason: .*reason must not be blank", blank.stderr), blank.stderr

    unknown = _rff(service, "status", "no-such-request", cwd=tmp_path)
    assert unknown.returncode == 1 and "HTTP 404" in unknown.stderr and "Traceback" not in unknown.stderr
    no_key = subprocess.run(["rff", "remote", "datasets", "list", "--key", "rff_wrong"], cwd=tmp_path,
                            env=service["env"], capture_output=True, text=True, timeout=120)
    assert no_key.returncode == 1 and "HTTP 401" in no_key.stderr


def test_unlearning_a_trained_model_watched_to_its_certificate(service: dict, tmp_path: Path) -> None:
    """A tiny model trained on an uploaded dataset (through the API, as tests/e2e/test_e2e_embedded.py does), then
    the client's request, status --watch, certificate and offline verification of an unlearning certificate."""
    to_npz(cheetah_dataset("arm-3", 3, name="arm"), tmp_path / "arm.npz")
    up = _rff(service, "datasets", "upload", "arm.npz", "--name", "arm", "--env-id", "halfcheetah", "--json",
              cwd=tmp_path)
    assert up.returncode == 0, up.stderr
    version_id = json.loads(up.stdout)["latest_version"]["id"]
    with httpx.Client(base_url=service["url"], headers={"Authorization": f"Bearer {service['key']}"},
                      timeout=30) as client:
        model = client.post("/v1/models", json={"name": "arm-policy"}).json()
        r = client.post(f"/v1/models/{model['id']}/train", json={
            "dataset_version_id": version_id, "steps": 6, "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 240
        while (job := client.get(r.headers["location"]).json())["status"] not in ("succeeded", "failed"):
            assert time.monotonic() < deadline, job
            time.sleep(0.5)
        assert job["status"] == "succeeded", job.get("error")
    config = json.dumps({"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16, "tau_batches": 1,
                         "td_warmup_steps": 2})
    req = _rff(service, "request", "arm-3/run-1", "--reason", "withdrawn", "--model", model["id"], "--config",
               config, cwd=tmp_path)
    assert req.returncode == 0, req.stderr
    request_id = re.search(r"^request (\S+) accepted", req.stdout, flags=re.M).group(1)  # type: ignore[union-attr]
    assert re.search(r"^job \S+ unlearn", req.stdout, flags=re.M), req.stdout
    watched = _rff(service, "status", request_id, "--watch", "--timeout", "280", cwd=tmp_path)
    assert watched.returncode == 0, watched.stdout + watched.stderr
    assert re.search(rf"^request {request_id} succeeded$", watched.stdout, flags=re.M)
    assert "[########################] 100.0%" in watched.stderr and "succeeded after" in watched.stderr
    got = _rff(service, "certificate", request_id, "--out", "unlearn.json", cwd=tmp_path)
    assert got.returncode == 0, got.stderr
    assert json.loads((tmp_path / "unlearn.json").read_text())["audit_entry"]["event_type"] == "unlearning.completed"
    assert _rff(service, "log-key", "--out", "log.pub", cwd=tmp_path).returncode == 0
    checked = _rff(service, "verify-certificate", "unlearn.json", "--public-key", "log.pub", cwd=tmp_path)
    assert checked.returncode == 0 and "certificate verified" in checked.stdout, checked.stdout + checked.stderr


def test_conditional_gets_answer_304_when_unchanged(service: dict) -> None:
    with Remote(service["url"], service["key"]) as remote:
        first = remote.get_json("/v1/datasets", conditional=True)
        again = remote.get_json("/v1/datasets", conditional=True)
        assert again == first and remote.not_modified == 1 and remote.polls == 2
        remote.get_json("/v1/datasets")  # unconditional: a full answer
        assert remote.not_modified == 1
