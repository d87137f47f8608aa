"""Signatures: invariants on real synthetic frame photos (bark mask from the manifest's
homography), the frame of returned keypoints, RootSIFT, the ONNX backend path, the cache."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.core.imageio import read_image
from indexer.core.patches import apply_homography
from indexer.core.signatures import (
    SIGNATURE_PRESETS,
    BackendUnavailable,
    Signature,
    SignatureConf,
    compute_signature,
    compute_signatures,
    make_backend,
    preset,
    root_sift,
    sift_octave_codes,
)
from indexer.core.vocabulary import Vocabulary


def _photo_with_bark_mask(dataset: Path, index: int = 0) -> tuple[np.ndarray, np.ndarray, Path]:
    """A frame photo of the dataset and the mask of its bark window (manifest homography)."""
    manifest = json.loads((dataset / "manifest.json").read_text())
    entry = manifest["surfaces"][index]["images"][index % 12]
    image = read_image(dataset / entry["file"])
    window = np.asarray(manifest["reference_frame"]["bark_window"], np.float64)
    corners = apply_homography(window, np.asarray(entry["H_R_to_image"], np.float64))
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners).astype(np.int32), 255)
    return image, mask, dataset / entry["file"]


@pytest.fixture(scope="module")
def photo(synth_small):
    return _photo_with_bark_mask(synth_small)


@pytest.mark.parametrize("name", ["sift", "rootsift"])
@pytest.mark.parametrize("phi, sigma", [(None, None), (2.0, 1.0)])
def test_signature_invariants_on_a_frame_photo(photo, name, phi, sigma):
    image, mask, _ = photo
    conf = preset(name, phi=phi, sigma=sigma)  # the preset, and a downsized variant
    backend = make_backend(name)
    signature = compute_signature(image, mask, backend, conf)
    again = compute_signature(image, mask, backend, conf)
    n = len(signature)
    print(f"{name}: {n} keypoints on a {image.shape[1]}x{image.shape[0]} photo, phi={conf.phi} sigma={conf.sigma}")
    assert 50 < n <= conf.max_keypoints
    assert signature.keypoints.dtype == np.float32 and signature.keypoints.shape == (n, 4)
    assert signature.descriptors.dtype == np.float32 and signature.descriptors.shape == (n, 128)
    assert signature.bow is None and signature.descriptor_model == backend.model_id
    # Deterministic, bit for bit.
    assert np.array_equal(signature.keypoints, again.keypoints)
    assert np.array_equal(signature.descriptors, again.descriptors)
    # On bark, at least `border` downsized pixels inside the bark window (in input pixels: × phi).
    inside = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, 5)
    x = np.round(signature.keypoints[:, 0]).astype(int)
    y = np.round(signature.keypoints[:, 1]).astype(int)
    assert (mask[y, x] == 255).all()
    assert inside[y, x].min() >= conf.border * conf.phi - 2 * conf.phi
    # Keypoints are in the input frame: they spread over the bark window, not over W/phi.
    if conf.phi > 1:
        assert x.max() > image.shape[1] / conf.phi or y.max() > image.shape[0] / conf.phi


def test_the_keypoint_cap_keeps_the_strongest_responses(photo):
    image, mask, _ = photo
    backend = make_backend("sift")
    many = compute_signature(image, mask, backend, SignatureConf("sift", phi=1.0, sigma=0.0, max_keypoints=500))
    few = compute_signature(image, mask, backend, SignatureConf("sift", phi=1.0, sigma=0.0, max_keypoints=100))
    assert len(many) == 500 and len(few) == 100
    # The 100 kept are the first 100 of the 500 (same order: decreasing response).
    assert np.array_equal(few.keypoints, many.keypoints[:100])


def test_keypoints_come_back_in_the_input_frame_when_downsized():
    """Dark blobs at known places are found there (in input pixels), whatever phi."""
    image = np.full((600, 800), 200, np.uint8)
    centres = np.array([(150, 150), (400, 160), (620, 170), (180, 420), (430, 430), (640, 410)], float)
    for (x, y), radius in zip(centres, (5, 7, 10, 13, 16, 20)):
        cv2.circle(image, (int(x), int(y)), radius, 40, -1)
    backend = make_backend("sift")
    for phi in (1.0, 2.0, 3.0):
        signature = compute_signature(image, None, backend, SignatureConf("sift", phi=phi, sigma=0.0, border=4))
        xy = signature.keypoints[:, :2]
        error = np.hypot(xy[:, None, 0] - centres[None, :, 0], xy[:, None, 1] - centres[None, :, 1]).min(axis=1)
        near = error < 1.0 + 0.5 * phi
        print(f"phi={phi}: {len(signature)} keypoints, {near.mean():.0%} within {1 + 0.5 * phi} px of a blob "
              f"centre, the strongest {error[0]:.2f} px")
        assert len(signature) >= 6
        assert near[0] and near.mean() >= 0.9  # the rest are rims of the largest blobs


def test_sift_describes_given_keypoints_like_its_own_detector():
    """Rows (x, y, size, angle) re-described by the backend equal detectAndCompute's descriptors,
    because the pyramid level is recovered from the size (sift_octave_codes)."""
    rng = np.random.default_rng(0)
    grey = cv2.normalize(cv2.GaussianBlur(rng.random((300, 400)).astype(np.float32), (0, 0), 2),
                         None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    sift = cv2.SIFT_create()
    kps, reference = sift.detectAndCompute(grey, None)
    rows = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float32)
    assert np.array_equal(sift_octave_codes(rows[:, 2]) & 0xFFFF, np.array([k.octave for k in kps]) & 0xFFFF)
    described = make_backend("sift").describe(grey, rows)
    assert described.shape == reference.shape
    assert np.array_equal(described, reference)


def test_rootsift_is_the_l2_normalised_root_of_the_l1_normalised_sift(photo):
    image, mask, _ = photo
    conf = SignatureConf("sift", phi=2.0, sigma=1.0)
    sift = compute_signature(image, mask, make_backend("sift"), conf)
    root = compute_signature(image, mask, make_backend("rootsift"), SignatureConf("rootsift", phi=2.0, sigma=1.0))
    assert np.array_equal(sift.keypoints, root.keypoints)
    assert np.allclose(np.linalg.norm(root.descriptors, axis=1), 1.0, atol=1e-5)
    assert (root.descriptors >= 0).all()
    expected = np.sqrt(sift.descriptors / sift.descriptors.sum(axis=1, keepdims=True))
    assert np.allclose(root.descriptors, expected, atol=1e-6)
    assert make_backend("sift").model_id != make_backend("rootsift").model_id
    assert np.allclose(np.linalg.norm(root_sift(np.zeros((2, 128))), axis=1), 0.0)


def _tiny_descriptor_onnx(path: Path) -> Path:
    """A real (untrained) ONNX descriptor graph with the contract's names: patches (N,1,64,64)
    -> flatten -> random projection -> l2-normalised descriptors (N,128)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weights = np.random.default_rng(0).normal(size=(64 * 64, 128)).astype(np.float32)
    nodes = [
        helper.make_node("Flatten", ["patches"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "weights"], ["projected"]),
        helper.make_node("ReduceL2", ["projected", "axes"], ["norm"], keepdims=1),
        helper.make_node("Div", ["projected", "norm"], ["descriptors"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("patches", TensorProto.FLOAT, ["N", 1, 64, 64])],
        [helper.make_tensor_value_info("descriptors", TensorProto.FLOAT, ["N", 128])],
        initializer=[numpy_helper.from_array(weights, "weights"),
                     numpy_helper.from_array(np.array([1], np.int64), "axes")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    onnx.save(model, path)
    return path


def test_learned_backend_runs_an_onnx_model_on_patches(photo, tmp_path):
    _tiny_descriptor_onnx(tmp_path / "deepbark.onnx")
    backend = make_backend("deepbark", precision="fp32", weights_dir=tmp_path)
    assert backend.model_id.startswith("deepbark-fp32:") and not backend.reads_blurred
    image, mask, _ = photo
    for mode in ("oriented", "thesis"):
        signature = compute_signature(image, mask, backend, preset("deepbark", patch_mode=mode))
        assert signature.descriptors.shape == (len(signature), 128) and len(signature) > 50
        assert np.allclose(np.linalg.norm(signature.descriptors, axis=1), 1.0, atol=1e-4)


def test_learned_backend_cuts_the_patches_its_model_was_trained_on(photo, tmp_path):
    # The export report beside the model says how its patches are cut; a report without the key
    # means structure-oriented patches.
    _tiny_descriptor_onnx(tmp_path / "deepbark.onnx")
    image, mask, _ = photo
    conf = preset("deepbark")
    unrecorded = make_backend("deepbark", precision="fp32", weights_dir=tmp_path)
    assert unrecorded.orientation == "structure"
    (tmp_path / "deepbark.json").write_text(json.dumps({"patches": {"mode": "oriented", "orientation": "keypoint"}}))
    recorded = make_backend("deepbark", precision="fp32", weights_dir=tmp_path)
    assert recorded.orientation == "keypoint" and recorded.model_id == unrecorded.model_id
    a = compute_signature(image, mask, unrecorded, conf)
    b = compute_signature(image, mask, recorded, conf)
    assert np.array_equal(a.keypoints, b.keypoints)
    assert not np.allclose(a.descriptors, b.descriptors, atol=1e-3)  # other patches, other vectors


def test_learned_backends_without_weights_say_what_to_do(tmp_path):
    for name in ("deepbark", "squeezebark"):
        with pytest.raises(BackendUnavailable, match=f"{name}.*missing.*barkid export"):
            make_backend(name, weights_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown descriptor"):
        make_backend("surf")


def test_bad_input_is_refused_with_a_clear_error(photo):
    image, mask, _ = photo
    backend = make_backend("sift")
    with pytest.raises(ValueError, match="mask shape"):
        compute_signature(image, mask[:-1], backend, SIGNATURE_PRESETS["sift"])
    with pytest.raises(ValueError, match="uint8"):
        compute_signature(image.astype(np.float32), mask, backend, SIGNATURE_PRESETS["sift"])
    with pytest.raises(ValueError, match="phi"):
        SignatureConf("sift", phi=0.5)
    with pytest.raises(ValueError, match="conf is for"):
        compute_signature(image, mask, backend, SIGNATURE_PRESETS["rootsift"])
    other = Vocabulary.from_centroids(np.zeros((4, 128)), np.ones(4), descriptor_model="rootsift:other")
    with pytest.raises(ValueError, match="built for"):
        compute_signature(image, mask, backend, SIGNATURE_PRESETS["sift"], vocabulary=other)


def test_bulk_signatures_are_cached_per_image_model_and_settings(photo, tmp_path):
    _, _, path = photo
    backend = make_backend("rootsift")
    conf = SignatureConf("rootsift", phi=2.0, sigma=1.0)
    first = compute_signatures([(path, None)], backend, conf, cache_dir=tmp_path, progress=False)
    files = list(tmp_path.rglob("*.npz"))
    assert len(files) == 1
    second = compute_signatures([(path, None)], backend, conf, cache_dir=tmp_path, progress=False)
    assert isinstance(second[0], Signature)
    assert np.array_equal(first[0].descriptors, second[0].descriptors)
    assert np.array_equal(first[0].keypoints, second[0].keypoints)
    compute_signatures([(path, None)], backend, SignatureConf("rootsift", phi=2.0, sigma=2.0),
                       cache_dir=tmp_path, progress=False)
    assert len(list(tmp_path.rglob("*.npz"))) == 2  # another setting, another entry
    files[0].write_bytes(b"damaged")
    third = compute_signatures([(path, None)], backend, conf, cache_dir=tmp_path, progress=False)
    assert np.array_equal(first[0].descriptors, third[0].descriptors)


def test_signatures_from_several_threads_equal_the_sequential_ones(photo):
    """The service describes photos from concurrent requests: each thread has its own SIFT."""
    from concurrent.futures import ThreadPoolExecutor

    image, mask, _ = photo
    crops = [(image[y:y + 500, x:x + 700], mask[y:y + 500, x:x + 700]) for y, x in ((300, 300), (400, 600), (350, 450))]
    backend, conf = make_backend("rootsift"), SignatureConf("rootsift", phi=1.0, sigma=1.0)
    sequential = [compute_signature(c, m, backend, conf) for c, m in crops]
    with ThreadPoolExecutor(3) as pool:
        concurrent = list(pool.map(lambda cm: compute_signature(cm[0], cm[1], backend, conf), crops * 3))
    for number, signature in enumerate(concurrent):
        assert np.array_equal(signature.descriptors, sequential[number % 3].descriptors)
        assert np.array_equal(signature.keypoints, sequential[number % 3].keypoints)


def test_a_lower_contrast_threshold_keeps_the_default_keypoints_and_finds_more(photo):
    image, mask, _ = photo
    backend = make_backend("sift")
    default = compute_signature(image, mask, backend, SignatureConf("sift", phi=1.0, sigma=3.0, max_keypoints=2000))
    lower = compute_signature(image, mask, backend,
                              SignatureConf("sift", phi=1.0, sigma=3.0, max_keypoints=2000, contrast_threshold=0.02))
    assert len(lower) > len(default) > 0
    # A lower threshold only adds weaker responses: every default keypoint is still found.
    found = {tuple(np.round(k, 2)) for k in lower.keypoints}
    assert all(tuple(np.round(k, 2)) in found for k in default.keypoints)
    with pytest.raises(ValueError, match="contrast_threshold"):
        SignatureConf("sift", contrast_threshold=0.0)


def test_a_setting_at_its_format_1_value_keeps_the_format_1_cache_key():
    conf = SignatureConf("sift", phi=1.0, sigma=3.0)
    assert conf.key() == SignatureConf("sift", phi=1.0, sigma=3.0, contrast_threshold=0.04).key()
    assert conf.key() != SignatureConf("sift", phi=1.0, sigma=3.0, contrast_threshold=0.02).key()
    assert SignatureConf("sift").key() == "182da5aed420"  # the key format-1 caches are stored under


def test_a_stored_conf_without_a_working_size_means_no_limit_and_keeps_its_key():
    stored = {"descriptor": "sift", "phi": 1.0, "sigma": 3.0, "max_keypoints": 500, "patch_mode": "oriented",
              "border": 16.0, "size_margin": 1.0, "contrast_threshold": 0.02}
    conf = SignatureConf(**stored)
    assert conf.max_side is None
    assert conf.key() == SignatureConf(**stored, max_side=None).key()
    assert conf.key() != SignatureConf(**stored, max_side=2000).key()
    assert all(p.max_side == 1600 for p in SIGNATURE_PRESETS.values())  # new presets get the limit
    with pytest.raises(ValueError, match="max_side"):
        SignatureConf("sift", max_side=0)


@pytest.mark.parametrize("name", ["sift", "deepbark"])
def test_a_photo_within_the_working_size_gives_the_signature_it_gives_without_a_limit(photo, name):
    image, mask, _ = photo  # 1600×1200, the size of every evaluation and demo photo
    backend = make_backend(name)
    limited = compute_signature(image, mask, backend, preset(name))
    unlimited = compute_signature(image, mask, backend, replace(preset(name), max_side=None))
    assert preset(name).max_side >= max(image.shape[:2])
    assert np.array_equal(limited.keypoints, unlimited.keypoints)
    assert np.array_equal(limited.descriptors, unlimited.descriptors)


@pytest.mark.parametrize("name", ["sift", "deepbark"])
def test_a_photo_over_the_working_size_is_detected_at_it_with_keypoints_in_its_own_frame(photo, name):
    image, mask, _ = photo
    big = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)  # 3200×2400
    big_mask = cv2.resize(mask, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    backend = make_backend(name)
    conf = preset(name)
    assert conf.max_side == max(image.shape[:2])
    at_working_size = compute_signature(big, big_mask, backend, conf)
    original = compute_signature(image, mask, backend, conf)
    # Area-downsizing a 2× nearest upscale gives the original back: the same keypoints, scaled by 2.
    assert len(original) > 50
    assert np.array_equal(at_working_size.descriptors, original.descriptors)
    expected = original.keypoints.copy()
    expected[:, :2] = (expected[:, :2] + 0.5) * 2 - 0.5
    expected[:, 2] *= 2
    assert np.allclose(at_working_size.keypoints, expected, atol=1e-4)


def test_signature_settings_that_differ_from_the_models_training_are_named():
    from indexer.core.signatures import patch_mismatches

    backend = make_backend("deepbark")  # the shipped model: oriented patches, keypoints found at σ = 3
    assert patch_mismatches(preset("deepbark"), backend) == []
    found = patch_mismatches(preset("deepbark", sigma=1.6, patch_mode="thesis"), backend)
    assert len(found) == 2 and "σ = 1.6" in found[1] and "'thesis'" in found[0]
    assert patch_mismatches(preset("sift", sigma=1.6), make_backend("sift")) == []  # nothing to match
