#!/usr/bin/env bash
# A local Docker engine for the compose test (as root, Debian/Ubuntu):
#   bash docker/engine.sh start    install docker.io, docker-compose, debootstrap if missing;
#                                  start dockerd unless one answers
#   bash docker/engine.sh stop     stop the dockerd that start started
# dockerd runs with --bridge=none --iptables=false: every container uses the host's network
# (compose.yaml says network_mode: host), so no bridge or firewall rule is made.
set -euo pipefail
PIDFILE=/run/acch-servo-dockerd.pid
LOG=${ACCH_DOCKERD_LOG:-/tmp/acch-servo-dockerd.log}

case "${1:-}" in
start)
  missing=()
  command -v dockerd >/dev/null || missing+=(docker.io)
  command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 || missing+=(docker-compose)
  command -v debootstrap >/dev/null || missing+=(debootstrap)
  if [ ${#missing[@]} -gt 0 ]; then
    echo "engine: installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
  if docker info >/dev/null 2>&1; then echo "engine: a Docker engine already answers"; exit 0; fi
  dockerd --bridge=none --iptables=false --ip6tables=false >"$LOG" 2>&1 &
  echo $! >"$PIDFILE"
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && { echo "engine: dockerd started (log $LOG)"; exit 0; }; sleep 0.5; done
  echo "engine: dockerd did not answer within 30 s; see $LOG" >&2; exit 1 ;;
stop)
  if [ -f "$PIDFILE" ]; then
    kill "$(cat "$PIDFILE")" 2>/dev/null || true
    for _ in $(seq 40); do kill -0 "$(cat "$PIDFILE")" 2>/dev/null || break; sleep 0.5; done
    rm -f "$PIDFILE"; echo "engine: dockerd stopped"
  fi ;;
*) echo "usage: bash docker/engine.sh start|stop" >&2; exit 2 ;;
esac
