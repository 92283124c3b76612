"""A userspace TCP proxy that degrades a link on command: delay, jitter, bandwidth, stall, reset.

This kernel has no ``netem``, so a test puts :class:`LinkProxy` between a Zenoh client and its
router (the client connects to :attr:`LinkProxy.endpoint`, the proxy to the router) and changes
the link while the system runs::

    with LinkProxy(("127.0.0.1", router_port)) as link:
        start_onboard(connect=link.endpoint)
        link.set(delay_s=0.3, jitter_s=0.1)     # every byte 200..400 ms late, order kept
        link.stall()                            # hold every byte, both ways
        link.resume()                           # deliver what was held
        link.reset()                            # close every connection with a TCP RST

Each direction of each connection is a reader thread (into a bounded queue, so a stalled or
slow link pushes back on the sender as a real one does once its buffers are full) and a writer
thread (which sends each chunk at its due time, at most ``bandwidth_bps``).  Another process
(a network namespace of the two-host test) runs it with ``python tests/link_proxy.py ...`` and
is commanded through a Unix socket (:func:`command`), which crosses namespaces.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import random
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: Bytes one direction may hold before its reader stops reading (then TCP pushes back).
DEFAULT_BUFFER_BYTES = 256 * 1024
_CHUNK = 16 * 1024
_POLL_S = 0.05


@dataclass
class LinkStats:
    """Counters of a proxy (all connections, both directions)."""

    accepted: int = 0
    resets: int = 0
    bytes_up: int = 0  # client -> upstream
    bytes_down: int = 0  # upstream -> client


class _Pipe:
    """One direction of one connection: read ``src``, deliver to ``dst`` as the link says.

    Both sockets are non-blocking, every wait a ``select`` or a condition wait of at most
    ``_POLL_S``, so a reset (another thread closing the sockets) ends both threads promptly.
    """

    def __init__(self, proxy: LinkProxy, src: socket.socket, dst: socket.socket, up: bool,
                 conn: _Conn) -> None:
        self.proxy = proxy
        self.src, self.dst, self.up, self.conn = src, dst, up, conn
        self.queue: deque[tuple[float, bytes]] = deque()
        self.queued = 0
        self.last_due = 0.0
        self.cv = threading.Condition()
        self.eof = False
        prefix = "up" if up else "down"
        self.threads = [threading.Thread(target=self._read, name=f"link-{prefix}-r",
                                         daemon=True),
                        threading.Thread(target=self._write, name=f"link-{prefix}-w",
                                         daemon=True)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def notify(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def _read(self) -> None:
        try:
            while not self.conn.closed:
                with self.cv:
                    if self.queued >= self.proxy.buffer_bytes:
                        self.cv.wait(_POLL_S)
                        continue
                ready, _, _ = select.select([self.src], [], [], _POLL_S)
                if not ready:
                    continue
                try:
                    data = self.src.recv(_CHUNK)
                except BlockingIOError:
                    continue
                if not data:
                    break
                with self.cv:
                    self.last_due = self.proxy._due(time.monotonic(), self.last_due)
                    self.queue.append((self.last_due, data))
                    self.queued += len(data)
                    self.cv.notify_all()
        except (OSError, ValueError):  # closed under us (reset): ValueError for fd -1
            pass
        with self.cv:
            self.eof = True
            self.cv.notify_all()

    def _next(self) -> bytes | None:
        """The next chunk once it is due and the link not stalled; None: stop."""
        p = self.proxy
        with self.cv:
            while not self.conn.closed:
                if not self.queue:
                    if self.eof:
                        return None
                    self.cv.wait(_POLL_S)
                    continue
                wait = max(self.queue[0][0], self.next_send) - time.monotonic()
                if p.stalled or wait > 0:
                    self.cv.wait(_POLL_S if p.stalled else min(wait, _POLL_S))
                    continue
                _, data = self.queue.popleft()
                self.queued -= len(data)
                self.cv.notify_all()
                return data
        return None

    def _write(self) -> None:
        p = self.proxy
        self.next_send = 0.0
        try:
            while (data := self._next()) is not None:
                view = memoryview(data)
                while view and not self.conn.closed:
                    _, ready, _ = select.select([], [self.dst], [], _POLL_S)
                    if not ready:
                        continue
                    try:
                        n = self.dst.send(view)
                    except BlockingIOError:
                        continue
                    view = view[n:]
                with p._lock:
                    if self.up:
                        p.stats.bytes_up += len(data)
                    else:
                        p.stats.bytes_down += len(data)
                bw = p.bandwidth_bps
                self.next_send = time.monotonic() + len(data) / bw if bw else 0.0
        except (OSError, ValueError):
            pass
        if not self.conn.closed:
            # The sender closed its side: pass the half-close on once all was delivered.
            with contextlib.suppress(OSError):
                self.dst.shutdown(socket.SHUT_WR)
        self.conn.pipe_done()


class _Conn:
    """One proxied connection: the client's socket, the upstream one, two pipes."""

    def __init__(self, proxy: LinkProxy, client: socket.socket, upstream: socket.socket
                 ) -> None:
        self.proxy = proxy
        self.client, self.upstream = client, upstream
        self.closed = False
        self._done = 0
        self._lock = threading.Lock()
        self.pipes = [_Pipe(proxy, client, upstream, True, self),
                      _Pipe(proxy, upstream, client, False, self)]

    def start(self) -> None:
        for p in self.pipes:
            p.start()

    def pipe_done(self) -> None:
        with self._lock:
            self._done += 1
            last = self._done == len(self.pipes)
        if last:
            self.close(rst=False)

    def close(self, rst: bool) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        for s in (self.client, self.upstream):
            with contextlib.suppress(OSError):
                if rst:
                    # Linger 0: close() sends a RST, as a middlebox dropping the flow would.
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.close()
        self.proxy._forget(self)


class LinkProxy:
    """A TCP proxy from ``listen`` to ``upstream`` whose link is degraded on command.

    Parameters
    ----------
    upstream
        ``(host, port)`` every accepted connection is forwarded to (the Zenoh router).
    listen
        ``(host, port)`` to accept on; port 0 picks a free one (see :attr:`address`).
    seed
        Seed of the jitter's random numbers.
    buffer_bytes
        Bytes one direction holds before it stops reading (back-pressure), default 256 KiB.
    """

    def __init__(self, upstream: tuple[str, int], listen: tuple[str, int] = ("127.0.0.1", 0),
                 seed: int = 0, buffer_bytes: int = DEFAULT_BUFFER_BYTES) -> None:
        self.upstream = upstream
        self.buffer_bytes = int(buffer_bytes)
        self.delay_s = 0.0
        self.jitter_s = 0.0
        self.bandwidth_bps = 0.0
        self.stalled = False
        self.stats = LinkStats()
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._conns: set[_Conn] = set()
        self._closing = False
        self._sock = socket.create_server(listen, reuse_port=False)
        self._sock.settimeout(0.1)
        self._thread = threading.Thread(target=self._accept, name="link-accept", daemon=True)

    # ------------------------------------------------------------------ lifecycle

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` clients connect to."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint of :attr:`address`: ``tcp/host:port``."""
        host, port = self.address
        return f"tcp/{host}:{port}"

    def start(self) -> LinkProxy:
        """Start accepting (idempotent)."""
        if not self._thread.is_alive():
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop accepting and close every connection (with a RST)."""
        self._closing = True
        with contextlib.suppress(OSError):
            self._sock.close()
        self.reset()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def __enter__(self) -> LinkProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands

    def set(self, delay_s: float | None = None, jitter_s: float | None = None,
            bandwidth_bps: float | None = None) -> None:
        """Change the link: one-way ``delay_s`` +- uniform ``jitter_s`` per chunk (bytes stay
        in order), at most ``bandwidth_bps`` bytes/s each way (0: unlimited).  ``None`` keeps
        a value; applies to bytes read from now on."""
        with self._lock:
            if delay_s is not None:
                self.delay_s = max(0.0, float(delay_s))
            if jitter_s is not None:
                self.jitter_s = max(0.0, float(jitter_s))
            if bandwidth_bps is not None:
                self.bandwidth_bps = max(0.0, float(bandwidth_bps))
        self._notify()

    def clear(self) -> None:
        """A clean link again: no delay, jitter, limit or stall."""
        self.set(delay_s=0.0, jitter_s=0.0, bandwidth_bps=0.0)
        self.resume()

    def stall(self) -> None:
        """Hold every byte, both ways, until :meth:`resume` (connections stay open)."""
        self.stalled = True

    def resume(self) -> None:
        """End a stall: what was held is delivered (after its delay), in order."""
        self.stalled = False
        self._notify()

    def reset(self) -> int:
        """Close every current connection with a TCP RST; return how many.  New
        connections are still accepted (the client's reconnect goes through)."""
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            c.close(rst=True)
        with self._lock:
            self.stats.resets += len(conns)
        return len(conns)

    @property
    def connections(self) -> int:
        """Connections open right now."""
        with self._lock:
            return len(self._conns)

    def handle(self, line: str) -> dict[str, Any]:
        """Run one text command (the control socket's protocol): ``delay S [JITTER]``,
        ``bandwidth BPS``, ``stall``, ``resume``, ``reset``, ``clear``, ``stats``."""
        words = line.split()
        if not words:
            raise ValueError("empty command")
        cmd, args = words[0], [float(w) for w in words[1:]]
        if cmd == "delay":
            self.set(delay_s=args[0], jitter_s=args[1] if len(args) > 1 else 0.0)
        elif cmd == "bandwidth":
            self.set(bandwidth_bps=args[0])
        elif cmd == "stall":
            self.stall()
        elif cmd == "resume":
            self.resume()
        elif cmd == "clear":
            self.clear()
        elif cmd == "reset":
            return {"ok": True, "reset": self.reset()}
        elif cmd != "stats":
            raise ValueError(f"unknown command {cmd!r}")
        with self._lock:
            return {"ok": True, "delay_s": self.delay_s, "jitter_s": self.jitter_s,
                    "bandwidth_bps": self.bandwidth_bps, "stalled": self.stalled,
                    "connections": len(self._conns), **vars(self.stats)}

    # ------------------------------------------------------------------ internals

    def _due(self, now: float, last_due: float) -> float:
        with self._lock:
            d = self.delay_s
            if self.jitter_s:
                d += self._rng.uniform(-self.jitter_s, self.jitter_s)
        # TCP keeps order: a chunk never overtakes the one before it.
        return max(now + max(0.0, d), last_due)

    def _notify(self) -> None:
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            for pipe in c.pipes:
                pipe.notify()

    def _forget(self, conn: _Conn) -> None:
        with self._lock:
            self._conns.discard(conn)

    def _accept(self) -> None:
        while not self._closing:
            try:
                client, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            try:
                upstream = socket.create_connection(self.upstream, timeout=5.0)
                upstream.settimeout(None)
            except OSError as exc:
                # No upstream: the client sees its connection refused-like, as without a link.
                log.debug("upstream %s unreachable: %s", self.upstream, exc)
                with contextlib.suppress(OSError):
                    client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                      struct.pack("ii", 1, 0))
                    client.close()
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.setblocking(False)
            conn = _Conn(self, client, upstream)
            with self._lock:
                self._conns.add(conn)
                self.stats.accepted += 1
            conn.start()


# ---------------------------------------------------------------------- another process


def serve_control(proxy: LinkProxy, path: str, stop: threading.Event) -> None:
    """Answer one JSON line per command line on the Unix socket ``path`` until ``stop``."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(4)
    try:
        while not stop.is_set():
            ready, _, _ = select.select([srv], [], [], 0.1)
            if not ready:
                continue
            conn, _ = srv.accept()
            with conn, conn.makefile("rw", buffering=1) as f:
                for line in f:
                    try:
                        reply = proxy.handle(line)
                    except (ValueError, IndexError) as exc:
                        reply = {"ok": False, "error": str(exc)}
                    f.write(json.dumps(reply) + "\n")
                    f.flush()
    finally:
        srv.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


def command(path: str, line: str, timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one command to a proxy process's control socket; its JSON reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(line.encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf or b"{}")


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.removeprefix("tcp/").rpartition(":")
    return host or "127.0.0.1", int(port)


def main(argv: list[str] | None = None) -> int:
    """``python tests/link_proxy.py --listen H:P --upstream H:P --control PATH``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", required=True, help="host:port (or tcp/host:port)")
    ap.add_argument("--upstream", required=True, help="host:port of the router")
    ap.add_argument("--control", required=True, help="Unix socket path for commands")
    a = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with LinkProxy(_hostport(a.upstream), listen=_hostport(a.listen)) as proxy:
        print(f"link proxy {proxy.endpoint} -> {a.upstream}, control {a.control}", flush=True)
        serve_control(proxy, a.control, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
