#!/usr/bin/env bash
# Deploy the flexhil onboard service to a vehicle's computer over ssh:
#   deploy/deploy-onboard.sh user@host [--dry-run] [--profile P] [--ground-router tcp/HOST:7447]
#                            [--prefix DIR] [--port N] [--identity FILE] [--ssh-option K=V]...
# Same as `flexhil deploy onboard ...`: builds the wheel and a wheelhouse of the base
# dependencies here, copies them over ssh, creates a virtualenv there offline, writes the profile
# and a Zenoh client config pointing at the ground router, installs flexhil-onboard.service
# (or a pid-file launcher under --prefix) and starts it.  --dry-run prints the steps only.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/.." && pwd)

if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
  sed -n '2,8p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
  [[ $# -ge 1 ]] && exit 0 || exit 2
fi

# The ground station runs from a checkout: DEPLOY_PYTHON, else its virtualenv, else python3.
# (Not FLEXHIL_PYTHON: FLEXHIL_* variables override profile fields.)
if [[ -n ${DEPLOY_PYTHON:-} ]]; then
  py=$DEPLOY_PYTHON
elif [[ -x $repo/.venv/bin/python ]]; then
  py=$repo/.venv/bin/python
else
  py=$(command -v python3)
fi

export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
exec "$py" -m services.deploy.cli onboard "$@"
