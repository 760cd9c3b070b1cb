#!/usr/bin/env bash
# Start PostgreSQL and Redis on 127.0.0.1 when they are not already running (used by `make test`).
set -euo pipefail

pg_up() { pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; }
redis_up() { redis-cli -h 127.0.0.1 -p 6379 ping 2>/dev/null | grep -q PONG; }

if ! pg_up; then
  if ! command -v pg_ctlcluster >/dev/null; then
    echo "services: PostgreSQL is not running and not installed (apt-get install postgresql)" >&2
    exit 1
  fi
  echo "services: starting PostgreSQL"
  pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -n1)" main start
  for _ in $(seq 60); do pg_up && break; sleep 0.5; done
fi

if ! redis_up; then
  if ! command -v redis-server >/dev/null; then
    echo "services: Redis is not running and not installed (apt-get install redis-server)" >&2
    exit 1
  fi
  echo "services: starting Redis"
  mkdir -p /var/lib/redis /var/log/redis
  redis-server --daemonize yes --bind 127.0.0.1 -::1 --port 6379 --save "" --appendonly no \
    --dir /var/lib/redis --logfile /var/log/redis/ci.log
  for _ in $(seq 60); do redis_up && break; sleep 0.5; done
fi

pg_up || { echo "services: PostgreSQL did not come up" >&2; exit 1; }
redis_up || { echo "services: Redis did not come up" >&2; exit 1; }
echo "services: PostgreSQL and Redis are up"
