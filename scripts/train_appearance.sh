#!/usr/bin/env bash
# Fine-tune the shipped DeepBark for bark it never saw: today's generator (`barkid synth`'s
# default) under mixed and harsh light, four families, and the `appearance` jitter (shading
# gradients, shot noise, JPEG, wider blur / gamma / contrast / noise; models/augment.py).
# Start it with nohup and leave it running; the same command continues after any stop:
#
#   nohup nice -n 15 scripts/train_appearance.sh $BARKID_DATA_ROOT/generator/train \
#       $BARKID_DATA_ROOT/generator/runs/deepbark-appearance 3000 > /dev/null 2>&1 &
#   tail -f $BARKID_DATA_ROOT/generator/runs/deepbark-appearance/train.log
#
# 1. renders DATA_ROOT/forest-mixed (TREES trees, --light mixed, seed 6160) and
#    DATA_ROOT/forest-harsh (TREES trees, --light harsh, seed 6161), families FAMILIES — never
#    the held-out family blocky, never the held-out generator (`--generator cellular`), never an
#    evaluation forest's seed;
# 2. aligns both as the shipped DeepBark's data was (--detect-normalise clahe:2:8
#    --min-distance 20, split 0.7,0.1,0.2 by tree);
# 3. trains deepbark for STEPS steps in all: resumes RUN_DIR/last.pt when it is there, else starts
#    from INIT (default the shipped models/weights/deepbark.onnx) at LR.
# A forest without its manifest.json (a stopped render) is rendered again; an aligned folder
# with a splits.json newer than its forest's manifest is kept (scripts/train_common.sh). Log:
# RUN_DIR/train.log.
#
# Environment (defaults): TREES (16), FAMILIES (elm,redpine,lenticel,birch), LR (1e-4),
# JITTER (appearance), THREADS (1), WORKERS (2), BATCH (128), VAL_EVERY (50), VAL_POINTS (all the
# validation points; a number caps them), PATIENCE_STOP (40),
# INIT (models/weights/deepbark.onnx), BARKID (.venv/bin/barkid, else barkid on PATH).
set -euo pipefail

if [ "$#" -ne 3 ]; then
    echo "usage: $0 DATA_ROOT RUN_DIR STEPS" >&2
    exit 2
fi
data_root=$1
run_dir=$2
steps=$3
trees=${TREES:-16}
families=${FAMILIES:-elm,redpine,lenticel,birch}
here=$(cd "$(dirname "$0")/.." && pwd)
init=${INIT:-$here/models/weights/deepbark.onnx}
workers=${WORKERS:-2}
# shellcheck source=scripts/train_common.sh
. "$here/scripts/train_common.sh"

train_log "$data_root" "$run_dir" "train_appearance.sh $data_root $run_dir $steps ($trees trees mixed + harsh, $families)"

render "$data_root/forest-mixed" mixed "$trees" 6160 "$families" 1600x1200 "$workers"
render "$data_root/forest-harsh" harsh "$trees" 6161 "$families" 1600x1200 "$workers"
align "$data_root/forest-mixed" "$data_root/aligned-mixed" 0.7,0.1,0.2 clahe:2:8 "$workers"
align "$data_root/forest-harsh" "$data_root/aligned-harsh" 0.7,0.1,0.2 clahe:2:8 "$workers"

# --init stays on the command line of a resumed run (`barkid train` checks it is the run's own).
start=(--init "$init")
if [ -n "${VAL_POINTS:-}" ]; then
    start+=(--val-points "$VAL_POINTS")
fi
if [ -f "$run_dir/last.pt" ]; then
    start+=(--resume)
    stamp "resuming $run_dir/last.pt"
fi
stamp "training deepbark for $steps steps"
"$barkid" train "$data_root/aligned-mixed" "$data_root/aligned-harsh" "$run_dir" --arch deepbark \
    --steps "$steps" --batch "${BATCH:-128}" --val-every "${VAL_EVERY:-50}" --lr "${LR:-1e-4}" \
    --jitter "${JITTER:-appearance}" --patience-stop "${PATIENCE_STOP:-40}" --threads "${THREADS:-1}" "${start[@]}"
training_done "$run_dir"
