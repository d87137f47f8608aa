"""Shared fixtures. `synth_small` is used by many test modules: keep its name and content stable."""

from pathlib import Path

import pytest

from indexer.synth import SynthConf, main


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory) -> Path:
    """A synthetic dataset made once per session: 3 trees = 6 surfaces = 72 framed photos at
    1600x1200, plus 6 distractors (seed 7). Returns the dataset directory (manifest.json inside)."""
    out = tmp_path_factory.mktemp("synth_small") / "dataset"
    return main(SynthConf(trees=3, seed=7, distractors=6, size=(1600, 1200), workers=2, progress=False), out)
