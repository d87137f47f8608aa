"""The registry gallery's plan: disjoint roles, the held-out test set, resumable rendering."""

from __future__ import annotations

import json

import pytest

from indexer.pipeline.registry_gallery import (
    ENROLLED_SHOTS,
    GalleryPlan,
    enrollment_order,
    load_plan,
    render,
    render_one,
    surface_name,
)


def test_roles_are_disjoint_and_the_gallery_reaches_its_size():
    plan = GalleryPlan(photos=1000)
    ranges = plan.role_ranges()
    seen: set[int] = set()
    for indices in ranges.values():
        assert seen.isdisjoint(indices)
        seen |= set(indices)
    assert len(enrollment_order(plan, 1000)) * len(ENROLLED_SHOTS) >= 1000
    assert not set(enrollment_order(plan, 1000)) & (set(ranges["novel"]) | set(ranges["novel_validation"]))


def test_test_surfaces_are_enrolled_front_lit_and_queried_under_side_light():
    plan = GalleryPlan(photos=1000)
    for index in plan.role_ranges()["test"]:
        enrolled, queries = plan.shots(index)
        assert {s.light for s in enrolled} == {"front"} and {s.condition for s in enrolled} == {"standard"}
        assert queries and all(s.light in ("left", "right") for s in queries)
    novel = plan.role_ranges()["novel"][0]
    assert plan.shots(novel)[0] == []  # never enrolled


def test_a_registry_of_a_hundred_thousand_photos_keeps_every_surface_of_the_ten_thousand():
    small, large = GalleryPlan(photos=10_000), GalleryPlan(photos=100_000)
    before, after = small.role_ranges(), large.role_ranges()
    for role, indices in before.items():
        if role != "filler_more":
            assert after[role] == indices, role  # same indices, so the same renders
    assert len(before["filler_more"]) == 0 and after["filler_more"].start == after["novel_validation"].stop
    assert enrollment_order(large, 10_000) == enrollment_order(small, 10_000)
    order = enrollment_order(large, 100_000)
    assert len(order) * len(ENROLLED_SHOTS) >= 100_000 and len(set(order)) == len(order)
    assert not set(order) & (set(after["novel"]) | set(after["novel_validation"]))
    more = after["filler_more"][0]
    assert large.shots(more) == GalleryPlan(photos=100_000).shots(more) and len(large.shots(more)[0]) == 2


def test_a_larger_gallery_than_rendered_is_refused():
    with pytest.raises(ValueError, match="renders"):
        enrollment_order(GalleryPlan(photos=1000), 5000)


def test_render_resumes_and_records_its_seed(tmp_path):
    plan = GalleryPlan(seed=11, validation=1, test=1, novel=1, novel_validation=1, photos=4)
    render(plan, tmp_path, progress=False)
    assert load_plan(tmp_path) == plan
    entry = tmp_path / "photos" / surface_name(0) / "surface.json"
    stamp = entry.stat().st_mtime_ns
    render_one(plan, 0, tmp_path)  # done: skipped
    assert entry.stat().st_mtime_ns == stamp
    assert json.loads(entry.read_text())["role"] == "validation"
    with pytest.raises(ValueError, match="seed"):
        render(GalleryPlan(seed=12, validation=1, test=1, novel=1, novel_validation=1, photos=4), tmp_path)
