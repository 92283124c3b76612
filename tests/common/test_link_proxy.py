"""The link-fault proxy (tests/link_proxy.py) with plain sockets: it delays, limits, stalls and
resets as commanded, and never reorders or loses a byte it delivers."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from link_proxy import LinkProxy, command  # type: ignore[import-not-found]

HERE = Path(__file__).resolve().parents[1]


class Echo:
    """A TCP echo server on loopback (one thread per connection)."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            threading.Thread(target=self._echo, args=(conn,), daemon=True).start()

    def _echo(self, conn: socket.socket) -> None:
        with conn:
            try:
                while data := conn.recv(65536):
                    conn.sendall(data)
            except OSError:
                pass

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


@pytest.fixture
def echo() -> Iterator[Echo]:
    e = Echo()
    yield e
    e.close()


@pytest.fixture
def proxy(echo: Echo) -> Iterator[LinkProxy]:
    with LinkProxy(echo.address, seed=1) as p:
        yield p


def _client(p: LinkProxy) -> socket.socket:
    s = socket.create_connection(p.address, timeout=10)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _recv_exactly(s: socket.socket, n: int, timeout_s: float = 20.0) -> bytes:
    s.settimeout(timeout_s)
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def test_clean_link_passes_every_byte_in_order(proxy: LinkProxy) -> None:
    payload = bytes(range(256)) * 4096  # 1 MiB, more than the proxy's buffer
    with _client(proxy) as c:
        sender = threading.Thread(target=c.sendall, args=(payload,), daemon=True)
        sender.start()
        got = _recv_exactly(c, len(payload))
        sender.join(10)
    assert got == payload
    # The writer counts a chunk after sending it: the reader may have it first.
    deadline = time.monotonic() + 10
    while proxy.stats.bytes_down < len(payload) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proxy.stats.bytes_up == proxy.stats.bytes_down == len(payload)


def test_delay_applies_each_way(proxy: LinkProxy) -> None:
    with _client(proxy) as c:
        c.sendall(b"warm")
        assert _recv_exactly(c, 4) == b"warm"
        proxy.set(delay_s=0.25)
        t0 = time.monotonic()
        c.sendall(b"ping")
        assert _recv_exactly(c, 4) == b"ping"
        rtt = time.monotonic() - t0
    # Up and down: at least twice the one-way delay (a lower bound, never a speed claim).
    assert rtt >= 0.5, rtt


def test_jitter_never_reorders(proxy: LinkProxy) -> None:
    proxy.set(delay_s=0.05, jitter_s=0.05)
    msgs = [f"{i:05d};".encode() for i in range(300)]
    with _client(proxy) as c:
        for m in msgs:
            c.sendall(m)
            time.sleep(0.001)
        got = _recv_exactly(c, sum(map(len, msgs)))
    assert got == b"".join(msgs)


def test_stall_holds_everything_until_resumed(proxy: LinkProxy) -> None:
    with _client(proxy) as c:
        c.sendall(b"a")
        assert _recv_exactly(c, 1) == b"a"
        proxy.stall()
        c.sendall(b"held bytes")
        c.settimeout(1.0)
        with pytest.raises(TimeoutError):
            c.recv(100)
        assert proxy.handle("stats")["stalled"] is True
        proxy.resume()
        assert _recv_exactly(c, 10) == b"held bytes"


def test_stall_pushes_back_on_the_sender(proxy: LinkProxy) -> None:
    # A stalled link does not swallow unbounded data: the proxy's buffer and the kernel's
    # fill, then the sender blocks, as on a real link whose acknowledgements stopped.
    proxy.stall()
    with _client(proxy) as c:
        c.setblocking(False)
        sent = 0
        deadline = time.monotonic() + 20
        block = b"x" * 65536
        while time.monotonic() < deadline:
            try:
                sent += c.send(block)
            except BlockingIOError:
                break
        assert time.monotonic() < deadline, "the sender never blocked"
        assert sent < 64 * 1024 * 1024
        proxy.resume()
        c.setblocking(True)
        assert len(_recv_exactly(c, sent, timeout_s=60)) == sent


def test_reset_closes_connections_and_accepts_new_ones(proxy: LinkProxy) -> None:
    c = _client(proxy)
    c.sendall(b"hi")
    assert _recv_exactly(c, 2) == b"hi"
    deadline = time.monotonic() + 10
    while proxy.connections == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proxy.reset() == 1
    c.settimeout(10)
    with pytest.raises((ConnectionResetError, BrokenPipeError)):
        # A RST: reading reports it (a FIN would read as b"" instead).
        data = c.recv(10)
        assert data, "got an orderly close, not a reset"
        c.recv(10)
    c.close()
    assert proxy.stats.resets == 1
    with _client(proxy) as c2:
        c2.sendall(b"again")
        assert _recv_exactly(c2, 5) == b"again"


def test_bandwidth_limit(proxy: LinkProxy) -> None:
    proxy.set(bandwidth_bps=200_000)
    payload = b"y" * 400_000
    with _client(proxy) as c:
        t0 = time.monotonic()
        threading.Thread(target=c.sendall, args=(payload,), daemon=True).start()
        assert len(_recv_exactly(c, len(payload), timeout_s=60)) == len(payload)
        took = time.monotonic() - t0
    # 400 kB through 200 kB/s: about 2 s (less the first chunk's free pass).
    assert took >= 1.5, took


def test_upstream_down_refuses_the_client() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[:2]  # bound, never listening: connections are refused
        with LinkProxy(dead) as p:
            # The proxy accepts, fails to reach upstream and resets: the client sees the reset
            # on connect or on its first read, or an orderly close.
            try:
                with _client(p) as c:
                    c.settimeout(10)
                    assert c.recv(1) == b""
            except ConnectionResetError:
                pass
            assert p.connections == 0


def test_control_socket_of_a_proxy_process(echo: Echo, tmp_path: Path) -> None:
    ctl = str(tmp_path / "link.sock")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    host, up = echo.address
    proc = subprocess.Popen([sys.executable, str(HERE / "link_proxy.py"), "--listen",
                             f"127.0.0.1:{port}", "--upstream", f"{host}:{up}", "--control",
                             ctl], stdout=subprocess.PIPE, text=True)
    try:
        assert "link proxy" in (proc.stdout.readline() if proc.stdout else "")
        deadline = time.monotonic() + 20
        while not Path(ctl).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
            c.sendall(b"1")
            assert _recv_exactly(c, 1) == b"1"
            assert command(ctl, "stall")["stalled"] is True
            c.sendall(b"2")
            c.settimeout(0.5)
            with pytest.raises(TimeoutError):
                c.recv(1)
            reply = command(ctl, "delay 0.1 0.05")
            assert reply["delay_s"] == 0.1 and reply["jitter_s"] == 0.05
            command(ctl, "resume")
            assert _recv_exactly(c, 1) == b"2"
            assert command(ctl, "nonsense")["ok"] is False
            assert command(ctl, "reset")["reset"] == 1
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) == 0
