"""The consumer app's reliability settings, and the prefork rules: the parent imports no torch, and a forked child
gets fresh DB engines and its torch thread count from ``worker_process_init``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from worker_harness import ROOT, settings_env

from service.queue import RUN_JOB_TASK, SWEEP_TASK, WEBHOOKS_TASK
from service.settings import Settings
from worker.app import consumer_config


def _run(code: str, env: dict[str, str]) -> dict:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("RFF_", "OMP_", "MKL_"))}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**base, **env}, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_consumer_config_sets_every_reliability_option(tmp_path: Path) -> None:
    settings = Settings(env="test", data_dir=tmp_path, broker_url="redis://127.0.0.1:6379/15",
                        job_time_limit_s=1000, sweep_interval_s=7, long_queue="jobs.long", short_queue="jobs.short",
                        webhook_dispatch_interval_s=1.5)
    config = consumer_config(settings)
    assert config["task_acks_late"] is True and config["worker_prefetch_multiplier"] == 1
    assert config["task_reject_on_worker_lost"] is False
    assert config["worker_cancel_long_running_tasks_on_connection_loss"] is True
    assert (config["task_time_limit"], config["task_soft_time_limit"]) == (1000, 950)
    assert config["broker_transport_options"]["visibility_timeout"] > config["task_time_limit"]
    assert config["task_routes"] == {RUN_JOB_TASK: {"queue": "jobs.long"}, SWEEP_TASK: {"queue": "jobs.short"},
                                     WEBHOOKS_TASK: {"queue": "jobs.short"}}
    assert [(q.name, q.exchange.name, q.routing_key) for q in config["task_queues"]] == [
        ("jobs.long", "jobs.long", "jobs.long"), ("jobs.short", "jobs.short", "jobs.short")]
    assert config["beat_schedule"] == {
        "rff-sweep": {"task": SWEEP_TASK, "schedule": 7.0, "options": {"queue": "jobs.short", "expires": 7.0}},
        "rff-deliver-webhooks": {"task": WEBHOOKS_TASK, "schedule": 1.5,
                                 "options": {"queue": "jobs.short", "expires": 1.5}}}


def test_worker_parent_imports_no_torch(tmp_path: Path) -> None:
    settings = Settings(env="test", data_dir=tmp_path, broker_url="redis://127.0.0.1:6379/15", job_time_limit_s=100)
    out = _run(
        "import json, sys\n"
        "import worker.app, worker.tasks, worker.sweeper\n"
        "app = worker.app.app\n"
        "print(json.dumps({'torch': 'torch' in sys.modules, 'tasks': sorted(t for t in app.tasks if "
        "t.startswith('rff.')), 'acks_late': app.conf.task_acks_late, 'soft': app.conf.task_soft_time_limit}))",
        settings_env(settings))
    assert out == {"torch": False, "tasks": ["rff.deliver_webhooks", "rff.run_job", "rff.sweep"], "acks_late": True,
                   "soft": 95}


def test_worker_process_init_in_a_forked_child(tmp_path: Path) -> None:
    settings = Settings(env="test", data_dir=tmp_path, worker_threads=1)
    # The parent opens a database engine and forks, as prefork does; the child runs the signal's handlers.
    out = _run(
        "import json, os\n"
        "from celery.signals import worker_process_init\n"
        "import worker.app\n"
        "from service import db\n"
        "from service.settings import get_settings\n"
        "db.get_engine(get_settings())\n"
        "r, w = os.pipe()\n"
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    inherited = len(db._engines)\n"
        "    worker_process_init.send(sender=None)\n"
        "    import torch\n"
        "    os.write(w, json.dumps({'inherited': inherited, 'after': len(db._engines), 'threads': "
        "torch.get_num_threads(), 'omp': os.environ.get('OMP_NUM_THREADS')}).encode())\n"
        "    os._exit(0)\n"
        "os.close(w)\n"
        "os.waitpid(pid, 0)\n"
        "print(os.read(r, 10000).decode())\n",
        settings_env(settings))
    assert out == {"inherited": 1, "after": 0, "threads": 1, "omp": "1"}
