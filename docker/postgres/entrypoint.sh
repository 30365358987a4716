#!/bin/sh
# den3d-postgres: make the cluster on first start, then run PostgreSQL in the foreground (PID 1).
# POSTGRES_PASSWORD is required; POSTGRES_USER (postgres) and POSTGRES_DB ($POSTGRES_USER)
# are optional; PGPORT (5432) and POSTGRES_LISTEN (127.0.0.1) say where it listens.
set -eu
POSTGRES_USER=${POSTGRES_USER:-postgres}
POSTGRES_DB=${POSTGRES_DB:-$POSTGRES_USER}
POSTGRES_LISTEN=${POSTGRES_LISTEN:-127.0.0.1}
if [ -z "${POSTGRES_PASSWORD:-}" ]; then
  echo "den3d-postgres: set POSTGRES_PASSWORD" >&2
  exit 1
fi

if [ ! -s "$PGDATA/PG_VERSION" ]; then
  echo "den3d-postgres: initialising $PGDATA (user $POSTGRES_USER, database $POSTGRES_DB)"
  pwfile=$(mktemp)
  printf '%s\n' "$POSTGRES_PASSWORD" > "$pwfile"
  # TCP needs the password; the Unix socket stays inside the container.
  initdb -D "$PGDATA" -U "$POSTGRES_USER" --pwfile="$pwfile" --encoding=UTF8 \
    --locale=C.UTF-8 --auth-local=trust --auth-host=scram-sha-256 >/dev/null
  rm -f "$pwfile"
  # Started with no TCP listener, only to create the database.
  pg_ctl -D "$PGDATA" -w -s -o "-c listen_addresses=''" start
  if [ "$POSTGRES_DB" != postgres ]; then
    createdb -U "$POSTGRES_USER" "$POSTGRES_DB"
  fi
  pg_ctl -D "$PGDATA" -w -s -m fast stop
fi

exec postgres -D "$PGDATA" -c listen_addresses="$POSTGRES_LISTEN" -c port="$PGPORT" "$@"
