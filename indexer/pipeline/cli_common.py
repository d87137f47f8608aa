"""What every `barkid` step on a service database shares: the store of the flags / environment,
and the flags that pick it, the descriptor backend and the GV the service runs."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE, PREFILTER, QUERY_MAX_SIDE
from indexer.serving.prefilter import PREFILTERS
from indexer.store.database import Store

DESCRIPTOR_CHOICES = ["auto", "sift", "rootsift", "sift-chroma", "deepbark", "squeezebark", "sift+deepbark", "sift+squeezebark"]


def open_store(database_url: str | None = None, data_dir: Path | str | None = None) -> Store:
    """The Store of the flags / environment: BARKID_DATABASE_URL, BARKID_DATA_DIR, else ./data
    and sqlite:///<data dir>/barkid.sqlite (the same defaults as the service). Migrates it."""
    data = Path(data_dir or os.environ.get("BARKID_DATA_DIR") or "data")
    return Store(database_url or os.environ.get("BARKID_DATABASE_URL"), data)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--database-url, --data-dir, --descriptor, --precision, --weights-dir, --no-progress,
    --gv-alpha, --gv-rho, --prefilter, --similarity-tolerance, --query-max-side (defaults from the BARKID_*
    environment, as the service reads it)."""
    parser.add_argument("--database-url", help="SQLAlchemy URL (default: BARKID_DATABASE_URL or "
                                               "sqlite:///<data dir>/barkid.sqlite)")
    parser.add_argument("--data-dir", type=Path, help="data directory (default: BARKID_DATA_DIR or ./data)")
    parser.add_argument("--descriptor", default=os.environ.get("BARKID_DESCRIPTOR", "auto"),
                        choices=DESCRIPTOR_CHOICES,
                        help="descriptor backend; auto = the choice of the selection record beside the "
                             "weights (SIFT unless a learned one leads it everywhere)")
    parser.add_argument("--precision", default=os.environ.get("BARKID_PRECISION", "int8"),
                        choices=["int8", "fp32"], help="ONNX model precision (learned descriptors)")
    parser.add_argument("--weights-dir", type=Path,
                        default=Path(os.environ["BARKID_WEIGHTS_DIR"]) if os.environ.get("BARKID_WEIGHTS_DIR") else None,
                        help="folder of ONNX weights and selection.json (BARKID_WEIGHTS_DIR, default: shipped)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--gv-alpha", type=int, default=int(os.environ.get("BARKID_GV_ALPHA", GV_ALPHA)),
                        help=f"GV neighbours α, as the service runs (BARKID_GV_ALPHA, default {GV_ALPHA})")
    parser.add_argument("--gv-rho", type=float, default=float(os.environ.get("BARKID_GV_RHO", GV_RHO)),
                        help=f"GV share ρ, as the service runs (BARKID_GV_RHO, default {GV_RHO})")
    parser.add_argument("--prefilter", choices=PREFILTERS, default=os.environ.get("BARKID_PREFILTER", PREFILTER),
                        help="which photos GV sees, as the service runs (BARKID_PREFILTER; default %(default)s): "
                             "descriptor votes or the bag of words")
    parser.add_argument("--similarity-tolerance", type=similarity_tolerance_value,
                        default=similarity_tolerance_value(os.environ.get("BARKID_SIMILARITY_TOLERANCE",
                                                                          str(GV_SIMILARITY_TOLERANCE))),
                        help="the similarity check after GV, as the service runs (BARKID_SIMILARITY_TOLERANCE, "
                             f"default {GV_SIMILARITY_TOLERANCE}; 'off': GV's count alone)")
    parser.add_argument("--query-max-side", type=_query_max_side,
                        default=_query_max_side(os.environ.get("BARKID_QUERY_MAX_SIDE", str(QUERY_MAX_SIDE))),
                        help="longest side (px) a query photo is detected at, as the service runs "
                             f"(BARKID_QUERY_MAX_SIDE, default {QUERY_MAX_SIDE}; 'none': the signature's own)")


def similarity_tolerance_value(text: str) -> float | None:
    """A tolerance in (0, 0.5] (the service's bounds), or 'off' / 'none' for no similarity check."""
    if text.strip().lower() in ("off", "none", "null"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 0.5] or 'off', got {text!r}") from None
    if not 0 < value <= 0.5:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 0.5] or 'off', got {text!r}")
    return value


def _query_max_side(text: str) -> int | None:
    """An integer ≥ 64, or 'none' / empty for no query-specific working size."""
    if text.strip().lower() in ("", "none", "null"):
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 64 or 'none', got {text!r}") from None
    if value < 64:
        raise argparse.ArgumentTypeError(f"must be an integer >= 64 or 'none', got {text!r}")
    return value
