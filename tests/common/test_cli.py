"""The flexhil CLI lists every service of DESIGN.md, each with the common flags."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.registry import names

SERVICES = names()

REPO = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env={"COLUMNS": "200",
                                                                  "PATH": "/usr/bin:/bin"})


def test_help_lists_every_service() -> None:
    out = _cli("--help")
    assert out.returncode == 0, out.stderr
    for svc in SERVICES:
        assert svc in out.stdout


@pytest.mark.parametrize("svc", SERVICES)
def test_each_service_takes_the_common_flags(svc: str) -> None:
    out = _cli(svc, "--help")
    assert out.returncode == 0, out.stderr
    for flag in ("--profile", "--vehicle", "--connect", "--listen", "--mode"):
        assert flag in out.stdout, f"{svc} lacks {flag}"


def test_a_bad_lidar_address_exits_2_naming_the_field() -> None:
    out = _cli("lidar", "--profile", "autonomous", "--host", "not-an-ip")
    assert out.returncode == 2, out.stderr
    assert "host" in out.stderr and "not-an-ip" in out.stderr
