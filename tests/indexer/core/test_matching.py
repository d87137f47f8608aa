"""Scoring of signature pairs: BoW distance, descriptor NN, Lowe ratio, geometric verification."""

import json

import faiss
import numpy as np
import pytest

from indexer.core.matching import (
    MatchSet,
    MatchTable,
    bow_distance,
    geometric_verification,
    lowe_ratio,
    match_table,
    nearest_neighbours,
    putative_matches,
    spatial_neighbours,
)


def _unit(rng: np.random.Generator, n: int, dim: int = 128) -> np.ndarray:
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _keypoints(xy: np.ndarray) -> np.ndarray:
    """(N, 2) positions -> (N, 4) keypoints (x, y, size 4, angle 0)."""
    return np.column_stack([xy, np.full(len(xy), 4.0), np.zeros(len(xy))]).astype(np.float32)


def _rigid(xy: np.ndarray, degrees: float = 30.0, shift=(400.0, -50.0)) -> np.ndarray:
    """Rotate and translate: distances, hence spatial neighbourhoods, are unchanged."""
    a = np.deg2rad(degrees)
    rotation = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ rotation.T + np.asarray(shift)


# Five points within ~1.5 px of each other; clusters are 100 px apart, so with alpha = 4 the
# spatial neighbours of every point are exactly the other four points of its cluster.
CLUSTER = np.array([[0.0, 0.0], [1.0, 0.1], [0.2, 1.2], [-1.1, 0.3], [0.4, -1.3]])


def _cluster_layout(n_clusters: int) -> np.ndarray:
    centres = np.array([[100.0 * c, 37.0 * (c % 2)] for c in range(n_clusters)])
    return (centres[:, None, :] + CLUSTER[None]).reshape(-1, 2)


# --------------------------------------------------------------------------- MatchSet / BoW / NN


def test_match_set_serialises_to_json_and_back_and_checks_its_score():
    matches = MatchSet(np.array([[0, 3], [2, 1]]))
    assert matches.score == 2 and matches.pairs.dtype == np.int32
    text = json.dumps(matches.to_json())
    assert json.loads(text) == {"pairs": [[0, 3], [2, 1]], "score": 2}
    again = MatchSet.from_json(json.loads(text))
    np.testing.assert_array_equal(again.pairs, matches.pairs)
    assert MatchSet.empty().to_json() == {"pairs": [], "score": 0}
    with pytest.raises(ValueError, match="score"):
        MatchSet(np.array([[0, 1]]), score=2)
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        MatchSet(np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="non-negative"):
        MatchSet(np.array([[0, -1]]))


def test_bow_distance_is_squared_l2_and_ranks_like_cosine():
    rng = np.random.default_rng(1)
    bows = np.abs(rng.standard_normal((50, 1000))).astype(np.float32)
    bows /= np.linalg.norm(bows, axis=1, keepdims=True)
    dist = bow_distance(bows[7], bows)
    assert dist.shape == (50,) and dist.dtype == np.float32
    np.testing.assert_allclose(dist, ((bows - bows[7]) ** 2).sum(axis=1), atol=1e-5)
    assert dist[7] == pytest.approx(0.0, abs=1e-6) and int(np.argmin(dist)) == 7
    np.testing.assert_array_equal(np.argsort(dist, kind="stable")[:10], np.argsort(-(bows @ bows[7]), kind="stable")[:10])
    with pytest.raises(ValueError, match="bows_db"):
        bow_distance(bows[0], bows[:, :10])


def test_nearest_neighbours_agree_with_faiss_exact_search():
    rng = np.random.default_rng(2)
    q, db = _unit(rng, 300), _unit(rng, 400)
    dist2, index = nearest_neighbours(q, db, k=2)
    faiss_dist, faiss_index = faiss.knn(q, db, 2)
    np.testing.assert_array_equal(index, faiss_index)
    np.testing.assert_allclose(dist2, faiss_dist, atol=1e-5)
    dist5, index5 = nearest_neighbours(q, db, k=5)  # partition path
    np.testing.assert_array_equal(index5[:, :2], index)
    assert (np.diff(dist5, axis=1) >= 0).all()
    # Fewer database rows than k: padded with -1 / inf.
    short_dist, short_index = nearest_neighbours(q[:3], db[:1], k=2)
    assert (short_index[:, 1] == -1).all() and np.isinf(short_dist[:, 1]).all()


def test_match_table_reverse_neighbours_agree_with_a_search_the_other_way():
    rng = np.random.default_rng(3)
    q, db = _unit(rng, 200), _unit(rng, 150)
    q[:150] = db + 0.01 * _unit(rng, 150)  # 150 true pairs, plus 50 unpaired query descriptors
    table = match_table(q, db)
    forward = faiss.knn(q, db, 1)[1][:, 0]
    backward = faiss.knn(db, q, 1)[1][:, 0]
    np.testing.assert_array_equal(table.index[:, 0], forward)
    # reverse names, for each database descriptor, its mutual partner (or -1).
    expected_reverse = np.where(forward[backward] == np.arange(len(db)), backward, -1)
    np.testing.assert_array_equal(table.reverse, expected_reverse)
    np.testing.assert_array_equal(table.mutual(), backward[forward] == np.arange(len(q)))
    # A duplicated query descriptor: both rows reach the column minimum; the lower one is kept.
    twins = match_table(np.vstack([q[:1], q[:1]]), db)
    assert twins.mutual().tolist() == [True, False] and twins.reverse[0] == 0
    mutual = putative_matches(q, db, one_to_one=True)
    assert mutual.to_lists() == [[i, i] for i in range(150)]
    assert putative_matches(q, db, one_to_one=False).score == 200  # |M| = |V_q| in the thesis


def test_descriptor_inputs_are_checked():
    rng = np.random.default_rng(4)
    q, db = _unit(rng, 10), _unit(rng, 10, dim=64)
    with pytest.raises(ValueError, match="widths differ"):
        lowe_ratio(q, db)
    bad = q.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        match_table(bad, q)
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        nearest_neighbours(q[0], q)
    with pytest.raises(ValueError, match="precomputed table"):
        lowe_ratio(q, q[:5], table=match_table(q, q))


# --------------------------------------------------------------------------- Lowe ratio


def test_lowe_ratio_compares_plain_not_squared_distances():
    # Database: two points 10 apart on a line (and one far away); a query at x has d1 = x, d2 = 10 - x.
    db = np.array([[0.0, 0.0], [10.0, 0.0], [100.0, 0.0]], np.float32)
    xs = [1.0, 4.0, 4.5, 5.0, 6.0]  # d1/d2: 0.11, 0.67, 0.82, 1.0 (tie), 0.67 (nearest is db 1)
    q = np.array([[x, 0.0] for x in xs], np.float32)
    matches = lowe_ratio(q, db, ratio=0.8)
    # x = 4.5: 0.82 > 0.8 is rejected; on squared distances (0.67 < 0.8) it would have passed.
    assert matches.to_lists() == [[0, 0], [1, 0], [4, 1]]
    assert lowe_ratio(q, db, ratio=0.85).to_lists() == [[0, 0], [1, 0], [2, 0], [4, 1]]
    # Many-to-one by default (the thesis); mutual only on request.
    assert lowe_ratio(q, db, ratio=0.8, one_to_one=True).to_lists() == [[0, 0], [4, 1]]
    # A single database descriptor has no second neighbour: the test is undefined, no match.
    assert lowe_ratio(q, db[:1]).score == 0
    # Nor from a precomputed table without second neighbours (as a GV-only batched table is).
    table = match_table(q, db)
    first_only = MatchTable(table.index * np.array([1, 0]) - np.array([0, 1]),
                            np.column_stack([table.dist2[:, 0], np.full(len(q), np.inf, np.float32)]), table.reverse)
    assert lowe_ratio(q, db, table=first_only).score == 0
    with pytest.raises(ValueError, match="ratio"):
        lowe_ratio(q, db, ratio=1.5)


# --------------------------------------------------------------------------- geometric verification


def _hand_built_pair():
    """Query: clusters A, B, C (points 0-4, 5-9, 10-14). Database: the same 15 points moved
    rigidly (same indices) plus 5 decoy clusters (points 15-39). Descriptors are copies (with a
    little noise) of the database descriptor each query point is meant to match:
    A all correct; B: 5, 6, 7 correct, 8 -> decoy 15, 9 -> decoy 20;
    C: 10, 11 correct, 12 -> 25, 13 -> 30, 14 -> 35 (each scrambled one into its own decoy cluster).
    """
    rng = np.random.default_rng(5)
    xy_q = _cluster_layout(3)
    xy_db = _rigid(_cluster_layout(8))
    desc_db = _unit(rng, 40)
    target = np.arange(15)
    target[[8, 9, 12, 13, 14]] = [15, 20, 25, 30, 35]
    desc_q = desc_db[target] + 0.01 * _unit(rng, 15)
    return _keypoints(xy_q), desc_q, _keypoints(xy_db), desc_db


def test_gv_accepts_exactly_the_matches_with_enough_neighbour_support():
    kp_q, desc_q, kp_db, desc_db = _hand_built_pair()
    # alpha = 4, rho = 0.5: a match needs 2 of its 4 cluster mates matched into the mate's cluster.
    # A: support 4 each. B: correct ones have support 2 (the other two correct), scrambled ones 0.
    # C: correct ones have support 1 (only each other), scrambled ones 0. So A and 5, 6, 7.
    expected = [[i, i] for i in range(8)]
    accepted = geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.5)
    assert accepted.to_lists() == expected and accepted.score == 8
    # The putative set holds all 15 (every match is mutual here), and many-to-one gives the same.
    assert putative_matches(desc_q, desc_db).score == 15
    assert geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.5, one_to_one=False).to_lists() == expected
    # rho = 0.75 needs 3 supporting neighbours: only cluster A survives.
    assert geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.75).to_lists() == expected[:5]


def test_gv_with_precomputed_table_and_neighbours_gives_the_same_matches():
    kp_q, desc_q, kp_db, desc_db = _hand_built_pair()
    cold = geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.5)
    warm = geometric_verification(
        kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.5,
        table=match_table(desc_q, desc_db),
        neighbours_q=spatial_neighbours(kp_q, 4), neighbours_db=spatial_neighbours(kp_db, 4),
    )
    np.testing.assert_array_equal(cold.pairs, warm.pairs)
    with pytest.raises(ValueError, match="neighbours_db"):
        geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=4, rho=0.5, neighbours_db=spatial_neighbours(kp_db, 3))


@pytest.mark.parametrize("n_correct", [4, 5])
def test_gv_default_parameters_need_five_of_fifteen_neighbours(n_correct):
    """Thesis defaults alpha = 15, rho = 0.33: ceil(4.95) = 5 supporting neighbours."""
    rng = np.random.default_rng(6)
    angles = np.linspace(0, 2 * np.pi, 15, endpoint=False)
    ring = np.column_stack([np.cos(angles), np.sin(angles)]) * (3 + 0.1 * np.arange(15))[:, None]
    xy_q = np.vstack([[0.0, 0.0], ring])  # point 0 and its 15 neighbours, alone in the image
    decoys = np.array([[1000.0 + 200 * k, 0.0] for k in range(15)])  # isolated database points
    xy_db = np.vstack([_rigid(xy_q), decoys])
    desc_db = _unit(rng, 31)
    target = np.arange(16)
    wrong = np.arange(1 + n_correct, 16)  # ring points beyond the first n_correct go to decoys
    target[wrong] = 16 + (wrong - 1)
    desc_q = desc_db[target] + 0.01 * _unit(rng, 16)
    accepted = geometric_verification(_keypoints(xy_q), desc_q, _keypoints(xy_db), desc_db)
    assert ([0, 0] in accepted.to_lists()) == (n_correct >= 5)


def test_gv_on_images_with_few_keypoints_is_graceful():
    rng = np.random.default_rng(7)
    xy = rng.random((5, 2)) * 50
    desc = _unit(rng, 5)
    # 5 keypoints: 4 neighbours each, fewer than the 5 supporting ones alpha = 15, rho = 0.33 need.
    assert spatial_neighbours(_keypoints(xy), 15).shape == (5, 4)
    assert geometric_verification(_keypoints(xy), desc, _keypoints(xy), desc).score == 0
    # The same tiny pair passes with a small alpha, where 2 of 3 neighbours suffice.
    assert geometric_verification(_keypoints(xy), desc, _keypoints(xy), desc, alpha=3, rho=0.6).score == 5
    empty = np.zeros((0, 4), np.float32)
    assert geometric_verification(empty, np.zeros((0, 128), np.float32), _keypoints(xy), _unit(rng, 5, 128)).score == 0
    assert spatial_neighbours(_keypoints(xy[:1]), 15).shape == (1, 0)


def test_spatial_neighbours_match_a_sorted_search_with_ties_to_the_lowest_index():
    # A square grid has many equal distances: ties at the alpha-th neighbour are common.
    gx, gy = np.meshgrid(np.arange(8.0), np.arange(7.0))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    for alpha in (4, 6, 15):
        got = spatial_neighbours(_keypoints(xy), alpha)
        d = ((xy[:, None] - xy[None]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        order = np.lexsort((np.broadcast_to(np.arange(len(xy)), d.shape), d), axis=1)
        expected = np.sort(order[:, :alpha], axis=1)
        np.testing.assert_array_equal(got, expected)


def _photo_pair(rng, n_query=200, n_shared=100):
    """A query and its true database photo: n_shared keypoints re-detected (moved rigidly, noisy
    descriptors), the rest new keypoints with unrelated descriptors."""
    xy_q = rng.random((n_query, 2)) * 600
    desc_q = _unit(rng, n_query)
    shared = rng.choice(n_query, n_shared, replace=False)
    xy_db = rng.random((n_query, 2)) * 600
    xy_db[:n_shared] = xy_q[shared]
    xy_db = _rigid(xy_db, degrees=12.0, shift=(30.0, 10.0))
    desc_db = _unit(rng, n_query)
    desc_db[:n_shared] = desc_q[shared] + 0.35 * _unit(rng, n_shared) / np.sqrt(2)
    desc_db /= np.linalg.norm(desc_db, axis=1, keepdims=True)
    return _keypoints(xy_q), desc_q, _keypoints(xy_db), desc_db


def test_a_photo_with_few_keypoints_does_not_absorb_the_query_with_mutual_matches():
    """The trap of the thesis's many-to-one M: all 200 query descriptors land on a 25-keypoint
    photo, whose 15 spatial neighbours are 60 % of it, so random matches pass the rho test."""
    rng = np.random.default_rng(8)
    kp_q, desc_q, kp_true, desc_true = _photo_pair(rng)
    kp_small = _keypoints(rng.random((25, 2)) * 600)
    desc_small = _unit(rng, 25)
    true_score = geometric_verification(kp_q, desc_q, kp_true, desc_true).score
    small_score = geometric_verification(kp_q, desc_q, kp_small, desc_small).score
    print(f"one-to-one: true {true_score}, 25-keypoint photo {small_score}")
    assert true_score >= 50 and small_score <= 2
    many_true = geometric_verification(kp_q, desc_q, kp_true, desc_true, one_to_one=False).score
    many_small = geometric_verification(kp_q, desc_q, kp_small, desc_small, one_to_one=False).score
    print(f"many-to-one: true {many_true}, 25-keypoint photo {many_small}")
    assert many_small > many_true  # the trap, reproduced: the small photo wins (≈ 198 vs ≈ 103)


def _reference_gv(xy_q, desc_q, xy_db, desc_db, alpha, rho, one_to_one):
    """The rule of figure 2.8 written out with loops, for a few dozen keypoints."""
    d = ((desc_q[:, None].astype(np.float64) - desc_db[None]) ** 2).sum(-1)
    forward, backward = d.argmin(1), d.argmin(0)
    matches = {i: int(forward[i]) for i in range(len(desc_q)) if not one_to_one or backward[forward[i]] == i}

    def neighbours(xy, k):
        dist = ((xy[:, None] - xy[None]) ** 2).sum(-1)
        out = []
        for row in range(len(xy)):
            others = sorted((dist[row, c], c) for c in range(len(xy)) if c != row)
            out.append({c for _, c in others[:k]})
        return out

    nq, ndb = neighbours(xy_q, alpha), neighbours(xy_db, alpha)
    need = int(np.ceil(rho * alpha - 1e-9))
    accepted = []
    for i, j in sorted(matches.items()):
        support = sum(1 for n in nq[i] if n in matches and matches[n] in ndb[j])
        if support >= need:
            accepted.append([i, j])
    return accepted


@pytest.mark.parametrize("one_to_one", [True, False])
def test_gv_equals_the_rule_written_out_with_loops(one_to_one, monkeypatch):
    rng = np.random.default_rng(9)
    kp_q, desc_q, kp_db, desc_db = _photo_pair(rng, n_query=60, n_shared=35)
    expected = _reference_gv(kp_q[:, :2].astype(np.float64), desc_q, kp_db[:, :2].astype(np.float64), desc_db,
                             alpha=6, rho=0.4, one_to_one=one_to_one)
    got = geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=6, rho=0.4, one_to_one=one_to_one)
    assert got.to_lists() == expected and len(expected) >= 10
    # The same with memory blocks of a few rows (the path taken for very large keypoint sets).
    from indexer.core.matching import spatial

    monkeypatch.setattr(spatial, "BLOCK_ELEMENTS", 7 * 60)
    blocked = geometric_verification(kp_q, desc_q, kp_db, desc_db, alpha=6, rho=0.4, one_to_one=one_to_one)
    assert blocked.to_lists() == expected
