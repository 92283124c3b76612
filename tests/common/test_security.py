"""Zenoh mTLS and access rules, end to end: a real ``flexhil router`` process on loopback.

The router runs the hil profile's generated config (TLS with client certificates, Zenoh's
``access_control`` derived from the specs); clients are real zenoh-python sessions holding the
generated certificates, another CA's, or none.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from tests_support import free_port  # type: ignore[import-not-found]

from common import keys, security
from common.bus import Bus
from common.config import ZenohConfig, load_profile
from common.errors import BusError
from common.messages import Goal, MissionCmd, OnboardState, Pose
from services.registry import REGISTRY

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration]


@pytest.fixture(autouse=True)
def _profile_security_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests are about the profiles' own security: drop the session's plain override
    (tests/conftest.py)."""
    monkeypatch.delenv("FLEXHIL_SECURITY__MODE", raising=False)


def _profile(root: Path, port: int) -> object:
    return load_profile("hil", sets=[f"security.dir={root}", f"security.port={port}"],
                        catalog=REGISTRY)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    """A real router process with the hil profile's mTLS config and access rules."""
    root = tmp_path_factory.mktemp("security")
    port = free_port("tcp")
    prof = _profile(root, port)
    log_path = root / "router.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEXHIL_")}
    env["PYTHONPATH"] = str(REPO)
    with log_path.open("wb") as logf:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--profile", "hil",
             "--set", f"security.dir={root}", "--set", f"security.port={port}"],
            stdout=logf, stderr=subprocess.STDOUT, cwd=REPO, env=env)
    info = {"root": root, "port": port, "profile": prof, "log": log_path, "proc": proc,
            "endpoint": f"tls/127.0.0.1:{port}"}
    try:
        deadline = time.monotonic() + 30
        while True:  # the router creates the material on first use, then listens
            try:
                _client(info, "supervisor").close()
                break
            except (BusError, Exception):
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.fail("router did not come up:\n" + log_path.read_text())
                time.sleep(0.3)
        yield info
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _client(info: dict[str, object], service: str) -> Bus:
    cfg = security.client_config_path(info["profile"], service)
    return Bus(ZenohConfig(mode="client", connect=[str(info["endpoint"])],
                           config_file=str(cfg), timeout_s=5.0),
               vehicle="uav1", service=service).open()


def _raw_session(endpoint: str, tls: dict[str, object] | None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def _opens(endpoint: str, tls: dict[str, object] | None) -> bool:
    """Whether a session opens within 8 s (zenoh raises, or we give up)."""
    result: dict[str, object] = {}

    def _try() -> None:
        try:
            result["s"] = _raw_session(endpoint, tls)
        except Exception as exc:
            result["e"] = exc

    t = threading.Thread(target=_try, daemon=True)
    t.start()
    t.join(8)
    s = result.get("s")
    if isinstance(s, zenoh.Session):
        s.close()
        return True
    return False


def test_no_certificate_and_another_ca_cannot_connect(router: dict[str, object],
                                                      tmp_path: Path) -> None:
    root = Path(str(router["root"]))
    port = int(router["port"])
    # Plain TCP to a TLS-only router: nothing listens for it.
    assert not _opens(f"tcp/127.0.0.1:{port}", None)
    # TLS without a client certificate (trusting the right CA): the router demands one.
    assert not _opens(str(router["endpoint"]), {"root_ca_certificate": str(root / "ca.pem")})
    # A certificate from another CA, named like a real service.
    other = _profile(tmp_path / "other", port)
    security.init_material(other)
    m = security.Material(tmp_path / "other")
    cn = security.common_name("supervisor", "uav1")
    assert not _opens(str(router["endpoint"]), {
        "root_ca_certificate": str(root / "ca.pem"), "enable_mtls": True,
        "connect_private_key": str(m.key(cn)), "connect_certificate": str(m.cert(cn))})
    # Control: the profile's own supervisor certificate does connect.
    m_ok = security.Material(root)
    assert _opens(str(router["endpoint"]), {
        "root_ca_certificate": str(root / "ca.pem"), "enable_mtls": True,
        "connect_private_key": str(m_ok.key(cn)), "connect_certificate": str(m_ok.cert(cn))})


def _wait(pred: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


def test_explorer_cannot_command_or_fake_poses_but_its_goal_goes_through(
        router: dict[str, object]) -> None:
    onboard = _client(router, "onboard")
    planner = _client(router, "global_planner")
    explorer = _client(router, "explorer")
    supervisor = _client(router, "supervisor")
    mocap = _client(router, "mocap")
    seen: list[str] = []
    try:
        onboard.subscribe("mission/cmd", lambda m: seen.append(f"cmd {m.command}"))
        onboard.subscribe("pose/mocap", lambda m: seen.append(f"pose {m.position[0]}"))
        goals: list[Goal] = []
        planner.subscribe("explore/goal", goals.append)
        # Routes settle: the supervisor's own command and mocap's pose reach the onboard.
        assert _wait(lambda: (supervisor.publish("mission/cmd", MissionCmd(
            stamp=1.0, command="land")), "cmd land" in seen)[1], 10), seen
        assert _wait(lambda: (mocap.publish("pose/mocap", Pose(
            stamp=1.0, position=(7.0, 0, 1), orientation=(0, 0, 0, 1))),
            "pose 7.0" in seen)[1], 10), seen
        seen.clear()
        for _ in range(5):
            explorer.publish("mission/cmd", MissionCmd(stamp=2.0, command="abort"))
            explorer.publish("pose/mocap", Pose(stamp=2.0, position=(9.0, 0, 1),
                                                orientation=(0, 0, 0, 1)))
            explorer.put_raw("mission/cmd", b"not even msgpack")
            explorer.publish("explore/goal", Goal(stamp=2.0, position=(1, 2, 1), goal_id=4))
            time.sleep(0.1)
        assert _wait(lambda: len(goals) >= 5, 5), "the explorer's goals did not arrive"
        # A marker the onboard does receive, sent after the forgeries: they had their chance.
        assert _wait(lambda: (supervisor.publish("mission/cmd", MissionCmd(
            stamp=3.0, command="start")), "cmd start" in seen)[1], 10)
        assert "cmd abort" not in seen and "pose 9.0" not in seen, seen
        assert onboard.stats.decode_errors == 0, "the raw forgery reached the onboard"
        # The onboard itself may put its state, but not a command or a pose.
        states: list[OnboardState] = []
        supervisor.subscribe("onboard/state", states.append)
        cmds: list[MissionCmd] = []
        supervisor.subscribe("mission/cmd", cmds.append)
        assert _wait(lambda: (onboard.publish("onboard/state", OnboardState(
            stamp=1.0, state="HOVER")), bool(states))[1], 10)
        onboard.publish("mission/cmd", MissionCmd(stamp=4.0, command="abort"))
        time.sleep(0.5)
        assert not any(c.command == "abort" for c in cmds)
        # The router logged the explorer's denials, naming its certificate.
        log = Path(str(router["log"]))
        assert _wait(lambda: "access denied: explorer.uav1" in log.read_text()
                     and "mission/cmd" in log.read_text(), 5), log.read_text()[-3000:]
        text = log.read_text()
        assert any("explorer.uav1" in line and "Put (ingress) on flexhil/uav1/pose/mocap"
                   in line for line in text.splitlines()), text[-3000:]
    finally:
        for b in (onboard, planner, explorer, supervisor, mocap):
            b.close()


def test_only_the_mapper_answers_map_queries(router: dict[str, object]) -> None:
    import numpy as np

    from common.messages import MapSnapshot

    fake = _client(router, "explorer")
    asker = _client(router, "local_planner")
    try:
        fake.queryable("map", lambda _p: MapSnapshot(stamp=1.0, resolution_m=0.1,
                                                     occupied=np.zeros((0, 3), np.float32)))
        with pytest.raises(BusError):
            asker.get("map", MapSnapshot, timeout_s=1.5)
        mapper = _client(router, "mapper")
        try:
            mapper.queryable("map", lambda _p: MapSnapshot(
                stamp=2.0, resolution_m=0.2, occupied=np.zeros((1, 3), np.float32)))
            snap = None
            for _ in range(10):
                try:
                    snap = asker.get("map", MapSnapshot, timeout_s=1.0)
                    break
                except BusError:
                    continue
            assert snap is not None and snap.resolution_m == 0.2
        finally:
            mapper.close()
    finally:
        fake.close()
        asker.close()


# ---------------------------------------------------------------------------- pure parts


def test_generated_rules_follow_the_specs(tmp_path: Path) -> None:
    idents = {i.name: i for i in security.identities(REGISTRY, "uav1")}
    k = lambda t: keys.key("uav1", t)  # noqa: E731
    putters = {t: sorted(n for n, i in idents.items() if k(t) in i.put)
               for t in ("mission/cmd", "pose/mocap", "pose/truth", "pose/estimate", "imu")}
    assert putters["mission/cmd"] == ["supervisor"]
    assert putters["pose/mocap"] == ["mocap"]
    assert putters["pose/truth"] == ["labsim", "world"]
    assert putters["pose/estimate"] == ["slam"]
    assert sorted(n for n, i in idents.items() if k("map") in i.answer) == ["mapper"]
    # The onboard also puts the flight controller's IMU (hil-slam, autonomous).
    assert putters["imu"] == ["onboard", "world"]
    assert sorted(idents["onboard"].put) == sorted((k("onboard/state"), k("imu")))
    assert idents["onboard"].tokens == (keys.alive("uav1", "onboard"),)
    assert keys.alive("uav1", "recorder") in idents["supervisor"].tokens
    acl = security.access_control(list(idents.values()), "uav1")
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert {s["cert_common_names"][0] for s in acl["subjects"]} >= {"onboard.uav1",
                                                                     "mapper.uav1"}
    assert all(r["permission"] == "allow" for r in acl["rules"])
    # The onboard's Zenoh refuses messages bigger than what it subscribes (path/local).
    assert idents["onboard"].max_rx_bytes < 2 * 1024 * 1024


def test_material_files_and_modes(tmp_path: Path) -> None:
    prof = _profile(tmp_path / "m", 7447)
    res = security.init_material(prof)
    assert res.created_ca and "onboard.uav1" in res.issued
    m = security.Material(tmp_path / "m")
    for p in [m.ca_key, *(tmp_path / "m" / "keys").iterdir()]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    cfg = json.loads("\n".join(line for line in m.router_config.read_text().splitlines()
                               if not line.startswith("//")))
    assert cfg["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
    # Again: nothing reissued; ensure_material is a no-op when nothing changed.
    assert security.init_material(prof).issued == []
    before = m.cert("onboard.uav1").read_bytes()
    security.ensure_material(prof)
    assert m.cert("onboard.uav1").read_bytes() == before
    # Rotation replaces the CA and every key.
    rot = security.init_material(prof, force=True)
    assert rot.created_ca and m.cert("onboard.uav1").read_bytes() != before
    # A key readable by others is refused.
    os.chmod(m.key("onboard.uav1"), 0o644)
    with pytest.raises(security.SecurityError):
        security.client_config_path(prof, "onboard")


def test_the_router_never_listens_on_every_interface() -> None:
    from common.errors import ConfigError

    with pytest.raises(ConfigError):
        load_profile("hil", sets=["security.interface=0.0.0.0"], catalog=REGISTRY)
    assert load_profile("hil", catalog=REGISTRY).security.mode == "mtls"
    assert load_profile("sim", catalog=REGISTRY).security.mode == "off"
    assert load_profile("sim", sets=["security.mode=off"], catalog=REGISTRY).security.mode \
        == "off"


def test_denial_audit_reports_message_denials_not_cache_fills() -> None:
    from common.zenoh_log import DenialAudit

    out: list[tuple[str, str, str, int]] = []
    t = [0.0]
    audit = DenialAudit(lambda ident, _z, what, key, n: out.append((ident, what, key, n)),
                        clock=lambda: t[0])
    tgt = "zenoh::net::routing::interceptor::access_control:"
    zid = "f8d935d326f06104d35e51a03568e762"
    subj = f"Interface(lo)+CertCommonName(explorer.uav1)+Transport(Tls)+{zid}"
    audit.feed(f"TRACE rx-0 ThreadId(10) {tgt} ACL (ingress): caching permissions for "
               "`flexhil/uav1/explore/goal` ...")
    for what in ("Query (ingress)", "Put (ingress)", "Reply (ingress)"):
        audit.feed(f"TRACE rx-0 ThreadId(10) {tgt} {zid} on {subj} is unauthorized to {what} "
                   "on flexhil/uav1/explore/goal")
    assert out == []
    for _ in range(3):
        audit.feed(f"TRACE rx-0 ThreadId(10) {tgt} Using cached result: {zid} is unauthorized "
                   "to Put (ingress) on flexhil/uav1/mission/cmd")
    t[0] = 10.0
    audit.feed(f"TRACE rx-0 ThreadId(10) {tgt} Using cached result: {zid} is unauthorized "
               "to Put (ingress) on flexhil/uav1/mission/cmd")
    assert out[0] == ("explorer.uav1", "Put (ingress)", "flexhil/uav1/mission/cmd", 1)
    assert out[1][3] == 3  # two held back, reported with the next one
    assert audit.denied == 4


def test_zenoh_drops_what_the_onboard_may_not_receive(router: dict[str, object]) -> None:
    """The onboard's generated config caps Zenoh's own reassembly below path/local's 1 MiB
    plus a margin: a bigger message dies in Zenoh, before flexhil (or Python) sees a byte."""
    onboard = _client(router, "onboard")
    planner = _client(router, "local_planner")
    got: list[int] = []
    try:
        onboard.subscribe_raw(lambda _t, p: got.append(len(p)), "path/local")
        small = b"\x00" * 1000
        assert _wait(lambda: (planner.put_raw("path/local", small), bool(got))[1], 10)
        time.sleep(0.5)
        got.clear()
        planner.put_raw("path/local", b"\x00" * (3 * 1024 * 1024))
        # Under the cap: delivered.  Zenoh may reset the link that carried the oversized
        # message (seen under load: the next sample then lost), so it is sent until it arrives.
        assert _wait(lambda: (planner.put_raw("path/local", b"\x00" * (512 * 1024)),
                              bool(got))[1], 20)
        time.sleep(0.3)
        assert got and set(got) == {512 * 1024}, got
    finally:
        onboard.close()
        planner.close()


def test_the_deployed_json5_configs_are_what_router_and_services_load(tmp_path: Path) -> None:
    """``flexhil router --zenoh-config deploy/zenoh/ground-router.json5`` runs, and a service
    session built from ``deploy/zenoh/onboard-client.json5`` (as the deployed unit does with
    ``--zenoh-config``) reaches it."""
    from common.runtime import zenoh_with_overrides

    port = free_port("tcp")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEXHIL_")}
    env["PYTHONPATH"] = str(REPO)
    log = tmp_path / "router.log"
    with log.open("wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--zenoh-config",
             str(REPO / "deploy/zenoh/ground-router.json5"),
             "--listen", f"tcp/127.0.0.1:{port}"], stdout=f, stderr=subprocess.STDOUT,
            cwd=REPO, env=env)
    try:
        base = load_profile("sim", catalog=REGISTRY).zenoh
        zcfg = zenoh_with_overrides(base, connect=[f"tcp/127.0.0.1:{port}"],
                                    config_file=str(REPO / "deploy/zenoh/onboard-client.json5"))
        assert zcfg.mode == "client"  # from the file
        bus = None
        deadline = time.monotonic() + 20
        while bus is None:
            try:
                bus = Bus(zcfg, service="onboard").open()
            except BusError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.fail(log.read_text())
                time.sleep(0.3)
        try:
            assert bus.wait_alive("onboard", timeout_s=15)
        finally:
            bus.close()
        assert _wait(lambda: "ground-router.json5" in log.read_text(), 10), log.read_text()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert "ground-router.json5" in log.read_text(), log.read_text()
