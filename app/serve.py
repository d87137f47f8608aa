"""`barkid serve --host H --port P [--data-dir D] [--database-url U] [--demo-if-empty]`: run the service.

Flags override `BARKID_*` environment variables, which override the defaults of `app.settings`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import uvicorn
from pydantic import ValidationError

from app.heap import limit_arenas
from app.http_limits import bounded_h11
from app.logs import configure_logging
from app.main import create_app
from app.settings import Settings


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="barkid serve", description="Run the barkid HTTP service (uvicorn).")
    parser.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    parser.add_argument("--data-dir", type=Path, help="data directory (database, index, uploads)")
    parser.add_argument("--database-url", help="SQLAlchemy database URL (default: SQLite in the data dir)")
    parser.add_argument("--descriptor", help="descriptor backend: auto | sift | rootsift | sift-chroma | deepbark | squeezebark | "
                                             "sift+deepbark | sift+squeezebark")
    parser.add_argument("--weights-dir", type=Path, help="folder of ONNX weights and selection.json (default: shipped)")
    parser.add_argument(
        "--demo-if-empty", action="store_true", help="enroll a small synthetic demo forest when the database is empty"
    )
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return parser


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Environment settings with the given flags on top."""
    overrides: dict[str, object] = {}
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    if args.descriptor is not None:
        overrides["descriptor"] = args.descriptor
    if args.weights_dir is not None:
        overrides["weights_dir"] = args.weights_dir
    if args.demo_if_empty:
        overrides["demo_if_empty"] = True
    overrides["public_url"] = f"http://{_url_host(args.host)}:{args.port}"
    return Settings(**overrides)


def settings_errors(error: ValidationError) -> str:
    """One line per bad setting, named as its environment variable: `BARKID_CORS_ORIGINS: ...`."""
    lines = []
    for item in error.errors():
        name = "BARKID_" + str(item["loc"][0]).upper() if item.get("loc") else "settings"
        lines.append(f"  {name}: {str(item['msg']).removeprefix('Value error, ')}")
    return "\n".join(lines)


def _url_host(host: str) -> str:
    if host in {"0.0.0.0", ""}:
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def cli(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if not 0 < args.port < 65536:
        print(f"barkid serve: --port must be 1..65535, got {args.port}", file=sys.stderr)
        return 2
    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        print(f"barkid serve: bad settings, not started:\n{settings_errors(exc)}", file=sys.stderr)
        return 2
    configure_logging(settings.log_format, args.log_level)
    os.umask(0o077)  # every file the service writes is its own: 0600, folders 0700
    limit_arenas()  # a few malloc arenas, so a large photo's memory goes back (app.heap)
    app = create_app(settings)
    # uvicorn logs through the root handler (log_config=None); barkid.access writes the access lines.
    # Its h11 parser, bounded: request line and headers in size, fields and time (`app.http_limits`).
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, timeout_graceful_shutdown=10,
                log_config=None, access_log=False, http=bounded_h11(settings))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
