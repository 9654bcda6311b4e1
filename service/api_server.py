"""The API's server processes: one uvicorn server per process, each accepting on its own ``SO_REUSEPORT``
listener, under a supervisor that restarts a process that dies.

**Why not ``uvicorn --workers``.** uvicorn binds one socket in its supervisor and hands it to every worker: all
of them share one accept queue, and the worker that wakes first accepts every connection waiting (asyncio takes
up to the backlog per wake-up). Clients that hold long-lived keep-alive connections — an HTTP client's pool, a
proxy's upstream pool, ``wrk`` — end up mostly on one process: 30, 26 and 23 of 32 connections over three runs
of benchmarks/api_load.py with 2 workers. That process saturates its core (its event loop, intake and audit
chainer share one GIL) while the other idles, and its queue sets the latency of most requests.

**What this does.** Each server process binds its own listener into one ``SO_REUSEPORT`` group (Linux 3.9+),
and the kernel spreads new connections over the group's listeners by a hash of their addresses: each process gets
a share of the connections by chance rather than by who woke first (13/19, 16/16, 14/18 of 32 over three runs
like the ones above; throughput 608 → 920, 624 → 837 and 708 → 898 req/s, each pair back to back). A hash still
splits unevenly often enough (12/20 or worse one time in five), so each process also sheds the connections it
holds beyond its fair share (:class:`Rebalancer`): they close after their current response and reconnect, and
the split settles at 16/16 within a second.

**The audit chain.** With several processes the parent chains the audit outbox for all of them (an
:class:`service.audit_chainer.AuditChainer` thread polling every ``audit_chain_poll_s``) and their own chainers are
off (``RFF_API_AUDIT_CHAINER=false``): a chainer in each server process hashed its rounds under the same
interpreter lock as the requests. With 2 processes under benchmarks/api_load.py's POST load (24 connections),
moving it here took 484/501/531 to 524/531/572 req/s, three interleaved pairs. Events are chained within about
``audit_chain_poll_s + audit_chain_min_interval_s`` of their commit (every reader of the chain chains what is
pending first), and a last round after the servers stopped chains what they left.

**Supervision.** The parent imports nothing of the app but the chainer; it starts ``workers`` processes
(``spawn``: each a fresh interpreter), and waits until every one has finished its startup (its lifespan ran and its
listener accepts) before it says ``ready``. Settings that cannot run (a placeholder secret in production) are
refused by the parent before any process starts. A process that dies after its startup is restarted, at most once
per ``restart_delay_s`` per slot; its listener left the group when it died, so meanwhile the others take every new
connection (its own open connections and the ones waiting in its accept queue are lost with it, as with any
crashed worker). A process that dies *before* finishing its startup (an app that cannot start) would die again: the
supervisor stops the others and exits with status 1. SIGTERM or SIGINT stops every process gracefully (uvicorn's
shutdown: in-flight requests finish, the lifespan's shutdown drains the intake) and the supervisor exits 0 after
its chainer's last round.

Before starting anything the parent binds the address *without* ``SO_REUSEPORT``: if something already listens
there — another program, or another ``rff-service api`` (with ``SO_REUSEPORT``, a second server of the same user
would otherwise silently join the group and take half the connections) — it refuses at once. Port 0 is refused
(every process would get a port of its own).

``--listener shared`` (or ``workers == 1``, or a platform without ``SO_REUSEPORT``) runs uvicorn's own model,
``uvicorn.run(..., workers=N)``.

    rff-service api [--host 127.0.0.1] [--port 8000] [--workers 2] [--listener reuseport|shared]
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import multiprocessing
import os
import signal
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.context import SpawnProcess
from multiprocessing.synchronize import Event as EventType
from pathlib import Path
from typing import Any

__all__ = ["APP", "ServerOptions", "Supervisor", "listening_sockets", "main", "reuseport_available",
           "reuseport_socket", "server_processes", "sockets_by_process"]

APP = "service.api.app:create_app"
"""The app factory every server process serves."""

LISTENERS = ("reuseport", "shared")

CHAINER_ENV = "RFF_API_AUDIT_CHAINER"
"""The setting (``Settings.api_audit_chainer``) that turns a server process's own audit chainer off."""

log = logging.getLogger("rff.api_server")


def reuseport_available() -> bool:
    """Whether this platform balances connections over a ``SO_REUSEPORT`` group (Linux; BSDs only share)."""
    return sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT")


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def reuseport_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``(host, port)`` with ``SO_REUSEPORT``: listening, it joins the port's group."""
    sock = socket.socket(_family(host), socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def _check_free(host: str, port: int) -> None:
    """Refuse an address something already listens on (a bind without ``SO_REUSEPORT`` fails there)."""
    if port == 0:
        raise ValueError("port 0 cannot be shared by several server processes (each would get its own port); name "
                         "a port, or run one worker")
    probe = socket.socket(_family(host), socket.SOCK_STREAM)
    try:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT leftovers are no obstacle
        probe.bind((host, port))
    except OSError as exc:
        raise OSError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror} (is another server running "
                                 "there?)") from None
    finally:
        probe.close()


_TCP_STATES = {"established": "01", "listen": "0A"}


def _tcp_inodes(port: int, state: str) -> list[int]:
    """Inodes of the TCP sockets in ``state`` whose local port is ``port``, from ``/proc/net/tcp{,6}`` (Linux)."""
    code = _TCP_STATES[state]
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[3] == code and int(cols[1].rsplit(":", 1)[1], 16) == port:
                out.append(int(cols[9]))
    return out


def listening_sockets(port: int) -> int:
    """How many TCP sockets listen on ``port`` (all addresses; Linux)."""
    return len(_tcp_inodes(port, "listen"))


def sockets_by_process(port: int, pids: Sequence[int], state: str = "established") -> dict[int, int]:
    """How many of the TCP sockets on local port ``port`` in ``state`` (``established``: the servers' ends of
    connections; ``listen``) each of ``pids`` holds (Linux; a process that is gone holds none)."""
    inodes = set(_tcp_inodes(port, state))
    counts = {}
    for pid in pids:
        held = 0
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
        except OSError:
            fds = []
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            held += target.startswith("socket:[") and int(target[8:-1]) in inodes
        counts[pid] = held
    return counts


def server_processes(pid: int) -> list[int]:
    """The server processes a supervisor ``pid`` spawned (``rff-service api``, or uvicorn's ``--workers``): its
    children started by ``multiprocessing``'s spawn, not its resource tracker (Linux)."""
    children = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:  # gone meanwhile
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            children.append(int(entry.name))
    return sorted(children)


@dataclass(frozen=True)
class ServerOptions:
    """What each server process runs (picklable: it crosses into spawned processes)."""

    host: str = "127.0.0.1"
    port: int = 8000
    log_level: str = "warning"
    access_log: bool = True
    app: str = APP
    factory: bool = True
    rebalance: bool = True
    """Each process sheds the connections it holds beyond its fair share (:class:`Rebalancer`)."""

    def uvicorn_kwargs(self) -> dict[str, Any]:
        return {"log_level": self.log_level, "access_log": self.access_log, "factory": self.factory}


class Rebalancer:
    """Keeps each server process at its fair share of the open connections.

    The hash spreads connections by chance: 32 connections over 2 listeners split 16/16 only one time in seven,
    and 12/20 or worse one time in five. Long-lived connections keep that split for their whole life. So every
    process publishes how many connections it holds (``counts``, shared memory, one slot per process; -1 while a
    slot's process is not serving yet, so a restart does not send connections away to a listener that is not
    there) and, on each of uvicorn's ticks (10 a second), marks the ones it holds beyond ``ceil(total / serving
    processes)`` to close after their current response — uvicorn then sends ``Connection: close``, the client
    reconnects, and the kernel hashes the new connection afresh. Only a connection whose current request has not
    been answered yet is marked (an idle one might be carrying a request that has not arrived), so no request is
    ever refused or lost; an overloaded process sheds a share at each tick until the split is even.

    It reads uvicorn's per-connection state (``Server.server_state.connections``, each HTTP protocol's ``cycle``
    with ``response_started`` and ``keep_alive``: what uvicorn's own graceful shutdown uses), not a public API. A
    uvicorn without them turns rebalancing off with a logged error, and the test on real processes
    (tests/service/test_api_server.py) fails, rather than the server.
    """

    def __init__(self, counts: Any, slot: int) -> None:
        self.counts = counts
        self.slot = slot
        self.retiring: set[Any] = set()
        self.shed = 0
        self.enabled = True

    def tick(self, connections: set[Any]) -> int:
        """Publish this process's count and mark its excess; returns how many connections it marked now."""
        if not self.enabled:
            return 0
        try:
            return self._tick(connections)
        except AttributeError:  # a uvicorn whose connections look otherwise: serve on, unbalanced
            log.exception("connection rebalancing is off: this uvicorn's connection state is not what it expects")
            self.enabled = False
            return 0

    def _tick(self, connections: set[Any]) -> int:
        self.retiring &= connections  # those closed since are gone
        mine = len(connections)
        self.counts[self.slot] = mine
        serving = [c for c in self.counts[:] if c >= 0]  # a slot starting or restarting reads -1: no share
        fair = -(-sum(serving) // len(serving))
        excess = mine - fair - len(self.retiring)
        marked = 0
        for conn in connections:
            if marked >= excess:
                break
            cycle = getattr(conn, "cycle", None)
            if conn in self.retiring or cycle is None or cycle.response_started or not cycle.keep_alive:
                continue
            cycle.keep_alive = False  # what uvicorn's graceful shutdown does: close after this response
            self.retiring.add(conn)
            marked += 1
        self.shed += marked
        return marked


def _serve(options: ServerOptions, ready: EventType, counts: Any, slot: int, parent: int) -> None:
    """One server process: its own listener, uvicorn on it; ``ready`` is set once its startup is done. SIGTERM
    (uvicorn's graceful shutdown) when the supervisor ``parent`` dies, however it dies: a killed supervisor
    leaves no server holding the port."""
    import uvicorn

    from service.children import set_parent_death_signal

    set_parent_death_signal(signal.SIGTERM, parent=parent)
    rebalancer = Rebalancer(counts, slot) if options.rebalance else None

    class _Server(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            if self.started:  # False when the lifespan's startup failed: the server is about to exit
                ready.set()

        async def on_tick(self, counter: int) -> bool:
            if rebalancer is not None and self.started:
                rebalancer.tick(self.server_state.connections)
            return await super().on_tick(counter)

    sock = reuseport_socket(options.host, options.port)
    server = _Server(uvicorn.Config(options.app, **options.uvicorn_kwargs()))
    server.run(sockets=[sock])
    # uvicorn returns (does not raise) when startup fails; the supervisor tells that from a crash by `ready`.
    sys.exit(0 if server.started else 3)


@dataclass
class _Slot:
    process: SpawnProcess
    ready: EventType
    started_at: float = field(default_factory=time.monotonic)


class Supervisor:
    """``workers`` server processes on ``options``' address; :meth:`run` until SIGTERM/SIGINT (see module doc)."""

    def __init__(self, options: ServerOptions, workers: int, *, restart_delay_s: float = 1.0,
                 startup_timeout_s: float = 120.0, stop_timeout_s: float = 30.0) -> None:
        if workers < 1:
            raise ValueError("workers must be at least 1")
        self.options = options
        self.workers = workers
        self.restart_delay_s = restart_delay_s
        self.startup_timeout_s = startup_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self._context = multiprocessing.get_context("spawn")
        self._counts = self._context.Array("i", workers, lock=False)  # connections per slot (Rebalancer)
        self._slots: list[_Slot] = []
        self._stopping = False

    def _start(self, slot: int) -> _Slot:
        ready = self._context.Event()
        self._counts[slot] = -1  # not serving until its first tick
        process = self._context.Process(target=_serve, args=(self.options, ready, self._counts, slot, os.getpid()),
                                        name=f"rff-api-{slot}", daemon=False)
        process.start()
        return _Slot(process, ready)

    def _stop_all(self) -> None:
        for slot in self._slots:
            if slot.process.is_alive():
                slot.process.terminate()  # SIGTERM: uvicorn's graceful shutdown
        deadline = time.monotonic() + self.stop_timeout_s
        for slot in self._slots:
            slot.process.join(max(0.1, deadline - time.monotonic()))
            if slot.process.is_alive():
                log.warning("server process %s did not stop in %.0f s; killing it", slot.process.pid,
                            self.stop_timeout_s)
                slot.process.kill()
                slot.process.join()

    def _on_signal(self, *_: object) -> None:
        self._stopping = True

    def run(self) -> int:
        """Start, supervise, stop; the exit status (0 after a signal, 1 when a process failed to start)."""
        o = self.options
        _check_free(o.host, o.port)
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            self._slots = [self._start(i) for i in range(self.workers)]
            return self._supervise()
        finally:
            self._stop_all()
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _supervise(self) -> int:
        o = self.options
        announced = False
        while not self._stopping:
            for i, slot in enumerate(self._slots):
                if slot.process.is_alive():
                    continue
                slot.process.join()
                self._counts[i] = -1  # its connections died with it; no share until its successor serves
                if not slot.ready.is_set():
                    print(f"rff-service api: a server process failed to start (exit {slot.process.exitcode}); "
                          "stopping", file=sys.stderr, flush=True)
                    return 1
                wait = slot.started_at + self.restart_delay_s - time.monotonic()
                if wait > 0:  # a process dying at once after each start is not restarted in a tight loop
                    continue
                print(f"rff-service api: server process {slot.process.pid} exited with {slot.process.exitcode}; "
                      "restarting it", file=sys.stderr, flush=True)
                self._slots[i] = self._start(i)
            if not announced and all(s.ready.is_set() for s in self._slots):
                announced = True
                print(f"rff-service api: ready, {self.workers} processes on http://{o.host}:{o.port} "
                      "(SO_REUSEPORT)", flush=True)
            waiting = [s for s in self._slots if not s.ready.is_set()]
            if any(time.monotonic() - s.started_at > self.startup_timeout_s for s in waiting):
                print(f"rff-service api: a server process did not start within {self.startup_timeout_s:.0f} s; "
                      "stopping", file=sys.stderr, flush=True)
                return 1
            time.sleep(0.1)
        return 0


@contextlib.contextmanager
def chaining_here() -> Iterator[None]:
    """While the block runs, this process chains the audit outbox (an :class:`service.audit_chainer.AuditChainer`
    thread, polling every ``audit_chain_poll_s``) and the server processes it spawns do not
    (``RFF_API_AUDIT_CHAINER=false`` in their environment). After the block — the servers stopped, their intakes
    drained — a last round chains what they left."""
    from service.audit_chainer import AuditChainer
    from service.settings import Settings

    chainer = AuditChainer(Settings())  # invalid settings fail here, before any server starts
    previous = os.environ.get(CHAINER_ENV)
    os.environ[CHAINER_ENV] = "false"  # inherited by the spawned processes
    chainer.start()
    try:
        yield
    finally:
        chainer.stop()
        if previous is None:
            os.environ.pop(CHAINER_ENV, None)
        else:
            os.environ[CHAINER_ENV] = previous


def serve_api(options: ServerOptions, workers: int, listener: str = "reuseport") -> int:
    """Serve the API with ``workers`` processes; ``listener``: ``reuseport`` (this module) or ``shared``
    (uvicorn's ``--workers``, also what one worker or a platform without ``SO_REUSEPORT`` gets). With several,
    this process chains the audit outbox for all of them (:func:`chaining_here`)."""
    if listener not in LISTENERS:
        raise ValueError(f"listener must be one of {', '.join(LISTENERS)}, not {listener!r}")
    if workers == 1:
        return _uvicorn(options, workers)
    with chaining_here():
        if listener == "reuseport" and reuseport_available():
            return Supervisor(options, workers).run()
        return _uvicorn(options, workers)


def _uvicorn(options: ServerOptions, workers: int) -> int:
    import uvicorn

    uvicorn.run(options.app, host=options.host, port=options.port, workers=workers, **options.uvicorn_kwargs())
    return 0


def _at_least_one(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"at least 1 server process, not {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=_at_least_one, default=1, help="server processes")
    p.add_argument("--listener", choices=LISTENERS, default="reuseport",
                   help="reuseport: a listener per process, connections spread by the kernel (Linux); shared: "
                        "uvicorn's one socket for all")
    p.add_argument("--no-rebalance", action="store_true",
                   help="reuseport: leave the kernel's split of connections as it falls (no shedding of a process's "
                        "excess)")
    p.add_argument("--log-level", default="warning")
    p.add_argument("--no-access-log", action="store_true")


def run_from_args(args: argparse.Namespace) -> int:
    options = ServerOptions(host=args.host, port=args.port, log_level=args.log_level,
                            access_log=not args.no_access_log, rebalance=not args.no_rebalance)
    try:
        return serve_api(options, args.workers, args.listener)
    except (OSError, ValueError) as exc:
        print(f"rff-service api: {exc}", file=sys.stderr)
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rff-service api", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
