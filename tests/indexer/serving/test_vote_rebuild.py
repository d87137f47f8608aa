"""A vote index rebuilt on a thread while the pre-filter answers (`VotePrefilter(rebuild="background")`).

A real SQLite store of SIFT descriptors of rendered bark, real FAISS files. The build is held back
by the progress hook the test passes (it waits on a `threading.Event`), or by the build lock held
as another process would hold it (`vote_rebuild.BuildLock`).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from indexer.serving.prefilter import VotePrefilter, VotesNotBuilt
from indexer.serving.vote_rebuild import BackgroundBuild, BuildLock, build_lock_path
from indexer.store.database import Store
from indexer.store.vote_index import VoteIndex
from tests.support.vote_gallery import MODEL, enroll, render_bark, save_older_lists

WAIT_S = 60.0  # a bound on waiting for the build thread, never a speed target


@pytest.fixture(scope="module")
def bark() -> dict[str, list[np.ndarray]]:
    return render_bark()


class HeldBuild:
    """A progress hook that holds the build at its first step until `release`, and raises on
    the first `fail` attempts."""

    def __init__(self, fail: int = 0) -> None:
        self.held, self.go = threading.Event(), threading.Event()
        self.fail, self.calls = fail, 0
        self.attempts: list[tuple[int, int]] = []

    def __call__(self, done: int, total: int) -> None:
        self.calls += 1
        if done == 0:
            self.attempts.append((done, total))
            if len(self.attempts) <= self.fail:
                raise OSError(28, "No space left on device")
            self.held.set()
            assert self.go.wait(WAIT_S), "the test never released the build"

    def release(self) -> None:
        self.go.set()


def _gallery(store: Store, bark, trees=(1, 2, 3, 4)) -> None:
    for tree in trees:
        enroll(store, tree, None, {tree: bark["front"][tree - 1]})


def _saved(path) -> dict:
    return json.loads(path.with_name(path.name + ".json").read_text())


@contextmanager
def background(store: Store, path, hook: HeldBuild, **options) -> Iterator[VotePrefilter]:
    """A pre-filter building in the background, its hook released and its build stopped at the end."""
    votes = VotePrefilter(store, MODEL, 128, path, rebuild="background", on_progress=hook, **options)
    try:
        yield votes
    finally:
        hook.release()
        votes.close()


def test_without_a_vote_index_file_the_bag_of_words_serves_until_the_build_is_in_with_photos_enrolled_meanwhile(
        bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    path = tmp_path / "barkid.votes.faiss"
    hook = HeldBuild()
    with background(store, path, hook) as votes:
        assert hook.held.wait(WAIT_S)
        assert votes.serving == "bow" and votes.index is None
        assert votes.search(bark["side"][1], 3) is None  # the caller searches the bag of words
        status = votes.status()
        assert status["serving"] == "bow" and status["kind"] is None and status["photos"] == 0
        building = status["building"]
        assert building["reason"].startswith("no vote index") and building["started"].endswith("Z")
        assert (building["photos_done"], building["photos_total"], building["error"]) == (0, 4, None)
        enroll(store, 5, None, {5: bark["front"][4]})  # enrolled while the build reads the database
        assert not path.exists()  # nothing half-built on disk
        hook.release()
        votes.wait_built(WAIT_S)
        assert votes.serving == "votes" and votes.status()["building"] is None
        assert votes.index.image_ids() == {1, 2, 3, 4, 5} and votes.index.generation == store.index_generation()
        on_disk = VoteIndex.load(path)
        assert on_disk.image_ids() == {1, 2, 3, 4, 5} and on_disk.generation == store.index_generation()
        assert votes.search(bark["side"][1], 3).ids[0] == 2
        assert votes.search(bark["side"][4], 3).ids[0] == 5


def test_a_file_of_an_older_rules_lists_serves_caught_up_until_its_replacement_is_saved(bark, tmp_path):
    """A file of 4 IVF lists where the rule makes this gallery's index exact (`needs_rebuild`)."""
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    path = tmp_path / "barkid.votes.faiss"
    save_older_lists(store, bark, path)
    hook = HeldBuild()
    with background(store, path, hook) as votes:
        assert hook.held.wait(WAIT_S)
        assert votes.serving == "previous-lists" and (votes.index.kind, votes.index.nlist) == ("ivfpq", 4)
        assert votes.search(bark["side"][1], 3).ids[0] == 2  # answered from the older lists
        enroll(store, 5, None, {5: bark["front"][4]})
        found = votes.search(bark["side"][4], 3)  # the older file caught up as before, not rebuilt in the query
        assert found.ids[0] == 5 and votes.index.nlist == 4
        status = votes.status()
        assert status["serving"] == "previous-lists" and status["kind"] == "ivfpq" and status["photos"] == 5
        assert status["building"]["reason"].startswith("lists of an older rule: 4 lists")
        assert _saved(path)["kind"] == "ivfpq"  # the older file stays until the replacement is saved
        hook.release()
        votes.wait_built(WAIT_S)
        assert votes.serving == "votes" and (votes.index.kind, votes.index.nlist) == ("flat", 0)
        assert votes.index.image_ids() == {1, 2, 3, 4, 5}
        assert _saved(path)["kind"] == "flat" and VoteIndex.load(path).image_ids() == {1, 2, 3, 4, 5}


def test_a_build_that_fails_is_reported_and_tried_again_after_a_back_off(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    path = tmp_path / "barkid.votes.faiss"
    hook = HeldBuild(fail=1)
    with background(store, path, hook, retry_s=0.05) as votes:
        assert hook.held.wait(WAIT_S)  # the second attempt, held
        building = votes.status()["building"]
        assert building["error"] == "OSError: [Errno 28] No space left on device" and building["attempts"] == 2
        assert votes.serving == "bow" and not path.exists()
        hook.release()
        votes.wait_built(WAIT_S)
        assert votes.serving == "votes" and VoteIndex.load(path).image_ids() == {1, 2, 3, 4}
        assert len(hook.attempts) == 2


def test_waiting_for_a_build_whose_attempt_fails_raises_instead_of_hanging(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    with background(store, tmp_path / "barkid.votes.faiss", HeldBuild(fail=100), retry_s=0.05) as votes:
        with pytest.raises(VotesNotBuilt, match="No space left on device"):
            votes.wait_built(WAIT_S)
        assert votes.serving == "bow"


def test_of_two_pre_filters_on_one_file_one_builds_and_the_other_takes_its_saved_file(bark, tmp_path):
    """Each pre-filter opens the build lock itself, as two processes do (flock locks each open
    file): the second finds the lock held, serves the bag of words and loads the first's file."""
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    path = tmp_path / "barkid.votes.faiss"
    first_hook, second_hook = HeldBuild(), HeldBuild()
    with background(store, path, first_hook, poll_s=0.05) as first:
        assert first_hook.held.wait(WAIT_S)
        with background(store, path, second_hook, poll_s=0.05) as second:
            deadline = time.monotonic() + WAIT_S
            while not (second.status()["building"] or {}).get("waiting") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert second.serving == "bow" and second.status()["building"]["waiting"] is True
            enroll(store, 5, None, {5: bark["front"][4]})
            first_hook.release()
            first.wait_built(WAIT_S)
            second.wait_built(WAIT_S)
            assert second.serving == "votes" and second.index.image_ids() == {1, 2, 3, 4, 5}
            assert second_hook.calls == 0  # it never built: it loaded the saved file
            assert VoteIndex.load(path).image_ids() == {1, 2, 3, 4, 5}


def test_a_build_lock_held_elsewhere_is_refused_and_free_once_released(tmp_path):
    path = build_lock_path(tmp_path / "barkid.votes.faiss")
    holder, other = BuildLock(path), BuildLock(path)
    assert holder.acquire() and not other.acquire()
    holder.release()
    assert other.acquire()
    other.release()


def test_the_library_default_builds_before_the_first_answer(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _gallery(store, bark)
    votes = VotePrefilter(store, MODEL, 128, tmp_path / "barkid.votes.faiss")
    status = votes.status()
    assert (status["rebuild"], status["serving"], status["building"]) == ("blocking", "votes", None)
    assert votes.index.image_ids() == {1, 2, 3, 4} and votes.search(bark["side"][1], 3).ids[0] == 2
    with pytest.raises(ValueError, match="rebuild must be one of"):
        VotePrefilter(store, MODEL, 128, tmp_path / "other.faiss", rebuild="later")


def test_a_build_asked_for_while_one_is_under_way_follows_it_with_its_own_reason(tmp_path):
    """`BackgroundBuild` with builds of a real empty vote index: the second reason is built after
    the first, on the same thread, and the state ends cleared."""
    hook, reasons, installed = HeldBuild(), [], []
    builder = None

    def build(progress):
        reasons.append(builder.status()["reason"])
        progress(0, 0)
        return VoteIndex(128)

    builder = BackgroundBuild(build_lock_path(tmp_path / "barkid.votes.faiss"), build=build, found=lambda: None,
                              install=lambda index, built: installed.append(built), on_progress=hook)
    builder.start("first")
    try:
        assert hook.held.wait(WAIT_S)
        builder.start("second")  # while the first is held
        hook.release()
        deadline = time.monotonic() + WAIT_S
        while builder.status() is not None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert reasons == ["first", "second"] and installed == [True, True] and builder.status() is None
    finally:
        hook.release()
        builder.stop()
