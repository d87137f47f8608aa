"""A long fuzz of a real `barkid serve` against its own OpenAPI document: schemathesis with every
check, every phase, repeated until the time budget is spent (`make soak`).

    .venv/bin/python benchmarks/fuzz_soak.py [--minutes 10] [--work-dir TMPDIR/barkid-fuzz-soak]
                                             [--seed 20260101] [--out fuzz_soak.json]

The data directory is the synthetic forest of `benchmarks/faults.py` (a vocabulary, one key per
role); each request gets a fresh Idempotency-Key (`tests/app/schemathesis_hooks.py`) and the
expected statuses of `tests/app/test_api_conformance.py` (why each is allowed is said there).
Prints the requests sent, the server errors (5xx answers and failures of not_a_server_error),
the failures of every other check by check, and the CPU; exits 1 when the server answered any
5xx.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ElementTree
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from faults import make_forest  # noqa: E402
from identify import cpu_description  # noqa: E402

from tests.app.test_api_conformance import CONFIG  # noqa: E402
from tests.support.server import REPO, Server  # noqa: E402


def failures_by_check(junit: Path) -> Counter:
    """Failed test cases of a schemathesis JUnit report, counted by the check named in them."""
    counts: Counter = Counter()
    for case in ElementTree.parse(junit).getroot().iter("testcase"):
        for problem in (*case.findall("failure"), *case.findall("error")):
            text = (problem.get("message") or "") + (problem.text or "")
            named = [c for c in ("Server error", "Undocumented HTTP status", "Undocumented Content-Type",
                                 "Response violates schema", "API rejected schema-compliant request",
                                 "Schema-violating request accepted", "Missing required header accepted",
                                 "Missing header") if c in text]
            counts.update(named or ["other"])
    return counts


ACCESS_STATUS = re.compile(r'barkid\.access.*" (\d{3}) [0-9.]+ ms request_id=')


def server_errors(log: Path) -> int:
    """5xx answers in the server's access log lines (`app.request_context`)."""
    return sum(1 for line in log.read_text(errors="replace").splitlines()
               if (found := ACCESS_STATUS.search(line)) and found.group(1).startswith("5"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "barkid-fuzz-soak")
    parser.add_argument("--seed", type=int, default=20260101)
    parser.add_argument("--out", type=Path, default=Path("fuzz_soak.json"))
    args = parser.parse_args()
    cpu = cpu_description()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    prepared, _ = make_forest(args.work_dir)
    server = Server(prepared.data_dir, extra_args=("--log-level", "info")).start()
    config, junit = args.work_dir / "schemathesis.toml", args.work_dir / "junit.xml"
    config.write_text(CONFIG)
    command = [str(Path(sys.executable).with_name("st")), "--config-file", str(config), "run",
               f"{server.url}/openapi.json", "--header", f"X-API-Key: {prepared.keys.admin}", "--checks", "all",
               "--phases", "examples,coverage,fuzzing,stateful", "--max-time", str(int(args.minutes * 60)),
               "--seed", str(args.seed), "--workers", "1", "--request-timeout", "60", "--continue-on-failure",
               "--no-shrink", "--report", "junit", "--report-junit-path", str(junit), "--output-truncate", "true"]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.app.schemathesis_hooks",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    try:
        run = subprocess.run(command, capture_output=True, text=True, cwd=args.work_dir, env=env,
                             timeout=args.minutes * 60 + 900)
    finally:
        server.stop()
    checks = failures_by_check(junit) if junit.exists() else Counter({"no report": 1})
    answered_5xx = server_errors(server.log_path)
    tail = [line for line in run.stdout.splitlines() if "test cases" in line or "API probing" in line
            or "generated" in line.lower()]
    result = {"minutes": args.minutes, "seed": args.seed, "cpu": cpu, "server_5xx": answered_5xx,
              "failures_by_check": dict(checks), "schemathesis_summary": tail[-5:], "returncode": run.returncode}
    args.out.write_text(json.dumps(result, indent=2))
    print(f"CPU: {cpu['model']}; ISA: {' '.join(cpu['isa'])}")
    print("\n".join(run.stdout.splitlines()[-25:]))
    print(f"server 5xx answers: {answered_5xx}; server-error check failures: {checks.get('Server error', 0)}")
    print(f"other check failures: {dict((k, v) for k, v in checks.items() if k != 'Server error') or 'none'}")
    return 1 if answered_5xx or checks.get("Server error") else 0


if __name__ == "__main__":
    raise SystemExit(main())
