"""The images built offline by deploy/build-image.sh, and docker-compose.yml run on a real engine.

``docker compose up`` on the repository flies the sim mission to its end, leaves the run
directory on the host and stops every container; ``--profile hil`` flies the lab stand-in
through compose; the onboard image holds the base dependencies only.  Needs a Docker engine and
a compose client (``.ci/install-system-deps.sh`` installs docker.io, docker-compose and
mmdebstrap and starts dockerd); the first build takes a few minutes, later ones reuse the
wheelhouse, the base image and docker's layer cache.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
#: The image's user (deploy/Dockerfile), who writes the runs directory.
IMAGE_UID = 1000
#: What `flexhil demo` writes into a run directory (and so must the mission container).
RUN_FILES = ("map.bt", "trajectory.tum", "coverage.csv", "summary.json", "report.png",
             "flight.mcap")
UNSKIP = "run .ci/install-system-deps.sh as root (installs docker.io, docker-compose, " \
         "mmdebstrap and starts dockerd)"

pytestmark = [pytest.mark.docker, pytest.mark.integration, pytest.mark.slow]


def _env() -> dict[str, str]:
    # The compose settings come from each test, not from the caller's FLEXHIL_* variables.
    return {k: v for k, v in os.environ.items() if not k.startswith(("FLEXHIL_", "COMPOSE_"))}


def _run(argv: list[str], timeout_s: float, env: dict[str, str] | None = None,
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                          env=env or _env(), cwd=REPO, stdin=subprocess.DEVNULL, check=False)


def _compose_client() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and _run([docker, "compose", "version"], 30).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


@pytest.fixture(scope="session")
def images() -> dict[str, int]:
    """Build flexhil:latest and flexhil-onboard:latest with deploy/build-image.sh; their sizes."""
    if shutil.which("docker") is None:
        pytest.skip(f"no docker client: {UNSKIP}")
    if _run(["docker", "info"], 60).returncode != 0:
        pytest.skip(f"no Docker engine answers `docker info`: {UNSKIP}")
    env = _env()
    env["DEPLOY_PYTHON"] = sys.executable
    r = _run(["bash", str(REPO / "deploy" / "build-image.sh")], 2400, env)
    if r.returncode != 0 and "mmdebstrap is missing" in r.stderr:
        pytest.skip(f"no base image: no registry serves python:3.11-slim and mmdebstrap is "
                    f"not installed: {UNSKIP}")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    sizes = {}
    for tag in ("flexhil:latest", "flexhil-onboard:latest"):
        out = _run(["docker", "image", "inspect", "-f", "{{.Size}}", tag], 60)
        assert out.returncode == 0, out.stderr
        sizes[tag] = int(out.stdout.strip())
    return sizes


@dataclass
class Project:
    """One compose project on the repository's docker-compose.yml, removed afterwards."""

    client: list[str]
    name: str
    env: dict[str, str]

    def __call__(self, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
        return _run([*self.client, "-p", self.name, "-f", str(COMPOSE), "--project-directory",
                     str(REPO), *args], timeout_s, self.env)

    def logs(self) -> str:
        r = self("logs", "--no-color", "--tail", "30")
        return (r.stdout + r.stderr)[-12000:]

    def containers(self) -> dict[str, tuple[str, int]]:
        """``{compose service: (state, exit code)}`` of every container of the project."""
        r = _run(["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={self.name}",
                  "--format", "{{.ID}}"], 60)
        assert r.returncode == 0, r.stderr
        out = {}
        for cid in r.stdout.split():
            fmt = ('{{index .Config.Labels "com.docker.compose.service"}} {{.State.Status}} '
                   '{{.State.ExitCode}}')
            info = _run(["docker", "inspect", "-f", fmt, cid], 60).stdout.split()
            out[info[0]] = (info[1], int(info[2]))
        return out


@pytest.fixture
def project(images: dict[str, int], tmp_path: Path) -> Iterator[Project]:
    client = _compose_client()
    if client is None:
        pytest.skip(f"no compose client (docker compose / docker-compose): {UNSKIP}")
    runs = tmp_path / "runs"
    runs.mkdir()
    env = _env()
    env["FLEXHIL_RUNS_DIR"] = str(runs)
    if os.geteuid() == 0:
        # The mission runs as the image's user, never as root: give it the directory.
        os.chown(runs, IMAGE_UID, IMAGE_UID)
    else:
        env["FLEXHIL_UID"], env["FLEXHIL_GID"] = str(os.getuid()), str(os.getgid())
    proj = Project(client, f"flexhil-test-{uuid.uuid4().hex[:8]}", env)
    try:
        yield proj
    finally:
        proj("down", "--volumes", "--remove-orphans", "--timeout", "20", timeout_s=180)


def _map_scans(run: Path) -> int:
    """Scans in the run's saved map (its recorded ``event/map_saved``)."""
    from services.supervisor.flight import FlightReader

    reader = FlightReader(run / "flight.mcap")
    saved = [r.message() for r in reader.records() if r.topic == "event/map_saved"]
    assert len(saved) == 1, saved
    return int(saved[0].data["scans_inserted"])


def _world_published(project: Project) -> dict[str, int]:
    """What the world container published in its last run (its ``published=`` log line)."""
    from common.runtime import PUBLISHED_TAG

    r = project("logs", "--no-color", "world")
    lines = [ln for ln in r.stdout.splitlines() if "world down;" in ln and PUBLISHED_TAG in ln]
    assert lines, r.stdout[-3000:]
    return json.loads(lines[-1].split(PUBLISHED_TAG, 1)[1])


def _run_dir(runs: Path, profile: str) -> Path:
    found = sorted(runs.glob(f"*-{profile}"))
    assert len(found) == 1, f"expected one run directory in {runs}, found {found}"
    return found[0]


def _assert_all_stopped(project: Project) -> dict[str, tuple[str, int]]:
    states = project.containers()
    assert "mission" in states and "zenoh-router" in states, states
    assert all(state == "exited" for state, _ in states.values()), states
    assert all(code == 0 for _, code in states.values()), states
    return states


def _sim_run(project: Project) -> dict:
    """One plain ``docker compose up``; its run directory checked, its summary."""
    runs = Path(project.env["FLEXHIL_RUNS_DIR"])
    before = set(runs.iterdir())
    r = project("up", "--no-color", timeout_s=1200)
    logs = r.stdout[-6000:] + r.stderr[-3000:]
    assert r.returncode == 0, logs
    new = sorted(set(runs.glob("*-sim")) - before)
    assert len(new) == 1, f"expected one new run directory in {runs}, found {new}"
    run = new[0]
    missing = [f for f in RUN_FILES if not (run / f).is_file()]
    assert not missing, (missing, sorted(p.name for p in run.iterdir()), logs)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, logs)
    assert summary["profile"] == "sim"
    assert summary["coverage"] >= 0.95, summary
    assert summary["collisions"] == 0, summary
    # Written by the mission container's user, not root.
    assert (run / "summary.json").stat().st_uid != 0 or os.geteuid() != 0
    # The map is this run's: it holds no more scans than the world published in this run (a
    # mapper resuming an earlier run's snapshot holds that run's too).  Not the recorded count:
    # the recorder may drop a few scans on a loaded machine, the mapper's link not.
    inserted = _map_scans(run)
    published = _world_published(project)["scan"]
    assert 0 < inserted <= published, (inserted, published)
    states = _assert_all_stopped(project)
    assert set(states) == {"zenoh-router", "world", "mapper", "explorer", "global_planner",
                           "local_planner", "onboard", "mission"}, states
    return summary


def test_plain_compose_up_flies_the_sim_mission(project: Project) -> None:
    """``docker compose up`` as a user types it (.env picks sim): mission, files, all stopped;
    and again, in the same (restarted) containers, from an empty map."""
    _sim_run(project)
    # compose starts the same containers again; the mapper must not resume the first map.
    _sim_run(project)


def test_compose_hil_profile_flies_the_lab_stand_in(project: Project, tmp_path: Path) -> None:
    """``--profile hil`` (labsim's emulated drone and Motive) to completion; the exit status of
    ``up --exit-code-from mission`` is the mission's."""
    from common.resources import data_dir

    profiles = tmp_path / "profiles"
    shutil.copytree(data_dir("profiles"), profiles)
    hil = yaml.safe_load((profiles / "hil.yaml").read_text())
    svc = hil["services"]
    # A corner of the lab, as tests/system/test_up.py flies it, so the run stays short; the
    # stand-in streams unicast (no multicast route needed on the host network).
    svc["explorer"]["params"].update(world_size_m=[3.5, 4.0], world_center_m=[-2.0, 0.0])
    svc["labsim"]["params"]["multicast"] = False
    (profiles / "hil.yaml").write_text(yaml.safe_dump(hil, sort_keys=False))
    profiles.chmod(0o755)
    project.env.update(FLEXHIL_PROFILE="hil", FLEXHIL_PROFILE_DIR=str(profiles))
    r = project("--profile", "hil", "up", "--no-color", "--exit-code-from", "mission",
                timeout_s=1200)
    logs = r.stdout[-6000:] + r.stderr[-3000:]
    assert r.returncode == 0, logs + project.logs()
    run = _run_dir(Path(project.env["FLEXHIL_RUNS_DIR"]), "hil")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["outcome"] == "complete", (summary, logs)
    assert summary["collisions"] == 0, summary
    assert (run / "report.png").is_file() and (run / "map.bt").is_file()
    states = project.containers()
    assert {"labsim", "mocap", "world", "mission"} <= set(states), states
    assert states["mission"] == ("exited", 0), states
    assert all(state == "exited" for state, _ in states.values()), states


def test_onboard_image_has_no_ground_packages(images: dict[str, int],
                                              record_property: pytest.RecordProperty) -> None:
    """The onboard image runs the vehicle's services and cannot import the ground's packages."""
    probe = (
        "import importlib, json\n"
        "ground = ['pybullet', 'scipy', 'matplotlib', 'numba', 'trimesh', 'octomap', 'mcap',\n"
        "          'embreex', 'psutil', 'small_gicp']\n"
        "present = []\n"
        "for m in ground:\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "        present.append(m)\n"
        "    except ImportError:\n"
        "        pass\n"
        "import services.onboard.service, services.mocap.service, zenoh, pymavlink\n"
        "from pymavlink.dialects.v20 import common\n"
        "print(json.dumps(present))\n"
    )
    r = _run(["docker", "run", "--rm", "--network", "none", "--entrypoint", "python",
              "flexhil-onboard:latest", "-c", probe], 120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []
    # The CLI runs there, as the image's user, and knows the vehicle's services.
    r = _run(["docker", "run", "--rm", "--network", "none", "flexhil-onboard:latest",
              "onboard", "--help"], 120)
    assert r.returncode == 0 and "--profile" in r.stdout, r.stdout + r.stderr
    r = _run(["docker", "run", "--rm", "--network", "none", "--entrypoint", "id",
              "flexhil-onboard:latest", "-u"], 60)
    assert r.stdout.strip() == str(IMAGE_UID)
    mb = images["flexhil-onboard:latest"] / 1e6
    record_property("onboard_image_mb", round(mb, 1))
    record_property("ground_image_mb", round(images["flexhil:latest"] / 1e6, 1))
    assert mb <= 350, f"onboard image is {mb:.0f} MB (target <= 350 MB)"
