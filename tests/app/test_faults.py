"""The fault suite, short: `benchmarks/faults.py` (the same code) with 10 SIGKILLs of the real
service under mixed load, a full disk on a small tmpfs, and a truncated and a bit-flipped index
file. `make soak` runs the full count."""

from __future__ import annotations

import pytest

from benchmarks.faults import SERVER_ENV, run_disk_full, run_index_damage, run_kills
from tests.app.conftest import ENROLLED, copy_prepared, split
from tests.support.server import Server

KILLS = 10


@pytest.fixture(scope="module")
def photos(synth_crops):
    return [p for s in ENROLLED for p in split(synth_crops, s)[0]]


def test_sigkills_under_mixed_load_lose_no_acknowledged_write(vocabulary_template, photos, tmp_path):
    prepared = copy_prepared(vocabulary_template, tmp_path / "data")
    server = Server(prepared.data_dir, SERVER_ENV)
    try:
        report = run_kills(server, prepared, photos, KILLS, seed=1, load_seconds=(1.0, 3.0), progress=print)
    finally:
        server.stop()
    assert report.kills == KILLS
    assert report.statuses.get(201, 0) + report.statuses.get(202, 0) > 0  # writes were acknowledged
    assert report.problems == [] and report.server_errors == [], report
    assert report.integrity_failures == report.acknowledged_missing == report.deleted_but_present == 0
    assert report.empty_surfaces == report.orphan_files == report.temporary_files == report.not_ready == 0
    # Ready within 10 s of the process start: the median, since on a shared machine the wall time
    # of a start includes waiting for the CPU (the maximum is reported by `make soak`).
    assert report.ready_p50_s <= 10.0, (report.ready_p50_s, report.ready_max_s)


def test_a_full_disk_answers_507_saves_nothing_and_recovers(vocabulary_template, photos, tmp_path):
    report = run_disk_full(vocabulary_template, photos, tmp_path, progress=print)
    if report.skipped:
        pytest.skip(f"filling a disk for real needs a small tmpfs: {report.skipped}")
    assert [c["case"] for c in report.cases] == ["photo write", "database commit", "index save"]
    for case in report.cases:
        assert case["status"] == 507 and case["content_type"] == "application/problem+json", case
        assert case["rows_unchanged"] and case["files_unchanged"] and case["index_intact"], case
        assert case["temporary_files"] == 0, case
    assert "index" in report.cases[2]["detail"]  # the commit fitted; the index save met the full disk
    assert report.identify_while_full == 507
    assert report.after_freeing == {"photo write": 201, "database commit": 201, "index save": 201}
    assert report.index_consistent_after and report.problems == []


def test_a_truncated_or_bit_flipped_index_is_rebuilt_on_start(vocabulary_template, photos, tmp_path):
    report = run_index_damage(vocabulary_template, photos[:4], photos[4], tmp_path, progress=print)
    assert [c["case"] for c in report.cases] == ["truncated", "bit flipped"]
    for case in report.cases:
        assert case["rebuilt"] and case["ready"] and case["top_tree_right"], case
