"""Liveliness checks (the compose healthchecks) and stopping with the mission driver, over a real
Zenoh router on loopback."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from tests_support import free_port  # type: ignore[import-not-found]

from common.bus import Bus, Router
from common.config import ZenohConfig
from common.errors import BusError
from common.health import check
from common.runtime import stop_when_gone

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.integration


def _client(endpoint: str, service: str | None) -> Bus:
    return Bus(ZenohConfig(mode="client", connect=[endpoint]), service=service)


def test_check_sees_declared_tokens_only(zenoh_endpoint: str) -> None:
    with Router([zenoh_endpoint]), _client(zenoh_endpoint, "mapper"):
        ok, alive = check(["mapper"], [zenoh_endpoint], retry_until_s=10)
        assert ok and "mapper" in alive
        ok, alive = check(["mapper", "world"], [zenoh_endpoint])
        assert not ok and "world" not in alive
        assert check([], [zenoh_endpoint])[0], "router only"
        assert not check(["mapper"], [zenoh_endpoint], vehicle="uav2")[0]


def test_check_without_router_raises() -> None:
    with pytest.raises(BusError):
        check([], [f"tcp/127.0.0.1:{free_port('tcp')}"], timeout_s=3)


def test_health_module_exit_codes(zenoh_endpoint: str) -> None:
    def run(*args: str) -> int:
        return subprocess.run([sys.executable, "-m", "common.health", "--connect",
                               zenoh_endpoint, *args], cwd=REPO, capture_output=True,
                              timeout=60, check=False).returncode

    assert run() == 1, "no router yet"
    with Router([zenoh_endpoint]), _client(zenoh_endpoint, "explorer"):
        assert run("--service", "explorer", "--wait", "10") == 0
        assert run("--service", "explorer", "--service", "onboard") == 1


def test_stop_when_gone_follows_a_token_once_seen(zenoh_endpoint: str) -> None:
    with Router([zenoh_endpoint]), _client(zenoh_endpoint, "mapper") as follower:
        stop = threading.Event()
        stop_when_gone(follower, "supervisor", stop, grace_s=0.5)
        # Never seen: waiting for it is not a reason to stop.
        assert not stop.wait(1.5)
        with _client(zenoh_endpoint, "supervisor"):
            time.sleep(1.0)
            assert not stop.is_set()
        # Gone for longer than the grace: stop.
        assert stop.wait(10.0)
