"""``rff serve`` and ``rff service-demo`` leave nothing running when they die, however they die (real processes).

- SIGKILL of ``rff serve`` (which runs no clean-up code): its API and worker processes — every descendant — are
  gone within seconds (the kernel's parent-death signal), the port is free, and a restart on the same data
  directory serves; a second supervisor on a directory whose supervisor lives is refused with a message.
- A child that outlived a dead supervisor anyway is stopped by the next ``rff serve`` on that directory, and a
  recorded pid that now belongs to another process (another start time) is left alone.
- SIGTERM or SIGKILL of ``rff service-demo``: the service it started, and everything under it, stops with it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_support import free_port

from service.children import AlreadyRunning, SupervisorState, process_start_time
from service.serve import stop_process_groups, wait_ready

pytestmark = pytest.mark.slow


def _env(data_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({"RFF_DATA_DIR": str(data_dir), "RFF_ENV": "development", "RFF_WORKER_THREADS": "1",
                "RFF_DEVICE": "cpu", "PYTHONUNBUFFERED": "1"})
    return env


def _stat(pid: int) -> tuple[int, str] | None:
    try:
        _, tail = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)
    except OSError:
        return None
    return int(tail.split()[1]), tail.split()[0]


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, grandchildren, …), from /proc."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None and st[1] != "Z":
                parents.setdefault(st[0], []).append(int(entry.name))
    out, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive(pids: set[int], starts: dict[int, int | None]) -> set[int]:
    return {p for p in pids if process_start_time(p) is not None and process_start_time(p) == starts[p]}


def _wait_gone(pids: set[int], timeout_s: float) -> dict[int, str]:
    """Waits until none of ``pids`` runs (a zombie holds nothing); returns those still running, with their
    command lines."""
    starts = {p: process_start_time(p) for p in pids}
    deadline = time.monotonic() + timeout_s
    while _alive(pids, starts) and time.monotonic() < deadline:
        time.sleep(0.1)
    return {p: _cmdline(p) for p in _alive(pids, starts)}


def _wait_for_worker_pool(pid: int, timeout_s: float = 120) -> set[int]:
    """The supervisor's descendants once the Celery worker has forked its pool (the whole tree is up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tree = _descendants(pid)
        celery = [p for p in tree if "celery" in _cmdline(p)]
        if any(_descendants(c) for c in celery):
            return tree
        time.sleep(0.3)
    pytest.fail(f"the worker of {pid} did not start its pool: {[_cmdline(p) for p in _descendants(pid)]}")


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _serve(data_dir: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    """``rff serve`` with its stderr (and its children's) in ``<data_dir>.<port>.log`` (a file: a pipe nobody
    reads would fill and block them)."""
    log = data_dir.parent / f"{data_dir.name}.{port}.log"
    with log.open("ab") as fh:
        return subprocess.Popen([sys.executable, "-m", "service.serve", "serve", "--port", str(port), *extra],
                                env=_env(data_dir), start_new_session=True, stdout=subprocess.DEVNULL, stderr=fh)


def _log(data_dir: Path, proc: subprocess.Popen[bytes]) -> str:
    port = proc.args[proc.args.index("--port") + 1]  # type: ignore[union-attr]
    return (data_dir.parent / f"{data_dir.name}.{port}.log").read_text(errors="replace")


def test_sigkill_of_rff_serve_takes_its_children_and_a_restart_serves(tmp_path: Path) -> None:
    data, port = tmp_path / "svc", free_port()
    first = _serve(data, port)
    try:
        wait_ready(f"http://127.0.0.1:{port}", first, 120)
        tree = _wait_for_worker_pool(first.pid)
        assert len(tree) >= 3, [_cmdline(p) for p in tree]  # the API, the Celery worker and its pool process
        # A second supervisor on the same data directory while the first lives: refused, with who holds it.
        second = _serve(data, free_port())
        assert second.wait(120) == 1
        assert f"another supervisor (pid {first.pid})" in _log(data, second), _log(data, second)[-2000:]

        first.kill()
        first.wait()
        left = _wait_gone(tree, 20)
        assert not left, f"still running after SIGKILL of rff serve: {left}"
        assert _port_free(port)
    finally:
        stop_process_groups([first], 5)

    again = _serve(data, port)
    try:
        wait_ready(f"http://127.0.0.1:{port}", again, 120)
        tree = _wait_for_worker_pool(again.pid)
        again.send_signal(signal.SIGTERM)
        assert again.wait(60) == 0
        assert not _wait_gone(tree, 5)
        assert not (data / "serve.json").exists()
    finally:
        stop_process_groups([again], 5)


_LEFT_BEHIND = """
import subprocess, sys, time
from pathlib import Path
from service.children import SupervisorState
state = SupervisorState(Path(sys.argv[1]))
state.acquire()
# Children that do not die with this process (their own sessions, no parent-death signal): what a supervisor
# leaves when they outlive it, e.g. a worker still finishing its job in a warm shutdown.
kids = [subprocess.Popen(["sleep", "300"], start_new_session=True) for _ in range(2)]
state.record(kids)
print(" ".join(str(k.pid) for k in kids), flush=True)
time.sleep(300)
"""


def test_a_restart_stops_what_a_dead_supervisor_left_running(tmp_path: Path) -> None:
    data, port = tmp_path / "svc", free_port()
    dead = subprocess.Popen([sys.executable, "-c", _LEFT_BEHIND, str(data)], stdout=subprocess.PIPE,
                            start_new_session=True)
    orphan = decoy = 0
    again = None
    try:
        orphan, decoy = map(int, dead.stdout.readline().split())  # type: ignore[union-attr]
        dead.kill()
        dead.wait()
        # The decoy's record no longer matches it (as if its pid had been reused by another program).
        doc = json.loads((data / "serve.json").read_text())
        for child in doc["children"]:
            if child["pid"] == decoy:
                child["start"] -= 1
        (data / "serve.json").write_text(json.dumps(doc))
        assert process_start_time(orphan) is not None

        again = _serve(data, port, "--no-worker")
        wait_ready(f"http://127.0.0.1:{port}", again, 120)
        assert process_start_time(orphan) is None, "the left-over child of the dead supervisor still runs"
        assert process_start_time(decoy) is not None, "a process the record no longer describes was signalled"
        again.send_signal(signal.SIGTERM)
        assert again.wait(60) == 0
        assert f"stopped pid {orphan}" in _log(data, again)
    finally:
        if again is not None:
            stop_process_groups([again], 5)
        for pid in (orphan, decoy):
            if pid and process_start_time(pid) is not None:
                os.kill(pid, signal.SIGKILL)
        stop_process_groups([dead], 1)


def test_a_live_lock_holder_is_never_cleaned_up(tmp_path: Path) -> None:
    state = SupervisorState(tmp_path)
    state.acquire()
    try:
        kid = subprocess.Popen(["sleep", "60"])
        state.record([kid])
        with pytest.raises(AlreadyRunning, match=f"pid {os.getpid()}"):
            SupervisorState(tmp_path).acquire()
        assert kid.poll() is None and (tmp_path / "serve.json").exists()
    finally:
        kid.kill()
        kid.wait()
        state.release()
    assert not (tmp_path / "serve.json").exists()
    SupervisorState(tmp_path).acquire()  # free once released


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_the_death_of_service_demo_stops_the_service_it_started(tmp_path: Path, sig: signal.Signals) -> None:
    port, log = free_port(), tmp_path / "demo.log"
    env = _env(tmp_path / "unused")
    with log.open("wb") as fh:  # a file, not a pipe: a pipe nobody reads would block the demo's progress bars
        demo = subprocess.Popen([sys.executable, "-m", "service.serve", "service-demo", "--out",
                                 str(tmp_path / "demo"), "--port", str(port), "--train-steps", "10"], env=env,
                                start_new_session=True, stdout=fh, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 180
        # [3/6]: the service is up and a key was made; the behaviour-data collection starts
        while b"\n[3/6]" not in log.read_bytes():
            if demo.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the demo did not reach step 3: {log.read_text(errors='replace')[-3000:]}")
            time.sleep(0.3)
        tree = _wait_for_worker_pool(demo.pid)
        demo.send_signal(sig)
        demo.wait(120)
        # SIGTERM unwinds the demo (its `finally` stops the service); SIGKILL leaves it to the kernel's
        # parent-death signal, which makes `rff serve` stop its own children.
        expected = 128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGKILL
        assert demo.returncode == expected, log.read_text(errors="replace")[-3000:]
        left = _wait_gone(tree, 5 if sig == signal.SIGTERM else 40)
        assert not left, f"still running after {sig.name} of rff service-demo: {left}"
        assert _port_free(port)
    finally:
        stop_process_groups([demo], 5)
