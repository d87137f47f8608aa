"""A gallery that looks like a registry: thousands of look-alike bark surfaces, rendered and enrolled.

    python -m indexer.pipeline.registry_gallery render OUT [--photos 10000] [--seed 2828]
    python -m indexer.pipeline.registry_gallery enroll OUT --data-dir DIR [--photos 1000]

Every surface is rendered by `indexer.synth.cropped` (every bark family, relief parameters and
relief scale drawn per surface) from (seed, index) alone, so the manifest's seed and roles
rebuild the gallery byte for byte. Surface indices fall into roles (`GalleryPlan`):

- ``validation``: enrolled from two front-lit standard photos, queried under side light; the
  only photos the vocabulary and the threshold calibration may see besides filler;
- ``test``: enrolled the same way; its side-lit (standard and harsh) photos are the held-out
  queries, which no training, vocabulary or tuning sees;
- ``novel``: never enrolled; one photo each under a side or random light, queried to be novel;
- ``novel_validation``: never enrolled, like ``novel``; the calibration's negatives;
- ``filler``: the look-alike registry, two photos per surface under lights drawn from standard,
  harsh and random (front, left or right), enrolled in index order until the gallery holds the
  size asked;
- ``filler_more``: filler past the first `FIRST_FILLER_PHOTOS` photos (a 10⁵-photo registry),
  indexed after ``novel_validation`` so that a larger plan keeps every surface of a smaller one
  where it was: the 10⁴-photo gallery is the first part of the 10⁵-photo one, byte for byte.

Both steps resume: `render` skips surfaces whose ``surface.json`` (written last) exists; `enroll`
skips surfaces already in the database and can follow a `render` still running (it waits for
each surface's files).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from indexer.core.files import write_durable
from indexer.core.naming import FAMILIES
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.errors import DuplicateImage
from indexer.store.schema import Surface
from indexer.synth.cropped import Shot, render_cropped_surface

FORMAT = "barkid-registry-gallery/1"
ENROLLED_SHOTS = (Shot("standard", "front", 0), Shot("standard", "front", 1))
FILLER_CONDITIONS = ("standard", "harsh", "random")
FILLER_CONDITION_P = (0.45, 0.35, 0.20)
FIRST_FILLER_PHOTOS = 10_000  # filler up to this gallery size comes before novel_validation


@dataclass(frozen=True)
class GalleryPlan:
    """Which surface index plays which role; photos = the largest gallery to render."""

    seed: int = 2828
    validation: int = 40
    test: int = 120
    novel: int = 220
    photos: int = 10_000
    novel_validation: int = 100

    @property
    def enrolled_fixed(self) -> int:
        """Photos enrolled before any filler: validation and test surfaces, two each."""
        return (self.validation + self.test) * len(ENROLLED_SHOTS)

    def filler_surfaces(self, photos: int) -> int:
        """Filler surfaces (two photos each) that bring the gallery to `photos` enrolled photos."""
        return max(0, (int(photos) - self.enrolled_fixed + 1) // 2)

    def role_ranges(self) -> dict[str, range]:
        start = 0
        ranges = {}
        first = self.filler_surfaces(min(self.photos, FIRST_FILLER_PHOTOS))
        for role, count in (("validation", self.validation), ("test", self.test), ("novel", self.novel),
                            ("filler", first), ("novel_validation", self.novel_validation),
                            ("filler_more", self.filler_surfaces(self.photos) - first)):
            ranges[role] = range(start, start + count)
            start += count
        return ranges

    def role_of(self, index: int) -> str:
        for role, indices in self.role_ranges().items():
            if index in indices:
                return role
        raise ValueError(f"surface {index} is outside the plan")

    def shots(self, index: int) -> tuple[list[Shot], list[Shot]]:
        """(enrolled shots, query shots) of surface `index`; drawn from (seed, index) alone."""
        role = self.role_of(index)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(4, index)))
        side = ("left", "right")[int(rng.integers(2))]
        other = "right" if side == "left" else "left"
        if role in ("validation", "test"):
            return list(ENROLLED_SHOTS), [Shot("standard", side, 2), Shot("harsh", other, 3)]
        if role in ("novel", "novel_validation"):
            condition = FILLER_CONDITIONS[int(rng.choice(3, p=FILLER_CONDITION_P))]
            return [], [Shot(condition, side, 0)]
        lights = rng.choice(3, size=2, replace=False)
        shots = []
        for pose, light in enumerate(lights):
            condition = FILLER_CONDITIONS[int(rng.choice(3, p=FILLER_CONDITION_P))]
            shots.append(Shot(condition, ("front", "left", "right")[int(light)], pose))
        return shots, []


def surface_name(index: int) -> str:
    """Tree reference of surface `index` (one surface per tree); its surface label adds _frame-1."""
    return f"RG-{index:06d}"


def manifest(plan: GalleryPlan) -> dict:
    return {"format": FORMAT, "plan": asdict(plan), "families": list(FAMILIES),
            "roles": {role: [r.start, r.stop] for role, r in plan.role_ranges().items()},
            "renderer": "indexer.synth.cropped.render_cropped_surface"}


def load_plan(out: Path) -> GalleryPlan:
    data = json.loads((Path(out) / "manifest.json").read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{out}: not a registry gallery (format {data.get('format')!r})")
    return GalleryPlan(**data["plan"])


def render_one(plan: GalleryPlan, index: int, out: Path) -> Path:
    """Render surface `index` into OUT/photos/<name>/ (skipped when its surface.json exists)."""
    folder = Path(out) / "photos" / surface_name(index)
    done = folder / "surface.json"
    if done.exists():
        return done
    enrolled, queries = plan.shots(index)
    entry, photos = render_cropped_surface(plan.seed, index, enrolled + queries, families=FAMILIES)
    folder.mkdir(parents=True, exist_ok=True)
    for shot, data in zip(entry["photos"], photos):
        (folder / f"{shot['shot']}.jpg").write_bytes(data)
    entry.update(role=plan.role_of(index), enrolled=[s.name for s in enrolled], queries=[s.name for s in queries])
    write_durable(done, json.dumps(entry, indent=1).encode())
    return done


def render(plan: GalleryPlan, out: Path, *, progress: bool = True) -> Path:
    """Step: render every surface of the plan (resumable). Returns OUT/manifest.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "manifest.json"
    if target.exists() and load_plan(out).seed != plan.seed:
        raise ValueError(f"{out} holds a gallery of seed {load_plan(out).seed}, not {plan.seed}")
    write_durable(target, json.dumps(manifest(plan), indent=1).encode())
    total = sum(len(r) for r in plan.role_ranges().values())
    for index in tqdm(range(total), desc="render gallery", unit="surface", disable=not progress):
        render_one(plan, index, out)
    return target


def surface_entry(out: Path, index: int, *, wait_s: float = 0.0) -> dict:
    """The rendered surface's entry (waiting up to `wait_s` for a render still running)."""
    done = Path(out) / "photos" / surface_name(index) / "surface.json"
    deadline = time.monotonic() + wait_s
    while not done.exists():
        if time.monotonic() > deadline:
            raise FileNotFoundError(f"{done}: not rendered (run the render step)")
        time.sleep(2.0)
    return json.loads(done.read_text())


def photo_path(out: Path, index: int, shot: str) -> Path:
    return Path(out) / "photos" / surface_name(index) / f"{shot}.jpg"


def enrollment_order(plan: GalleryPlan, photos: int) -> list[int]:
    """Surfaces enrolled for a gallery of `photos`: validation, test, then filler in order."""
    ranges = plan.role_ranges()
    filler = (list(ranges["filler"]) + list(ranges["filler_more"]))[:plan.filler_surfaces(photos)]
    if len(filler) < plan.filler_surfaces(photos):
        raise ValueError(f"the plan renders {plan.photos} photos at most; {photos} asked")
    return list(ranges["validation"]) + list(ranges["test"]) + filler


_WORKER: dict = {}


def _describe_init(database_url: str, data_dir: str, descriptor: str) -> None:
    """A describing worker: its own backends, signature conf and vocabulary, as the writer's; one
    ONNX thread each (the workers are the parallelism)."""
    import os

    os.environ.setdefault("BARKID_ONNX_THREADS", "1")
    from indexer.serving.backends import resolve_descriptors
    from indexer.serving.signature_maker import SignatureMaker
    from indexer.serving.vocabularies import load_signature_conf, load_vocabulary
    from indexer.store.database import Store

    store = Store(database_url, Path(data_dir), upgrade=False)
    backend, companion = resolve_descriptors(descriptor, "int8", None)
    _WORKER["maker"] = SignatureMaker(backend, load_signature_conf(store, backend.model_id),
                                      load_vocabulary(store, backend.model_id), companion)
    store.dispose()


def _describe(job: tuple[Path, str]) -> tuple[str, bytes, tuple]:
    """(name, bytes, (signature, companion)) of one photo, in a describing worker."""
    from indexer.core.imageio import decode_image

    path, name = job
    maker = _WORKER["maker"]
    data = Path(path).read_bytes()
    image = decode_image(data, name=name, max_side=maker.conf.max_side)
    return name, data, maker.signatures(image, None)


def enroll(identifier, plan: GalleryPlan, out: Path, photos: int, *, progress: bool = True,
           wait_s: float = 3600.0, workers: int = 1, descriptor: str = "auto") -> int:
    """Step: enroll the gallery of `photos` photos through `identifier` (the service's enrollment
    code); surfaces already enrolled are skipped. With `workers` > 1 the photos are described in
    that many processes (the identifier's `descriptor` setting, its stored conf and vocabulary)
    and written by this one. Returns the photos now enrolled."""
    with identifier.store.session() as session:
        done = {label for (label,) in session.query(Surface.label).all()}
    order = [i for i in enrollment_order(plan, photos) if f"{surface_name(i)}_frame-1" not in done]

    def jobs():
        for index in order:
            entry = surface_entry(out, index, wait_s=wait_s)
            for shot in entry["enrolled"]:
                yield photo_path(out, index, shot), f"{surface_name(index)}|{entry['family']}|{shot}"

    pool = None
    if workers > 1:
        pool = get_context("spawn").Pool(workers, _describe_init,
                                         (identifier.store.url, str(identifier.store.data_dir), descriptor))
        described = pool.imap(_describe, jobs(), chunksize=4)
    else:
        described = ((name, Path(path).read_bytes(), None) for path, name in jobs())
    surfaces: dict[str, int] = {}
    try:
        with identifier.batch():
            bar = tqdm(total=sum(len(ENROLLED_SHOTS) for _ in order), desc=f"enroll gallery to {photos}",
                       unit="photo", disable=not progress)
            for key, data, signatures in described:
                name, family, shot = key.split("|")
                if name not in surfaces:
                    with identifier.store.session() as session:
                        tree = get_or_create_tree(session, name, species=family)
                        surfaces[name] = get_or_create_surface(session, tree, f"{name}_frame-1").id
                try:
                    identifier.enroll_image(surfaces[name], data, f"{name}_{shot}.jpg", signatures=signatures)
                except DuplicateImage:
                    pass
                bar.update()
            bar.close()
    finally:
        if pool is not None:
            pool.terminate()
    return int(identifier.status()["images"])


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m indexer.pipeline.registry_gallery", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    draw = commands.add_parser("render", help="render the gallery's photos (resumable)")
    draw.add_argument("out", type=Path)
    draw.add_argument("--photos", type=int, default=GalleryPlan.photos, help="largest gallery (enrolled photos)")
    draw.add_argument("--seed", type=int, default=GalleryPlan.seed)
    draw.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.photos < GalleryPlan().enrolled_fixed:
        parser.error(f"--photos must be at least {GalleryPlan().enrolled_fixed}")
    print(render(GalleryPlan(seed=args.seed, photos=args.photos), args.out, progress=not args.quiet))
    return 0


if __name__ == "__main__":
    sys.exit(cli())
