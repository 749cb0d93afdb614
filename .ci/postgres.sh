#!/usr/bin/env bash
# Install (if needed) and start a PostgreSQL server on loopback for the store tests; prints the
# admin URL the tests create their databases with.  Used by .ci/run; safe to run twice.
set -euo pipefail
if ! ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) >&2
fi
ver=$(ls /usr/lib/postgresql | sort -V | tail -n 1)
if ! pg_lsclusters -h 2>/dev/null | grep -q "^$ver main"; then
  pg_createcluster "$ver" main >&2
fi
pg_ctlcluster "$ver" main start >&2 2>/dev/null || true
for _ in $(seq 1 30); do
  pg_isready -h 127.0.0.1 -q && break
  sleep 1
done
# the admin role over the local socket (peer authentication), then a password role for the tests over TCP
su postgres -c "psql -q -c \"DO \\\$\\\$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'stingcal') THEN CREATE ROLE stingcal LOGIN CREATEDB PASSWORD 'stingcal'; END IF; END \\\$\\\$;\"" >&2
# DROP DATABASE ... WITH (FORCE) in the tests' teardown (tests/conftest.py) must end whatever still holds the test
# database, an autovacuum worker included; that takes this role (else "must be a member of the role whose process
# is being terminated or member of pg_signal_backend", now and then)
su postgres -c "psql -q -c 'GRANT pg_signal_backend TO stingcal;'" >&2
echo "postgresql+psycopg://stingcal:stingcal@127.0.0.1:5432/postgres"
