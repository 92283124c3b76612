#!/usr/bin/env bash
# System packages the test suite needs beyond Python: sshd for the onboard deployment test,
# iproute2 for the two-host (network namespace) test, the compose client to validate
# docker-compose.yml. Idempotent: does nothing when everything is present; apt only when not.
set -euo pipefail

need=()
have() { command -v "$1" >/dev/null 2>&1 || [[ -x "$2" ]]; }

have sshd /usr/sbin/sshd || need+=(openssh-server)
have ssh /usr/bin/ssh || need+=(openssh-client)
have ip /usr/sbin/ip || need+=(iproute2)
have setsid /usr/bin/setsid || need+=(util-linux)
if ! { docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null 2>&1; }; then
  need+=(docker-compose)
fi

if [[ ${#need[@]} -eq 0 ]]; then
  echo "install-system-deps: all present"
  exit 0
fi

if [[ $(id -u) -ne 0 ]]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
  else
    echo "install-system-deps: missing ${need[*]} and not root; the tests needing them skip" >&2
    exit 0
  fi
else
  SUDO=""
fi

if ! command -v apt-get >/dev/null 2>&1; then
  echo "install-system-deps: missing ${need[*]} and no apt-get; the tests needing them skip" >&2
  exit 0
fi

echo "install-system-deps: installing ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
timeout 600 $SUDO apt-get update -qq
# No service autostart from the package: the tests run their own sshd on a free port.
if [[ ! -e /usr/sbin/policy-rc.d ]]; then
  printf '#!/bin/sh\nexit 101\n' | $SUDO tee /usr/sbin/policy-rc.d >/dev/null
  $SUDO chmod +x /usr/sbin/policy-rc.d
  trap '$SUDO rm -f /usr/sbin/policy-rc.d' EXIT
fi
timeout 900 $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
echo "install-system-deps: done"
