"""Child processes that cannot outlive the process that started them, and the state a supervisor leaves behind.

``rff serve`` (and ``rff service-demo``, which runs ``rff serve``) start long-lived children: the API server, a
Celery worker. A supervisor killed with SIGKILL runs no clean-up code, so the children must not depend on it:

- :func:`spawn` starts each child in a process group of its own (the supervisor stops a child together with
  whatever it forked: Celery's pool, uvicorn's processes) and, on Linux, sets ``PR_SET_PDEATHSIG`` in the child
  between ``fork`` and ``exec`` (``prctl`` through ctypes): the kernel sends the child a signal (SIGTERM: the
  child's own graceful shutdown) when the supervisor dies, however it dies. The signal survives ``exec``.
- :class:`SupervisorState` is a lock file plus a JSON record of the children (pid, process group, start time) in
  the supervisor's data directory. A second supervisor on the same directory while the first lives is refused
  (the ``flock`` is held); once the first is dead the lock is free, and any recorded child still running — one
  that outlived the death signal, e.g. a worker finishing its job in a warm shutdown — is stopped (its whole
  process group) before the new one starts, instead of the restart failing on a port or a queue still held.
  A recorded pid is only signalled while its start time matches, so a reused pid is never touched.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

__all__ = ["AlreadyRunning", "SupervisorState", "process_start_time", "set_parent_death_signal", "spawn",
           "stop_process_groups"]

_PR_SET_PDEATHSIG = 1


def _prctl() -> Any:
    """libc's ``prctl`` (Linux), looked up before any fork so the child only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    return ctypes.CDLL(None, use_errno=True).prctl


def set_parent_death_signal(sig: int = signal.SIGTERM, *, parent: int | None = None) -> bool:
    """Linux: have the kernel send ``sig`` to this process when its parent dies; False elsewhere. With ``parent``
    (the pid the caller expects as its parent), a parent that died before the call is caught too: the process
    sends itself ``sig`` at once."""
    prctl = _prctl()
    if prctl is None:
        return False
    if prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(err)}")
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)
    return True


def spawn(cmd: Sequence[str], *, death_signal: int = signal.SIGTERM, **popen: Any) -> subprocess.Popen[bytes]:
    """``subprocess.Popen(cmd, **popen)`` as the leader of a new process group, receiving ``death_signal`` when
    this process dies (Linux; elsewhere only the process group)."""
    prctl, parent = _prctl(), os.getpid()

    def in_child() -> None:  # between fork and exec: no allocation-heavy work, no locks
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, int(death_signal), 0, 0, 0)
            if os.getppid() != parent:  # the parent died between fork and prctl
                os.kill(os.getpid(), death_signal)

    return subprocess.Popen(list(cmd), process_group=0, preexec_fn=in_child, **popen)


def stop_process_groups(procs: Sequence[subprocess.Popen[bytes]], grace_s: float = 30.0) -> None:
    """SIGTERM the process group of every child still running (a warm shutdown: Celery re-queues unacknowledged
    late-ack messages), wait up to ``grace_s`` for all of them together, then SIGKILL what is left."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def process_start_time(pid: int) -> int | None:
    """When ``pid`` started (clock ticks since boot, ``/proc/<pid>/stat`` field 22), or None if it is gone (or
    a zombie, which holds nothing any more)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] == "Z" else int(fields[19])


class AlreadyRunning(RuntimeError):
    """Another supervisor holds the state directory's lock."""


@dataclass(frozen=True)
class _Child:
    pid: int
    pgid: int
    start: int | None
    cmd: str


class SupervisorState:
    """``<directory>/<name>.lock`` (held with ``flock`` for the supervisor's life; the kernel releases it when the
    process dies) and ``<directory>/<name>.json`` (the supervisor's pid and its children)."""

    def __init__(self, directory: Path, name: str = "serve") -> None:
        self.directory = Path(directory)
        self.lock_path = self.directory / f"{name}.lock"
        self.state_path = self.directory / f"{name}.json"
        self._lock: IO[str] | None = None

    def acquire(self, *, grace_s: float = 30.0) -> list[str]:
        """Take the lock (AlreadyRunning if a live supervisor holds it) and stop what a dead one left running;
        returns a line per stopped child."""
        self.directory.mkdir(parents=True, exist_ok=True)
        lock = self.lock_path.open("a+")  # not inherited by children (Python's default): only we hold it
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            owner = self._read().get("pid", "?")
            raise AlreadyRunning(f"another supervisor (pid {owner}) is running on {self.directory}; stop it "
                                 "first, or use another data directory") from None
        self._lock = lock
        return self._stop_leftovers(grace_s)

    def record(self, procs: Sequence[subprocess.Popen[bytes]]) -> None:
        """Write the children (each the leader of its process group, as :func:`spawn` makes them)."""
        children = [{"pid": p.pid, "pgid": p.pid, "start": process_start_time(p.pid),
                     "cmd": " ".join(map(str, p.args))[:300]} for p in procs]  # type: ignore[arg-type]
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "children": children}, indent=1))
        os.replace(tmp, self.state_path)

    def release(self) -> None:
        """After the children stopped: forget them and free the lock."""
        self.state_path.unlink(missing_ok=True)
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _read(self) -> dict[str, Any]:
        try:
            doc = json.loads(self.state_path.read_text())
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def _stop_leftovers(self, grace_s: float) -> list[str]:
        left = []
        for entry in self._read().get("children", []):
            try:
                child = _Child(int(entry["pid"]), int(entry["pgid"]), entry.get("start"), str(entry.get("cmd", "")))
            except (KeyError, TypeError, ValueError):
                continue
            leader = process_start_time(child.pid)
            # Ours: the leader itself (same start time), or, the leader gone, its group's other members (a pid
            # is not reused while a process group of that number exists, so the group is still the one recorded).
            if (leader is not None and leader == child.start) or (leader is None and _group_members(child.pgid)):
                left.append(child)
        for child in left:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.pgid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while any(_group_members(c.pgid) for c in left) and time.monotonic() < deadline:
            time.sleep(0.1)
        for child in left:
            if _group_members(child.pgid):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(child.pgid, signal.SIGKILL)
        self.state_path.unlink(missing_ok=True)
        return [f"pid {c.pid} ({c.cmd[:80]})" for c in left]


def _group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid`` (Linux ``/proc``)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(entry.name))
    return out
