"""The synthetic demo forest: what `barkid serve --demo-if-empty` (`make run`) and `barkid index
demo` enroll.

`enroll_demo_forest` renders a small forest with `indexer.synth`, crops it to the bark windows,
trains a vocabulary, enrolls all but the held-out photos and calibrates the threshold on them.
`demo_access_if_empty` does that for an empty database and creates an identify key, so that the
service can print a curl line that identifies a held-out photo; later starts read the key back
from <data dir>/demo/demo_key.json (mode 0600).
"""

from __future__ import annotations

import json
import logging
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from indexer.core.signatures import SignatureConf, preset
from indexer.pipeline.calibrate import calibrate
from indexer.pipeline.enroll import enroll_items, train_vocabulary_from
from indexer.pipeline.photos import DISTRACTOR_DIR, crop_synth_dataset, discover_photos, hold_out
from indexer.serving.backends import resolve_descriptors
from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE, QUERY_MAX_SIDE
from indexer.serving.identifier import Identifier
from indexer.serving.status import image_count
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from indexer.store.keys import create_api_key
from indexer.synth import SynthConf
from indexer.synth import main as synth_main

log = logging.getLogger(__name__)

DEMO_VOCABULARY_K = 256
DEMO_KEY_FILE = "demo_key.json"
# Made-up locations for the demo trees (a park in Québec City), ~100 m apart, so that lat/lon
# queries have something to filter.
DEMO_ORIGIN = (46.8030, -71.2245)


def demo_signature_conf(descriptor: str) -> SignatureConf:
    """The signature conf of the demo: the descriptor's preset (φ = 1, σ = 3, contrast threshold
    0.02). The demo's crops (~950 × 400 px) are like those the presets were chosen on (≈ 700 ×
    370), and the learned models were trained on keypoints detected so."""
    return preset(descriptor)


@dataclass
class DemoForest:
    """The demo forest: what was enrolled and the held-out photos (for the README curl)."""

    trees: list[str]
    surfaces: list[str]
    enrolled_images: int
    held_out: dict[str, list[Path]]  # tree external_ref -> held-out photos (files on disk)
    novel: list[Path]  # photos of surfaces never enrolled, and distractors
    root: Path
    threshold: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {"trees": self.trees, "surfaces": self.surfaces, "enrolled_images": self.enrolled_images,
                "held_out": {k: [str(p) for p in v] for k, v in self.held_out.items()},
                "novel": [str(p) for p in self.novel], "root": str(self.root), "threshold": self.threshold}


def enroll_demo_forest(store: Store, *, descriptor: str = "auto", precision: str = "int8",
                       weights_dir: Path | None = None, root: Path | None = None,
                       trees: int = 4, held_out_per_surface: int = 2, seed: int = 0,
                       size: tuple[int, int] = (1024, 768), gv_alpha: int = GV_ALPHA,
                       gv_rho: float = GV_RHO, query_max_side: int | None = QUERY_MAX_SIDE,
                       similarity_tolerance: float | None = GV_SIMILARITY_TOLERANCE,
                       progress: bool = True) -> DemoForest:
    """Synthesise a small forest, crop it, train a vocabulary, enroll all but the held-out photos.

    `trees` trees are enrolled (2 surfaces each, 12 photos per surface, `held_out_per_surface`
    of them kept out); one more tree and two distractors are rendered but never enrolled (novel
    photos). `root` (default <data dir>/demo) keeps the photos, and demo.json lists the held-out
    and novel ones (for the README's curl). The threshold is calibrated on them (1 % target),
    with the GV α, ρ and similarity check the service runs (else the service would not apply it).
    """
    root = Path(root) if root is not None else Path(store.data_dir) / "demo"
    synth_dir, crops_dir = root / "synth", root / "crops"
    if not (synth_dir / "manifest.json").exists():
        synth_main(SynthConf(trees=trees + 1, seed=seed, distractors=2, size=size, progress=progress), synth_dir)
    crop_synth_dataset(synth_dir, crops_dir, progress=progress)
    items = discover_photos(crops_dir, progress=progress)
    manifest = json.loads((synth_dir / "manifest.json").read_text())
    render_order = list(dict.fromkeys(s["tree_id"] for s in manifest["surfaces"]))
    novel_tree = render_order[-1]
    enrolled_items = [i for i in items if i.tree_ref != novel_tree]
    kept, held = hold_out(enrolled_items, held_out_per_surface)
    backend, companion = resolve_descriptors(descriptor, precision, weights_dir)
    conf = demo_signature_conf(backend.name)
    vocabulary = train_vocabulary_from(kept, backend, conf, k=DEMO_VOCABULARY_K, seed=seed, progress=progress)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    identifier = Identifier.open(store, backend=backend, companion=companion, signature_conf=conf,
                                 gv_alpha=gv_alpha, gv_rho=gv_rho, query_max_side=query_max_side,
                                 similarity_tolerance=similarity_tolerance)
    locations = {ref: (DEMO_ORIGIN[0] + 0.0009 * n, DEMO_ORIGIN[1] + 0.0004 * n)
                 for n, ref in enumerate(render_order)}
    report = enroll_items(identifier, kept, progress=progress, locations=locations)
    held_out: dict[str, list[Path]] = {}
    for item in held:
        held_out.setdefault(item.tree_ref, []).append(item.path)
    novel = [i.path for i in items if i.tree_ref == novel_tree]
    novel += sorted((crops_dir / DISTRACTOR_DIR).glob("*.jpg")) if (crops_dir / DISTRACTOR_DIR).is_dir() else []
    calibration = calibrate(identifier, [i.path for i in held], novel, progress=progress)
    demo = DemoForest(trees=sorted({i.tree_ref for i in kept}), surfaces=sorted({i.surface_label for i in kept}),
                      enrolled_images=report.enrolled, held_out=held_out, novel=novel, root=root,
                      threshold=calibration.threshold)
    (root / "demo.json").write_text(json.dumps(demo.to_json(), indent=2))
    return demo


@dataclass(frozen=True)
class DemoAccess:
    """The demo's identify key and a held-out photo of `expected_tree` to identify with it."""

    key: str
    photo: Path
    expected_tree: str

    def curl(self, public_url: str) -> str:
        """The command line that identifies `photo` with the demo key at the service's `public_url`."""
        url = public_url.rstrip("/") + "/v1/identify"
        return f"curl -s -H {shlex.quote('X-API-Key: ' + self.key)} -F {shlex.quote('photo=@' + str(self.photo))} {url}"


def demo_access_if_empty(store: Store, *, descriptor: str, precision: str, trees: int, gv_alpha: int,
                         gv_rho: float, query_max_side: int | None = QUERY_MAX_SIDE,
                         similarity_tolerance: float | None = GV_SIMILARITY_TOLERANCE,
                         weights_dir: Path | None = None, progress: bool = True) -> DemoAccess | None:
    """Enroll the demo forest into an empty database and create an identify key for it.

    A database with photos is left alone: the access saved by the start that enrolled the demo
    is returned (None when it was not the demo that filled it)."""
    demo_dir = store.data_dir / "demo"
    key_file = demo_dir / DEMO_KEY_FILE
    if image_count(store):
        if not key_file.exists():
            return None
        saved = json.loads(key_file.read_text())
        return DemoAccess(saved["key"], Path(saved["photo"]), saved.get("expected_tree", ""))
    log.info("empty database: enrolling the synthetic demo forest (descriptor %s)", descriptor)
    forest = enroll_demo_forest(store, descriptor=descriptor, precision=precision, weights_dir=weights_dir,
                                root=demo_dir, trees=trees, gv_alpha=gv_alpha, gv_rho=gv_rho,
                                query_max_side=query_max_side, similarity_tolerance=similarity_tolerance,
                                progress=progress)
    with store.session() as session:
        key, _ = create_api_key(session, "identify", "demo")
    tree, photos = next((t, p) for t, p in sorted(forest.held_out.items()) if p)
    access = DemoAccess(key, Path(photos[0]).resolve(), tree)
    demo_dir.mkdir(parents=True, exist_ok=True)
    key_file.touch(mode=0o600)
    key_file.write_text(json.dumps({"key": access.key, "photo": str(access.photo), "expected_tree": tree}))
    log.info("demo forest: %d trees, %d photos enrolled", len(forest.trees), forest.enrolled_images)
    return access
