#!/usr/bin/env bash
# System packages the tests use beyond Python: the PostgreSQL server binaries (initdb, pg_ctl,
# postgres) for the PostgreSQL half of the tests, and Debian's chromium for the browser tests of
# /ui (tests/app/test_ui.py; Playwright drives it, its own browser download is not used). Installed with apt only when missing, only as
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

have_chromium() {
  if [ -n "${BARKID_CHROMIUM:-}" ] && [ -x "$BARKID_CHROMIUM" ]; then return 0; fi
  [ -x /usr/bin/chromium ] || command -v chromium >/dev/null 2>&1
}

can_apt() {
  [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1
}

updated=0
apt_install() {  # apt_install PACKAGE: 0 when installed
  export DEBIAN_FRONTEND=noninteractive
  if [ "$updated" = 0 ]; then apt-get update -qq || return 1; updated=1; fi
  apt-get install -y -qq --no-install-recommends "$1" >/dev/null
}

if ! have_postgres; then
  if ! can_apt; then
    echo "system-deps: no PostgreSQL server binaries, and no apt-get as root to install them:" \
         "the PostgreSQL tests will be skipped" >&2
  else
    echo "system-deps: installing Debian's postgresql (server binaries for the tests)" >&2
    if apt_install postgresql; then
      have_postgres || echo "system-deps: postgresql installed but initdb/pg_ctl not found" >&2
    else
      echo "system-deps: apt-get could not install postgresql: the PostgreSQL tests will be skipped" >&2
    fi
  fi
fi

if ! have_chromium; then
  if ! can_apt; then
    echo "system-deps: no chromium, and no apt-get as root to install it: the browser tests will be skipped" >&2
  else
    echo "system-deps: installing Debian's chromium (for the browser tests of /ui)" >&2
    if apt_install chromium; then
      have_chromium || echo "system-deps: chromium installed but /usr/bin/chromium not found" >&2
    else
      echo "system-deps: apt-get could not install chromium: the browser tests will be skipped" >&2
    fi
  fi
fi
exit 0
