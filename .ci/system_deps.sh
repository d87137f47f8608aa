#!/usr/bin/env bash
# System packages the tests use beyond Python: the PostgreSQL server binaries (initdb, pg_ctl,
# postgres) for the PostgreSQL half of the tests. Installed with apt only when missing, only as
# root, non-interactively; never fails: without them those tests are skipped with the reason.
set -u

have_postgres() {
  local dir
  if [ -n "${BARKID_PG_BINDIR:-}" ] && [ -x "$BARKID_PG_BINDIR/initdb" ]; then return 0; fi
  if command -v pg_config >/dev/null 2>&1; then
    dir="$(pg_config --bindir 2>/dev/null)"
    if [ -x "$dir/initdb" ] && [ -x "$dir/pg_ctl" ]; then return 0; fi
  fi
  for dir in /usr/lib/postgresql/*/bin; do
    if [ -x "$dir/initdb" ] && [ -x "$dir/pg_ctl" ]; then return 0; fi
  done
  command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1
}

if have_postgres; then
  exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: no PostgreSQL server binaries, and no apt-get as root to install them:" \
       "the PostgreSQL tests will be skipped" >&2
  exit 0
fi
echo "system-deps: installing Debian's postgresql (server binaries for the tests)" >&2
export DEBIAN_FRONTEND=noninteractive
if apt-get update -qq && apt-get install -y -qq --no-install-recommends postgresql >/dev/null; then
  have_postgres || echo "system-deps: postgresql installed but initdb/pg_ctl not found" >&2
else
  echo "system-deps: apt-get could not install postgresql: the PostgreSQL tests will be skipped" >&2
fi
exit 0
