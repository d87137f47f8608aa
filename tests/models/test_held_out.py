"""Data of a held-out generator is refused to training unless asked for explicitly."""

import json
import shutil

from models.held_out import held_out_generator
from models.train import cli

TINY = ["--arch", "squeezebark", "--batch", "8", "--threads", "1", "--steps", "1", "--val-every", "1"]


def _held_out_copy(bark_aligned, tmp_path, alignment: dict):
    folder = tmp_path / "aligned"
    shutil.copytree(bark_aligned, folder)
    (folder / "alignment.json").write_text(json.dumps(alignment))
    return folder


def test_training_refuses_aligned_data_of_the_held_out_generator_and_writes_nothing(bark_aligned, tmp_path, capsys):
    folder = _held_out_copy(bark_aligned, tmp_path, {"source": {"generator": "cellular", "held_out": True}})
    run = tmp_path / "run"
    assert cli([str(bark_aligned), str(folder), str(run), *TINY]) == 2
    err = capsys.readouterr().err
    assert "held-out generator 'cellular'" in err and "--allow-held-out" in err
    assert not run.exists()


def test_training_takes_held_out_data_when_told_explicitly(bark_aligned, tmp_path):
    folder = _held_out_copy(bark_aligned, tmp_path, {"source": {"generator": "cellular", "held_out": True}})
    run = tmp_path / "run"
    assert cli([str(folder), str(run), *TINY, "--allow-held-out"]) == 0
    assert (run / "best.pt").is_file()


def test_an_older_alignment_is_judged_by_its_forests_manifest(bark_aligned, tmp_path):
    forest = tmp_path / "forest"
    forest.mkdir()
    (forest / "manifest.json").write_text(json.dumps({"generator": "cellular", "held_out": True}))
    folder = _held_out_copy(bark_aligned, tmp_path, {"input": str(forest)})
    assert held_out_generator(folder) == "cellular"
    assert held_out_generator(folder / "BarkAligned") == "cellular"
    (forest / "manifest.json").write_text(json.dumps({"generator": "families", "held_out": False}))
    assert held_out_generator(folder) is None
    assert held_out_generator(bark_aligned) is None
