"""The `barkid` command line: one sub-command per pipeline step.

Each step module owns its own argument parser (`cli(argv) -> int`), so this table is the only
place that names them, and a step's heavy imports (torch, FAISS) happen only when it runs.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("indexer.synth", "render synthetic bark photographed in the marker frame"),
    "frame": ("indexer.pipeline.frame", "write a print-ready marker frame (PDF, SVG, PNG) and its definition"),
    "align": ("indexer.pipeline.align", "crop frame photos and cut Bark-Aligned patch tuples"),
    "train": ("models.train", "train DeepBark / SqueezeBark on Bark-Aligned patches"),
    "export": ("models.export", "export a checkpoint to ONNX fp32 and int8"),
    "index": ("indexer.pipeline.index", "build a vocabulary, enroll photos, re-index"),
    "eval": ("indexer.pipeline.evaluation.evaluate", "evaluate descriptors and scorings (thesis protocol)"),
    "calibrate": ("indexer.pipeline.calibrate", "compute the novel-surface threshold and the tree margin"),
    "select": ("indexer.pipeline.selection", "record which descriptor `auto` serves, from eval reports"),
    "adopt": ("indexer.pipeline.adopt", "align, train, export, evaluate and select a model of your own photos"),
    "keys": ("app.keys_cli", "create, list and revoke API keys"),
    "serve": ("app.serve", "run the HTTP service"),
    "client": ("app.client", "talk to a running service: identify, enroll a folder, list jobs"),
}


# Steps that score as the service does: they get the service's settings object (`app.settings`),
# so that what they calibrate or enroll is made with the service's companion plan.
SERVICE_SETTINGS_STEPS = {"index", "calibrate"}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in {"-h", "--help"} or argv[0] not in COMMANDS:
        print("usage: barkid COMMAND [options]\n\ncommands:")
        for name, (_, help_text) in COMMANDS.items():
            print(f"  {name:<10} {help_text}")
        if argv and argv[0] not in {"-h", "--help"}:
            print(f"\nbarkid: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    module = importlib.import_module(COMMANDS[argv[0]][0])
    if argv[0] not in SERVICE_SETTINGS_STEPS:
        return int(module.cli(argv[1:]) or 0)
    from pydantic import ValidationError

    from app.settings import Settings
    try:
        settings = Settings()
    except ValidationError as exc:
        from app.serve import settings_errors
        print(f"barkid {argv[0]}: bad settings:\n{settings_errors(exc)}", file=sys.stderr)
        return 2
    return int(module.cli(argv[1:], settings=settings) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
