"""Deploy the onboard service over ssh to a real sshd on 127.0.0.1 and watch it join Zenoh.

The deployment goes through ``deploy/deploy-onboard.sh`` (wheel + base-dependency wheelhouse,
scp, offline virtualenv, pid-file launcher under a temporary prefix); the test runs the Zenoh
router the deployed service connects to and waits for its liveliness token.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml
import zenoh

from common.keys import alive

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "deploy" / "deploy-onboard.sh"
# Reused across runs: the wheelhouse needs the package index only the first time.
CACHE = Path(os.environ.get("DEPLOY_TEST_CACHE", "/tmp/flexhil-test-cache"))
# Services that run with the base dependencies only, best first; onboard is the real target.
CANDIDATES = ("onboard", "mocap", "explorer", "local_planner", "global_planner")

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _service_under_test() -> str:
    chosen = os.environ.get("DEPLOY_TEST_SERVICE")
    if chosen:
        return chosen
    for name in CANDIDATES:
        if (REPO / "services" / name / "cli.py").is_file() and (
            REPO / "services" / name / "service.py"
        ).is_file():
            return name
    pytest.skip("no light service has services/<svc>/cli.py and service.py yet to deploy")
    raise AssertionError("unreachable")


def _router(port: int, config_file: Path | None = None) -> zenoh.Session:
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    scheme = "tls" if config_file else "tcp"
    cfg.insert_json5("listen/endpoints", json.dumps([f"{scheme}/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def _alive(session: zenoh.Session, token: str) -> bool:
    replies = session.liveliness().get(token, timeout=2.0)
    return any(r.ok is not None for r in replies)


def _wait(pred, timeout_s: float, what: str, log: Path | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.5)
    tail = log.read_text()[-4000:] if log is not None and log.exists() else ""
    pytest.fail(f"{what} not within {timeout_s:.0f} s\n--- service log ---\n{tail}")


@pytest.mark.parametrize("security_mode", ["off", "mtls"])
def test_deploy_over_ssh_installs_starts_and_joins_zenoh(sshd, tmp_path: Path,
                                                         security_mode: str) -> None:
    service = _service_under_test()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        router_port = s.getsockname()[1]
    prefix = tmp_path / "onboard-prefix"
    launcher = prefix / "bin" / "flexhil-onboard-launch"
    log = prefix / "log" / "flexhil-onboard.log"
    # The sim profile, with the onboard MAVLink endpoint on a free port instead of PX4's 14540
    # so a concurrent test or a real autopilot link on this machine cannot collide with it.
    profile = tmp_path / "sim-deploy.yaml"
    raw = yaml.safe_load((REPO / "common" / "data" / "profiles" / "sim.yaml").read_text())
    if service == "onboard":
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            mav_port = s.getsockname()[1]
        entry = raw["services"].setdefault("onboard", {})
        entry.setdefault("params", {})["connection"] = f"udpin:127.0.0.1:{mav_port}"
    router_cfg = None
    if security_mode == "mtls":
        # The ground side's material (created here as `flexhil up` would on first use); the
        # deployment ships the service's own certificate and key, and the router enforces the
        # access rules on the deployed service too.
        raw["security"] = {"mode": "mtls", "dir": str(tmp_path / "security"),
                           "port": router_port}
    profile.write_text(yaml.safe_dump(raw, sort_keys=False))
    if security_mode == "mtls":
        from common import security
        from common.config import load_profile
        from services.registry import REGISTRY

        security.init_material(load_profile(profile, catalog=REGISTRY), REGISTRY)
        router_cfg = tmp_path / "security" / "zenoh" / "router.json5"
    session = _router(router_port, router_cfg)
    try:
        argv = ["bash", str(SCRIPT), f"{sshd.user}@127.0.0.1", "--port", str(sshd.port),
                "--identity", str(sshd.identity), "--prefix", str(prefix),
                "--profile", str(profile),
                "--ground-router", f"tcp/127.0.0.1:{router_port}", "--cache", str(CACHE),
                "--remote-python", sys._base_executable, "--service", service]
        for o in sshd.ssh_options:
            argv += ["--ssh-option", o]
        env = {k: v for k, v in os.environ.items() if not k.startswith("FLEXHIL_")}
        env["DEPLOY_PYTHON"] = sys.executable
        r = subprocess.run(argv, capture_output=True, text=True, timeout=900, env=env,
                           stdin=subprocess.DEVNULL)
        assert r.returncode == 0, f"deploy failed:\n{r.stdout}\n{r.stderr}\n{sshd.log.read_text()}"
        assert "deployed to" in r.stdout

        # What the installer left on the target.
        flexhil = prefix / "venv" / "bin" / "flexhil"
        assert flexhil.is_file()
        assert (prefix / "etc" / "profile.yaml").read_text() == profile.read_text()
        zcfg = (prefix / "etc" / "zenoh-client.json5").read_text()
        scheme = "tls" if security_mode == "mtls" else "tcp"
        assert f"{scheme}/127.0.0.1:{router_port}" in zcfg
        if security_mode == "mtls":
            key = prefix / "etc" / "security" / "identity.key"
            assert key.stat().st_mode & 0o777 == 0o600
            assert (prefix / "etc" / "security").stat().st_mode & 0o777 == 0o700
            assert str(key) in zcfg
            assert not list(prefix.rglob("ca.key")), "the CA's key left the ground station"
        # The offline venv holds the base dependencies only, never the ground extra.
        probe = subprocess.run(
            [str(prefix / "venv" / "bin" / "python"), "-c",
             "import zenoh, numpy, pymavlink, common, services\n"
             "import importlib.util as u; print(u.find_spec('pybullet') is None)"],
            capture_output=True, text=True, timeout=60,
        )
        assert probe.returncode == 0, probe.stderr
        assert probe.stdout.strip() == "True"
        assert str(prefix) not in str(Path(sys.executable).resolve())

        # The service runs from the launcher and declares its liveliness token on our router.
        token = alive("uav1", service)
        _wait(lambda: _alive(session, token), 90, f"liveliness token {token}", log)
        status = sshd.ssh(f"{launcher} status")
        assert status.returncode == 0 and "running" in status.stdout, status

        # Restart on failure: kill the service process, the launcher brings it back.
        sup = psutil.Process(int((prefix / "run" / "flexhil-onboard.pid").read_text()))
        children = sup.children()
        assert children, "the launcher has no service child"
        first = children[0].pid
        os.kill(first, signal.SIGKILL)
        _wait(lambda: any(c.pid != first for c in sup.children()), 30, "service restart", log)
        _wait(lambda: _alive(session, token), 90, f"{token} after the restart", log)
        assert "restarting" in log.read_text()

        # Stop over ssh: the token goes away and the pid file is removed.
        stop = sshd.ssh(f"{launcher} stop", timeout_s=90)
        assert stop.returncode == 0, stop
        _wait(lambda: not _alive(session, token), 30, f"{token} gone after stop", log)
        assert not (prefix / "run" / "flexhil-onboard.pid").exists()
    finally:
        if launcher.exists():
            subprocess.run([str(launcher), "stop"], capture_output=True, timeout=90, check=False)
        session.close()
