"""Unit tests of the pure deployment planning (services/deploy/core) and the rendered files."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from common.errors import DeployError
from services.deploy.core import (
    DeployOptions,
    base_dependencies,
    parse_endpoint,
    parse_target,
    plan_deploy,
    render_launcher,
    render_unit,
    render_zenoh_client,
    service_command,
    strip_json5_comments,
)
from services.deploy.core.plan import UNIT_NAME

REPO = Path(__file__).resolve().parents[2]
UNIT = (REPO / "deploy/systemd/flexhil-onboard.service").read_text()
LAUNCHER = (REPO / "services/deploy/remote/flexhil-onboard-launch.sh").read_text()
INSTALLER = (REPO / "services/deploy/remote/install-onboard.sh").read_text()
ZENOH_CLIENT = (REPO / "deploy/zenoh/onboard-client.json5").read_text()


def _opts(**kw) -> DeployOptions:
    base = dict(
        target=parse_target("pi@vehicle1", port=2222, identity="/home/me/.ssh/id_ed25519"),
        profile_file="/x/hil.yaml",
        ground_router="tcp/10.0.0.1:7447",
        repo="/src/flexhil",
        base_deps=base_dependencies((REPO / "pyproject.toml").read_text()),
        stage="/tmp/stage",
        cache="/tmp/cache",
        python_tag="cp311",
        arch="x86_64",
    )
    base.update(kw)
    return DeployOptions(**base)


def test_parse_target_variants() -> None:
    t = parse_target("pi@vehicle1.lab", port=2200, options=("UserKnownHostsFile=/tmp/kh",))
    assert (t.user, t.host, t.port) == ("pi", "vehicle1.lab", 2200)
    assert t.destination == "pi@vehicle1.lab"
    assert parse_target("10.1.2.3").destination == "10.1.2.3"


@pytest.mark.parametrize(
    "spec",
    ["pi@", "@host", "pi@host;rm -rf /", "pi@ho st", "p i@host", "pi@-oProxyCommand=x", ""],
)
def test_parse_target_rejects_malformed(spec: str) -> None:
    with pytest.raises(DeployError):
        parse_target(spec)


def test_parse_target_rejects_bad_port_and_options() -> None:
    with pytest.raises(DeployError, match="port"):
        parse_target("pi@h", port=70000)
    with pytest.raises(DeployError, match="ssh option"):
        parse_target("pi@h", options=("ProxyCommand=sh -c 'x'",))
    with pytest.raises(DeployError, match="identity"):
        parse_target("pi@h", identity="/tmp/k;id")


@pytest.mark.parametrize("ep", ["tcp/10.0.0.1:7447", "udp/ground:7447", "tcp/[::1]:7447"])
def test_parse_endpoint_ok(ep: str) -> None:
    assert parse_endpoint(ep) == ep


@pytest.mark.parametrize("ep", ["10.0.0.1:7447", "tcp/host", "tcp/host:99999", "tcp/a b:1", ""])
def test_parse_endpoint_bad(ep: str) -> None:
    with pytest.raises(DeployError, match="endpoint"):
        parse_endpoint(ep)


def test_base_dependencies_exclude_extras() -> None:
    deps = base_dependencies((REPO / "pyproject.toml").read_text())
    names = {d.split(">")[0].split("<")[0].split("=")[0].strip().lower() for d in deps}
    assert "eclipse-zenoh" in names and "numpy" in names
    # The heavy ground extra must never reach the onboard computer.
    assert not names & {"pybullet", "embreex", "numba", "matplotlib", "scipy"}
    with pytest.raises(DeployError):
        base_dependencies("[project]\nname='x'\n")
    with pytest.raises(DeployError):
        base_dependencies("not = [toml")


def test_options_validate_paths_and_names() -> None:
    with pytest.raises(DeployError, match="prefix"):
        _opts(prefix="relative/dir")
    with pytest.raises(DeployError, match="prefix"):
        _opts(prefix="/opt/$(id)")
    with pytest.raises(DeployError, match="prefix"):
        _opts(prefix="/opt/../etc")
    with pytest.raises(DeployError, match="init"):
        _opts(init="upstart")
    with pytest.raises(DeployError, match="endpoint"):
        _opts(ground_router="ground:7447")
    with pytest.raises(DeployError, match="service"):
        _opts(service="onboard; reboot")


def test_wheelhouse_key_depends_on_deps_and_target() -> None:
    a = _opts()
    assert a.wheelhouse == _opts().wheelhouse
    assert a.wheelhouse != _opts(arch="aarch64").wheelhouse
    assert a.wheelhouse != _opts(python_tag="cp312").wheelhouse
    assert a.wheelhouse != _opts(base_deps=("numpy",)).wheelhouse
    assert a.wheelhouse != _opts(lock="/src/flexhil/deploy/requirements-onboard.lock",
                                 lock_digest="ab12").wheelhouse
    assert a.wheelhouse.startswith("/tmp/cache/wheelhouse-cp311-x86_64-")


def test_service_command_and_unit() -> None:
    o = _opts(prefix="/srv/fh", vehicle="uav2")
    cmd = service_command(o)
    assert cmd[:2] == ["/srv/fh/venv/bin/flexhil", "onboard"]
    assert cmd[cmd.index("--profile") + 1] == "/srv/fh/etc/profile.yaml"
    assert cmd[cmd.index("--connect") + 1] == "tcp/10.0.0.1:7447"
    assert cmd[cmd.index("--mode") + 1] == "client"
    assert cmd[cmd.index("--vehicle") + 1] == "uav2"
    unit = render_unit(UNIT, o)
    lines = dict(
        line.split("=", 1) for line in unit.splitlines() if "=" in line and not line.startswith("#")
    )
    assert lines["ExecStart"] == " ".join(cmd)
    assert lines["Restart"] == "always" and float(lines["RestartSec"]) > 0
    assert lines["StartLimitIntervalSec"] == "0"  # systemd never gives up restarting it
    # A dedicated user, never the deploying one (pi) nor root, and a hardened sandbox.
    assert lines["User"] == "flexhil" and lines["Group"] == "flexhil"
    assert lines["NoNewPrivileges"] == "yes"
    assert lines["ProtectSystem"] == "strict" and lines["StateDirectory"] == "flexhil"
    assert lines["MemoryMax"] == "80M"  # the onboard budget (issue 6: peak RSS <= 80 MB)
    assert lines["WantedBy"] == "multi-user.target"
    # No --connect-timeout: the service waits for the ground router as long as it takes.
    assert "--connect-timeout" not in lines["ExecStart"]
    assert "@" not in unit
    with pytest.raises(DeployError, match="service user"):
        _opts(service_user="root")


def test_rendered_unit_passes_systemd_analyze_verify(tmp_path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    prefix = tmp_path / "fh"
    exe = prefix / "venv" / "bin" / "flexhil"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    unit = tmp_path / UNIT_NAME
    unit.write_text(render_unit(UNIT, _opts(prefix=str(prefix))))
    # --man=no: the Documentation= link is a file on the target; root: the User= need not
    # exist for verify, but keep the run independent of this machine's users.
    r = subprocess.run([analyze, "verify", "--man=no", str(unit)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Unknown" not in r.stderr and "Invalid" not in r.stderr, r.stderr


def test_launcher_renders_to_valid_bash() -> None:
    text = render_launcher(LAUNCHER, _opts(prefix="/tmp/fh_prefix"))
    assert "@COMMAND@" not in text and "@PREFIX@" not in text
    r = subprocess.run(["bash", "-n"], input=text, text=True, capture_output=True, timeout=10)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["bash", "-n"], input=INSTALLER, text=True, capture_output=True, timeout=10)
    assert r.returncode == 0, r.stderr


def test_render_fails_on_unknown_placeholder() -> None:
    with pytest.raises(DeployError, match="placeholder"):
        render_unit(UNIT + "\nX=@NOPE@\n", _opts())


def test_zenoh_client_render_is_a_valid_zenoh_config() -> None:
    text = render_zenoh_client(ZENOH_CLIENT, "tcp/10.9.8.7:7447")
    cfg = json.loads(strip_json5_comments(text))
    assert cfg["mode"] == "client"
    assert cfg["connect"]["endpoints"] == ["tcp/10.9.8.7:7447"]
    # Zenoh itself must accept it (and the shipped templates).
    z = zenoh.Config.from_json5(text)
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/10.9.8.7:7447"]
    for name in ("onboard-client.json5", "ground-router.json5"):
        zenoh.Config.from_file(str(REPO / "deploy/zenoh" / name))
    router_text = (REPO / "deploy/zenoh/ground-router.json5").read_text()
    router = json.loads(strip_json5_comments(router_text))
    assert router["mode"] == "router" and router["listen"]["endpoints"]


def test_strip_comments_keeps_slashes_inside_strings() -> None:
    text = '{"a": "tcp//x", // comment\n "b": "c\\"//d"} // tail'
    assert json.loads(strip_json5_comments(text)) == {"a": "tcp//x", "b": 'c"//d'}


def test_plan_order_and_contents() -> None:
    o = _opts(prefix="/tmp/fh", init="launcher")
    steps = plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "name: hil\n")
    names = [s.name for s in steps]
    assert names[:3] == ["sources", "build-wheel", "wheelhouse"]
    assert names[-4:] == ["preflight", "remote-stage", "copy", "install"]
    by = {s.name: s for s in steps}
    # The wheelhouse holds base deps only and is cached by a stamp.
    wh = by["wheelhouse"]
    assert wh.stamp == f"{o.wheelhouse}/.complete"
    assert "pybullet" not in " ".join(wh.argv) and "numpy>=1.26" in wh.argv
    assert "--no-deps" in by["build-wheel"].argv
    # The wheel is built from a copy, never in the checkout.
    assert by["build-wheel"].argv[-1] == "/tmp/stage/src" == by["sources"].copy_to
    assert by["sources"].copy_from == "/src/flexhil"
    assert set(by["sources"].copy_items) >= {"pyproject.toml", "common", "services"}
    # Every remote command is bounded and non-interactive.
    for name in ("preflight", "remote-stage", "copy", "install"):
        argv = by[name].argv
        assert argv[0] in ("ssh", "scp")
        assert "BatchMode=yes" in argv and "ConnectTimeout=10" in argv
        assert ("-p" if argv[0] == "ssh" else "-P") in argv and "2222" in argv
        assert "-i" in argv and by[name].timeout_s > 0
    remote = shlex.split(by["install"].argv[-1])
    assert remote[:2] == ["bash", "/tmp/fh/stage/files/install-onboard.sh"]
    assert remote[2:5] == ["/tmp/fh/stage", "/tmp/fh", "launcher"]
    assert by["write:profile.yaml"].content == "name: hil\n"
    assert "tcp/10.0.0.1:7447" in (by["write:zenoh-client.json5"].content or "")
    assert by["copy"].argv[-1] == "pi@vehicle1:/tmp/fh/stage/"


def test_plan_cross_target_downloads_binary_wheels() -> None:
    o = _opts(python_tag="cp312", arch="aarch64", native=False)
    steps = plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "")
    wh = next(s for s in steps if s.name == "wheelhouse")
    assert wh.argv[3] == "download" and "--only-binary=:all:" in wh.argv
    assert wh.argv[wh.argv.index("--python-version") + 1] == "3.12"
    assert {"manylinux_2_28_aarch64", "manylinux2014_aarch64"} <= set(wh.argv)
    pre = next(s for s in steps if s.name == "preflight")
    assert "cp312-aarch64" in pre.argv[-1]


def test_plan_with_the_lock_installs_its_hashed_pins() -> None:
    lock = str(REPO / "deploy" / "requirements-onboard.lock")
    for native in (True, False):
        o = _opts(lock=lock, lock_digest="x", native=native)
        wh = next(s for s in plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "")
                  if s.name == "wheelhouse")
        assert wh.argv[wh.argv.index("-r") + 1] == lock
        assert "--require-hashes" in wh.argv and "--no-deps" in wh.argv
        assert not set(o.base_deps) & set(wh.argv)


def test_preflight_snippet_checks_the_interpreter() -> None:
    o = _opts()
    steps = plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "")
    remote = shlex.split(next(s for s in steps if s.name == "preflight").argv[-1])
    snippet = remote[2]
    want = f"cp{sys.version_info[0]}{sys.version_info[1]}"
    ok = subprocess.run([sys.executable, "-c", snippet.replace("cp311", want)],
                        capture_output=True, text=True, timeout=30)
    import platform

    if platform.machine() == "x86_64":
        assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, "-c", snippet.replace("cp311-x86_64", "cp27-sparc")],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode != 0 and "wheelhouse is for cp27-sparc" in bad.stderr


def test_dry_run_cli_prints_steps_and_changes_nothing(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    r = subprocess.run(
        ["bash", str(REPO / "deploy/deploy-onboard.sh"), "pi@vehicle1", "--dry-run",
         "--profile", "hil", "--ground-router", "tcp/10.0.0.1:7447", "--prefix", "/tmp/fh",
         "--port", "2222", "--cache", str(cache)],
        capture_output=True, text=True, timeout=120,
        env={"PATH": "/usr/bin:/bin", "DEPLOY_PYTHON": sys.executable, "HOME": str(tmp_path)},
    )
    assert r.returncode == 0, r.stderr
    for word in ("build-wheel", "wheelhouse", "preflight", "copy", "install", "dry run"):
        assert word in r.stdout
    assert "pi@vehicle1:/tmp/fh/stage/" in r.stdout
    assert not cache.exists()


def test_cli_rejects_bad_router_with_exit_code(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "deploy", "onboard", "pi@vehicle1", "--dry-run",
         "--ground-router", "ground:7447"],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert r.returncode == 1
    assert "endpoint" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "deploy", "onboard", "pi@vehicle1", "--dry-run",
         "--profile", "no-such-profile"],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert r.returncode == 2, r.stderr


def test_signing_key_is_shipped_owner_only_and_never_printed(tmp_path: Path) -> None:
    from services.deploy.runner import run_steps

    key = "ab" * 32
    o = _opts(prefix="/tmp/fh", init="launcher", stage=str(tmp_path / "stage"),
              mavlink_key_hex=key)
    assert key not in repr(o)
    cmd = service_command(o)
    assert cmd[cmd.index("--set") + 1] == \
        "mavlink_signing.key_file=/tmp/fh/etc/security/mavlink.key"
    steps = plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "name: hil\n")
    by = {s.name: s for s in steps}
    step = by["write:mavlink.key"]
    assert key not in step.render()  # what --dry-run prints
    assert "mkdir -p -m 0700" in by["remote-stage"].argv[-1]
    run_steps([step], echo=lambda _s: None)
    written = Path(step.write_path or "")
    assert written.read_text() == key + "\n"
    assert written.stat().st_mode & 0o777 == 0o600
    # Installed 0600 (owned by the service's user under systemd).
    assert re.search(r'install -m 0600 [^\n]*"\$STAGE/files/mavlink.key"', INSTALLER)
    # A profile without signing ships no key and passes no key file.
    plain = _opts()
    assert "--set" not in service_command(plain)
    assert "write:mavlink.key" not in {s.name for s in plan_deploy(
        plain, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "")}
    with pytest.raises(DeployError, match="64 lowercase hex"):
        _opts(mavlink_key_hex="not-a-key")


def test_dry_run_of_a_signing_profile_creates_no_key(tmp_path: Path) -> None:
    r = subprocess.run(
        ["bash", str(REPO / "deploy/deploy-onboard.sh"), "pi@vehicle1", "--dry-run",
         "--profile", "hil", "--ground-router", "tcp/10.0.0.1:7447", "--prefix", "/tmp/fh",
         "--cache", str(tmp_path / "cache")],
        capture_output=True, text=True, timeout=120,
        env={"PATH": "/usr/bin:/bin", "DEPLOY_PYTHON": sys.executable, "HOME": str(tmp_path)},
    )
    assert r.returncode == 0, r.stderr
    assert "write:mavlink.key" in r.stdout and "00" * 32 not in r.stdout
    assert not list(tmp_path.rglob("mavlink.key"))


def test_mtls_plan_ships_the_identity_with_a_0600_key(tmp_path) -> None:
    key = tmp_path / "onboard.uav1.key"
    key.write_text("KEY")
    o = _opts(ground_router="tls/10.0.0.1:7447",
              tls_files=(str(tmp_path / "ca.pem"), str(tmp_path / "c.pem"), str(key)),
              max_rx_bytes=2_000_000)
    steps = plan_deploy(o, UNIT, LAUNCHER, ZENOH_CLIENT, INSTALLER, "name: hil\n")
    by = {s.name: s for s in steps}
    assert by["copy:identity.key"].mode == 0o600 and by["copy:identity.key"].source == str(key)
    assert by["copy:ca.pem"].mode == 0o644
    assert not any("ca.key" in (s.source or "") for s in steps)
    cfg = json.loads(strip_json5_comments(by["write:zenoh-client.json5"].content or ""))
    tls = cfg["transport"]["link"]["tls"]
    assert tls["connect_private_key"] == "/opt/flexhil/etc/security/identity.key"
    assert tls["enable_mtls"] is True
    assert cfg["transport"]["link"]["rx"]["max_message_size"] == 2_000_000
    zenoh.Config.from_json5(by["write:zenoh-client.json5"].content or "")
    cmd = service_command(o)
    assert cmd[cmd.index("--zenoh-config") + 1] == "/opt/flexhil/etc/zenoh-client.json5"
    with pytest.raises(DeployError, match="tls/"):
        render_zenoh_client(ZENOH_CLIENT, "tcp/10.0.0.1:7447", ("a", "b", "c"))
