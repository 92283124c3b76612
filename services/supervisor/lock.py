"""One supervisor per vehicle: an exclusive ``flock`` on a file named after the vehicle.

Two ``flexhil up`` for one vehicle would start two onboards on one autopilot and two mappers
writing one map.  The lock is the kernel's (``fcntl.flock``): it goes with the process however
that ends, SIGKILL included, so a stale lock file never blocks the next run.  The holder writes
its PID into the file so the refused one can say who holds it.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
from collections.abc import Mapping
from pathlib import Path

from common.errors import SupervisorError

log = logging.getLogger(__name__)

#: Directory for the lock files (tests point it at a directory of their own).
LOCK_DIR_ENV = "FLEXHIL_RUNTIME_DIR"


def lock_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where the lock files live: ``$FLEXHIL_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/flexhil``
    (per user, cleared at logout), else ``$XDG_STATE_HOME/flexhil`` or
    ``~/.local/state/flexhil``."""
    env = os.environ if env is None else env
    if env.get(LOCK_DIR_ENV):
        return Path(env[LOCK_DIR_ENV])
    if env.get("XDG_RUNTIME_DIR"):
        return Path(env["XDG_RUNTIME_DIR"]) / "flexhil"
    state = env.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "flexhil"


class VehicleLock:
    """Exclusive lock of one vehicle id, held from :meth:`acquire` until :meth:`release`.

    Parameters
    ----------
    vehicle
        Vehicle id (the profile's ``vehicle``).
    directory
        Where the lock file goes (default :func:`lock_dir`).
    """

    def __init__(self, vehicle: str, directory: Path | None = None) -> None:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", vehicle) or "_"
        self.vehicle = vehicle
        self.path = (directory or lock_dir()) / f"supervisor-{safe}.lock"
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or fail at once.

        Raises
        ------
        SupervisorError
            Another process holds the lock (its PID is in the message), or the lock file cannot
            be created.
        """
        if self._fd is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            raise SupervisorError(f"cannot create the lock file {self.path}: {exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            raise SupervisorError(
                f"vehicle {self.vehicle!r} is already supervised by "
                + (f"PID {holder}" if holder else "another process")
                + f" (lock {self.path}); stop it first, or give this run another vehicle id"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        log.info("holding %s", self.path)

    def release(self) -> None:
        """Give the lock up (idempotent).  The file stays: removing it would race a newcomer
        that has opened it but not yet locked it."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


def _read_pid(fd: int) -> int | None:
    try:
        raw = os.pread(fd, 32, 0).decode(errors="replace").strip()
        return int(raw) if raw else None
    except (OSError, ValueError):
        return None
