"""Services connect like daemons: they wait for their router, or fail fast when told to.

Real processes on loopback: a service started before its router connects once the router is
up (with the deployed onboard client config, ``deploy/zenoh/onboard-client.json5``); with
``--connect-timeout 1`` and no router it exits 1 naming the endpoint; a stop signal ends the
wait cleanly.  In-process: the backoff is capped and a stop event interrupts it.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common import bus as bus_mod
from common.bus import Bus, Router
from common.config import ZenohConfig
from common.errors import BusInterrupted, BusTimeout

REPO = Path(__file__).resolve().parents[2]
CLIENT_CONFIG = REPO / "deploy" / "zenoh" / "onboard-client.json5"

pytestmark = pytest.mark.integration


def _onboard(endpoint: str, *extra: str) -> list[str]:
    # No autopilot (NullLink): the onboard service is the lightest real service there is.
    return [sys.executable, "-m", "services.cli", "onboard", "--mode", "client", "--connect",
            endpoint, "--mavlink", "", "--log-level", "INFO", *extra]


def _router(endpoint: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "router", "--listen", endpoint]


def _wait_alive(endpoint: str, service: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with Bus(ZenohConfig(mode="client", connect=[endpoint], timeout_s=2)) as b:
                if b.wait_alive(service, timeout_s=max(0.5, deadline - time.monotonic())):
                    return True
        except Exception:  # the router is still starting
            time.sleep(0.2)
    return False


def test_service_started_before_its_router_connects_when_it_comes_up(
        zenoh_endpoint, procs, env, tmp_path) -> None:
    log = tmp_path / "onboard.log"
    with log.open("w") as out:
        svc = subprocess.Popen(_onboard(zenoh_endpoint, "--zenoh-config", str(CLIENT_CONFIG)),
                               cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    procs.append(svc)
    # Long enough for several attempts (0.2, 0.4, 0.8 s ...): the old behaviour exited here.
    deadline = time.monotonic() + 30
    while "no Zenoh router at" not in log.read_text() and time.monotonic() < deadline:
        assert svc.poll() is None, log.read_text()
        time.sleep(0.1)
    time.sleep(2.0)
    assert svc.poll() is None, f"the service gave up without a router:\n{log.read_text()}"
    text = log.read_text()
    assert f"no Zenoh router at {zenoh_endpoint} yet" in text, text
    # Once a while, not once per attempt.
    assert text.count("Zenoh router at") == 1, text

    procs.append(subprocess.Popen(_router(zenoh_endpoint), cwd=REPO, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    assert _wait_alive(zenoh_endpoint, "onboard", 60), log.read_text()
    assert "connected to the Zenoh router at" in log.read_text()
    svc.send_signal(signal.SIGTERM)
    assert svc.wait(timeout=30) == 0, log.read_text()


def test_connect_timeout_without_router_exits_1_naming_the_endpoint(zenoh_endpoint,
                                                                      env) -> None:
    t0 = time.monotonic()
    res = subprocess.run(_onboard(zenoh_endpoint, "--connect-timeout", "1"), cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1, res.stderr
    assert f"no Zenoh router reachable at {zenoh_endpoint} within 1 s" in res.stderr, res.stderr
    # Interpreter start-up and imports included; far from "forever".
    assert time.monotonic() - t0 < 60


def test_connect_timeout_from_the_profile(zenoh_endpoint, env) -> None:
    res = subprocess.run(_onboard(zenoh_endpoint, "--set", "zenoh.connect_timeout_s=0.5"),
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 1, res.stderr
    assert f"no Zenoh router reachable at {zenoh_endpoint} within 0.5 s" in res.stderr


def test_sigterm_ends_the_wait_cleanly(zenoh_endpoint, env, procs, tmp_path) -> None:
    log = tmp_path / "onboard.log"
    with log.open("w") as out:
        svc = subprocess.Popen(_onboard(zenoh_endpoint), cwd=REPO, env=env, stdout=out,
                               stderr=subprocess.STDOUT)
    procs.append(svc)
    deadline = time.monotonic() + 30
    while "no Zenoh router at" not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    svc.send_signal(signal.SIGTERM)
    assert svc.wait(timeout=20) == 0, log.read_text()
    assert "stopped before its Zenoh router answered" in log.read_text()


def test_backoff_is_capped_and_a_stop_event_interrupts_it(zenoh_endpoint, monkeypatch
                                                          ) -> None:
    pauses: list[float] = []
    real_wait = threading.Event.wait

    class Stop(threading.Event):
        def wait(self, timeout: float | None = None) -> bool:
            pauses.append(float(timeout or 0.0))
            if len(pauses) >= 8:
                self.set()
            return real_wait(self, 0.0)

    stop = Stop()
    cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint])
    with pytest.raises(BusInterrupted, match=zenoh_endpoint):
        Bus(cfg, service="probe").open(wait=True, stop=stop)
    assert pauses[:6] == pytest.approx([0.2, 0.4, 0.8, 1.6, 3.2, 5.0])
    assert max(pauses) == bus_mod.BACKOFF_MAX_S


def test_wait_with_a_deadline_raises_bus_timeout(zenoh_endpoint) -> None:
    cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint], connect_timeout_s=0.5)
    with pytest.raises(BusTimeout, match=f"no Zenoh router reachable at {zenoh_endpoint}"):
        Bus(cfg).open(wait=True)


def test_waiting_client_connects_to_a_late_router_in_process(zenoh_endpoint) -> None:
    cfg = ZenohConfig(mode="client", connect=[zenoh_endpoint], connect_timeout_s=60)
    got: dict[str, object] = {}

    def _open() -> None:
        try:
            got["bus"] = Bus(cfg, service="late").open(wait=True, stop=threading.Event())
        except Exception as exc:  # reported below
            got["error"] = exc

    t = threading.Thread(target=_open, daemon=True)
    t.start()
    time.sleep(1.0)
    assert t.is_alive()
    with Router([zenoh_endpoint]):
        t.join(30)
        assert not t.is_alive() and "error" not in got, got
        b = got["bus"]
        assert isinstance(b, Bus)
        b.close()


def test_a_handshake_stuck_on_a_stalled_link_is_given_up(zenoh_endpoint) -> None:
    from link_proxy import LinkProxy  # type: ignore[import-not-found]

    host, port = zenoh_endpoint.removeprefix("tcp/").rsplit(":", 1)
    with Router([zenoh_endpoint]), LinkProxy((host, int(port))) as link:
        link.stall()  # TCP connects, the Zenoh handshake never completes
        cfg = ZenohConfig(mode="client", connect=[link.endpoint], connect_timeout_s=2.0,
                          timeout_s=1.0)
        t0 = time.monotonic()
        with pytest.raises(BusTimeout, match=f"no Zenoh router reachable at {link.endpoint}"):
            Bus(cfg).open(wait=True)
        assert time.monotonic() - t0 < 30
        link.resume()
        with Bus(cfg.model_copy(update={"connect_timeout_s": 30.0})).open(wait=True) as b:
            assert b.session is not None
