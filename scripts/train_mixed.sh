#!/usr/bin/env bash
# A long training run on light that is hard for SIFT, to be started with nohup and left running:
#
#   nohup scripts/train_mixed.sh DATA_ROOT RUN_DIR ARCH STEPS > /dev/null 2>&1 &
#   tail -f RUN_DIR/train.log
#
# 1. renders DATA_ROOT/forest-mixed: TREES trees under `--light mixed` (per surface 4 standard,
#    4 harsh, 4 random-light photos) of the families FAMILIES, and DATA_ROOT/forest-harsh:
#    HARSH_TREES trees under `--light harsh`;
# 2. aligns both into DATA_ROOT/aligned-mixed-SPEC and DATA_ROOT/aligned-harsh-SPEC (":" written
#    "-") with `--detect-normalise SPEC`, SPEC = ALIGN_NORMALISE (default clahe:2:8, the signature
#    presets' normalisation, as the shipped DeepBark was trained), and the shipped models' other
#    patch settings (defaults and --min-distance 20); ALIGN_NORMALISE=none aligns into
#    DATA_ROOT/aligned-mixed and DATA_ROOT/aligned-harsh without normalisation;
# 3. trains ARCH (deepbark | squeezebark) on both aligned folders into RUN_DIR for a budget of
#    STEPS steps in all, resuming RUN_DIR/last.pt when it is there, else starting from the
#    weights $INIT when given — a `barkid train` checkpoint or an fp32 ONNX of `barkid export`,
#    e.g. INIT=models/weights/deepbark.onnx LR=1e-4 to fine-tune the shipped DeepBark —, else
#    from scratch.
#
# Every step is skipped when its output is complete (a forest has its manifest.json, an aligned
# folder a splits.json newer than its forest's manifest: scripts/train_common.sh), so the script can be stopped at any
# point and started again with the same arguments; a forest left without its manifest by a stop
# is rendered again (and then aligned again). Everything
# is logged to RUN_DIR/train.log (progress bars at most once a minute).
#
# Environment (defaults): TREES (40), HARSH_TREES (40), FAMILIES (elm,redpine,lenticel,birch,blocky),
# HARSH_FAMILIES (FAMILIES), MIXED_SEED (5150), HARSH_SEED (5151) — not the evaluation forests'
# 2026 and 4242, so that their test trees stay unseen —, SIZE (1600x1200), SPLIT (0.7,0.1,0.2),
# WORKERS (all cores), DEVICE (auto: cuda when torch sees one), THREADS (all cores), LR (3e-4),
# BATCH (128), VAL_EVERY (250), PATIENCE_STOP (40), INIT (none), ALIGN_NORMALISE (clahe:2:8), BARKID (the barkid command: .venv/bin/barkid
# when there is one, else barkid on PATH).
set -euo pipefail

if [ "$#" -ne 4 ]; then
    echo "usage: $0 DATA_ROOT RUN_DIR ARCH STEPS" >&2
    exit 2
fi
data_root=$1
run_dir=$2
arch=$3
steps=$4
trees=${TREES:-40}
harsh_trees=${HARSH_TREES:-40}
families=${FAMILIES:-elm,redpine,lenticel,birch,blocky}
harsh_families=${HARSH_FAMILIES:-$families}
mixed_seed=${MIXED_SEED:-5150}
harsh_seed=${HARSH_SEED:-5151}
size=${SIZE:-1600x1200}
split=${SPLIT:-0.7,0.1,0.2}
cores=$(nproc)
workers=${WORKERS:-$cores}
threads=${THREADS:-$cores}
device=${DEVICE:-auto}
lr=${LR:-3e-4}
batch=${BATCH:-128}
val_every=${VAL_EVERY:-250}
patience_stop=${PATIENCE_STOP:-40}
align_normalise=${ALIGN_NORMALISE:-clahe:2:8}
aligned_suffix=""
if [ "$align_normalise" != "none" ]; then
    aligned_suffix="-${align_normalise//:/-}"
fi
here=$(cd "$(dirname "$0")/.." && pwd)
case "$arch" in deepbark|squeezebark) ;; *) echo "ARCH must be deepbark or squeezebark, got $arch" >&2; exit 2 ;; esac
# shellcheck source=scripts/train_common.sh
. "$here/scripts/train_common.sh"

train_log "$data_root" "$run_dir" "train_mixed.sh $data_root $run_dir $arch $steps (trees $trees mixed / $harsh_trees harsh, $families)"

render "$data_root/forest-mixed" mixed "$trees" "$mixed_seed" "$families" "$size" "$workers"
render "$data_root/forest-harsh" harsh "$harsh_trees" "$harsh_seed" "$harsh_families" "$size" "$workers"
align "$data_root/forest-mixed" "$data_root/aligned-mixed$aligned_suffix" "$split" "$align_normalise" "$workers"
align "$data_root/forest-harsh" "$data_root/aligned-harsh$aligned_suffix" "$split" "$align_normalise" "$workers"

start=()
if [ -f "$run_dir/last.pt" ]; then
    start=(--resume)
    stamp "resuming $run_dir/last.pt"
elif [ -n "${INIT:-}" ]; then
    start=(--init "$INIT")
    stamp "starting from $INIT"
fi
# --init stays on the command line of a resumed run that began with it (`barkid train` checks it).
if [ "${start[0]:-}" = "--resume" ] && [ -n "${INIT:-}" ]; then
    start+=(--init "$INIT")
fi
stamp "training $arch for $steps steps"
"$barkid" train "$data_root/aligned-mixed$aligned_suffix" "$data_root/aligned-harsh$aligned_suffix" "$run_dir" --arch "$arch" \
    --steps "$steps" --batch "$batch" --val-every "$val_every" --lr "$lr" --patience-stop "$patience_stop" \
    --device "$device" --threads "$threads" "${start[@]}"
training_done "$run_dir"
