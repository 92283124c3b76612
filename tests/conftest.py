"""Shared pytest fixtures: free loopback ports, a Zenoh router on loopback, process cleanup."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from tests_support import free_port

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def tcp_port() -> int:
    return free_port("tcp")


@pytest.fixture
def udp_port() -> int:
    return free_port("udp")


@pytest.fixture
def zenoh_endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:<port>`` endpoint string for one test."""
    return f"tcp/127.0.0.1:{free_port('tcp')}"


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen]]:
    """Processes a test starts; every one is terminated (then killed) at teardown."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.terminate()
    for p in started:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def flexhil_cmd(*args: str) -> list[str]:
    """Command line running the ``flexhil`` CLI of this checkout with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


@pytest.fixture
def env() -> dict[str, str]:
    """Environment for child processes: this checkout importable, unbuffered output."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONUNBUFFERED"] = "1"
    return e


#: Environment override of every profile's ``security.mode`` (common.config's env layering).
SECURITY_ENV = "FLEXHIL_SECURITY__MODE"


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile numba kernels once, into their on-disk cache, before any test starts a service.

    Services started as subprocesses then load the cached machine code instead of compiling
    inside their start-up deadlines.  Security material a test creates (the MAVLink signing
    key of ``flexhil up --profile hil``) goes to a per-session ``XDG_CONFIG_HOME``, never into
    the user's own ``~/.config``.  Supervisor lock files (one ``flexhil up`` per vehicle) go to
    a per-session ``FLEXHIL_RUNTIME_DIR``: test sessions running side by side on one machine,
    each flying vehicle ``uav1``, must not refuse each other.
    """
    import importlib
    import tempfile

    os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="flexhil-test-config-")
    os.environ["FLEXHIL_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="flexhil-test-run-")
    # The hil, hil-slam and autonomous profiles default to mTLS (issue 15); tests of mocap,
    # twin, lidar and the like use those profiles with plain loopback sessions of their own.
    # Tests of security itself (tests/common/test_security.py, the hil system test) drop this
    # variable (and every FLEXHIL_ one) for the processes they start: see SECURITY_ENV.
    os.environ[SECURITY_ENV] = "off"

    for module in ("services.vehicle.core.control", "services.occupancy"):
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue
        warm = getattr(mod, "warm_up", None) or getattr(mod, "warmup", None)
        if callable(warm):
            warm()
