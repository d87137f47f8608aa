# Sourced by scripts/train_mixed.sh and scripts/train_appearance.sh (not run on its own): the
# barkid command, the log, and the render / align steps, each skipped when its output is complete
# so that a stopped script started again with the same arguments carries on.
#
# The sourcing script sets `here` (the repository root) first. BARKID: the barkid command
# (default .venv/bin/barkid when there is one, else barkid on PATH).

if [ -n "${BARKID:-}" ]; then
    barkid=$BARKID
elif [ -x "$here/.venv/bin/barkid" ]; then
    barkid=$here/.venv/bin/barkid
else
    barkid=barkid
fi

stamp() { echo "[$(date '+%F %T')] $*"; }

train_log() {  # train_log DATA_ROOT RUN_DIR LINE: from here on everything goes to RUN_DIR/train.log
    mkdir -p "$1" "$2"
    exec >> "$2/train.log" 2>&1
    export PYTHONUNBUFFERED=1 TQDM_MININTERVAL=60  # progress bars at most once a minute
    stamp "$3"
}

render() {  # render OUT LIGHT TREES SEED FAMILIES SIZE WORKERS: skipped once OUT has its manifest.json
    local out=$1 light=$2 count=$3 seed=$4 kinds=$5 size=$6 workers=$7
    if [ -f "$out/manifest.json" ]; then
        stamp "$out: rendered already"
        return
    fi
    if [ -d "$out" ]; then
        stamp "$out: no manifest.json (a stopped render), rendering it again"
        rm -rf -- "$out"
    fi
    stamp "rendering $out: $count trees, --light $light, seed $seed"
    "$barkid" synth "$out" --trees "$count" --seed "$seed" --light "$light" --families "$kinds" \
        --size "$size" --workers "$workers" --quiet
}

align() {  # align IN OUT SPLIT NORMALISE WORKERS: skipped once OUT's splits.json (written last) is newer than IN's manifest
    local in=$1 out=$2 split=$3 normalise=$4 workers=$5
    if [ -f "$out/splits.json" ] && [ "$out/splits.json" -nt "$in/manifest.json" ]; then
        stamp "$out: aligned already"
        return
    fi
    stamp "aligning $in -> $out"
    "$barkid" align "$in" "$out" --split "$split" --seed 0 --min-distance 20 --detect-normalise "$normalise" \
        --workers "$workers" --quiet
}

training_done() {  # training_done RUN_DIR: the run's status and best validation P@1, from its log.json
    stamp "done: $(python3 -c 'import json, sys; log = json.load(open(sys.argv[1])); print(log["status"], "at step", log["step"], "best P@1", round(log["best"]["val_p1"], 4), "at step", log["best"]["step"])' "$1/log.json" 2>/dev/null || echo "see $1/log.json")"
}
