#!/usr/bin/env bash
# Render the held-out evaluation forests (docs/eval/service_accuracy.md, docs/eval/fusion.md) from
# their seeds, and crop them: standard light (7171), harsh light (7272), the held-out family
# blocky (7373), the never-enrolled forests (7474 standard, 7575 harsh), and the held-out
# generator's forest (7676: `barkid synth --generator cellular`, its manifest's surfaces say
# `cellular/2` — low grazing suns —, 24 trees, ≈ 6 min of 2 cores; docs/eval/held_out_generator.md).
# Usage: scripts/render_eval_forests.sh [OUT]   (default $BARKID_DATA_ROOT/bars, BARKID_DATA_ROOT defaulting to
# data/ in the repository; forests already there are kept)
# ≈ 20 min of 2 cores. Each step prints its progress; a finished forest is skipped.
set -euo pipefail
OUT=${1:-${BARKID_DATA_ROOT:-data}/bars}
BARKID=${BARKID:-.venv/bin/barkid}
WORKERS=${WORKERS:-2}
mkdir -p "$OUT"

render() {  # name trees seed light families | name trees seed --generator GENERATOR
  local name=$1 trees=$2 seed=$3
  shift 3
  local options=("$@")
  if [ "$1" != "--generator" ]; then
    options=(--light "$1" --families "$2")
  fi
  if [ ! -f "$OUT/$name-forest/manifest.json" ]; then
    rm -rf "$OUT/$name-forest"
    echo "== synth $name ($trees trees, seed $seed, ${options[*]})"
    "$BARKID" synth "$OUT/$name-forest" --trees "$trees" --seed "$seed" "${options[@]}" --workers "$WORKERS"
  fi
}

crop() {  # name
  local name=$1
  if [ ! -f "$OUT/$name-crops/splits.json" ]; then
    rm -rf "$OUT/$name-crops"
    echo "== align $name"
    "$BARKID" align "$OUT/$name-forest" "$OUT/$name-crops" --split 0.125,0.0625,0.8125 \
      --workers "$WORKERS"
  fi
}

render standard 32 7171 standard elm,redpine
render harsh 32 7272 harsh elm,redpine
render family 32 7373 standard blocky
render novel-standard 10 7474 standard elm,redpine
render novel-harsh 10 7575 harsh elm,redpine
render generator 24 7676 --generator cellular
for name in standard harsh family generator; do crop "$name"; done
echo "== done: $OUT"
