"""CPU ms per search and recall@200 against n for the BoW index types, from bow_index_choice.py's JSON.

    .venv/bin/python benchmarks/bow_index_plot.py OUT.png RESULTS.json [RESULTS.json ...]

One point per n for each index present: the flat index, SQ8, the service's PQ500x4fs k_factor
16, PQ250x4fs k_factor 24 and IVF at nprobe 16 (the first file that has an index at an n wins).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.figures import save_figure  # noqa: E402

SERIES = {"flat": "flat (exact)", "flat sq8": "SQ8 flat",
          "PQ500x4fs,RFlat k_factor=16": "PQ500x4fs,RFlat k_factor 16 (served)",
          "PQ250x4fs,RFlat k_factor=24": "PQ250x4fs,RFlat k_factor 24", "ivf nprobe=16": "IVF √n lists, nprobe 16"}


def main(argv: list[str]) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, files = Path(argv[0]), [Path(a) for a in argv[1:]]
    points: dict[str, dict[int, tuple[float, float]]] = {key: {} for key in SERIES}
    for file in files:
        results = json.loads(file.read_text())
        for name, r in results["indexes"].items():
            key = "ivf nprobe=16" if name.startswith("ivf ") and name.endswith("nprobe=16") else name
            if key in points:
                points[key].setdefault(results["n"], (r["cpu_p50_ms"], r["recall"]))
    fig, (time_ax, recall_ax) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, label in SERIES.items():
        series = sorted((n, ms, recall) for n, (ms, recall) in points[key].items())
        if series:
            n, ms, recall = zip(*series)
            time_ax.plot(n, ms, "o-", label=label)
            recall_ax.plot(n, recall, "o-", label=label)
    time_ax.axhline(10, color="grey", ls="--", lw=1)
    time_ax.set(xscale="log", yscale="log", xlabel="vectors in the index",
                ylabel="CPU ms per search, p50 (one thread)", title="BoW pre-filter: search time")
    recall_ax.axhline(0.99, color="grey", ls="--", lw=1)
    recall_ax.set(xscale="log", xlabel="vectors in the index", ylabel="recall@200 against exact",
                  title="BoW pre-filter: recall of the exact top 200", ylim=(0, 1.02))
    time_ax.legend(fontsize=8)
    print(save_figure(fig, out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
