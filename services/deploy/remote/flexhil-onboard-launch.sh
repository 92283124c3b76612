#!/usr/bin/env bash
# flexhil @SERVICE@ launcher for targets without systemd (or installs under --prefix):
# start|stop|restart|status with a pid file, restarting the service when it fails like
# systemd's Restart=on-failure.  Rendered by flexhil deploy onboard.
set -euo pipefail

PREFIX=@PREFIX@
PIDFILE="$PREFIX/run/flexhil-onboard.pid"
LOG="$PREFIX/log/flexhil-onboard.log"
CMD=(@COMMAND@)
RESTART_SEC=2
STOP_TIMEOUT_S=60

is_running() {
  [[ -f "$PIDFILE" ]] && kill -0 "$(cat "$PIDFILE")" 2>/dev/null
}

supervise() {
  echo $$ >"$PIDFILE"
  local child=""
  # Forward stop requests to the service and wait for it: it lands the vehicle on SIGTERM.
  trap '[[ -n "$child" ]] && kill -TERM "$child" 2>/dev/null; [[ -n "$child" ]] && wait "$child"; rm -f "$PIDFILE"; exit 0' TERM INT
  while true; do
    echo "$(date -u +%FT%TZ) starting: ${CMD[*]}"
    "${CMD[@]}" </dev/null &
    child=$!
    set +e
    wait "$child"
    rc=$?
    set -e
    child=""
    if [[ $rc -eq 0 ]]; then
      echo "$(date -u +%FT%TZ) service exited cleanly"
      rm -f "$PIDFILE"
      exit 0
    fi
    echo "$(date -u +%FT%TZ) service exited with status $rc, restarting in ${RESTART_SEC} s"
    sleep "$RESTART_SEC"
  done
}

start() {
  if is_running; then
    echo "flexhil-onboard already running (pid $(cat "$PIDFILE"))"
    return 0
  fi
  mkdir -p "$PREFIX/run" "$PREFIX/log"
  rm -f "$PIDFILE"
  setsid "$0" supervise </dev/null >>"$LOG" 2>&1 &
  for _ in $(seq 1 50); do
    [[ -s "$PIDFILE" ]] && break
    sleep 0.1
  done
  if ! is_running; then
    echo "flexhil-onboard failed to start; see $LOG" >&2
    return 1
  fi
  echo "flexhil-onboard started (pid $(cat "$PIDFILE")), log $LOG"
}

stop() {
  if ! is_running; then
    rm -f "$PIDFILE"
    echo "flexhil-onboard not running"
    return 0
  fi
  local pid
  pid=$(cat "$PIDFILE")
  kill -TERM "$pid"
  for _ in $(seq 1 $((STOP_TIMEOUT_S * 10))); do
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.1
  done
  if kill -0 "$pid" 2>/dev/null; then
    echo "flexhil-onboard did not stop within ${STOP_TIMEOUT_S} s, killing it" >&2
    kill -KILL -- "-$pid" 2>/dev/null || kill -KILL "$pid" 2>/dev/null || true
  fi
  rm -f "$PIDFILE"
  echo "flexhil-onboard stopped"
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  restart) stop; start ;;
  status)
    if is_running; then echo "flexhil-onboard running (pid $(cat "$PIDFILE"))"; else echo "flexhil-onboard stopped"; exit 3; fi ;;
  supervise) supervise ;;
  *) echo "usage: $0 start|stop|restart|status" >&2; exit 2 ;;
esac
