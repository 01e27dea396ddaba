#!/usr/bin/env bash
# System services the tests need: PostgreSQL (multi-user store) and Chromium
# (browser tests). Installs the Debian packages if missing (needs root) and
# starts PostgreSQL with a 'lorel' user and a 'lorel_test' database.
set -euo pipefail
need=()
command -v pg_ctlcluster >/dev/null 2>&1 || need+=(postgresql)
[ -x /usr/bin/chromium ] || need+=(chromium)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "system_deps: missing ${need[*]} and not root; the tests that need them will be skipped" >&2
    exit 0
  fi
fi
if command -v pg_ctlcluster >/dev/null 2>&1; then
  ver=$(ls /etc/postgresql 2>/dev/null | sort -n | tail -1)
  if [ -n "$ver" ]; then
    pg_ctlcluster --skip-systemctl-redirect "$ver" main start 2>/dev/null || true
    for _ in $(seq 1 30); do
      su postgres -c "pg_isready -q" && break
      sleep 1
    done
    su postgres -c "psql -tAc \"SELECT 1 FROM pg_roles WHERE rolname='lorel'\"" | grep -q 1 ||
      su postgres -c "psql -q -c \"CREATE USER lorel WITH PASSWORD 'lorel' CREATEDB\""
    su postgres -c "psql -tAc \"SELECT 1 FROM pg_database WHERE datname='lorel_test'\"" | grep -q 1 ||
      su postgres -c "psql -q -c \"CREATE DATABASE lorel_test OWNER lorel\""
  fi
fi
