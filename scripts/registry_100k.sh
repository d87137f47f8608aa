#!/usr/bin/env bash
# The 10⁵-photo registry (docs/eval/registry.md): render the gallery's 50,320 surfaces from seed
# 2828 (the 10⁴-photo gallery is its first part, byte for byte) and enroll 100,000 photos of them
# through the service's enrollment code with the served descriptor, then measure it.
# Usage: scripts/registry_100k.sh [GALLERY] [WORK]   (defaults $BARKID_DATA_ROOT/registry and
# $BARKID_DATA_ROOT/registry-100k, BARKID_DATA_ROOT defaulting to data/ in the repository)
# Every step resumes where it stopped: the render skips rendered surfaces, the enrollment the
# surfaces already in WORK's database, and it follows a render still running. WORK may start as a
# copy of a smaller registry's data dir (SQLite backup API) to skip its photos. ≈ 6 h of one core
# to render, ≈ 6 h of one core to enroll (SIFT), ≈ 1.5 h to build the vote index at the first
# measurement; each step prints its progress. Set NICE=19 to leave the machine to other work.
set -euo pipefail
ROOT=${BARKID_DATA_ROOT:-data}
GALLERY=${1:-$ROOT/registry}
WORK=${2:-$ROOT/registry-100k}
PY=${PY:-.venv/bin/python}
NICE=${NICE:-0}
WORKERS=${WORKERS:-1}
STEP=${STEP:-all}   # render | grow | measure | all
mkdir -p "$WORK"

if [ "$STEP" = render ] || [ "$STEP" = all ]; then
  echo "== render $GALLERY to 100,000 photos"
  nice -n "$NICE" "$PY" -m indexer.pipeline.registry_gallery render "$GALLERY" --photos 100000 &
  RENDER=$!
  until grep -q '"photos": 100000' "$GALLERY/manifest.json" 2>/dev/null; do sleep 1; done  # the plan is written first
fi
if [ "$STEP" = grow ] || [ "$STEP" = all ]; then
  echo "== enroll $WORK to 100,000 photos"
  nice -n "$NICE" "$PY" benchmarks/registry.py grow --gallery "$GALLERY" --work "$WORK" --size 100000 \
    --workers "$WORKERS"
fi
if [ -n "${RENDER:-}" ]; then wait "$RENDER"; fi
if [ "$STEP" = measure ] || [ "$STEP" = all ]; then
  echo "== measure $WORK at 100,000 photos"
  nice -n "$NICE" "$PY" benchmarks/registry.py measure --gallery "$GALLERY" --work "$WORK" --size 100000 \
    --descriptor sift --prefilters votes
fi
echo "== done: $WORK"
