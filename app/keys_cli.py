"""`barkid keys create|list|revoke`: API keys of a service database.

    barkid keys create --role ROLE [--label L] [--expires-in 90d | --expires-at 2027-03-31T00:00Z]
    barkid keys list
    barkid keys revoke ID

The new key is printed once, on stdout alone (so `KEY=$(barkid keys create --role identify)` works);
only its SHA-256 is stored. A revoked or expired key is refused (401) from its next request on.
"""

from __future__ import annotations

import argparse
import re
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import select

from app.security import Role
from app.settings import Settings
from indexer.store.database import Store
from indexer.store.keys import as_utc, create_api_key, inactive_reason, revoke_api_key
from indexer.store.schema import ApiKey, utcnow

_DURATION = re.compile(r"^\s*(\d+)\s*([smhdw])\s*$")
_UNITS = {"s": "seconds", "m": "minutes", "h": "hours", "d": "days", "w": "weeks"}


def parse_duration(text: str) -> timedelta:
    """"90d", "12h", "30m", "2w", "45s" -> timedelta (positive); argparse error otherwise."""
    match = _DURATION.match(text)
    if match is None or int(match[1]) == 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration like 90d, 12h, 30m or 2w")
    try:
        return timedelta(**{_UNITS[match[2]]: int(match[1])})
    except OverflowError:
        raise argparse.ArgumentTypeError(f"{text!r} is too long a duration") from None


def parse_instant(text: str) -> datetime:
    """An ISO 8601 date or date-time -> aware UTC datetime; a time without offset is UTC, a date
    alone its midnight UTC."""
    try:
        moment = datetime.fromisoformat(text.strip().replace("z", "Z"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an ISO 8601 date or time, e.g. 2027-03-31T00:00Z") from None
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)


def _parser() -> argparse.ArgumentParser:
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--data-dir", type=Path, help="data directory (default: BARKID_DATA_DIR or ./data)")
    where.add_argument("--database-url", help="database URL (default: BARKID_DATABASE_URL or the data dir's SQLite)")
    parser = argparse.ArgumentParser(prog="barkid keys", description="Create, list and revoke API keys.")
    commands = parser.add_subparsers(dest="command", required=True)
    create = commands.add_parser("create", parents=[where], help="create a key and print it (once)")
    create.add_argument("--role", required=True, choices=[r.name for r in Role],
                        help="what the key may do: lookup (read only) < identify < enroll < admin")
    create.add_argument("--label", help="who or what the key is for")
    expiry = create.add_mutually_exclusive_group()
    expiry.add_argument("--expires-in", type=parse_duration, metavar="DURATION",
                        help="refuse the key after this long: 90d, 12h, 30m, 2w (default: never)")
    expiry.add_argument("--expires-at", type=parse_instant, metavar="ISO",
                        help="refuse the key from this instant: 2027-03-31 or 2027-03-31T12:00+02:00 "
                             "(UTC when no offset)")
    commands.add_parser("list", parents=[where],
                        help="list keys (id, role, state, created, expires, last used, revoked, label); "
                             "never the keys themselves")
    revoke = commands.add_parser("revoke", parents=[where], help="revoke a key: refused from its next request on")
    revoke.add_argument("id", type=int, help="the key's id (from `barkid keys list`)")
    return parser


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, with the --data-dir / --database-url flags on top."""
    overrides = {}
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    return Settings(**overrides)


def create_key(settings: Settings, role: str, label: str | None = None, expires_at: datetime | None = None) -> str:
    """A new key of `role` in the database of `settings` (migrated first), valid until
    `expires_at` (None = no expiry); returns the key."""
    store = Store(settings.resolved_database_url, settings.data_dir)
    try:
        with store.session() as session:
            key, _ = create_api_key(session, Role.parse(role).name, label, expires_at=expires_at)
        return key
    finally:
        store.dispose()


def _when(moment: datetime | None) -> str:
    return f"{as_utc(moment):%Y-%m-%d %H:%M}" if moment is not None else "-"


def list_keys(settings: Settings) -> list[str]:
    """The lines of `barkid keys list`: a header, then one line per key, oldest first (UTC times)."""
    store = Store(settings.resolved_database_url, settings.data_dir)
    now = utcnow()
    try:
        with store.sessionmaker() as session:
            rows = session.scalars(select(ApiKey).order_by(ApiKey.id)).all()
            lines = [f"{'id':>4}  {'role':<8}  {'state':<7}  {'created':<16}  {'expires':<16}  "
                     f"{'last used':<16}  {'revoked':<16}  label"]
            for row in rows:
                reason = inactive_reason(row, now)
                state = "active" if reason is None else reason.split()[0]
                lines.append(f"{row.id:>4}  {row.role:<8}  {state:<7}  {_when(row.created):<16}  "
                             f"{_when(row.expires_at):<16}  {_when(row.last_used_at):<16}  "
                             f"{_when(row.revoked):<16}  {row.label or ''}")
        return lines
    finally:
        store.dispose()


def revoke_key(settings: Settings, key_id: int) -> tuple[ApiKey, bool]:
    """Revoke key `key_id`; (its row, whether it was revoked now). LookupError when there is none."""
    store = Store(settings.resolved_database_url, settings.data_dir)
    try:
        with store.session() as session:
            row, revoked_now = revoke_api_key(session, key_id)
            session.expunge(row)
            return row, revoked_now
    finally:
        store.dispose()


def cli(argv: list[str]) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    settings = settings_from_args(args)
    if args.command == "create":
        expires_at = utcnow() + args.expires_in if args.expires_in is not None else args.expires_at
        try:
            key = create_key(settings, args.role, args.label, expires_at=expires_at)
        except (ValueError, OverflowError) as error:
            parser.exit(2, f"barkid keys create: {error}\n")
        print(key)
        article = "an" if args.role[0] in "aeiou" else "a"
        until = f", valid until {expires_at:%Y-%m-%d %H:%M} UTC" if expires_at is not None else ""
        print(f"created {article} {args.role} key{until}; it is shown only this once", file=sys.stderr)
        return 0
    if args.command == "revoke":
        try:
            row, revoked_now = revoke_key(settings, args.id)
        except LookupError as error:
            print(f"barkid keys revoke: {error}", file=sys.stderr)
            return 1
        what = f"key {row.id} ({row.role}{', ' + row.label if row.label else ''})"
        if revoked_now:
            print(f"revoked {what}; it is refused from its next request on", file=sys.stderr)
        else:
            print(f"{what} was already revoked on {_when(row.revoked)} UTC", file=sys.stderr)
        return 0
    print("\n".join(list_keys(settings)))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
