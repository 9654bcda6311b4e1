"""``rff-service api`` (service.api_server): every server process on its own SO_REUSEPORT listener, connections
spread over them, a crashed process restarted, a clean stop on SIGTERM, refusals before anything starts, and the
audit outbox chained by the parent for all of them.
Real processes on real sockets; the kernel's tables are read from /proc."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from service_support import free_port

from service.api_server import (
    Rebalancer,
    ServerOptions,
    Supervisor,
    listening_sockets,
    main,
    reuseport_socket,
    server_processes,
    sockets_by_process,
)

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_REUSEPORT balancing is Linux's")


@dataclass
class Served:
    proc: subprocess.Popen[str]
    port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def wait_processes(self, count: int, listeners: int | None = None, timeout_s: float = 90) -> list[int]:
        """The ``count`` server processes, once ``listeners`` (default ``count``) sockets listen and the API
        answers."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"the supervisor exited with {self.proc.returncode}"
            children = server_processes(self.proc.pid)
            if len(children) == count and listening_sockets(self.port) == (listeners or count):
                try:
                    if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                        return children
                except httpx.TransportError:
                    pass
            time.sleep(0.2)
        pytest.fail(f"{count} server processes did not come up on port {self.port}")


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    from service.serve import migrate
    from service.settings import Settings

    data = tmp_path / "svc"
    migrate(Settings(env="development", data_dir=data))
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    return {**env, "RFF_ENV": "development", "RFF_DATA_DIR": str(data), **extra}


def _start(tmp_path: Path, *args: str, **env: str) -> Served:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service.api_server", "--port", str(port), *args], cwd=ROOT,
                            env=_env(tmp_path, **env), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    return Served(proc, port)


def _stop(served: Served) -> tuple[int, str, str]:
    if served.proc.poll() is None:
        served.proc.send_signal(signal.SIGTERM)
    try:
        out, err = served.proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(served.proc.pid, signal.SIGKILL)
        out, err = served.proc.communicate()
    return served.proc.returncode, out, err


@pytest.fixture
def two_workers(tmp_path: Path) -> Iterator[Served]:
    served = _start(tmp_path, "--workers", "2")
    try:
        yield served
    finally:
        _stop(served)


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting to be reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _open_connections(port: int, count: int) -> list[socket.socket]:
    """``count`` keep-alive connections, each having been answered once (so each is accepted by a server)."""
    conns = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        conns.append(s)
    return conns


def test_each_process_has_its_own_listener_and_gets_connections(tmp_path: Path) -> None:
    # The kernel's split alone: with rebalancing, a connection answered while its process is over its share
    # would be closed after that answer.
    served = _start(tmp_path, "--workers", "2", "--no-rebalance")
    conns: list[socket.socket] = []
    try:
        children = served.wait_processes(2)
        assert listening_sockets(served.port) == 2
        # One listener each, not one shared.
        assert sorted(sockets_by_process(served.port, children, "listen").values()) == [1, 1]
        conns = _open_connections(served.port, 32)
        held = sockets_by_process(served.port, children)
        assert sum(held.values()) == 32
        assert min(held.values()) >= 1, held  # all 32 on one process by the hash: p = 2^-31
    finally:
        for s in conns:
            s.close()
        _stop(served)


def test_connections_are_rebalanced_to_an_even_split_without_failing_a_request(two_workers: Served) -> None:
    children = two_workers.wait_processes(2)
    stop = threading.Event()
    statuses: list[int] = []
    errors: list[BaseException] = []

    def client() -> None:  # one keep-alive connection, reopened by httpx whenever the server closes it
        with httpx.Client(base_url=two_workers.url, timeout=30, limits=httpx.Limits(max_connections=1)) as c:
            while not stop.is_set():
                try:
                    statuses.append(c.get("/healthz").status_code)
                except httpx.HTTPError as exc:
                    errors.append(exc)

    threads = [threading.Thread(target=client) for _ in range(32)]
    for t in threads:
        t.start()
    try:
        deadline, split = time.monotonic() + 30, None
        while time.monotonic() < deadline:
            split = sorted(sockets_by_process(two_workers.port, children).values())
            if split == [16, 16]:
                break
            time.sleep(0.2)
        # The hash alone gives 16/16 one time in seven; shedding makes it the rule.
        assert split == [16, 16]
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert errors == [] and statuses and set(statuses) == {200}


def test_rebalancer_marks_only_the_excess_and_only_unanswered_requests() -> None:
    class Cycle:
        def __init__(self, started: bool) -> None:
            self.response_started, self.keep_alive = started, True

    class Conn:
        def __init__(self, started: bool = False) -> None:
            self.cycle = Cycle(started)

    counts = [0, 7]  # slot 1 (the other process) holds 7
    answered = {Conn(started=True) for _ in range(5)}
    mine = answered | {Conn() for _ in range(20)}
    rebalancer = Rebalancer(counts, 0)
    assert rebalancer.tick(mine) == 9  # 25 of 32: fair share 16
    assert counts == [25, 7]
    closing = {c for c in mine if not c.cycle.keep_alive}
    assert len(closing) == 9 and not closing & answered  # a response already under way is left alone
    assert rebalancer.tick(mine) == 0  # those 9 are still on their way out
    mine -= closing
    mine |= {Conn() for _ in range(4)}  # 4 of the 9 came back here by the hash, 5 went to the other
    counts[1] = 12
    assert rebalancer.tick(mine) == 4 and rebalancer.shed == 13  # 20 of 32 now
    mine = {c for c in mine if c.cycle.keep_alive}
    counts[1] = 16
    assert len(mine) == 16 and rebalancer.tick(mine) == 0  # at its share: nothing to shed


def test_rebalancer_gives_no_share_to_a_process_not_serving_yet() -> None:
    class Cycle:
        response_started, keep_alive = False, True

    class Conn:
        def __init__(self) -> None:
            self.cycle = Cycle()

    counts = [0, -1, 10]  # slot 1 is restarting; slot 2 serves 10
    mine = {Conn() for _ in range(22)}
    rebalancer = Rebalancer(counts, 0)
    assert rebalancer.tick(mine) == 6  # 32 over the 2 serving: 16 each, not ceil(32 / 3) = 11
    assert counts == [22, -1, 10]


def test_rebalancer_turns_itself_off_on_connections_it_does_not_know(caplog: pytest.LogCaptureFixture) -> None:
    class Cycle:  # a uvicorn that renamed response_started
        keep_alive = True

    class Conn:
        cycle = Cycle()

    rebalancer = Rebalancer([0, 0], 0)
    with caplog.at_level("ERROR", logger="rff.api_server"):
        assert rebalancer.tick({Conn() for _ in range(4)}) == 0
    assert not rebalancer.enabled and "rebalancing is off" in caplog.text
    assert rebalancer.tick({Conn()}) == 0  # and stays off, quietly
    assert caplog.text.count("rebalancing is off") == 1


def test_shared_listener_is_uvicorns_one_socket(tmp_path: Path) -> None:
    served = _start(tmp_path, "--workers", "2", "--listener", "shared")
    try:
        children = served.wait_processes(2, listeners=1)
        assert listening_sockets(served.port) == 1
        assert sockets_by_process(served.port, children, "listen") == {pid: 1 for pid in children}  # the same one
    finally:
        _stop(served)


def test_a_crashed_process_is_restarted_and_the_other_keeps_serving(two_workers: Served) -> None:
    first, second = two_workers.wait_processes(2)
    os.kill(first, signal.SIGKILL)
    while _alive(first):  # its listener closes as it dies
        time.sleep(0.01)
    for _ in range(20):  # its listener left the group with it: new connections go to the other
        assert httpx.get(f"{two_workers.url}/healthz", timeout=10).status_code == 200
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        children = server_processes(two_workers.proc.pid)
        if len(children) == 2 and first not in children and listening_sockets(two_workers.port) == 2:
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"the killed process was not replaced: {server_processes(two_workers.proc.pid)}")
    assert second in children
    code, _, err = _stop(two_workers)
    assert code == 0
    assert f"server process {first} exited with -9; restarting it" in err


def test_sigterm_stops_every_process_and_exits_zero(two_workers: Served) -> None:
    children = two_workers.wait_processes(2)
    code, out, _ = _stop(two_workers)
    assert code == 0
    assert f"ready, 2 processes on http://127.0.0.1:{two_workers.port}" in out
    assert not any(Path(f"/proc/{pid}").exists() for pid in children)
    assert listening_sockets(two_workers.port) == 0


def test_settings_that_cannot_run_are_refused_before_any_process_starts(tmp_path: Path) -> None:
    # In production the settings refuse the development default secret (settings.py); the parent, which chains
    # the audit log for its processes, reads them first.
    served = _start(tmp_path, "--workers", "2", RFF_ENV="production")
    out, err = served.proc.communicate(timeout=90)
    assert served.proc.returncode == 1
    assert "RFF_SECRET_KEY is a placeholder" in err and "ready" not in out


def test_a_process_that_cannot_start_stops_the_supervisor(capsys: pytest.CaptureFixture[str]) -> None:
    # An app that cannot be loaded fails in every process the same way: restarting would only loop.
    options = ServerOptions(port=free_port(), app="service.no_such_module:create_app")
    assert Supervisor(options, 2, startup_timeout_s=60).run() == 1
    assert "a server process failed to start" in capsys.readouterr().err


def test_several_processes_leave_the_audit_chain_to_their_parent(tmp_path: Path) -> None:
    from service.audit_log import append_event, pending_count, verify_chain
    from service.auth import bootstrap
    from service.db import dispose_engines, session_scope
    from service.models import Tenant
    from service.settings import Settings

    served = _start(tmp_path, "--workers", "2", RFF_AUDIT_CHAIN_POLL_S="0.1")
    try:
        for pid in served.wait_processes(2):  # their own chainers are off
            assert b"RFF_API_AUDIT_CHAINER=false" in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        settings = Settings(env="development", data_dir=tmp_path / "svc")
        bootstrap(settings, "chained")
        with session_scope(settings) as s:
            tenant = s.query(Tenant).filter_by(name="chained").one()
            append_event(s, tenant_id=tenant.id, event_type="test.deferred", actor="test", defer=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # nobody in this process chains: only the server's parent can
            with session_scope(settings) as s:
                if pending_count(s) == 0:
                    break
            time.sleep(0.1)
        with session_scope(settings) as s:
            assert pending_count(s) == 0 and verify_chain(s).ok
    finally:
        code, _, err = _stop(served)
        dispose_engines()
    assert code == 0, err
    assert server_processes(served.proc.pid) == [] and listening_sockets(served.port) == 0


@pytest.mark.parametrize("squatter", ["plain", "reuseport"])
def test_an_address_in_use_is_refused_before_anything_starts(squatter: str, capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    port = free_port()
    if squatter == "plain":
        other = socket.socket()
        other.bind(("127.0.0.1", port))
    else:  # another server's group: joining it silently would take half of its connections
        other = reuseport_socket("127.0.0.1", port)
    other.listen()
    try:
        assert main(["--port", str(port), "--workers", "2"]) == 1
    finally:
        other.close()
    assert f"cannot listen on 127.0.0.1:{port}: Address already in use" in capsys.readouterr().err


def test_socket_accounting_counts_what_each_process_holds() -> None:
    """The /proc reading the other tests rely on, against sockets this process holds itself."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]
    clients = [socket.create_connection(("127.0.0.1", port)) for _ in range(3)]
    accepted = [server.accept()[0] for _ in clients]
    try:
        assert listening_sockets(port) == 1
        assert sockets_by_process(port, [os.getpid()], "listen") == {os.getpid(): 1}
        # The server's ends only (the clients' local ports are their own), and none for a process without them.
        assert sockets_by_process(port, [os.getpid(), os.getppid()]) == {os.getpid(): 3, os.getppid(): 0}
        accepted.pop().close()
        assert sockets_by_process(port, [os.getpid()]) == {os.getpid(): 2}
    finally:
        for s in clients + accepted + [server]:
            s.close()
    assert listening_sockets(port) == 0


def test_port_zero_is_refused_with_several_processes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--port", "0", "--workers", "2"]) == 1
    assert "port 0 cannot be shared" in capsys.readouterr().err


def test_fewer_than_one_process_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--port", str(free_port()), "--workers", "0"])
    assert exit_.value.code == 2  # argparse's usage error, before anything starts
    assert "at least 1 server process, not 0" in capsys.readouterr().err
