"""docker-compose.yml and the Dockerfile describe the production shape with names that exist in the code: the
API factory, the Celery app, the queues of the settings, the `rff migrate` command (no Docker engine here, so
the files are checked, not run)."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

import yaml

from rff_core.cli import build_parser
from service.api_server import APP, run_from_args
from service.serve import register
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_compose_has_the_production_services_wired_to_real_code() -> None:
    services = _compose()["services"]
    assert {"postgres", "redis", "migrate", "api", "worker", "worker-short", "flower"} <= set(services)
    settings = Settings(_env_file=None)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    api = services["api"]["command"]
    assert api[:2] == ["rff-service", "api"]
    api_args = parser.parse_args(api[1:])
    assert api_args.func is run_from_args and api_args.workers == 2 and api_args.listener == "reuseport"
    module, factory = APP.split(":")
    assert callable(getattr(importlib.import_module(module), factory))
    for name, queue in (("worker", settings.long_queue), ("worker-short", settings.short_queue)):
        cmd = services[name]["command"]
        assert cmd[cmd.index("-A") + 1] == "worker.app" and cmd[cmd.index("-Q") + 1] == queue
    assert "--beat" in services["worker-short"]["command"]  # the sweeper's schedule runs somewhere
    assert services["migrate"]["command"] == ["rff-service", "migrate"]
    assert parser.parse_args(["migrate"]).func.__name__ == "_cmd_migrate"
    assert build_parser().parse_args(["migrate"]).func.__name__ == "_cmd_migrate"  # `rff migrate` too
    env = services["api"]["environment"]
    assert env["RFF_ENV"] == "production" and env["RFF_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert "noeviction" in services["redis"]["command"]  # kombu's bindings must never be evicted
    for name in ("api", "worker", "worker-short"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"


def test_compose_shares_artifacts_through_the_object_store_not_a_volume() -> None:
    services = _compose()["services"]
    assert "minio" in services and services["minio"]["command"][0] == "server"
    assert "mc mb --ignore-existing rff/rff-artifacts" in " ".join(services["minio-init"]["entrypoint"])
    for name in ("api", "worker", "worker-short"):
        svc = services[name]
        assert svc["depends_on"]["minio-init"]["condition"] == "service_completed_successfully"
        assert not svc.get("volumes"), f"{name} must not share artifacts through a volume"
        env = {k: v.replace("${MINIO_ROOT_USER:-rff}", "rff").replace(
            "${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8+ characters)}", "minio-secret")
            for k, v in svc["environment"].items() if k.startswith("RFF_ARTIFACT") or k == "RFF_SCRATCH_DIR"}
        settings = Settings(_env_file=None, **{k.removeprefix("RFF_").lower(): v for k, v in env.items()})
        assert settings.artifact_url == "s3://rff-artifacts/artifacts"
        assert settings.artifact_storage_options == {"endpoint_url": "http://minio:9000", "key": "rff",
                                                     "secret": "minio-secret",
                                                     "client_kwargs": {"region_name": "us-east-1"}}
        assert str(settings.resolved_scratch_dir) == "/data/scratch"


def test_dockerfile_pins_torch_before_the_project_and_installs_the_wheel() -> None:
    text = (ROOT / "Dockerfile").read_text()
    build, final = text.split("\nFROM ", 2)[1:]  # the wheel stage, the image
    for package in ("rff_core", "service", "worker"):  # what tests/service/test_packaging.py copies and builds
        assert f"COPY {package} {package}" in build and f"COPY {package}" not in final
    assert "pip wheel --no-deps" in build and "migrations" not in text.replace("service/migrations", "")
    install = 'pip install "$(ls /wheels/rff-*.whl)[core,service,worker,monitoring]"'
    assert final.index("torch==2.13.0") < final.index(install)  # a non-editable install of the wheel
    assert " -e " not in text and "pip install ." not in text
