"""`barkid keys create --role ROLE [--label L]` and `barkid keys list`: API keys of a service database.

The new key is printed once, on stdout alone (so `KEY=$(barkid keys create --role identify)` works);
only its SHA-256 is stored.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sqlalchemy import select

from app.security import Role
from app.settings import Settings
from indexer.store.database import Store
from indexer.store.keys import create_api_key
from indexer.store.schema import ApiKey


def _parser() -> argparse.ArgumentParser:
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--data-dir", type=Path, help="data directory (default: BARKID_DATA_DIR or ./data)")
    where.add_argument("--database-url", help="database URL (default: BARKID_DATABASE_URL or the data dir's SQLite)")
    parser = argparse.ArgumentParser(prog="barkid keys", description="Create and list API keys.")
    commands = parser.add_subparsers(dest="command", required=True)
    create = commands.add_parser("create", parents=[where], help="create a key and print it (once)")
    create.add_argument("--role", required=True, choices=[r.name for r in Role], help="what the key may do")
    create.add_argument("--label", help="who or what the key is for")
    commands.add_parser("list", parents=[where],
                        help="list keys (id, role, label, created, revoked); never the keys themselves")
    return parser


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, with the --data-dir / --database-url flags on top."""
    overrides = {}
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    return Settings(**overrides)


def create_key(settings: Settings, role: str, label: str | None = None) -> str:
    """A new key of `role` in the database of `settings` (migrated first); returns the key."""
    store = Store(settings.resolved_database_url, settings.data_dir)
    try:
        with store.session() as session:
            key, _ = create_api_key(session, Role.parse(role).name, label)
        return key
    finally:
        store.dispose()


def cli(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    settings = settings_from_args(args)
    if args.command == "create":
        key = create_key(settings, args.role, args.label)
        print(key)
        article = "an" if args.role[0] in "aeiou" else "a"
        print(f"created {article} {args.role} key; it is shown only this once", file=sys.stderr)
        return 0
    store = Store(settings.resolved_database_url, settings.data_dir)
    try:
        with store.session() as session:
            rows = session.scalars(select(ApiKey).order_by(ApiKey.id)).all()
            print(f"{'id':>4}  {'role':<8}  {'created':<20}  {'revoked':<20}  label")
            for row in rows:
                revoked = row.revoked.strftime("%Y-%m-%d %H:%M:%S") if row.revoked else "-"
                created = row.created.strftime("%Y-%m-%d %H:%M:%S")
                print(f"{row.id:>4}  {row.role:<8}  {created:<20}  {revoked:<20}  {row.label or ''}")
    finally:
        store.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
