"""Paths as records write them: under the data root, in the repository, elsewhere."""

from pathlib import Path

from models.paths import DATA_ROOT_ENV, REPO_ROOT, data_root, recorded_path, recorded_text, resolve_recorded


def test_the_data_root_is_the_environments_or_data_in_the_repository(monkeypatch, tmp_path):
    monkeypatch.delenv(DATA_ROOT_ENV, raising=False)
    assert data_root() == REPO_ROOT / "data"
    monkeypatch.setenv(DATA_ROOT_ENV, str(tmp_path))
    assert data_root() == tmp_path


def test_a_recorded_path_names_no_machine_and_reads_back(monkeypatch, tmp_path):
    monkeypatch.setenv(DATA_ROOT_ENV, str(tmp_path / "root"))
    under_root = tmp_path / "root" / "bars" / "standard-crops"
    assert recorded_path(under_root) == "$BARKID_DATA_ROOT/bars/standard-crops"
    assert recorded_path(REPO_ROOT / "models" / "weights") == "models/weights"
    elsewhere = tmp_path / "elsewhere"
    assert recorded_path(elsewhere) == str(elsewhere.resolve())
    for path in (under_root, REPO_ROOT / "models" / "weights", elsewhere):
        assert resolve_recorded(recorded_path(path)).resolve() == Path(path).resolve()
    # the same record read on a machine whose data root is elsewhere
    monkeypatch.setenv(DATA_ROOT_ENV, str(tmp_path / "other"))
    assert resolve_recorded("$BARKID_DATA_ROOT/bars/standard-crops") == tmp_path / "other" / "bars" / "standard-crops"


def test_a_recorded_command_names_the_data_root(monkeypatch, tmp_path):
    monkeypatch.setenv(DATA_ROOT_ENV, str(tmp_path))
    command = f"barkid eval {tmp_path}/bars/harsh-crops --out {tmp_path}/runs/eval --cache /elsewhere/cache"
    assert recorded_text(command) == ("barkid eval $BARKID_DATA_ROOT/bars/harsh-crops --out $BARKID_DATA_ROOT/runs/eval "
                                      "--cache /elsewhere/cache")
