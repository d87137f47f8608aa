"""The vote search's frontier: recall@200 at 10⁴ distinct photos against p50 ms at 10⁵ (copies).

    .venv/bin/python benchmarks/vote_cost_plot.py OUT.png RECALL.json COST.json

RECALL.json is `benchmarks/vote_recall.py --out`, COST.json `benchmarks/vote_search_cost.py
--out` (its sweep rows). A configuration is its lists (to the nearest 1,024: the 5,125 lists of
the 10⁵ copies and the 5,128 of the 10⁴ registry are the same capped rule), probes, query
descriptors voting and coarse quantizer; each found in both files is one point, so recall is
read at the lists and probes a 10⁵-photo registry searches with (the same share of the
descriptor space searched a query descriptor) and time where those lists hold 10⁵ photos.
Prints one line a point: `vote_frontier lists=L nprobe=P query_descriptors=Q quantizer=C
recall200=R p50_ms=T`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.figures import save_figure  # noqa: E402


def key(nlist: int, row: dict) -> tuple:
    return round(nlist / 1024), int(row["nprobe"]), str(row["query_descriptors"]), row["quantizer"]


def points(recall_file: Path, cost_file: Path) -> list[dict]:
    """Every configuration measured in both files: its recall@200 at 10⁴ and p50 ms at 10⁵."""
    recall = {key(r["nlist"], r): r for r in json.loads(recall_file.read_text())["rows"]
              if r.get("nlist") and r["descriptor"] != "fused"}
    out = []
    for variant in json.loads(cost_file.read_text())["rows"]:
        for swept in variant["sweep"]:
            found = recall.get(key(variant["nlist"], swept))
            if found is not None:
                out.append({"lists": variant["nlist"], "nprobe": swept["nprobe"],
                            "query_descriptors": swept["query_descriptors"], "quantizer": swept["quantizer"],
                            "recall200": found["recall200"], "harsh200": found["harsh200"],
                            "p50_ms": swept["p50_ms"], "p95_ms": swept["p95_ms"]})
    return out


def main(argv: list[str]) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, found = Path(argv[0]), points(Path(argv[1]), Path(argv[2]))
    fig, ax = plt.subplots(figsize=(9, 5.5))
    for n, p in enumerate(found):
        print("vote_frontier " + " ".join(f"{k}={v}" for k, v in p.items()), flush=True)
        served = (p["lists"], p["nprobe"], p["query_descriptors"]) == (32_768, 16, "all")
        ax.plot(p["p50_ms"], p["recall200"], "*" if served else "o" if p["quantizer"] == "hnsw" else "s",
                color="C0" if p["lists"] > 8192 else "C3", markersize=14 if served else 6)
        ax.annotate(f"{round(p['lists'] / 1024)}k lists, {p['nprobe']} probes, {p['query_descriptors']}",
                    (p["p50_ms"], p["recall200"]), fontsize=7, textcoords="offset points",
                    xytext=(5, 4 if n % 2 else -9))
    ax.axvline(300, color="grey", ls="--", lw=1)
    ax.axhline(0.863 - 0.01, color="grey", ls=":", lw=1)
    ax.set(xscale="log", xlabel="vote search p50 ms at 10⁵ photos (copies, one FAISS thread)",
           ylabel="recall@200 at 10⁴ distinct photos (240 side-lit queries)",
           title="Vote pre-filter: blue 32k lists (HNSW quantizer), red 5k (today's); star served;\n"
                 "dashed 300 ms, dotted 0.863 − 0.01; labels: query descriptors voting")
    print(save_figure(fig, out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
