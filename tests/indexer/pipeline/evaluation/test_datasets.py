"""Evaluation datasets: the layout of crop folders and the one split by tree."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.pipeline.evaluation.datasets import load_dataset, make_splits


def test_make_splits_cuts_by_tree_per_family_with_the_fractions():
    rows = [(f"{c}-tree-{t}_frame-{f}", f"{c}-tree-{t}", fam)
            for c, fam in (("EL", "elm"), ("RP", "redpine")) for t in range(20) for f in (1, 2)]
    splits = make_splits(rows, (0.6, 0.15, 0.25), seed=3)
    assert splits == make_splits(rows, (0.6, 0.15, 0.25), seed=3)
    assert splits["train"] != make_splits(rows, (0.6, 0.15, 0.25), seed=4)["train"]
    assert [len(splits[n]) for n in ("train", "validation", "test")] == [48, 12, 20]  # 2 × (12, 3, 5) trees × 2
    for name in ("train", "validation", "test"):
        trees = {s.split("_")[0] for s in splits[name]}
        assert all(f"{t}_frame-1" in splits[name] and f"{t}_frame-2" in splits[name] for t in trees)
    small = make_splits([r for r in rows if r[1] in ("EL-tree-0", "EL-tree-1", "RP-tree-0")], (0.6, 0.15, 0.25), 0)
    assert all(small[n] for n in ("train", "validation", "test"))  # 3 trees: nothing left empty
    assert sorted(small["train"] + small["validation"] + small["test"]) == sorted(
        s for s, t, _ in rows if t in ("EL-tree-0", "EL-tree-1", "RP-tree-0"))


def test_the_evaluation_split_keeps_trees_whole_and_each_family_cut_alike():
    rows = [(f"{code}-tree-{t}_frame-{f}", f"{code}-tree-{t}", fam)
            for code, fam in (("EL", "elm"), ("RP", "redpine")) for t in range(10) for f in (1, 2)]
    splits = make_splits(rows, seed=3)  # 40 / 10 / 50 % of the trees
    assert [len(splits[s]) for s in ("train", "validation", "test")] == [16, 4, 20]
    assert sum(s.startswith("EL") for s in splits["test"]) == 10  # each family cut alike
    assert make_splits(rows, seed=3) == splits and make_splits(rows, seed=4) != splits
    # without tree ids each surface is its own tree
    alone = make_splits([(s, s, fam) for s, _, fam in rows], seed=3)
    assert [len(alone[s]) for s in ("train", "validation", "test")] == [16, 4, 20]
    with pytest.raises(ValueError, match="split fractions"):
        make_splits(rows, (0.5, 0.5, 0.5))


def test_a_crop_folder_reads_every_photo_type_and_its_trees_and_splits_by_tree(tmp_path: Path):
    photo = np.full((40, 60, 3), 128, np.uint8)
    for t in range(4):
        for f in (1, 2):
            folder = tmp_path / f"RP-tree-{t}_frame-{f}"
            folder.mkdir()
            cv2.imwrite(str(folder / "a.jpg"), photo)
            cv2.imwrite(str(folder / "b.tif"), photo)
            cv2.imwrite(str(folder / "a_mask.png"), photo[:, :, 0])
            (folder / "._a.jpg").write_bytes(b"AppleDouble")
    (tmp_path / "__MACOSX" / "RP-tree-0_frame-1").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "__MACOSX" / "RP-tree-0_frame-1" / "c.jpg"), photo)
    dataset = load_dataset(tmp_path, fractions=(0.5, 0.25, 0.25))
    assert dataset.surfaces == sorted(f"RP-tree-{t}_frame-{f}" for t in range(4) for f in (1, 2))
    assert sorted({i.path.name for i in dataset.items}) == ["a.jpg", "b.tif"]
    assert all((i.mask_path is not None) == (i.path.name == "a.jpg") for i in dataset.items)
    assert {(i.tree_id, i.family) for i in dataset.items} == {(f"RP-tree-{t}", "redpine") for t in range(4)}
    splits_of: dict[str, set[str]] = {}
    for name in ("train", "validation", "test"):
        for item in dataset.photos_of(dataset.split(name)):
            splits_of.setdefault(item.tree_id, set()).add(name)
    assert sorted(n for names in splits_of.values() for n in names) == ["test", "train", "train", "validation"]
