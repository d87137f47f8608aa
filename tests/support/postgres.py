"""A throwaway PostgreSQL server for the tests: `initdb` in a temporary folder, `pg_ctl start` on
a free 127.0.0.1 port (its unix socket inside that folder), one database per test or module,
everything stopped and removed at the end.

PostgreSQL refuses to run as root. When the tests run as root, the server runs as the
unprivileged system user `TEST_USER` (created with ``useradd --system`` when missing) through
`subprocess`'s ``user=``/``group=`` (no ``su`` or ``runuser`` needed); the temporary folder is
handed to that user. The binaries come from ``BARKID_PG_BINDIR``, ``pg_config --bindir``,
``/usr/lib/postgresql/<newest>/bin`` or PATH. Anything missing raises `PostgresUnavailable` with
the reason, which the fixtures turn into a skip.

The cluster trades durability for speed (``fsync=off``, ``synchronous_commit=off``): it is
deleted after the run, and crash tests kill the service, not the database.
"""

from __future__ import annotations

import os
import pwd
import re
import shutil
import socket
import subprocess
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

TEST_USER = "barkid-test"  # the OS user the server runs as when the tests run as root
SUPERUSER = "barkid"  # the database superuser; trust authentication on 127.0.0.1 and the socket
SERVER_OPTIONS = ("-c fsync=off -c synchronous_commit=off -c full_page_writes=off "
                  "-c max_connections=200 -c shared_buffers=32MB")


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server can be started here (the reason is the message)."""


def find_bindir() -> Path | None:
    """The folder holding initdb, pg_ctl and postgres, or None."""
    candidates: list[Path] = []
    if os.environ.get("BARKID_PG_BINDIR"):
        candidates.append(Path(os.environ["BARKID_PG_BINDIR"]))
    if shutil.which("pg_config"):
        try:
            out = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, timeout=10)
            candidates.append(Path(out.stdout.strip()))
        except (OSError, subprocess.SubprocessError):
            pass
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                      key=lambda p: [int(x) for x in re.findall(r"\d+", p.parent.name)] or [0], reverse=True)
    candidates.extend(versions)
    if shutil.which("initdb"):
        candidates.append(Path(shutil.which("initdb")).resolve().parent)
    for folder in candidates:
        if all((folder / tool).is_file() for tool in ("initdb", "pg_ctl", "postgres")):
            return folder
    return None


def _server_user() -> tuple[int, int] | None:
    """(uid, gid) to run the server as: None when not root (run as ourselves), else TEST_USER,
    created when missing."""
    if os.geteuid() != 0:
        return None
    try:
        entry = pwd.getpwnam(TEST_USER)
    except KeyError:
        if shutil.which("useradd") is None:
            raise PostgresUnavailable(f"running as root and no user {TEST_USER!r} (no useradd to create it)")
        made = subprocess.run(["useradd", "--system", "--user-group", "--no-create-home", "--home-dir",
                               "/nonexistent", "--shell", "/usr/sbin/nologin", TEST_USER],
                              capture_output=True, text=True)
        if made.returncode != 0 and "already exists" not in made.stderr:
            raise PostgresUnavailable(f"useradd {TEST_USER} failed: {made.stderr.strip()}")
        entry = pwd.getpwnam(TEST_USER)
    return entry.pw_uid, entry.pw_gid


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class PostgresServer:
    """A running throwaway cluster; `create_database` gives each test its own database."""

    bindir: Path
    root: Path
    port: int
    owner: tuple[int, int] | None
    databases: set[str] = field(default_factory=set)

    @property
    def data_dir(self) -> Path:
        return self.root / "data"

    @property
    def log_path(self) -> Path:
        return self.root / "server.log"

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of `database` (psycopg 3 driver, TCP on 127.0.0.1)."""
        return f"postgresql+psycopg://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def _admin(self, sql: str) -> None:
        import psycopg  # optional (the postgres extra): imported only once a cluster runs

        with psycopg.connect(host="127.0.0.1", port=self.port, user=SUPERUSER, dbname="postgres",
                             autocommit=True, connect_timeout=10) as connection:
            connection.execute(sql)

    def create_database(self, name: str | None = None, template: str | None = None) -> str:
        """A new empty database (or a copy of `template`, which must have no open connections);
        returns its URL."""
        name = name or f"t_{uuid.uuid4().hex[:16]}"
        self._admin(f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else ""))
        self.databases.add(name)
        return self.url(name)

    def drop_database(self, name_or_url: str) -> None:
        """Drop a database, closing the connections still open to it."""
        name = name_or_url.rsplit("/", 1)[-1]
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        self.databases.discard(name)

    def run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        """A server tool of `bindir`, as the server's user."""
        user = {} if self.owner is None else {"user": self.owner[0], "group": self.owner[1], "extra_groups": []}
        env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "LC_ALL": "C", "TZ": "UTC"}
        return subprocess.run([str(self.bindir / args[0]), *args[1:]], capture_output=True, text=True,
                              timeout=timeout, env=env, cwd=self.root, **user)

    def stop(self) -> None:
        """Stop the server and delete its folder."""
        try:
            if (self.data_dir / "postmaster.pid").exists():
                self.run("pg_ctl", "-D", str(self.data_dir), "-m", "immediate", "-w", "stop", timeout=60)
        finally:
            shutil.rmtree(self.root, ignore_errors=True)


def start_postgres(parent: Path | None = None, attempts: int = 3) -> PostgresServer:
    """initdb + pg_ctl start in a new folder under `parent` (default: the system temp dir)."""
    bindir = find_bindir()
    if bindir is None:
        raise PostgresUnavailable("no PostgreSQL server binaries (initdb, pg_ctl, postgres) found via "
                                  "BARKID_PG_BINDIR, pg_config, /usr/lib/postgresql/*/bin or PATH; "
                                  "install Debian's `postgresql` package (make system-deps)")
    try:
        import psycopg  # noqa: F401
    except ImportError as error:
        raise PostgresUnavailable(f"psycopg is not installed (pip install -e '.[postgres]'): {error}") from None
    owner = _server_user()
    root = Path(tempfile.mkdtemp(prefix="barkid-pg-", dir=parent))
    if owner is not None:
        os.chown(root, *owner)
    server = PostgresServer(bindir, root, 0, owner)
    made = server.run("initdb", "-D", str(server.data_dir), "-U", SUPERUSER, "--auth=trust",
                      "--encoding=UTF8", "--locale=C", "--no-sync")
    if made.returncode != 0:
        shutil.rmtree(root, ignore_errors=True)
        raise PostgresUnavailable(f"initdb failed: {made.stderr.strip() or made.stdout.strip()}")
    sockets = root / "socket"
    sockets.mkdir()
    if owner is not None:
        os.chown(sockets, *owner)
    for _ in range(attempts):
        server.port = free_port()
        options = f"-c listen_addresses=127.0.0.1 -p {server.port} -k {sockets} {SERVER_OPTIONS}"
        started = server.run("pg_ctl", "-D", str(server.data_dir), "-l", str(server.log_path), "-o", options,
                             "-w", "-t", "60", "start")
        if started.returncode == 0:
            return server
    log = server.log_path.read_text(errors="replace")[-2000:] if server.log_path.exists() else ""
    server.stop()
    raise PostgresUnavailable(f"pg_ctl start failed: {started.stderr.strip()}\n{log}")

