"""`app.heap`: with `barkid serve`'s heap settings, the blocks a large photo takes (1–120 MB, of
changing sizes, as a decode and a SIFT pyramid allocate them) go back to the system as soon as
they are freed (no `malloc_trim` needed), so the resident set returns to its base after every
photo. Run in a fresh interpreter: mallopt
settings are the process's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import json
from pathlib import Path
import numpy as np
from app.heap import limit_arenas

def rss_mb():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024

limit_arenas()
base = rss_mb()
after = []
for photo in range(4):
    # A 30 MB block freed first would raise glibc's own mmap threshold; then pyramid-sized ones.
    big = np.ones(30 << 20, np.uint8)
    del big
    levels = [np.ones((29 << 20) >> (2 * (i // 6)) + photo * 4096, np.uint8) for i in range(24)]
    del levels
    after.append(rss_mb() - base)
print(json.dumps(after))
"""


def test_photo_sized_blocks_freed_leave_the_resident_set_at_its_base():
    result = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=120,
                            env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    growth = json.loads(result.stdout.strip().splitlines()[-1])
    assert len(growth) == 4
    assert max(growth) < 16, growth  # MB above the base after each "photo" (the blocks total ~260 MB)
