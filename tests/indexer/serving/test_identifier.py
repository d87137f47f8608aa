"""Enrollment and identification end to end: real SQLite file, real FAISS, SIFT signatures of the
`synth_small` crops (cropped with the manifest's homographies).

The forest: trees EL-tree-1 and RP-tree-1 (4 surfaces) are enrolled with 6 photos per surface;
two other photos per surface are held out as queries. EL-tree-2 (rendered, never enrolled) and the
distractors are the novel photos. A nearly flat crop (a handful of keypoints) is enrolled as a
third tree, FLAT-tree-1, to check that such a photo does not win queries.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from indexer.core.imageio import ImageError, decode_image, read_image, read_mask
from indexer.core.matching import batched_geometric_verification, geometric_verification, spatial_neighbours
from indexer.core.signatures import compute_signature, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.calibrate import cli as calibrate_cli
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.index import cli as index_cli
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.serving.candidates import other_photos
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.defaults import GV_ALPHA, GV_RHO
from indexer.serving.errors import DuplicateImage, InvalidRequest, UnknownSurface, UnknownTree
from indexer.serving.identifier import Identifier
from indexer.serving.match_image import draw_matches
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.blobs import signature_descriptors
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store
from indexer.store.schema import IdentificationLog, ImageRecord, ModelRecord, Setting, SignatureRecord

ENROLLED_POSES = ("front_0", "front_1", "front_2", "left_0", "left_1", "right_0")
QUERY_POSES = ("left_3", "right_3")
NOVEL_TREE = "EL-tree-2"
LOCATIONS = {"EL-tree-1": (46.8000, -71.2200), "RP-tree-1": (46.9000, -71.2200),  # 11 km apart
             "FLAT-tree-1": (46.8001, -71.2201)}


@dataclass
class Forest:
    store: Store
    identifier: Identifier
    crops: Path
    queries: list  # PhotoItem of held-out photos of enrolled surfaces
    novel: list[Path]  # never-enrolled surface photos and distractors
    spare: list  # PhotoItems of enrolled surfaces neither enrolled nor queried
    surface_ids: dict[str, int]
    flat_image_id: int


def pose_of(item) -> str:
    return item.path.stem.split("_", 2)[-1]


def flat_crop(shape=(399, 944)) -> tuple[bytes, np.ndarray]:
    """A nearly flat grey photo (faint smooth noise): SIFT finds only a few keypoints on it."""
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.normal(0, 1.5, shape).astype(np.float32), (0, 0), 12)
    grey = np.clip(128 + noise, 0, 255).astype(np.uint8)
    image = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), image


@pytest.fixture(scope="module")
def forest(synth_small, tmp_path_factory) -> Forest:
    root = tmp_path_factory.mktemp("forest")
    crops = crop_synth_dataset(synth_small, root / "crops", progress=False)
    items = discover_photos(crops, progress=False)
    known = [i for i in items if i.tree_ref != NOVEL_TREE]
    enrolled = [i for i in known if pose_of(i) in ENROLLED_POSES]
    queries = [i for i in known if pose_of(i) in QUERY_POSES]
    spare = [i for i in known if pose_of(i) not in ENROLLED_POSES + QUERY_POSES]
    novel = [i.path for i in items if i.tree_ref == NOVEL_TREE and pose_of(i) in QUERY_POSES]
    novel += sorted((crops / "distractors").glob("*.jpg"))[:2]

    store = Store(f"sqlite:///{root / 'data' / 'barkid.sqlite'}", root / "data")
    backend = make_backend("sift")
    conf = demo_signature_conf("sift")
    loaded = [(i, read_image(i.path), read_mask(i.mask_path)) for i in enrolled]
    descriptors = [compute_signature(image, mask, backend, conf).descriptors for _, image, mask in loaded]
    vocabulary = train_vocabulary(descriptors, k=128, seed=0, descriptor_model=backend.model_id)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    identifier = Identifier.open(store, backend=backend)
    assert identifier.signature_conf == conf  # stored with the vocabulary
    surface_ids: dict[str, int] = {}
    with store.session() as session:
        for item in enrolled:
            tree = get_or_create_tree(session, item.tree_ref, species=item.species,
                                      latitude=LOCATIONS[item.tree_ref][0], longitude=LOCATIONS[item.tree_ref][1])
            surface_ids[item.surface_label] = get_or_create_surface(session, tree, item.surface_label).id
        flat_tree = get_or_create_tree(session, "FLAT-tree-1", latitude=LOCATIONS["FLAT-tree-1"][0],
                                       longitude=LOCATIONS["FLAT-tree-1"][1])
        surface_ids["FLAT-tree-1_frame-1"] = get_or_create_surface(session, flat_tree, "FLAT-tree-1_frame-1").id
    with identifier.batch():
        for item, image, mask in loaded:
            identifier.enroll_image(surface_ids[item.surface_label], item.path.read_bytes(), item.path.name,
                                    image=image, mask=mask)
        flat_bytes, _ = flat_crop()
        flat_image_id = identifier.enroll_image(surface_ids["FLAT-tree-1_frame-1"], flat_bytes, "flat.jpg")
    yield Forest(store, identifier, crops, queries, novel, spare, surface_ids, flat_image_id)
    store.dispose()


def count(store: Store, model) -> int:
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(model)))


def test_the_descriptor_model_is_registered(forest):
    with forest.store.sessionmaker() as session:
        rows = session.scalars(select(ModelRecord)).all()
    assert [(r.name, r.precision) for r in rows] == [("sift", "none")]
    assert rows[0].sha256 == forest.identifier.descriptor_model.split(":", 1)[1]


def test_the_flat_photo_has_very_few_keypoints(forest):
    with forest.store.sessionmaker() as session:
        n = session.scalars(select(SignatureRecord.n).where(SignatureRecord.image_id == forest.flat_image_id)).one()
        typical = session.scalars(select(func.min(SignatureRecord.n)).where(
            SignatureRecord.image_id != forest.flat_image_id)).one()
    assert n < 40 <= typical


def test_held_out_photos_identify_their_tree_at_rank_1(forest):
    assert len(forest.queries) == 8
    for item in forest.queries:
        image = read_image(item.path)
        result = forest.identifier.identify(item.path.read_bytes(), top_k=3)  # no mask: as the service
        best = result.best
        assert best is not None and best.tree_ref == item.tree_ref, (item.path.name, result.to_dict(False))
        assert best.surface_label == item.surface_label
        assert not result.novel and best.score >= result.threshold
        assert best.tree_ref != "FLAT-tree-1"
        assert [c.rank for c in result.candidates] == list(range(1, len(result.candidates) + 1))
        assert len({c.tree_id for c in result.candidates}) == len(result.candidates)  # one entry per tree
        assert best.matches.shape == (best.image_score, 4) and best.score <= best.image_score
        assert np.all(best.matches[:, 0] < image.shape[1]) and np.all(best.matches[:, 1] < image.shape[0])
        assert set(result.timings_ms) >= {"decode", "signature", "votes", "gv", "aggregate", "total"}
        assert result.searched >= 24  # every bark photo enrolled got votes (the flat one may get none)


def test_a_surface_with_one_bow_candidate_has_its_other_photos_verified(forest):
    """With one BoW candidate, the best surface's other enrolled photos are verified too, so the
    tree scores the mean of its two best photos, not that one photo."""
    identifier = forest.identifier
    try:
        identifier.candidates = 1
        results = [identifier.identify(item.path.read_bytes(), top_k=2, log=False) for item in forest.queries]
    finally:
        identifier.candidates = 200
    for item, result in zip(forest.queries, results):
        best = result.best
        assert result.searched == 1 and best.tree_ref == item.tree_ref and not result.novel
        assert best.score <= best.image_score and (2 * best.score).is_integer()
    assert any(r.best.score < r.best.image_score for r in results)  # a second photo was verified


def test_other_photos_skips_the_verified_caps_each_surface_and_keeps_to_the_admissible(forest):
    identifier = forest.identifier
    surface = forest.surface_ids["EL-tree-1_frame-1"]
    with forest.store.sessionmaker() as session:
        ids = sorted(session.scalars(select(ImageRecord.id).where(ImageRecord.surface_id == surface)))
    assert len(ids) == 6
    model = identifier.descriptor_model
    assert list(other_photos(forest.store, [surface], {ids[0]}, descriptor_model=model, per_surface=3)) == ids[1:4]
    assert list(other_photos(forest.store, [surface], set(), descriptor_model=model, per_surface=9,
                             admissible=np.array(ids[2:4]))) == ids[2:4]
    assert other_photos(forest.store, [surface], set(ids), descriptor_model=model, per_surface=3) == {}
    query = identifier.maker.signatures(read_image(forest.queries[0].path), None)[0]
    similarities = other_photos(forest.store, [surface], set(), descriptor_model=model, per_surface=2,
                                query_bow=query.bow)
    assert all(0.0 < s <= 1.0 for s in similarities.values())  # BoW cosines of l2-normalised vectors


def test_a_large_query_photo_is_detected_at_the_query_working_size(forest):
    """A photo larger than the query working size (1,280 px) is detected at that size, not at the
    1,600 px its enrolled counterparts were, and still finds its tree."""
    identifier = forest.identifier
    assert identifier.signature_conf.max_side == 1600 and identifier.query_conf.max_side == 1280
    item = forest.queries[0]
    small = read_image(item.path)
    large = cv2.resize(small, None, fx=3.0, fy=3.0, interpolation=cv2.INTER_CUBIC)  # long side > 1,600
    payload = cv2.imencode(".jpg", large, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    result = identifier.identify(payload, log=False)
    assert result.best is not None and result.best.tree_ref == item.tree_ref and not result.novel
    backend = identifier.backend
    at_query_size = compute_signature(decode_image(payload, max_side=1280), None, backend, identifier.query_conf)
    at_enrolled_size = compute_signature(decode_image(payload, max_side=1600), None, backend,
                                         identifier.signature_conf)
    assert result.query_keypoints == len(at_query_size.keypoints)
    assert result.query_size == (large.shape[1], large.shape[0])  # matches stay in the photo's pixels
    assert np.all(result.best.matches[:, 0] < large.shape[1]) and np.all(result.best.matches[:, 1] < large.shape[0])
    assert not np.array_equal(at_query_size.keypoints, at_enrolled_size.keypoints)
    assert identifier.status()["query_max_side"] == 1280


def test_a_photo_below_the_query_working_size_is_detected_as_enrolled(forest):
    """Photos no larger than the query working size are detected at their own size, exactly as
    they would be enrolled: the query working size changes nothing for them."""
    identifier = forest.identifier
    item = forest.queries[1]
    image = read_image(item.path)
    assert max(image.shape[:2]) <= 1280
    as_query = identifier.maker.signature(image, conf=identifier.query_conf)
    as_enrolled = identifier.maker.signature(image)
    np.testing.assert_array_equal(as_query.keypoints, as_enrolled.keypoints)


def test_never_enrolled_surfaces_are_novel(forest):
    for path in forest.novel:
        result = forest.identifier.identify(path.read_bytes(), log=False)
        assert result.novel, (path.name, result.to_dict(False))
        assert result.threshold_source == "default"


def test_the_nearly_flat_photo_does_not_win_queries(forest):
    for path in [q.path for q in forest.queries] + forest.novel:
        result = forest.identifier.identify(path.read_bytes(), log=False, top_k=5)
        flat = [c for c in result.candidates if c.image_id == forest.flat_image_id]
        assert result.best.image_id != forest.flat_image_id or result.best.score == 0
        assert all(c.score < 5 for c in flat)
    flat_bytes, _ = flat_crop()  # the flat photo itself is not a strong match for anything either
    best = forest.identifier.identify(flat_bytes, log=False).best
    assert best is None or best.score < 5


def test_geographic_filter_excludes_far_trees_inside_the_search(forest):
    rp_query = next(q for q in forest.queries if q.tree_ref == "RP-tree-1")
    lat, lon = LOCATIONS["EL-tree-1"]
    with forest.store.sessionmaker() as session:
        n_near = session.scalar(select(func.count()).select_from(ImageRecord).where(
            ImageRecord.surface_id.in_([forest.surface_ids[s] for s in forest.surface_ids
                                        if not s.startswith("RP-")])))
    result = forest.identifier.identify(rp_query.path.read_bytes(), lat=lat, lon=lon, radius_km=2.0, log=False)
    assert result.admissible_images == n_near == 13  # 2 EL surfaces × 6 + the flat photo
    assert 12 <= result.searched <= min(forest.identifier.candidates, n_near)  # the voted admissible photos
    assert {c.tree_ref for c in result.candidates} <= {"EL-tree-1", "FLAT-tree-1"}
    assert result.novel  # its own tree is 11 km away
    # a small candidate budget is filled with admissible images only
    forest.identifier.candidates = 5
    try:
        small = forest.identifier.identify(rp_query.path.read_bytes(), lat=lat, lon=lon, radius_km=2.0, log=False)
    finally:
        forest.identifier.candidates = 200
    assert small.searched == 5 and {c.tree_ref for c in small.candidates} <= {"EL-tree-1", "FLAT-tree-1"}
    wide = forest.identifier.identify(rp_query.path.read_bytes(), lat=lat, lon=lon, radius_km=20.0, log=False)
    assert wide.admissible_images == 25 and wide.best.tree_ref == "RP-tree-1"


def test_identifications_are_logged_with_their_result(forest):
    before = count(forest.store, IdentificationLog)
    forest.identifier.identify(forest.queries[0].path.read_bytes(), key_id=None)
    assert count(forest.store, IdentificationLog) == before + 1
    with forest.store.sessionmaker() as session:
        row = session.scalars(select(IdentificationLog).order_by(IdentificationLog.id.desc())).first()
    assert row.novel is False and row.latency_ms > 0
    assert row.result["candidates"][0]["tree_ref"] == forest.queries[0].tree_ref
    assert "matches" not in row.result["candidates"][0]


def test_bad_input_is_refused_and_changes_nothing(forest):
    images, generation = count(forest.store, ImageRecord), forest.store.index_generation()
    some_surface = forest.surface_ids["EL-tree-1_frame-1"]
    enrolled_photo = next(forest.crops.glob(f"EL-tree-1_frame-1/*_{ENROLLED_POSES[0]}.jpg"))
    with pytest.raises(ImageError):
        forest.identifier.enroll_image(some_surface, b"definitely not a photo", "x.jpg")
    with pytest.raises(ImageError):
        forest.identifier.enroll_image(some_surface, enrolled_photo.read_bytes()[:2000], "truncated.jpg")
    with pytest.raises(UnknownSurface):
        forest.identifier.enroll_image(999_999, enrolled_photo.read_bytes(), "x.jpg")
    with pytest.raises(DuplicateImage) as duplicate:
        forest.identifier.enroll_image(some_surface, enrolled_photo.read_bytes(), "again.jpg")
    assert duplicate.value.image_id > 0
    with pytest.raises(ImageError):
        forest.identifier.identify(b"")
    with pytest.raises(InvalidRequest):
        forest.identifier.identify(enrolled_photo.read_bytes(), lat=46.8)
    with pytest.raises(InvalidRequest):
        forest.identifier.identify(enrolled_photo.read_bytes(), lat=123.0, lon=0.0)
    with pytest.raises(InvalidRequest):
        forest.identifier.identify(enrolled_photo.read_bytes(), top_k=0)
    assert (count(forest.store, ImageRecord), forest.store.index_generation()) == (images, generation)


def test_a_crash_between_commit_and_index_save_is_caught_up_on_start(forest):
    """Committed in the database, index file not yet saved (as after a SIGKILL): the next
    start sees the generation behind and catches the file up by the index change log (no
    rebuild), so the photo is searchable."""
    spare = forest.spare[0]
    with forest.identifier.batch():  # the index save is deferred to the end of the block
        image_id = forest.identifier.enroll_image(forest.surface_ids[spare.surface_label], spare.path.read_bytes(),
                                                  spare.path.name, mask=read_mask(spare.mask_path))
        on_disk = json.loads(forest.store.index_path.with_name(forest.store.index_path.name + ".json").read_text())
        assert on_disk["generation"] < forest.store.index_generation()
        restarted = Identifier.open(forest.store, backend=forest.identifier.backend)
        assert not restarted.last_consistency.rebuilt and "change log" in restarted.last_consistency.reason
        assert image_id in restarted.index.ids()
    assert Identifier.open(forest.store, backend=forest.identifier.backend).last_consistency.reason == "ok"


def test_an_index_write_failure_rolls_the_database_back(forest, tmp_path):
    spare = forest.spare[1]
    images = count(forest.store, ImageRecord)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    broken = Identifier.open(forest.store, backend=forest.identifier.backend, index_path=tmp_path / "bow.faiss")
    broken.index.path = blocker / "bow.faiss"  # saving there fails: its "folder" is a file
    ids_before = broken.index.ids()
    with pytest.raises(OSError):
        broken.enroll_image(forest.surface_ids[spare.surface_label], spare.path.read_bytes(), spare.path.name)
    assert count(forest.store, ImageRecord) == images
    assert broken.index.ids() == ids_before
    # the service's own index sees the generation move and re-checks: still consistent content
    result = forest.identifier.identify(spare.path.read_bytes(), log=False)
    assert result.best.tree_ref == spare.tree_ref


def test_two_writers_on_one_database_see_each_others_photos(forest):
    """The service and a `barkid index enroll` process both enroll: neither index may miss the
    other's photo, although each bump makes the generations look in step."""
    other = Identifier.open(forest.store, backend=forest.identifier.backend)
    first, second = forest.spare[2], forest.spare[3]
    first_id = other.enroll_image(forest.surface_ids[first.surface_label], first.path.read_bytes(), first.path.name)
    second_id = forest.identifier.enroll_image(forest.surface_ids[second.surface_label], second.path.read_bytes(),
                                               second.path.name)
    assert {first_id, second_id} <= forest.identifier.index.ids()
    assert forest.identifier.index.generation == forest.store.index_generation()
    result = other.identify(second.path.read_bytes(), log=False)  # sees the move, re-checks
    assert second_id in other.index.ids() and result.best.image_id == second_id


def test_index_cli_trains_a_vocabulary_enrolls_and_reports(forest, tmp_path, capsys):
    surface = forest.crops / "RP-tree-1_frame-2"
    common = ["--data-dir", str(tmp_path / "data"), "--descriptor", "sift", "--no-progress"]
    assert index_cli(["vocab", str(surface), "--k", "32", "--phi", "1", "--sigma", "1.6", *common]) == 0
    assert index_cli(["enroll", str(surface), "--hold-out", "2", *common]) == 0
    out = capsys.readouterr().out
    assert "enrolled 10 photos of 1 surfaces on 1 trees" in out and out.count("_right_") >= 2
    assert index_cli(["enroll", str(surface), *common]) == 0  # again: the 10 are duplicates, 2 new
    assert "enrolled 2 photos" in capsys.readouterr().out
    assert index_cli(["status", *common]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["images"] == status["indexed_images"] == 12 and status["trees"] == 1
    with pytest.raises(SystemExit) as refused:  # argparse: clear message, exit code 2
        index_cli(["enroll", str(tmp_path / "nowhere"), *common])
    assert refused.value.code == 2 and "no such file or folder" in capsys.readouterr().err


def test_index_vocab_normalise_stores_the_detector_s_normalisation_with_the_vocabulary(forest, tmp_path, capsys):
    surface = forest.crops / "RP-tree-1_frame-2"
    common = ["--data-dir", str(tmp_path / "data"), "--descriptor", "sift", "--no-progress"]
    assert index_cli(["vocab", str(surface), "--k", "16", "--normalise", "clahe:2:8", *common]) == 0
    store = Store(f"sqlite:///{tmp_path / 'data' / 'barkid.sqlite'}", tmp_path / "data")
    try:
        assert Identifier.open(store, backend=make_backend("sift")).signature_conf.normalise == "clahe:2:8"
    finally:
        store.dispose()
    with pytest.raises(SystemExit) as refused:  # a bad spec: argparse's message, nothing stored
        index_cli(["vocab", str(surface), "--k", "16", "--normalise", "sharpen:3", *common])
    assert refused.value.code == 2 and "sharpen" in capsys.readouterr().err


def test_the_index_is_rebuilt_after_its_file_is_deleted(forest):
    query = forest.queries[0]
    forest.store.index_path.unlink()
    reopened = Identifier.open(forest.store, backend=forest.identifier.backend)
    assert reopened.last_consistency.rebuilt and "missing" in reopened.last_consistency.reason
    assert forest.store.index_path.exists()
    assert reopened.identify(query.path.read_bytes(), log=False).best.tree_ref == query.tree_ref


def test_deleting_a_tree_removes_it_from_search(forest):
    novel = forest.novel[0]
    with forest.store.session() as session:
        tree = get_or_create_tree(session, "TMP-tree-1")
        surface = get_or_create_surface(session, tree, "TMP-tree-1_frame-1")
        tree_id, surface_id = tree.id, surface.id
    forest.identifier.enroll_image(surface_id, novel.read_bytes(), novel.name)
    assert forest.identifier.identify(novel.read_bytes(), log=False).best.tree_ref == "TMP-tree-1"
    assert forest.identifier.delete_tree(tree_id) == 1
    after = forest.identifier.identify(novel.read_bytes(), log=False)
    assert after.novel and all(c.tree_ref != "TMP-tree-1" for c in after.candidates)


def test_deleting_what_does_not_exist_changes_nothing(forest):
    generation, ids = forest.store.index_generation(), forest.identifier.index.ids()
    with pytest.raises(UnknownTree):
        forest.identifier.delete_tree(999_999)
    with pytest.raises(UnknownSurface):
        forest.identifier.delete_surface(999_999)
    assert forest.identifier.delete_images([999_998, 999_999]) == 0
    assert (forest.store.index_generation(), forest.identifier.index.ids()) == (generation, ids)


def test_draw_matches_makes_a_png_of_both_photos(forest):
    query = forest.queries[0]
    result = forest.identifier.identify(query.path.read_bytes(), log=False)
    with forest.store.sessionmaker() as session:
        enrolled_path = forest.store.data_dir / session.get(ImageRecord, result.best.image_id).path
    a, b = read_image(query.path), read_image(enrolled_path)
    png = draw_matches(a, b, result.best.matches, max_side=600)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    drawn = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    scaled = [(round(i.shape[0] * min(1, 600 / max(i.shape[:2]))), round(i.shape[1] * min(1, 600 / max(i.shape[:2]))))
              for i in (a, b)]
    assert drawn.shape[:2] == (max(scaled[0][0], scaled[1][0]), scaled[0][1] + scaled[1][1])


def test_calibrate_cli_stores_a_threshold_meeting_the_rate(forest, capsys):
    positives = [q.path for q in forest.queries[:4]]
    args = ["--positives", *map(str, positives), "--negatives", *map(str, forest.novel),
            "--database-url", forest.store.url, "--data-dir", str(forest.store.data_dir),
            "--descriptor", "sift", "--json"]
    try:
        assert calibrate_cli(args) == 0
        printed = json.loads(capsys.readouterr().out)
        info = forest.store.get_json_setting(SETTING_THRESHOLD_INFO)
        assert printed["threshold"] == info["threshold"] == forest.store.get_json_setting(SETTING_THRESHOLD)
        assert printed["false_accept_rate"] <= 0.01 and printed["true_accept_rate"] == 1.0
        assert (info["gv_alpha"], info["gv_rho"]) == (GV_ALPHA, GV_RHO)  # the scores' GV, recorded
        assert info["query_max_side"] == forest.identifier.query_conf.max_side == 1280  # and the query size
        threshold, source = forest.identifier.current_threshold()
        assert (threshold, source) == (printed["threshold"], "calibrated")
        result = forest.identifier.identify(forest.queries[5].path.read_bytes(), log=False)
        assert result.threshold_source == "calibrated" and not result.novel
    finally:
        with forest.store.session() as session:
            session.execute(Setting.__table__.delete().where(Setting.key.in_([SETTING_THRESHOLD,
                                                                                SETTING_THRESHOLD_INFO])))


@pytest.mark.parametrize("flag, environment, recorded", [
    (["--similarity-tolerance", "off"], None, None),
    ([], "0.05", 0.05),
])
def test_calibrate_cli_scores_with_the_similarity_check_the_service_runs(forest, capsys, monkeypatch, flag,
                                                                         environment, recorded):
    """`barkid calibrate` takes the check from --similarity-tolerance or, as the service,
    BARKID_SIMILARITY_TOLERANCE, and records it: a service run with that setting applies the
    threshold, one run with the default does not."""
    if environment is not None:
        monkeypatch.setenv("BARKID_SIMILARITY_TOLERANCE", environment)
    args = ["--positives", *map(str, [q.path for q in forest.queries[:4]]), "--negatives", *map(str, forest.novel),
            "--database-url", forest.store.url, "--data-dir", str(forest.store.data_dir),
            "--descriptor", "sift", "--json", *flag]
    served = forest.identifier.similarity_tolerance
    try:
        assert calibrate_cli(args) == 0
        printed = json.loads(capsys.readouterr().out)
        assert printed["similarity_tolerance"] == recorded
        assert forest.store.get_json_setting(SETTING_THRESHOLD_INFO)["similarity_tolerance"] == recorded
        assert forest.identifier.current_threshold()[1] == "default"  # the service's 0.027: not this record
        forest.identifier.similarity_tolerance = recorded
        assert forest.identifier.current_threshold() == (printed["threshold"], "calibrated")
    finally:
        forest.identifier.similarity_tolerance = served
        with forest.store.session() as session:
            session.execute(Setting.__table__.delete().where(Setting.key.in_([SETTING_THRESHOLD,
                                                                                SETTING_THRESHOLD_INFO])))


@pytest.mark.parametrize("value", ["0", "0.9", "tight"])
def test_calibrate_cli_refuses_a_similarity_tolerance_outside_the_services_bounds(forest, capsys, value):
    args = ["--positives", str(forest.queries[0].path), "--negatives", str(forest.novel[0]),
            "--database-url", forest.store.url, "--data-dir", str(forest.store.data_dir),
            "--similarity-tolerance", value]
    with pytest.raises(SystemExit) as stop:
        calibrate_cli(args)
    assert stop.value.code == 2
    assert "(0, 0.5] or 'off'" in capsys.readouterr().err
    assert forest.store.get_json_setting(SETTING_THRESHOLD_INFO) is None


def test_reindex_after_a_vocabulary_change_restores_search(forest):
    """A new vocabulary makes every BoW stale (nothing searchable); reindex recomputes them from
    the stored descriptors and search works again."""
    with forest.store.sessionmaker() as session:
        rows = session.scalars(select(SignatureRecord)).all()
    descriptors = [signature_descriptors(r) for r in rows if r.n > 40]
    vocabulary = train_vocabulary(descriptors, k=64, seed=1, descriptor_model=forest.identifier.descriptor_model)
    save_vocabulary(forest.store, vocabulary, signature_conf=forest.identifier.signature_conf)
    stale = Identifier.open(forest.store, backend=forest.identifier.backend)
    assert stale.index.ntotal == 0 and stale.status()["stale_images"] == count(forest.store, ImageRecord)
    counts = stale.reindex(progress=False)
    assert counts["bow"] == count(forest.store, ImageRecord) and counts["recomputed"] == 0
    assert stale.index.ntotal == count(forest.store, ImageRecord)
    query = forest.queries[1]
    assert stale.identify(query.path.read_bytes(), log=False).best.tree_ref == query.tree_ref


def test_batched_gv_agrees_with_matching_geometric_verification():
    """The service's vectorised GV over many candidates = matching.geometric_verification one by one."""
    rng = np.random.default_rng(5)
    kp_q = np.c_[rng.uniform(0, 900, (400, 2)), rng.uniform(2, 12, 400), rng.uniform(0, 360, 400)].astype(np.float32)
    desc_q = rng.integers(0, 120, (400, 128)).astype(np.float32)  # SIFT-like integers
    databases, inputs = [], []
    for c, n in enumerate([400, 250, 12, 3, 0, 500, 400]):
        kp = np.c_[rng.uniform(0, 900, (n, 2)), rng.uniform(2, 12, n), rng.uniform(0, 360, n)].astype(np.float32)
        desc = rng.integers(0, 120, (n, 128)).astype(np.float32)
        if c in (0, 1, 6) and n:  # a transformed, noisy view of part of the query: real matches
            take = rng.choice(400, n if c != 1 else 250, replace=False)
            kp[:, :2] = kp_q[take, :2] * 0.9 + 40 + rng.normal(0, 1.5, (n, 2))
            desc = np.clip(desc_q[take] + rng.integers(-8, 9, (n, 128)), 0, 255).astype(np.float32)
            if c == 6:
                desc[0:300:3] = desc[1:300:3]  # duplicated rows: ties in the nearest neighbours
        databases.append((kp, desc))
        inputs.append((desc, spatial_neighbours(kp, 15) if n else np.zeros((0, 0), np.int32)))
    batched = batched_geometric_verification(kp_q, desc_q, spatial_neighbours(kp_q, 15), inputs, 15, 0.33,
                                             max_columns=600)
    for (kp, desc), pairs in zip(databases, batched):
        expected = geometric_verification(kp_q, desc_q, kp, desc, 15, 0.33, True).pairs if len(kp) else np.zeros((0, 2))
        assert np.array_equal(pairs, expected)
    assert len(batched[0]) > 100 and len(batched[2]) == len(batched[3]) == len(batched[4]) == 0
    with ThreadPoolExecutor(2) as executor:  # the groups on two threads: the same pairs
        threaded = batched_geometric_verification(kp_q, desc_q, spatial_neighbours(kp_q, 15), inputs, 15, 0.33,
                                                  max_columns=600, executor=executor)
    assert all(np.array_equal(a, b) for a, b in zip(batched, threaded))


def test_the_bow_prefilter_hands_gv_every_photo_of_a_small_gallery(forest):
    identifier = Identifier.open(forest.store, backend=forest.identifier.backend, prefilter="bow")
    item = forest.queries[0]
    result = identifier.identify(item.path.read_bytes(), log=False)
    assert identifier.votes is None and "bow_search" in result.timings_ms
    assert result.searched == identifier.index.ntotal < identifier.candidates  # every photo enrolled
    assert result.best.tree_ref == item.tree_ref


def test_votes_follow_enrollments_and_deletions_by_the_difference(forest):
    votes = forest.identifier.votes
    votes.refresh()
    assert votes.index.image_ids() == forest.identifier.index.ids()
    assert votes.status()["generation"] == forest.store.index_generation()
    spare = forest.spare[-1]
    mirrored = cv2.imencode(".jpg", read_image(spare.path)[:, ::-1])[1].tobytes()  # bytes no other test enrolls
    image_id = forest.identifier.enroll_image(forest.surface_ids[spare.surface_label], mirrored, "mirrored.jpg")
    assert votes.refresh() == (1, 0)
    forest.identifier.delete_images([image_id])
    assert votes.refresh() == (0, 1)
    assert image_id not in votes.index.image_ids()


def test_a_lost_vote_index_file_is_rebuilt_from_the_database(forest):
    from indexer.serving.prefilter import VotePrefilter

    path = forest.identifier.votes.path
    rebuilt = VotePrefilter(forest.store, forest.identifier.descriptor_model, 128, path.with_name("elsewhere.faiss"))
    assert rebuilt.index.image_ids() == forest.identifier.votes.index.image_ids()


def test_while_its_vote_index_is_built_the_bag_of_words_gives_the_candidates_under_the_votes_calibration(
        forest, tmp_path):
    """The build held back by its lock, held here as by another process building that file: the
    identifier answers from the bag of words, with the calibration made under the votes (neither
    stale nor set aside), and serves the votes once the file is built."""
    from indexer.serving.defaults import SURFACE_PHOTOS
    from indexer.serving.thresholds import save_threshold
    from indexer.serving.vote_rebuild import BuildLock, build_lock_path
    from indexer.store.database import votes_beside

    own = tmp_path / "own.bow.faiss"
    lock = BuildLock(build_lock_path(votes_beside(own)))
    assert lock.acquire()
    served = forest.identifier
    keys = (SETTING_THRESHOLD, SETTING_THRESHOLD_INFO)
    before = {key: forest.store.get_setting(key) for key in keys}
    identifier = None
    try:
        save_threshold(forest.store, 17.5, {
            "gv_alpha": served.gv_alpha, "gv_rho": served.gv_rho, "descriptor_model": served.scoring_model,
            "surface_photos": SURFACE_PHOTOS, "similarity_tolerance": served.similarity_tolerance,
            "prefilter": "votes", "vote_space": served.vote_space, "check_model": served.check_model,
            "query_max_side": served.query_conf.max_side, "gallery_images": count(forest.store, ImageRecord)})
        identifier = Identifier.open(forest.store, backend=served.backend, index_path=own, votes_rebuild="background")
        assert identifier.votes.serving == "bow" and identifier.vote_space == served.vote_space
        item = forest.queries[0]
        result = identifier.identify(item.path.read_bytes(), log=False)
        assert result.best.tree_ref == item.tree_ref
        assert "bow_search" in result.timings_ms and "votes" not in result.timings_ms
        assert (result.threshold, result.threshold_source) == (17.5, "calibrated")
        status = identifier.status()
        assert status["votes"]["serving"] == "bow" and status["votes"]["building"]["waiting"] is True
        assert status["calibration_stale"] is False and status["threshold_source"] == "calibrated"
        lock.release()
        identifier.votes.wait_built(60)
        assert identifier.status()["votes"]["serving"] == "votes"
        assert identifier.votes.index.image_ids() == served.votes.index.image_ids()
        again = identifier.identify(item.path.read_bytes(), log=False)
        assert "votes" in again.timings_ms and "bow_search" not in again.timings_ms
        assert again.best.tree_ref == item.tree_ref and (again.threshold, again.threshold_source) == (17.5, "calibrated")
    finally:
        lock.release()
        if identifier is not None:
            identifier.votes.close()
        with forest.store.session() as session:
            for key, value in before.items():
                if value is None:
                    session.query(Setting).filter(Setting.key == key).delete()
                else:
                    forest.store.set_setting(key, value, session)
