"""Ground and onboard on two network hosts (Linux network namespaces joined by veth pairs).

``test_messages_cross_link_and_cut_is_detected`` needs only Zenoh: a router and a publisher in
``ground``, a subscriber in ``onboard`` connecting across the link; cutting the link stops the
messages and the onboard side sees the publisher's liveliness token go within a deadline.

``test_sim_mission_then_link_cut_failsafe`` is the full version: the world (with its simulated
autopilot) on the ground, ``onboard`` in the onboard namespace over the radio link, a MAVLink
"serial cable" link that stays up; after the radio is cut the onboard service must hold and land.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import netns  # tests/deploy/netns.py (put on sys.path by this folder's conftest)
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
NODE = Path(__file__).resolve().parent / "zenoh_node.py"

pytestmark = [pytest.mark.integration]

_REASON = netns.unavailable_reason()
needs_netns = pytest.mark.skipif(_REASON is not None, reason=f"no network namespaces: {_REASON}")


def _port() -> int:
    # Namespaces start empty, so any port is free there; take one the OS hands out for variety.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if not k.startswith("FLEXHIL_")}
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONUNBUFFERED"] = "1"
    return e


def _lines(path: Path) -> list[tuple[float, str]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        t, _, rest = line.partition(" ")
        try:
            out.append((float(t), rest))
        except ValueError:
            continue
    return out


def _wait(pred, timeout_s: float, what: str, *logs: Path) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.2)
    dump = "\n".join(f"--- {p.name} ---\n{p.read_text()[-3000:]}" for p in logs if p.exists())
    pytest.fail(f"{what} not within {timeout_s:.0f} s\n{dump}")


@needs_netns
def test_namespaces_are_isolated_and_cleaned_up() -> None:
    with netns.TwoHosts(links=("wifi", "serial")) as hosts:
        names = {hosts.ground, hosts.onboard}
        listed = netns._ip("netns", "list").stdout
        assert all(n in listed for n in names)
        assert hosts.ping("onboard", hosts.ground_ip("wifi"))
        assert hosts.ping("ground", hosts.onboard_ip("serial"))
        # The host's loopback is not the namespace's: nothing from the machine leaks in.
        r = hosts.run("onboard", ["ip", "-o", "-4", "addr"])
        assert hosts.onboard_ip("wifi") in r.stdout and hosts.ground_ip("wifi") not in r.stdout
        hosts.cut("wifi")
        assert not hosts.ping("onboard", hosts.ground_ip("wifi"), timeout_s=2.0)
        assert hosts.ping("onboard", hosts.ground_ip("serial"))
        hosts.restore("wifi")
        assert hosts.ping("onboard", hosts.ground_ip("wifi"))
    listed = netns._ip("netns", "list").stdout
    assert not any(n in listed for n in names)


@needs_netns
def test_cleanup_happens_on_failure() -> None:
    with pytest.raises(RuntimeError, match="boom"), netns.TwoHosts() as hosts:
        hosts.popen("ground", ["sleep", "60"])
        name = hosts.ground
        raise RuntimeError("boom")
    assert name not in netns._ip("netns", "list").stdout


@needs_netns
@pytest.mark.slow
def test_messages_cross_link_and_cut_is_detected(tmp_path: Path) -> None:
    sub_log = tmp_path / "onboard-sub.log"
    logs = [tmp_path / "router.log", tmp_path / "pub.log", sub_log]
    with netns.TwoHosts() as hosts:
        router = f"tcp/{hosts.ground_ip()}:{_port()}"
        py = sys.executable
        with logs[0].open("w") as r_out, logs[1].open("w") as p_out:
            hosts.popen("ground", [py, str(NODE), "router", "--listen", router],
                        stdout=r_out, stderr=r_out, env=_env())
            time.sleep(0.5)
            hosts.popen("ground", [py, str(NODE), "pub", "--connect", router],
                        stdout=p_out, stderr=p_out, env=_env())
            hosts.popen("onboard", [py, str(NODE), "sub", "--connect", router, "--out",
                                    str(sub_log)], stdout=p_out, stderr=p_out, env=_env())

            def msgs() -> int:
                return sum(1 for _, e in _lines(sub_log) if e.startswith("msg "))

            _wait(lambda: msgs() >= 40, 60, "40 messages across the link", *logs)
            assert any(e.startswith("alive ") for _, e in _lines(sub_log))

            hosts.cut()
            t_cut = time.monotonic()
            # Liveliness loss: the 2 s lease expires, the onboard side is told the token is gone.
            _wait(lambda: any(e.startswith("lost ") for _, e in _lines(sub_log)), 20,
                  "liveliness loss on the onboard side", *logs)
            t_lost = next(t for t, e in _lines(sub_log) if e.startswith("lost "))
            assert t_lost >= t_cut - 0.5
            # And no message crosses a cut link.
            before = msgs()
            time.sleep(2.0)
            assert msgs() == before

            # The client reconnects once the radio is back.
            hosts.restore()
            _wait(lambda: msgs() > before + 20, 60, "messages after restoring the link", *logs)


PROXY = REPO / "tests" / "link_proxy.py"


@needs_netns
@pytest.mark.slow
def test_link_faults_through_the_proxy_across_hosts(tmp_path: Path) -> None:
    """The link-fault proxy on the onboard host, in front of its Zenoh client: a delayed link
    still carries every message in order, a 3 s stall (within Zenoh's 10 s lease) loses no
    session, and a reset is followed by a reconnect through the proxy."""
    sys.path.insert(0, str(PROXY.parent))
    from link_proxy import command  # type: ignore[import-not-found]

    sub_log = tmp_path / "onboard-sub.log"
    logs = [tmp_path / "router.log", tmp_path / "pub.log", tmp_path / "proxy.log", sub_log]
    ctl = str(tmp_path / "link.sock")  # a Unix socket: reachable from any namespace
    with netns.TwoHosts() as hosts:
        port = _port()
        router = f"tcp/{hosts.ground_ip()}:{port}"
        py = sys.executable
        with logs[0].open("w") as r_out, logs[1].open("w") as p_out, \
                logs[2].open("w") as x_out:
            hosts.popen("ground", [py, str(NODE), "router", "--listen", router,
                                   "--lease-ms", "10000"], stdout=r_out, stderr=r_out,
                        env=_env())
            hosts.popen("onboard", [py, str(PROXY), "--listen", "127.0.0.1:7447",
                                    "--upstream", f"{hosts.ground_ip()}:{port}",
                                    "--control", ctl], stdout=x_out, stderr=x_out, env=_env())
            time.sleep(0.5)
            hosts.popen("ground", [py, str(NODE), "pub", "--connect", router, "--lease-ms",
                                   "10000"], stdout=p_out, stderr=p_out, env=_env())
            hosts.popen("onboard", [py, str(NODE), "sub", "--connect", "tcp/127.0.0.1:7447",
                                    "--lease-ms", "10000", "--out", str(sub_log)],
                        stdout=p_out, stderr=p_out, env=_env())

            def msgs() -> list[tuple[float, int]]:
                return [(t, int(e.split()[1])) for t, e in _lines(sub_log)
                        if e.startswith("msg ")]

            _wait(lambda: len(msgs()) >= 40, 60, "40 messages through the proxy", *logs)
            _wait(lambda: Path(ctl).exists(), 10, "the proxy's control socket", *logs)

            # 300 ms +- 100 ms: the messages keep coming, in order.
            assert command(ctl, "delay 0.3 0.1")["delay_s"] == 0.3
            n0 = len(msgs())
            _wait(lambda: len(msgs()) >= n0 + 40, 60, "messages on the delayed link", *logs)
            seq = [n for _, n in msgs()]
            assert seq == sorted(seq), "reordered on a delayed link"

            # A 3 s stall: nothing arrives, the session survives (no liveliness loss), and
            # the messages resume when the link does.
            command(ctl, "stall")
            time.sleep(0.8)  # what was already due when the stall began
            n_stall = len(msgs())
            time.sleep(2.2)
            assert len(msgs()) == n_stall, "messages crossed a stalled link"
            command(ctl, "resume")
            _wait(lambda: len(msgs()) > n_stall + 20, 60, "messages after the stall", *logs)
            assert not any(e.startswith("lost ") for _, e in _lines(sub_log))
            stats = command(ctl, "stats")
            # One session through the proxy, never re-opened: the stall was survived, not healed.
            assert stats["accepted"] >= 1 and stats["resets"] == 0, stats

            # A reset: the client's connection dies, it reconnects through the proxy.
            command(ctl, "clear")
            assert command(ctl, "reset")["reset"] >= 1
            n_reset = len(msgs())
            _wait(lambda: command(ctl, "stats")["accepted"] >= stats["accepted"] + 1, 60,
                  "a reconnect through the proxy", *logs)
            _wait(lambda: len(msgs()) > n_reset + 20, 60, "messages after the reset", *logs)


def _importable(module: str) -> str | None:
    try:
        importlib.import_module(module)
    except Exception as exc:  # a half-written service can fail in any way on import
        return f"{module} does not import yet ({type(exc).__name__}: {exc})"
    return None


def _full_stack_missing() -> str | None:
    for module in ("services.world.service", "services.world.cli", "services.onboard.service",
                   "services.onboard.cli", "common.bus"):
        reason = _importable(module)
        if reason:
            return reason
    return None


def _jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line being written right now
    return out


def _two_host_profile(tmp_path: Path, hosts: netns.TwoHosts, router: str) -> Path:
    """The sim profile with the simulated autopilot's onboard link on the serial cable."""
    raw = yaml.safe_load((REPO / "common" / "data" / "profiles" / "sim.yaml").read_text())
    raw["name"] = "sim-two-host"
    raw["zenoh"] = {"mode": "client", "connect": [router]}
    raw["hosts"] = {"ground": {"address": hosts.ground_ip()},
                    "onboard": {"address": hosts.onboard_ip()}}
    world = raw["services"].setdefault("world", {})
    params = world.setdefault("params", {}) or {}
    world["params"] = params
    vehicle = params.setdefault("vehicle", {})
    # PX4 SITL's two links, with the onboard one sent to the companion computer's cable address.
    vehicle.setdefault("mavlink", {})["links"] = [
        {"bind_port": 18570, "remote_host": "127.0.0.1", "remote_port": 14550, "name": "gcs"},
        # Bound to the ground's end of the cable: links bind a configured address (issue 15).
        {"bind_host": hosts.ground_ip("serial"), "bind_port": 14580,
         "remote_host": hosts.onboard_ip("serial"), "remote_port": 14540, "name": "onboard"},
    ]
    # The onboard listens on its end of the cable only (udpin binds a configured address, not
    # every interface: issue 15).
    onboard = raw["services"].setdefault("onboard", {})
    onboard["params"] = {**(onboard.get("params") or {}),
                         "connection": f"udpin:{hosts.onboard_ip('serial')}:14540"}
    path = tmp_path / "sim-two-host.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


@needs_netns
@pytest.mark.slow
def test_sim_mission_then_link_cut_failsafe(tmp_path: Path) -> None:
    missing = _full_stack_missing()
    if missing:
        pytest.skip(f"the full two-host mission needs world and onboard: {missing}")
    logs = {n: tmp_path / f"{n}.log" for n in ("router", "world", "onboard")}
    probe_out = tmp_path / "probe.jsonl"
    py = sys.executable
    cli = [py, "-m", "services.cli"]
    with netns.TwoHosts(links=("wifi", "serial")) as hosts:
        router = f"tcp/{hosts.ground_ip()}:{_port()}"
        profile = _two_host_profile(tmp_path, hosts, router)
        files = {n: p.open("w") for n, p in logs.items()}
        try:
            hosts.popen("ground", [*cli, "router", "--listen", router], env=_env(),
                        stdout=files["router"], stderr=subprocess.STDOUT, cwd=REPO)
            time.sleep(1.0)
            hosts.popen("ground", [*cli, "world", "--profile", str(profile), "--connect",
                                   router, "--mode", "client"],
                        env=_env(), stdout=files["world"], stderr=subprocess.STDOUT, cwd=REPO)
            hosts.popen("onboard", [*cli, "onboard", "--profile", str(profile), "--connect",
                                    router, "--mode", "client"],
                        env=_env(), stdout=files["onboard"], stderr=subprocess.STDOUT, cwd=REPO)
            hosts.popen("ground", [py, str(Path(__file__).parent / "mission_probe.py"),
                                   "--connect", router, "--out", str(probe_out),
                                   "--waypoints", "1.0,0.0,1.5;1.0,1.0,1.5"],
                        env=_env(), stdout=files["router"], stderr=subprocess.STDOUT, cwd=REPO)
            every = [*logs.values(), probe_out]

            def events() -> set[str]:
                return {r["event"] for r in _jsonl(probe_out) if "event" in r}

            # A short mission across the radio link: take off, fly two waypoints, hover.
            _wait(lambda: events() & {"mission done", "mission timeout"}, 240,
                  "the mission across the link", *every)
            assert "mission done" in events(), "mission timed out"
            seen = [r["state"] for r in _jsonl(probe_out) if r.get("topic") == "onboard/state"]
            for phase in ("TAKEOFF", "HOVER", "FLIGHT"):
                assert phase in seen, f"{phase} never seen from the ground: {seen[-20:]}"

            # Cut the radio; the MAVLink cable to the autopilot stays.
            cut_offset = len(logs["onboard"].read_text())
            hosts.cut("wifi")
            t_cut = time.monotonic()

            def onboard_after_cut() -> str:
                return logs["onboard"].read_text()[cut_offset:]

            hold = re.compile(r"\b[A-Z_]+ -> FAILSAFE_HOLD\b")
            land = re.compile(r"\b[A-Z_]+ -> (FAILSAFE_LAND|LANDING)\b")
            _wait(lambda: land.search(onboard_after_cut()) is not None, 60,
                  "onboard failsafe land after the cut (onboard log)", *every)
            text = onboard_after_cut()
            h, m = hold.search(text), land.search(text)
            assert h is not None and m is not None and h.start() < m.start(), text[-3000:]
            _wait(lambda: re.search(r"-> LANDED\b", onboard_after_cut()) is not None, 90,
                  "onboard LANDED after the cut (onboard log)", *every)

            # The ground still sees the simulated vehicle (world is on the ground): it lands.
            def landed() -> bool:
                zs = [r["position"][2] for r in _jsonl(probe_out)
                      if r.get("topic") == "pose/truth" and r["t"] > t_cut]
                return len(zs) >= 5 and max(zs[-5:]) < 0.25

            _wait(landed, 90, "the vehicle landed after the cut (pose/truth on the ground)",
                  *every)
            # Nothing crossed the cut radio: no onboard/state reached the ground after it.
            late = [r for r in _jsonl(probe_out)
                    if r.get("topic") == "onboard/state" and r["t"] > t_cut + 1.0]
            assert not late, late[:3]
        finally:
            hosts.close()
            for f in files.values():
                f.close()
