#!/usr/bin/env python3
"""Bootstrap and run: ``python3 dev.py demo`` (the main job) or ``python3 dev.py test``.

Creates ``.venv`` next to this file on first use and installs flexhil with its ground, slam and dev
extras (re-installing when ``pyproject.toml`` changes), then runs ``flexhil demo`` or the test
suite inside it.  Needs only Python >= 3.11 with pip and venv.

``test`` first runs ``.ci/install-system-deps.sh``, as CI does: as root (or with passwordless
sudo) on Debian/Ubuntu it installs what some tests need beyond Python (sshd, iproute2, the Docker
engine, the compose client, mmdebstrap) and starts dockerd; otherwise it says what is missing and
those tests skip, each naming that script.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("FLEXHIL_VENV", ROOT / ".venv"))
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".flexhil-installed"


def _ensure_env() -> None:
    want = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.is_file() and STAMP.read_text().strip() == want:
        return
    if not (BIN / "python").exists():
        print(f"creating virtual environment {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    py = str(BIN / "python")
    print("installing flexhil[ground,slam,dev] (first run takes a few minutes)", flush=True)
    subprocess.check_call([py, "-m", "pip", "install", "-q", "--upgrade", "pip"])
    subprocess.check_call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}[ground,slam,dev]"])
    STAMP.write_text(want)


def _system_deps() -> None:
    """Run .ci/install-system-deps.sh (idempotent; it never fails the test run)."""
    script = ROOT / ".ci" / "install-system-deps.sh"
    bash = shutil.which("bash")
    if not script.is_file() or bash is None:
        return
    rc = subprocess.call([bash, str(script)], cwd=ROOT)
    if rc != 0:
        print(f"dev.py: {script.name} exited with {rc}; the tests needing system packages "
              f"skip (run: sudo bash {script.relative_to(ROOT)})", flush=True)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("demo", "test", "flexhil", "install"):
        print(__doc__)
        return 2
    _ensure_env()
    cmd, rest = argv[0], argv[1:]
    env = dict(os.environ)
    env["PATH"] = str(BIN) + os.pathsep + env.get("PATH", "")
    if cmd == "install":
        return 0
    if cmd == "demo":
        return subprocess.call([str(BIN / "flexhil"), "demo", *rest], cwd=ROOT, env=env)
    if cmd == "flexhil":
        return subprocess.call([str(BIN / "flexhil"), *rest], cwd=ROOT, env=env)
    _system_deps()
    return subprocess.call([str(BIN / "python"), "-m", "pytest", *rest], cwd=ROOT, env=env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
