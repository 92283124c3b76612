"""Fixtures of the deployment tests: a throwaway sshd on 127.0.0.1, network namespaces."""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    # importlib import mode does not put this folder on sys.path; the helpers live here.
    sys.path.insert(0, str(HERE))

SSHD_CANDIDATES = ("/usr/sbin/sshd", "/usr/local/sbin/sshd")
SFTP_CANDIDATES = (
    "/usr/lib/openssh/sftp-server",
    "/usr/libexec/openssh/sftp-server",
    "/usr/libexec/sftp-server",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def find_sshd() -> str | None:
    found = shutil.which("sshd")
    if found:
        return found
    return next((p for p in SSHD_CANDIDATES if os.access(p, os.X_OK)), None)


@dataclass(frozen=True)
class Sshd:
    """A running throwaway sshd and what a client needs to reach it."""

    port: int
    user: str
    identity: Path
    known_hosts: Path
    log: Path

    @property
    def ssh_options(self) -> list[str]:
        return [
            f"UserKnownHostsFile={self.known_hosts}",
            "StrictHostKeyChecking=yes",
            "GlobalKnownHostsFile=/dev/null",
        ]

    def ssh(self, command: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
        argv = ["ssh", "-p", str(self.port), "-i", str(self.identity), "-o", "BatchMode=yes",
                "-o", "ConnectTimeout=10", "-o", "IdentitiesOnly=yes"]
        for o in self.ssh_options:
            argv += ["-o", o]
        argv += [f"{self.user}@127.0.0.1", command]
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                              stdin=subprocess.DEVNULL, check=False)


@pytest.fixture
def sshd(tmp_path: Path) -> Iterator[Sshd]:
    """An sshd on 127.0.0.1:<free port> with a host key and a user key made in ``tmp_path``."""
    exe = find_sshd()
    if exe is None:
        pytest.skip("sshd is not installed (run .ci/install-system-deps.sh: openssh-server)")
    sftp = next((p for p in SFTP_CANDIDATES if os.access(p, os.X_OK)), None)
    d = tmp_path / "sshd"
    d.mkdir()
    for name in ("host_key", "user_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", f"flexhil-test-{name}",
                        "-f", str(d / name)], check=True, timeout=30)
    (d / "authorized_keys").write_text((d / "user_key.pub").read_text())
    (d / "authorized_keys").chmod(0o600)
    port = _free_port()
    config = d / "sshd_config"
    lines = [
        f"Port {port}",
        "ListenAddress 127.0.0.1",
        f"HostKey {d / 'host_key'}",
        f"PidFile {d / 'sshd.pid'}",
        f"AuthorizedKeysFile {d / 'authorized_keys'}",
        # The keys live in pytest's tmp tree, whose parents are not owned by the login user.
        "StrictModes no",
        "UsePAM no",
        "PasswordAuthentication no",
        "KbdInteractiveAuthentication no",
        "PubkeyAuthentication yes",
        "PermitRootLogin prohibit-password",
        "LogLevel VERBOSE",
    ]
    if sftp:
        # scp speaks SFTP by default since OpenSSH 9.
        lines.append(f"Subsystem sftp {sftp}")
    config.write_text("\n".join(lines) + "\n")
    if os.geteuid() == 0:
        # Privilege separation needs this directory when sshd runs as root.
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
    log = d / "sshd.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([exe, "-D", "-e", "-f", str(config)], stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 15
        while True:
            if proc.poll() is not None:
                pytest.fail(f"sshd exited with {proc.returncode}: {log.read_text()}")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.fail(f"sshd did not listen on {port} within 15 s: {log.read_text()}")
                time.sleep(0.1)
        host_pub = (d / "host_key.pub").read_text().split()
        known = d / "known_hosts"
        known.write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
        yield Sshd(port=port, user=getpass.getuser(), identity=d / "user_key",
                   known_hosts=known, log=log)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
