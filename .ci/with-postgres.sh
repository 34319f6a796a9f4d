#!/usr/bin/env bash
# Run a command with a throwaway PostgreSQL server on loopback, exported as MODHUB_TEST_PG_URL.
# Installs PostgreSQL from Debian's packages when no server binaries are found. The server is
# stopped (and its data removed) when the command ends, whatever its exit status.
set -uo pipefail
cd "$(dirname "$0")/.."

find_bin() {
  local name=$1 p
  p=$(command -v "$name" 2>/dev/null) && { echo "$p"; return 0; }
  for p in /usr/lib/postgresql/*/bin/"$name"; do [ -x "$p" ] && { echo "$p"; return 0; }; done
  return 1
}

if ! find_bin initdb >/dev/null; then
  echo "with-postgres: PostgreSQL not found; installing Debian's postgresql package" >&2
  if command -v apt-get >/dev/null; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null) \
      || echo "with-postgres: apt-get install postgresql failed" >&2
  fi
fi

INITDB=$(find_bin initdb) || INITDB=""
PG_CTL=$(find_bin pg_ctl) || PG_CTL=""
if [ -z "$INITDB" ] || [ -z "$PG_CTL" ]; then
  if [ "${CI:-}" = "true" ]; then
    echo "with-postgres: no PostgreSQL server available in CI; refusing to skip its tests" >&2
    exit 1
  fi
  echo "with-postgres: no PostgreSQL; running without it (postgres tests skip)" >&2
  exec "$@"
fi

PGROOT=$(mktemp -d /tmp/modhub-pg.XXXXXX)
PORT=${MODHUB_TEST_PG_PORT:-$((20000 + RANDOM % 20000))}
RUNAS=()
if [ "$(id -u)" = "0" ]; then
  # initdb refuses to run as root: use an unprivileged system user.
  id modhubpg >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin modhubpg
  chown modhubpg "$PGROOT"
  RUNAS=(runuser -u modhubpg --)
fi

cleanup() {
  "${RUNAS[@]}" "$PG_CTL" -D "$PGROOT/data" -m immediate stop >/dev/null 2>&1
  rm -rf "$PGROOT"
}
trap cleanup EXIT

"${RUNAS[@]}" "$INITDB" -D "$PGROOT/data" -U modhub --auth=trust -E UTF8 >"$PGROOT/initdb.log" 2>&1 \
  || { cat "$PGROOT/initdb.log" >&2; exit 1; }
"${RUNAS[@]}" "$PG_CTL" -D "$PGROOT/data" -l "$PGROOT/server.log" -w -t 60 \
  -o "-c listen_addresses=127.0.0.1 -p $PORT -k $PGROOT -c fsync=off -c max_connections=100" start >/dev/null \
  || { cat "$PGROOT/server.log" >&2; exit 1; }

export MODHUB_TEST_PG_URL="postgresql://modhub@127.0.0.1:$PORT/postgres"
echo "with-postgres: PostgreSQL on 127.0.0.1:$PORT" >&2
"$@"
