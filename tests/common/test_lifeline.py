"""common/lifeline.py: a child bound to its parent does not outlive it, even ignoring SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration]

#: The child: bound to its parent, then deaf to SIGTERM (a stop path that never ends).
CHILD = (
    "import signal, time\n"
    "from common.lifeline import bind_to_parent\n"
    "assert bind_to_parent()\n"
    "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "print('bound', flush=True)\n"
    "time.sleep(60)\n"
)
#: The parent: starts the child with the lifeline variables, reports its PID, waits.
PARENT = (
    "import os, subprocess, sys, time\n"
    "env = {**os.environ, 'FLEXHIL_PARENT_PID': str(os.getpid()),\n"
    "       'FLEXHIL_ORPHAN_GRACE_S': sys.argv[2], 'FLEXHIL_ORPHAN_DELAY_S': sys.argv[3]}\n"
    "p = subprocess.Popen([sys.executable, '-c', sys.argv[1]], env=env, stdout=sys.stdout,\n"
    "                     start_new_session=True)\n"
    "print(p.pid, flush=True)\n"
    "time.sleep(60)\n"
)


def _gone(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


@pytest.mark.parametrize("delay", ["0", "0.3"])
def test_orphan_ends_within_its_grace_whatever_its_stop_path_does(delay: str) -> None:
    grace_s = 1.0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, str(grace_s), delay],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    child = -1
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == "bound"
        parent.kill()
        parent.wait(timeout=10)
        t0 = time.monotonic()
        while not _gone(child) and time.monotonic() - t0 < 5.0:
            time.sleep(0.02)
        took = time.monotonic() - t0
        assert _gone(child), f"the orphan ignored its lifeline for {took:.1f} s"
        # Not before the grace: the stop path was given its time.
        assert took >= grace_s - 0.1, took
    finally:
        parent.kill()
        parent.wait(timeout=10)
        if child > 0 and not _gone(child):
            os.kill(child, signal.SIGKILL)


def test_a_child_whose_parent_is_already_gone_exits_at_once() -> None:
    code = ("import os\nfrom common.lifeline import bind_to_parent\n"
            "os.environ['FLEXHIL_PARENT_PID'] = '1'\nbind_to_parent()\nprint('not reached')\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    assert res.returncode == 70 and "not reached" not in res.stdout, res


def test_unbound_without_the_variable_and_not_inherited() -> None:
    from common.lifeline import bind_to_parent

    env = {"OTHER": "x"}
    assert bind_to_parent(env) is False and env == {"OTHER": "x"}
