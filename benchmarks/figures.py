"""The one way a benchmark writes its picture: laid out, its folder made, 110 dpi, closed."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, out: Path) -> Path:
    """Write the matplotlib figure `fig` to `out` (folders created) and free it; returns `out`."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
