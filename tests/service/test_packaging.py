"""The wheel, installed as the Dockerfile installs it (not editable), runs the service end to end.

The test copies what the Dockerfile copies (pyproject.toml, README.md and the three packages) to a scratch
directory, builds the wheel there (``pip wheel --no-deps --no-build-isolation``: no index, no network), and
installs it into a fresh virtualenv. Then, from a directory outside the checkout and with no ``PYTHONPATH``, it
runs the installed ``rff-service migrate`` against a new PostgreSQL database, ``rff-service create-key``, the
installed ``rff-service api`` and a Celery worker on Redis, and drives a tiny train job and a deletion request
through HTTP to a verified certificate. Every module the processes import from ``rff_core``/``service``/``worker``
is the installed copy (checked), so a file the wheel forgot (the Alembic scripts, the Mish kernel source) fails
here as it would in the image.

The dependencies are not downloaded (torch alone is gigabytes): the venv reads the shared environment's
site-packages through a ``.pth`` line appended *after* its own site-packages — a plain path, so that directory's
own ``.pth`` files (the checkout's editable install) are not processed — and the test checks that every
requirement the wheel declares for ``[core,service,worker]`` is met there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
import uuid
from pathlib import Path

import httpx
import pytest
from service_support import ROOT, _admin_execute, _pg_url, cheetah_dataset, free_port

from rff_core.data.formats import to_npz
from service.children import stop_process_groups
from service.serve import wait_ready

pytestmark = pytest.mark.slow

SOURCES = ("pyproject.toml", "README.md", "rff_core", "service", "worker")
"""What the Dockerfile's build stage copies."""

_CHECK = """
import importlib.metadata as md, json, sys
from packaging.requirements import Requirement
import rff_core, service, worker, service.migrations.versions
import rff_core.nn.native as native
dist = md.distribution("rff")
bad = []
for text in dist.requires or []:
    req = Requirement(text)
    if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in ("", "core", "service", "worker")):
        continue
    try:
        have = md.version(req.name)
    except md.PackageNotFoundError:
        bad.append(f"{req} (missing)")
        continue
    if have not in req.specifier:
        bad.append(f"{req} (have {have})")
print(json.dumps({"files": [rff_core.__file__, service.__file__, worker.__file__, native._SOURCE.as_posix()],
                  "dist": str(dist.locate_file("")), "unmet": bad, "kernel_source": native._SOURCE.is_file()}))
"""



def _poll(client: httpx.Client, location: str, timeout_s: float = 300) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(location).json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.5)
    pytest.fail(f"job {location} did not finish in {timeout_s:.0f} s: {job}")


@pytest.fixture
def installed(tmp_path: Path) -> Path:
    """A fresh virtualenv holding the wheel built from this tree; returns its bin directory."""
    src = tmp_path / "src"
    src.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--no-index", "--wheel-dir", str(wheels), str(src)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("rff-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet", "--no-deps",
                    "--no-index", "--ignore-installed", "--no-compile", str(wheel)], check=True,
                   capture_output=True, timeout=300)
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    shared = Path(sysconfig.get_paths()["purelib"])  # this interpreter's: the deps, never the checkout
    (site / "zz_shared_dependencies.pth").write_text(f"{shared}\n")
    return venv / "bin"


def test_the_installed_wheel_migrates_serves_trains_and_unlearns(installed: Path, tmp_path: Path,
                                                                  redis_url: str) -> None:
    outside = tmp_path / "elsewhere"  # no checkout here: nothing can be imported from the working directory
    outside.mkdir()
    db = f"rff_pkg_{uuid.uuid4().hex[:10]}"
    _admin_execute(f'CREATE DATABASE "{db}"')
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_") and k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update({"RFF_ENV": "development", "RFF_DATABASE_URL": _pg_url(db), "RFF_BROKER_URL": redis_url,
                "RFF_DATA_DIR": str(tmp_path / "data"), "RFF_ARTIFACT_ROOT": str(tmp_path / "artifacts"),
                "RFF_SECRET_KEY": "packaging-test-secret-key-of-sufficient-length", "RFF_WORKER_THREADS": "1",
                "RFF_DEVICE": "cpu", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
                "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2",
                "RFF_KERNEL_CACHE": str(tmp_path / "kernels"),
                "PATH": f"{installed}{os.pathsep}{env.get('PATH', '')}"})
    py = str(installed / "python")

    def run(*cmd: str) -> str:
        done = subprocess.run(list(cmd), cwd=outside, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, f"{cmd}: {done.stdout[-2000:]}\n{done.stderr[-4000:]}"
        return done.stdout

    procs: list[subprocess.Popen[bytes]] = []
    try:
        check = json.loads(run(py, "-c", _CHECK))
        site = check["dist"]
        assert all(f.startswith(site) for f in check["files"]), check  # the installed copy, not the checkout
        assert check["kernel_source"] and not check["unmet"], check

        assert "migrated" in run(str(installed / "rff-service"), "migrate")
        key = run(str(installed / "rff-service"), "create-key", "--tenant", "pkg").split()[-1]
        port = free_port()
        logs = tmp_path / "logs"
        logs.mkdir()
        for name, cmd in (("api", [str(installed / "rff-service"), "api", "--port", str(port)]),
                          ("worker", [py, "-m", "celery", "-A", "worker.app", "worker", "--pool", "prefork",
                                      "--concurrency", "1", "-Q", "rff.long,rff.short", "--loglevel", "WARNING"])):
            with (logs / f"{name}.log").open("wb") as fh:
                procs.append(subprocess.Popen(cmd, cwd=outside, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                              start_new_session=True))
        wait_ready(f"http://127.0.0.1:{port}", procs[0], 120)

        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                          headers={"Authorization": f"Bearer {key}"}) as client:
            npz = to_npz(cheetah_dataset("pkg", 3), tmp_path / "pkg.npz")
            with open(npz, "rb") as fh:
                r = client.post("/v1/datasets", data={"format": "npz", "name": "pkg"},
                                files={"file": ("pkg.npz", fh, "application/octet-stream")})
            assert r.status_code == 201, r.text
            dataset = r.json()
            model = client.post("/v1/models", json={"name": "pkg-policy"}).json()
            r = client.post(f"/v1/models/{model['id']}/train",
                            json={"dataset_version_id": dataset["latest_version"]["id"], "steps": 6,
                                  "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
            assert r.status_code == 202, r.text
            trained = _poll(client, r.headers["location"])
            assert trained["status"] == "succeeded", (trained.get("error"), (logs / "worker.log").read_text()[-3000:])

            forget = ["pkg/run-1", "pkg/run-4"]
            r = client.post("/v1/deletion-requests", headers={"Idempotency-Key": str(uuid.uuid4())},
                            json={"trajectory_ids": forget, "reason": "packaging test",
                                  "method_config": {"steps": 4, "fisher_batches": 1, "fisher_batch_size": 16,
                                                    "tau_batches": 1, "td_warmup_steps": 2}})
            assert r.status_code == 202, r.text
            job = _poll(client, r.headers["location"])
            assert job["status"] == "succeeded", (job.get("error"), (logs / "worker.log").read_text()[-3000:])
            cert = client.get(f"/v1/deletion-requests/{r.json()['request_id']}/certificate").json()
            assert cert["complete"] is True and len(cert["certificates"]) == 1
            assert client.get("/v1/audit/verify").json()["ok"] is True
            # the dashboard's templates and static files are package data of the wheel
            assert "API key" in client.get("/dashboard/sign-in").text
            assert client.get("/dashboard/static/dashboard.css").status_code == 200
            assert "If-None-Match" in client.get("/dashboard/static/dashboard.js").text
            assert client.get(f"/v1/datasets/{dataset['id']}/trajectories/{forget[0]}").status_code == 410
        # The jobs ran the installed package's Mish kernel, compiled from the C source the wheel ships.
        assert list((tmp_path / "kernels").glob("rff_kernels_*.so"))
    finally:
        stop_process_groups(procs, 30)
        _admin_execute(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
