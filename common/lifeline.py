"""A supervised process dies with its supervisor.

``flexhil up`` starts each service in a session of its own (so a Ctrl-C at the terminal reaches
only the supervisor, which stops the services in order).  Nothing then ties a child to its
parent: a SIGKILLed supervisor used to leave every service running, and a second ``flexhil up``
could start beside the orphans (a second onboard even binds the same MAVLink port, which uses
``SO_REUSEADDR``).

The supervisor names itself in ``$FLEXHIL_PARENT_PID``; :func:`bind_to_parent`, called first
thing by the ``flexhil`` entry point, then

- asks the kernel for SIGTERM when the parent dies (``PR_SET_PDEATHSIG``), so the service's own
  stop path runs at once (the onboard's commands a land);
- or, with ``$FLEXHIL_ORPHAN_DELAY_S`` set, stops that much later instead: the supervisor gives
  every child but the onboard a delay, so the simulated autopilot (the world, labsim) still
  answers the onboard's final land, as the supervisor's own shutdown stops the vehicle side
  first;
- exits at once if the parent is already gone (it died while this process was starting, before
  the request could be made);
- watches ``getppid()`` in a thread: once orphaned, it arms a kernel timer whose SIGALRM
  (default action: terminate) ends the process ``grace_s`` later whatever it is doing, then
  sends SIGTERM itself (the death signal is tied to the parent *thread* that forked, so it is
  a backstop here, not the only mechanism).  A timer, not ``os._exit`` from the thread: a
  process stuck in interpreter finalization (a Zenoh session's teardown) never schedules a
  daemon thread again.  So nothing outlives the supervisor by much more than ``grace_s`` (1.2 s).

A process stopped with SIGSTOP, or one holding the GIL in a tight loop, cannot run this
thread; only the kernel's SIGTERM reaches the former once it is continued.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import MutableMapping

log = logging.getLogger(__name__)

#: PID of the supervisor a child must not outlive (set by the supervisor for its children).
PARENT_PID_ENV = "FLEXHIL_PARENT_PID"
#: Seconds an orphaned child may spend in its stop path before it is ended.
GRACE_ENV = "FLEXHIL_ORPHAN_GRACE_S"
DEFAULT_GRACE_S = 1.2
#: Seconds an orphaned child waits before it starts stopping (0: at once, by the kernel).
DELAY_ENV = "FLEXHIL_ORPHAN_DELAY_S"
#: Exit status of a child that started after its supervisor had gone.
ORPHAN_EXIT = 70
_PR_SET_PDEATHSIG = 1
_POLL_S = 0.05


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent (thread) dies.

    Returns
    -------
    bool
        True when the kernel accepted the request (Linux); False elsewhere.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def bind_to_parent(env: MutableMapping[str, str] | None = None) -> bool:
    """Tie this process's life to the supervisor named by ``$FLEXHIL_PARENT_PID``.

    The variable is removed from the environment, so a process this one starts is not bound
    to a grandparent.

    Parameters
    ----------
    env
        Environment to read (default ``os.environ``).

    Returns
    -------
    bool
        True when a parent was named and this process is now bound to it; False when no
        parent was named.  Does not return when the parent is already gone.
    """
    env = os.environ if env is None else env
    raw = env.pop(PARENT_PID_ENV, "").strip()
    grace_raw = env.pop(GRACE_ENV, "").strip()
    delay_raw = env.pop(DELAY_ENV, "").strip()
    if not raw:
        return False
    parent = int(raw)
    grace_s = float(grace_raw) if grace_raw else DEFAULT_GRACE_S
    delay_s = min(float(delay_raw), grace_s) if delay_raw else 0.0
    if delay_s <= 0:
        set_parent_death_signal(signal.SIGTERM)
    # The timer's end must terminate, not run a Python handler that needs the interpreter.
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    if os.getppid() != parent:
        # The supervisor died between starting us and this call: nothing will stop us later.
        os._exit(ORPHAN_EXIT)
    threading.Thread(target=_watch, args=(parent, delay_s, grace_s), daemon=True,
                     name="lifeline").start()
    return True


def _watch(parent: int, delay_s: float, grace_s: float) -> None:
    while os.getppid() == parent:
        time.sleep(_POLL_S)
    signal.setitimer(signal.ITIMER_REAL, grace_s)
    log.warning("supervisor (pid %d) is gone: stopping in %.1f s, ending in %.1f s", parent,
                delay_s, grace_s)
    time.sleep(delay_s)
    os.kill(os.getpid(), signal.SIGTERM)
