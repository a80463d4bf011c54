#!/usr/bin/env bash
# Start the local PostgreSQL and Redis used by the PostgreSQL, queue, fan-out and scaled tests, when they are
# not already running, and check that the chroma CLI (`chroma run`, from the chromadb package) is there.
# Outside CI a service that cannot start is reported and its tests skip with the reason; with CI=true (.ci/run)
# it fails the run here, with a sentence, since those tests would fail anyway.
set -u
cd "$(dirname "$0")/.."
failed=0
missing() {
  if [ "${CI:-}" = "true" ]; then
    echo "start-services.sh: $1; CI=true needs it for the service-backed tests" >&2
    failed=1
  else
    echo "start-services.sh: $1; the tests that need it will skip" >&2
  fi
}

if ! pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null; then
  if command -v pg_ctlcluster >/dev/null 2>&1 && [ -d /etc/postgresql ]; then
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -n 1)" main start
  fi
  for _ in $(seq 30); do pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null && break; sleep 1; done
  pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null \
    || missing "PostgreSQL is not answering at 127.0.0.1:5432 and could not be started (pg_ctlcluster)"
fi

if ! redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
  if command -v redis-server >/dev/null 2>&1; then
    mkdir -p /var/lib/redis /var/log/redis
    redis-server --daemonize yes --bind 127.0.0.1 -::1 --port 6379 --save "" --appendonly no \
      --dir /var/lib/redis --logfile /var/log/redis/ci.log
  fi
  for _ in $(seq 30); do redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 && break; sleep 1; done
  redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 \
    || missing "Redis is not answering at 127.0.0.1:6379 and could not be started (redis-server)"
fi

# The tests that start their own throwaway redis-server (outages, duplicate delivery) need the binary itself.
command -v redis-server >/dev/null 2>&1 || missing "redis-server is not installed (Debian package redis-server)"

# `chroma run` is started by the tests themselves (tests/servers.py ChromaServer); the CLI must be installed.
if [ -x .venv/bin/chroma ] || command -v chroma >/dev/null 2>&1; then
  :
else
  missing "the chroma CLI (from the chromadb package) is not installed in .venv"
fi

exit "$failed"
