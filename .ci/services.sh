#!/usr/bin/env bash
# Make sure the servers the tests use are up: PostgreSQL on 127.0.0.1:5432 (trust auth, database `test`) and
# Redis on 127.0.0.1:6379. Starts whichever is not answering; fails loudly if it still does not answer.
set -euo pipefail

pg_up() { pg_isready -q -h 127.0.0.1 -p 5432; }
redis_up() { [ "$(redis-cli -h 127.0.0.1 -p 6379 ping 2>/dev/null)" = "PONG" ]; }

if ! pg_up; then
  echo "services: starting PostgreSQL"
  service postgresql start >/dev/null 2>&1 || pg_ctlcluster "$(ls /etc/postgresql | sort -V | tail -1)" main start
  for _ in $(seq 60); do pg_up && break; sleep 1; done
fi
pg_up || { echo "services: PostgreSQL does not answer on 127.0.0.1:5432" >&2; exit 1; }
psql -h 127.0.0.1 -U postgres -tAc "SELECT 1 FROM pg_database WHERE datname = 'test'" | grep -q 1 \
  || psql -h 127.0.0.1 -U postgres -c "CREATE DATABASE test" >/dev/null

if ! redis_up; then
  echo "services: starting Redis"
  service redis-server start >/dev/null 2>&1 || redis-server --daemonize yes --bind 127.0.0.1 --port 6379
  for _ in $(seq 30); do redis_up && break; sleep 1; done
fi
redis_up || { echo "services: Redis does not answer on 127.0.0.1:6379" >&2; exit 1; }
echo "services: PostgreSQL and Redis are up"

# tests/e2e/test_two_hosts.py builds network namespaces (iproute2) and mount/UTS namespaces (util-linux's unshare)
if ! command -v ip >/dev/null || ! command -v unshare >/dev/null; then
  echo "services: installing iproute2 and util-linux for the two-host test"
  apt-get update -qq && apt-get install -y -qq iproute2 util-linux >/dev/null
fi
