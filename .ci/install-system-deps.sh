#!/usr/bin/env bash
# System packages and services the test suite needs beyond Python, on Debian/Ubuntu:
#   sshd            the onboard deployment test (openssh-server, openssh-client)
#   ip, setsid      the two-host (network namespace) test (iproute2, util-linux)
#   Docker engine   the image and compose tests: docker.io (dockerd), docker-compose (the compose
#                   client, unless `docker compose` works), mmdebstrap (the base image when no
#                   registry serves python:3.11-slim); dockerd is started when not running.
#   systemd         systemd-analyze, which checks the onboard's unit (tests/deploy/test_plan.py)
#   chromium        the live view's browser test (tests/supervisor/test_view.py): Debian's
#                   package, run headless with SwiftShader's software WebGL
# `python3 dev.py test` runs this first.  Idempotent: apt only for what is missing, dockerd only
# when `docker info` fails.  Without root (or passwordless sudo) or apt it installs nothing, says
# what is missing, and the tests needing it skip naming this script.
set -euo pipefail

need=()
have() { command -v "$1" >/dev/null 2>&1 || [[ -x "$2" ]]; }

have sshd /usr/sbin/sshd || need+=(openssh-server)
have ssh /usr/bin/ssh || need+=(openssh-client)
have ip /usr/sbin/ip || need+=(iproute2)
have setsid /usr/bin/setsid || need+=(util-linux)
have dockerd /usr/sbin/dockerd || need+=(docker.io)
have mmdebstrap /usr/bin/mmdebstrap || need+=(mmdebstrap)
have chromium /usr/bin/chromium || need+=(chromium)
have systemd-analyze /usr/bin/systemd-analyze || need+=(systemd)
if ! { docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null 2>&1; }; then
  need+=(docker-compose)
fi

SUDO=""
can_root=1
if [[ $(id -u) -ne 0 ]]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
  else
    can_root=0
  fi
fi

if [[ ${#need[@]} -eq 0 ]]; then
  echo "install-system-deps: all packages present"
elif [[ $can_root -eq 0 ]]; then
  echo "install-system-deps: missing ${need[*]} and not root; the tests needing them skip" \
       "(run: sudo bash .ci/install-system-deps.sh)" >&2
elif ! command -v apt-get >/dev/null 2>&1; then
  echo "install-system-deps: missing ${need[*]} and no apt-get; the tests needing them skip" >&2
else
  echo "install-system-deps: installing ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  timeout 600 $SUDO apt-get update -qq
  # No service autostart from the packages: the tests run their own sshd on a free port, and
  # dockerd is started below, the same way with or without an init system.
  if [[ ! -e /usr/sbin/policy-rc.d ]]; then
    printf '#!/bin/sh\nexit 101\n' | $SUDO tee /usr/sbin/policy-rc.d >/dev/null
    $SUDO chmod +x /usr/sbin/policy-rc.d
    trap '$SUDO rm -f /usr/sbin/policy-rc.d' EXIT
  fi
  timeout 900 $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
  echo "install-system-deps: packages done"
fi

# ------------------------------------------------------------------ the Docker engine
if ! command -v docker >/dev/null 2>&1 || ! have dockerd /usr/sbin/dockerd; then
  echo "install-system-deps: no Docker engine installed; the docker tests skip" >&2
  exit 0
fi
if timeout 20 docker info >/dev/null 2>&1; then
  echo "install-system-deps: Docker engine running"
  exit 0
fi
if [[ $can_root -eq 0 ]]; then
  echo "install-system-deps: dockerd is not running and this user cannot start it; the docker" \
       "tests skip (run: sudo bash .ci/install-system-deps.sh)" >&2
  exit 0
fi
dockerd_bin=$(command -v dockerd || echo /usr/sbin/dockerd)
log=${TMPDIR:-/tmp}/flexhil-dockerd.log
echo "install-system-deps: starting dockerd (overlay2; log $log)"
# Detached from this shell (setsid, nohup): it outlives the script, the tests use it.
$SUDO setsid nohup "$dockerd_bin" --storage-driver overlay2 >"$log" 2>&1 </dev/null &
for _ in $(seq 60); do
  if timeout 5 docker info >/dev/null 2>&1; then
    echo "install-system-deps: Docker engine running"
    exit 0
  fi
  sleep 1
done
echo "install-system-deps: dockerd did not answer within 60 s (see $log); the docker tests" \
     "skip" >&2
tail -n 20 "$log" >&2 || true
exit 0
