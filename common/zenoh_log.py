"""Zenoh's own log in a flexhil process, and the router's access-denial audit.

Zenoh (Rust) writes its log to the process's stdout.  :func:`capture` points that file
descriptor at a pipe read by a thread, which passes Zenoh's warnings and errors on to Python
logging and, when asked, turns the access-control trace into one WARNING per denial::

    access denied: explorer.uav1 (zid 8a48...) Put (ingress) on flexhil/uav1/mission/cmd

Zenoh traces every access decision (allowed ones too, and the decisions it precomputes for a
key expression when it is declared); only the decisions taken on an actual message and denied
are reported, each (identity, message, key) at most once per :data:`REPEAT_S` with a count.
Only a CLI entry point (``flexhil router``) calls :func:`capture`: it takes over fd 1.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)
audit_log = logging.getLogger("flexhil.acl")

#: Zenoh's tracing target of the access-control interceptor.
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
#: Shortest interval between two reports of the same denial, s.
REPEAT_S = 5.0

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_CN = re.compile(r"([0-9a-f]{8,32}) on \S*CertCommonName\(([^)]+)\)")
_CACHED_DENY = re.compile(r"Using cached result: ([0-9a-f]+) is unauthorized to (.+?) on (\S+)")
_DENY = re.compile(r"([0-9a-f]{8,32}) on \S+ is unauthorized to (.+?) on (\S+)")
_DECISION = re.compile(r" is (?:un)?authorized to ")
_CACHING = re.compile(r"ACL \((?:ingress|egress)\): caching permissions for")
#: Decisions Zenoh computes per key expression when it fills its cache (not message denials).
_CACHE_BATCH = 9


@dataclass
class DenialAudit:
    """Turns Zenoh's access-control trace lines into denial reports.

    Parameters
    ----------
    report
        Called with ``(identity, zid, what, key, count)`` for each report.
    clock
        Monotonic clock (tests pass their own).
    """

    report: Callable[[str, str, str, str, int], None]
    clock: Callable[[], float] = time.monotonic
    names: dict[str, str] = field(default_factory=dict)
    denied: int = 0
    _skip: dict[str, int] = field(default_factory=dict)
    _last: dict[tuple[str, str, str], tuple[float, int]] = field(default_factory=dict)

    def feed(self, line: str) -> None:
        """Read one log line (ANSI colours allowed)."""
        text = _ANSI.sub("", line)
        if ACL_TARGET not in text:
            return
        m = _THREAD.search(text)
        thread = m.group(1) if m else ""
        for zid, cn in _CN.findall(text):
            self.names[zid] = cn
        if _CACHING.search(text):
            self._skip[thread] = _CACHE_BATCH
            return
        if (m := _CACHED_DENY.search(text)) is not None:
            self._denied(*m.groups())
            return
        if not _DECISION.search(text):
            return
        if self._skip.get(thread, 0) > 0:
            self._skip[thread] -= 1
            return
        if (m := _DENY.search(text)) is not None:
            self._denied(*m.groups())

    def _denied(self, zid: str, what: str, key: str) -> None:
        self.denied += 1
        ident = self.names.get(zid, "unknown identity")
        k = (ident, what, key)
        now = self.clock()
        last, count = self._last.get(k, (None, 0))
        count += 1
        if last is None or now - last >= REPEAT_S:
            self.report(ident, zid, what, key, count)
            self._last[k] = (now, 0)
        else:
            self._last[k] = (last, count)


def _report(ident: str, zid: str, what: str, key: str, count: int) -> None:
    extra = f" ({count} since the last report)" if count > 1 else ""
    audit_log.warning("access denied: %s (zid %s) %s on %s%s", ident, zid[:8], what, key, extra)


def capture(acl_audit: bool, level: str = "warn") -> DenialAudit | None:
    """Route Zenoh's log through Python logging; with ``acl_audit``, report denials.

    Must run before the first Zenoh session opens (Zenoh's logger is initialised once).  Takes
    over file descriptor 1: the caller prints to stderr afterwards.

    Returns
    -------
    DenialAudit or None
        The audit (its ``denied`` counter), when ``acl_audit``.
    """
    import zenoh

    audit = DenialAudit(_report) if acl_audit else None
    read_fd, write_fd = os.pipe()
    sys.stdout.flush()
    os.dup2(write_fd, 1)
    os.close(write_fd)
    # Python's own prints go to stderr from now on (fd 1 is Zenoh's).
    sys.stdout = sys.stderr
    spec = level if not acl_audit else f"{level},{ACL_TARGET}=trace"
    zenoh.init_log_from_env_or(spec)
    levels = {"ERROR": logging.ERROR, "WARN": logging.WARNING, "INFO": logging.INFO}

    def _pump() -> None:
        zlog = logging.getLogger("zenoh")
        with os.fdopen(read_fd, "r", errors="replace") as f:
            for line in f:
                if audit is not None and ACL_TARGET in line:
                    audit.feed(line)
                    continue
                text = _ANSI.sub("", line).rstrip()
                for name, lvl in levels.items():
                    if f" {name} " in text[:48]:
                        zlog.log(lvl, "%s", text)
                        break

    threading.Thread(target=_pump, name="zenoh-log", daemon=True).start()
    return audit
