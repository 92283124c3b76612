#!/usr/bin/env bash
# Runs on the onboard computer (copied there by flexhil deploy onboard):
#   install-onboard.sh STAGE PREFIX INIT PYTHON WHEELHOUSE_NAME TIMEOUT_S [SERVICE_USER]
# creates PREFIX/venv offline from the copied wheelhouse, installs the profile and the Zenoh
# client config under PREFIX/etc, installs flexhil-onboard.service (INIT=systemd) or the pid-file
# launcher (INIT=launcher), then enables and starts it.  INIT=auto picks systemd when it runs.
# Under systemd the service runs as SERVICE_USER (default flexhil), a system user without a
# login that is created here, owns the keys and is in the serial ports' group (dialout).
set -euo pipefail

STAGE=$1 PREFIX=$2 INIT=$3 PY=$4 WHEELHOUSE=$STAGE/$5 TIMEOUT_S=$6 SERVICE_USER=${7:-flexhil}
UNIT=flexhil-onboard.service
LAUNCHER=flexhil-onboard-launch

log() { echo "[install-onboard] $*"; }

# Bound every long command: lab boards can hang on a dying SD card or a full disk.
with_timeout() {
  if command -v timeout >/dev/null 2>&1; then timeout "$TIMEOUT_S" "$@"; else "$@"; fi
}

if [[ $INIT == auto ]]; then
  if [[ -d /run/systemd/system ]] && command -v systemctl >/dev/null 2>&1; then
    INIT=systemd
  else
    INIT=launcher
  fi
fi
SUDO=""
if [[ $INIT == systemd && $(id -u) -ne 0 ]]; then
  SUDO="sudo -n"
fi
log "init system: $INIT, prefix: $PREFIX"

# Stop a running instance first so the virtualenv can be replaced.
if [[ $INIT == systemd ]]; then
  $SUDO systemctl stop "$UNIT" 2>/dev/null || true
elif [[ -x "$PREFIX/bin/$LAUNCHER" ]]; then
  "$PREFIX/bin/$LAUNCHER" stop || true
fi

if [[ $INIT == systemd ]] && ! id -u "$SERVICE_USER" >/dev/null 2>&1; then
  log "creating the system user $SERVICE_USER"
  $SUDO useradd --system --user-group --no-create-home --home-dir /var/lib/flexhil \
    --shell /usr/sbin/nologin "$SERVICE_USER"
fi
if [[ $INIT == systemd ]] && getent group dialout >/dev/null 2>&1; then
  $SUDO usermod -a -G dialout "$SERVICE_USER"  # MAVLink over /dev/ttyUSB*, /dev/ttyAMA*
fi

$SUDO mkdir -p "$PREFIX"
[[ -n "$SUDO" ]] && $SUDO chown "$(id -u):$(id -g)" "$PREFIX"
mkdir -p "$PREFIX/etc" "$PREFIX/bin" "$PREFIX/run" "$PREFIX/log"

log "creating $PREFIX/venv with $PY"
rm -rf "$PREFIX/venv"
with_timeout "$PY" -m venv "$PREFIX/venv"
log "installing flexhil offline from $WHEELHOUSE"
shopt -s nullglob
wheels=("$STAGE"/dist/flexhil-*.whl)
if [[ ${#wheels[@]} -ne 1 ]]; then
  echo "expected exactly one flexhil wheel in $STAGE/dist, found ${#wheels[@]}" >&2
  exit 1
fi
with_timeout "$PREFIX/venv/bin/python" -m pip install --quiet --no-index --disable-pip-version-check \
  --find-links "$WHEELHOUSE" "${wheels[0]}"
"$PREFIX/venv/bin/flexhil" --help >/dev/null

install -m 0644 "$STAGE/files/profile.yaml" "$PREFIX/etc/profile.yaml"
install -m 0644 "$STAGE/files/zenoh-client.json5" "$PREFIX/etc/zenoh-client.json5"
install -m 0755 "$STAGE/files/$LAUNCHER" "$PREFIX/bin/$LAUNCHER"
# Secrets go to a directory the service's user owns: the deploying user under the launcher,
# the dedicated one under systemd (installed with sudo, since that directory is not ours then).
KEYS_SUDO="" KEYS_OWNER=()
if [[ $INIT == systemd ]]; then
  KEYS_SUDO=$SUDO KEYS_OWNER=(-o "$SERVICE_USER" -g "$SERVICE_USER")
fi
# The profile's MAVLink signing key (only when it signs): owner-only, and out of the stage.
if [[ -f "$STAGE/files/mavlink.key" ]]; then
  $KEYS_SUDO install -d -m 0700 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$PREFIX/etc/security"
  $KEYS_SUDO install -m 0600 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$STAGE/files/mavlink.key" \
    "$PREFIX/etc/security/mavlink.key"
  rm -f "$STAGE/files/mavlink.key"
  log "MAVLink signing key installed in $PREFIX/etc/security (mode 0600)"
fi
# mtls: the service's certificate and its key (0600, readable by the service user only), and
# the CA's certificate. The staged copy of the key is removed once installed.
if [[ -f "$STAGE/files/security/identity.key" ]]; then
  $KEYS_SUDO install -d -m 0700 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$PREFIX/etc/security"
  $KEYS_SUDO install -m 0644 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$STAGE/files/security/ca.pem" \
    "$PREFIX/etc/security/ca.pem"
  $KEYS_SUDO install -m 0644 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$STAGE/files/security/identity.pem" \
    "$PREFIX/etc/security/identity.pem"
  $KEYS_SUDO install -m 0600 ${KEYS_OWNER[@]+"${KEYS_OWNER[@]}"} "$STAGE/files/security/identity.key" \
    "$PREFIX/etc/security/identity.key"
  rm -f "$STAGE/files/security/identity.key"
fi

if [[ $INIT == systemd ]]; then
  $SUDO install -m 0644 "$STAGE/files/$UNIT" "/etc/systemd/system/$UNIT"
  $SUDO systemctl daemon-reload
  $SUDO systemctl enable "$UNIT"
  $SUDO systemctl restart "$UNIT"
  sleep 2
  $SUDO systemctl is-active "$UNIT"
else
  "$PREFIX/bin/$LAUNCHER" start
  sleep 2
  "$PREFIX/bin/$LAUNCHER" status
fi
log "done"
