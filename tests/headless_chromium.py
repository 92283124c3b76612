"""A headless Chromium driven over the DevTools protocol on a pipe (no websocket library).

``--remote-debugging-pipe`` makes Chromium read protocol messages on fd 3 and write them on
fd 4, each a JSON text ended by a NUL byte.  This is enough for the view test: open a page,
collect its console, take screenshots.  WebGL comes from SwiftShader (software), so it runs on
a machine without a GPU.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

#: The command that un-skips the browser tests on Debian.
INSTALL_HINT = "apt-get install chromium (or: sudo bash .ci/install-system-deps.sh)"


def chromium_binary() -> str | None:
    """The Chromium executable on PATH (Debian's ``chromium``), or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessChromium:
    """One headless Chromium with one page; use as a context manager.

    Parameters
    ----------
    profile_dir
        Its user data directory (a fresh one per test).
    size
        Window size in pixels (width, height).
    """

    def __init__(self, profile_dir: Path, size: tuple[int, int] = (1600, 1000)) -> None:
        binary = chromium_binary()
        if binary is None:
            raise FileNotFoundError(f"no chromium on PATH ({INSTALL_HINT})")
        r_in, w_in = os.pipe()  # we write, Chromium reads (its fd 3)
        r_out, w_out = os.pipe()  # Chromium writes (its fd 4), we read

        def _fds() -> None:
            # dup first: a pipe end may already be fd 3 or 4 and must not be clobbered.
            a, b = os.dup(r_in), os.dup(w_out)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.log_path = profile_dir.with_suffix(".log")
        argv = [binary, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check",
                "--disable-dev-shm-usage", f"--window-size={size[0]},{size[1]}",
                f"--user-data-dir={profile_dir}", "about:blank"]
        with self.log_path.open("wb") as logf:
            self.proc = subprocess.Popen(argv, preexec_fn=_fds, close_fds=False,
                                         stdin=subprocess.DEVNULL, stdout=logf,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        os.close(r_in)
        os.close(w_out)
        self._w = os.fdopen(w_in, "wb")
        self._r = os.fdopen(r_out, "rb")
        self._inbox: queue.Queue[dict[str, Any]] = queue.Queue()
        self.console: list[str] = []
        self.exceptions: list[str] = []
        self._id = 0
        self._session = ""
        threading.Thread(target=self._read, name="cdp-read", daemon=True).start()

    def _read(self) -> None:
        buf = b""
        while True:
            chunk = self._r.read1(1 << 16)
            if not chunk:
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                self._inbox.put(json.loads(raw))

    def _event(self, m: dict[str, Any]) -> None:
        method = m.get("method")
        if method == "Runtime.consoleAPICalled":
            self.console.append(" ".join(str(a.get("value", a.get("description", "")))
                                         for a in m["params"].get("args", [])))
        elif method == "Runtime.exceptionThrown":
            self.exceptions.append(json.dumps(m["params"])[:2000])

    def pump(self, timeout_s: float = 0.0) -> None:
        """Take in the events that came (waiting up to ``timeout_s`` for the first)."""
        try:
            self._event(self._inbox.get(timeout=timeout_s) if timeout_s > 0
                        else self._inbox.get_nowait())
            while True:
                self._event(self._inbox.get_nowait())
        except queue.Empty:
            return

    def call(self, method: str, params: dict[str, Any] | None = None,
             timeout_s: float = 30.0, session: bool = True) -> dict[str, Any]:
        """Send one command and wait for its reply (events meanwhile are kept)."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session and self._session:
            msg["sessionId"] = self._session
        self._w.write(json.dumps(msg).encode() + b"\0")
        self._w.flush()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise TimeoutError(f"no reply to {method} within {timeout_s} s "
                                   f"(chromium log: {self.log_path})")
            try:
                m = self._inbox.get(timeout=min(left, 1.0))
            except queue.Empty:
                continue
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self._event(m)

    def open(self, url: str) -> None:
        """Open ``url`` in a new page, with its console recorded."""
        target = self.call("Target.createTarget", {"url": "about:blank"},
                           session=False)["targetId"]
        self._session = self.call("Target.attachToTarget",
                                  {"targetId": target, "flatten": True},
                                  session=False)["sessionId"]
        self.call("Runtime.enable")
        self.call("Page.enable")
        self.call("Page.navigate", {"url": url})

    def wait_console(self, needle: str, timeout_s: float) -> bool:
        """Wait until a console line contains ``needle``; False at the deadline."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(needle in line for line in self.console):
                return True
            self.pump(0.5)
        return any(needle in line for line in self.console)

    def screenshot(self, path: Path, timeout_s: float = 120.0) -> Path:
        """Save a PNG of the page."""
        data = self.call("Page.captureScreenshot", {"format": "png"}, timeout_s=timeout_s)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("Browser.close", session=False, timeout_s=5.0)
            except (TimeoutError, RuntimeError, OSError):
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, 9)
                self.proc.wait(timeout=5)
        for f in (self._w, self._r):
            try:
                f.close()
            except OSError:
                pass

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
