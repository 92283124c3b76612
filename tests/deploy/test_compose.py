"""docker-compose.yml: valid for the compose client, commands exist in the CLI, profiles match.

The checks that need no Docker engine: compose's own validation, every container command against
the real ``flexhil`` CLI, compose profiles against ``common/data/profiles/*.yaml``, healthchecks
and start order, and the Dockerfile's inputs.  ``test_compose_run.py`` builds the image and runs
the compose file on a real engine.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from common.config import load_profile
from common.resources import data_dir
from services.registry import REGISTRY

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
ROUTER = "zenoh-router"
MISSION = "mission"
# Services that speak UDP to lab hardware (NatNet multicast, MAVLink) need the host network.
HOST_NETWORK = {"world", "mocap", "labsim", "onboard"}
# The shipped profiles (not $FLEXHIL_PROFILE_DIR: compose mounts the checkout's).
PROFILE_DIR = data_dir("profiles")


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _compose_client() -> list[str] | None:
    docker = shutil.which("docker")
    if docker:
        r = subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30,
                           check=False)
        if r.returncode == 0:
            return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def _env() -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if not k.startswith("FLEXHIL_")}
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _profile_names() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


@pytest.mark.parametrize("profile", [None, *_profile_names()])
def test_compose_client_validates(profile: str | None, tmp_path: Path) -> None:
    client = _compose_client()
    if client is None:
        pytest.skip("no compose client (docker compose / docker-compose): "
                    "run .ci/install-system-deps.sh")
    args = [*client, "-f", str(COMPOSE), "--project-directory", str(REPO)]
    env = _env()
    if profile:
        args += ["--profile", profile]
        env["FLEXHIL_PROFILE"] = profile
    r = subprocess.run([*args, "config"], capture_output=True, text=True, timeout=60,
                       env=env, check=False)
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    if profile:
        # The variable reached every command.
        for name, svc in resolved["services"].items():
            if name != ROUTER:
                cmd = svc["command"]
                assert cmd[cmd.index("--profile") + 1] == profile, name


def test_plain_up_selects_sim() -> None:
    """.env makes plain ``docker compose up`` the sim mission: both names, set alike (compose's
    ``config`` lists every service whatever the profile, so this reads the file; the run test
    in test_compose_run.py shows it on an engine)."""
    env = dict(line.split("=", 1) for line in (REPO / ".env").read_text().splitlines()
               if line.strip() and not line.startswith("#"))
    assert env == {"COMPOSE_PROFILES": "sim", "FLEXHIL_PROFILE": "sim"}


def test_every_command_exists_in_the_cli() -> None:
    services = _compose()["services"]
    assert ROUTER in services
    cli_exists = (REPO / "services" / "cli.py").is_file()
    procs = {}
    for name, svc in services.items():
        cmd = svc["command"]
        sub = cmd[0]
        if name == ROUTER:
            assert sub == "router"
        elif name == MISSION:
            assert sub == "mission"
        else:
            assert sub == name, f"container {name} runs {sub}"
            assert sub in REGISTRY, f"{sub} is not a flexhil service"
        if cli_exists:
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "services.cli", sub, "--help"], cwd=REPO, env=_env(),
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                stdin=subprocess.DEVNULL,
            )
    for name, p in procs.items():
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0, f"flexhil {services[name]['command'][0]} --help: {out}"
        # The options the containers pass must be options of that command.
        for opt in (o for o in services[name]["command"] if o.startswith("--")):
            assert opt in out, f"{name}: {opt} is not an option of the CLI\n{out}"


def test_compose_profiles_match_deploy_profiles() -> None:
    services = _compose()["services"]
    names = _profile_names()
    assert set(names) >= {"sim", "sim-slam", "hil", "hil-slam", "autonomous"}
    compose_profiles = {p for s in services.values() for p in s.get("profiles", [])}
    assert compose_profiles == set(names), "a compose profile has no profile YAML"
    assert "profiles" not in services[ROUTER], "the router must run in every configuration"
    assert set(services[MISSION]["profiles"]) == set(names), "a profile without its mission"
    for prof_name in names:
        enabled = set(load_profile(PROFILE_DIR / f"{prof_name}.yaml",
                                   catalog=REGISTRY).enabled_services())
        in_compose = {n for n, s in services.items() if prof_name in s.get("profiles", [])
                      and n != MISSION}
        assert in_compose == enabled, (
            f"profile {prof_name}: compose runs {sorted(in_compose)}, "
            f"profile {prof_name}.yaml enables {sorted(enabled)}"
        )


def test_service_containers_share_runs_router_and_network_rules() -> None:
    services = _compose()["services"]
    router = services[ROUTER]
    assert "7447:7447" in [str(p) for p in router["ports"]]
    assert "tcp/0.0.0.0:7447" in router["command"]
    for name, svc in services.items():
        # Built by deploy/build-image.sh, never pulled (no registry has it).
        assert "build" not in svc and svc["pull_policy"] == "never", name
        assert svc["image"] == "flexhil:latest"
        if name == ROUTER:
            continue
        cmd = svc["command"]
        assert cmd[cmd.index("--connect") + 1] == "tcp/zenoh-router:7447"
        if name != MISSION:
            assert cmd[cmd.index("--mode") + 1] == "client"
        assert re.fullmatch(r"\$\{FLEXHIL_PROFILE(:-\w+)?\}", cmd[cmd.index("--profile") + 1])
        # Only the mission writes runs; every container reads the same profiles.
        runs = [v for v in svc["volumes"] if str(v).endswith(":/app/runs")]
        assert len(runs) == (1 if name == MISSION else 0), name
        # The services' own runs/ (the mapper's journal) starts empty with every `up`.
        tmpfs = [str(t).split(":")[0] for t in svc.get("tmpfs") or []]
        assert tmpfs == ([] if name == MISSION else ["/app/runs"]), name
        for vol in svc["volumes"]:
            src = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", str(vol).split(":/")[0])
            if src != "./runs":
                assert (REPO / src).exists(), f"{name} mounts {src}, which is not in the repo"
        if name in HOST_NETWORK:
            assert svc.get("network_mode") == "host", name
            # Host-network containers reach the router through its published port.
            assert "zenoh-router:127.0.0.1" in svc["extra_hosts"]
        else:
            assert "network_mode" not in svc, name


def test_healthchecks_start_order_and_restarts() -> None:
    """Every container checks its liveliness token; services wait for a healthy router, the
    mission for the services of every profile; restarts as the supervisor's."""
    services = _compose()["services"]
    every_profile = set.intersection(*(
        set(load_profile(PROFILE_DIR / f"{p}.yaml", catalog=REGISTRY).enabled_services())
        for p in _profile_names()))
    for name, svc in services.items():
        test = svc["healthcheck"]["test"]
        assert test[:4] == ["CMD", "python", "-m", "common.health"], name
        token = {ROUTER: None, MISSION: "supervisor"}.get(name, name)
        if token is None:
            assert "--service" not in test
        else:
            assert test[test.index("--service") + 1] == token, name
        deps = svc.get("depends_on") or {}
        if name == ROUTER:
            assert not deps
            continue
        assert deps[ROUTER]["condition"] == "service_healthy", name
        if name == MISSION:
            assert svc["restart"] == "no"
            assert set(deps) == every_profile | {ROUTER}
            assert all(d["condition"] == "service_healthy" for d in deps.values())
        else:
            assert svc["restart"] == "on-failure", name
            assert svc["environment"]["FLEXHIL_EXIT_WITH"] == "supervisor", name


def test_dockerfile_inputs_exist() -> None:
    """The Dockerfile builds from what deploy/build-image.sh puts in its context."""
    text = (REPO / "deploy" / "Dockerfile").read_text()
    script = (REPO / "deploy" / "build-image.sh").read_text()
    froms = re.findall(r"^FROM\s+(\S+)", text, flags=re.M)
    assert froms and froms[0] == "${BASE}"
    assert {"ground", "onboard"} <= set(re.findall(r"^FROM\s+\S+\s+AS\s+(\S+)", text, flags=re.M))
    for line in re.findall(r"^COPY\s+(?!--from)(.+)$", text, flags=re.M):
        *sources, _dest = line.split()
        for src in sources:
            if src.endswith(".lock"):
                assert (REPO / "deploy" / src).is_file(), src
            else:
                assert src in ("wheelhouse", "dist") and f"$ctx/{src}" in script, src
    assert "--no-index" in text and "--require-hashes" in text
    assert "--network none" in script
    assert re.search(r'^ENTRYPOINT \["flexhil"\]', text, flags=re.M)
    assert re.search(r"^USER flexhil", text, flags=re.M)
