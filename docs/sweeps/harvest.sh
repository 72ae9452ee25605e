#!/bin/bash
# Keep what a sweep has finished before its machine goes: every run of SWEEP_DIR whose summary.json is at its
# planned steps gets its small files (config, metadata, metrics, evaluations, summary, learning curve) copied to
# docs/results/runs/PREFIX-<preset>-s<seed>, once; with --zoo, seed 0 of a preset trained offline and not yet in the zoo (or carded from an
# earlier checkpoint of the run) becomes a zoo entry (`lac zoo add`: its ONNX artifact, 50 seeded episodes, a card and a video). Idempotent: run it as
# often as you like, e.g. after each stage of a sweep (the Table 5 lanes do).
#   bash docs/sweeps/harvest.sh SWEEP_DIR PREFIX [--zoo]
# Where they go: the repository this script is in, or $LAC_RESULTS_REPO (the queue runs from a snapshot of the code
# and harvests into the working repository).
set -uo pipefail
DIR=$(realpath "$1"); PREFIX=$2; ZOO=${3:-}
cd "${LAC_RESULTS_REPO:-$(dirname "$0")/../..}"  # docs/results/runs and the zoo are the repository's
export LAC_ZOO_DIR=${LAC_ZOO_DIR:-$PWD/runtime/zoo_entries}
exec 9>"$DIR/.harvest.lock" && flock 9  # two lanes never harvest one sweep at once
for run in "$DIR"/runs/*/; do
  run=${run%/}
  [ -f "$run/summary.json" ] && [ -f "$run/config.json" ] || continue
  python -P - "$run" <<'PY' || continue
import json, sys
run = sys.argv[1]
cfg = json.load(open(f"{run}/config.json"))
done = json.load(open(f"{run}/summary.json")).get("steps") == cfg["steps"] + cfg.get("online_steps", 0)
sys.exit(0 if done else 1)
PY
  cell=$(basename "$run"); short=${cell#*-task[0-9]-}                    # puzzle-3x3-task1-fql-s1 -> fql-s1
  dest="docs/results/runs/$PREFIX-$short"
  if [ ! -d "$dest" ]; then
    mkdir -p "$dest"
    for f in config.json metadata.json metrics.jsonl eval.jsonl summary.json learning_curve.png; do
      [ -f "$run/$f" ] && cp "$run/$f" "$dest/"
    done
    echo "harvested $run -> $dest"
  fi
  online=$(python -P -c "import json, sys; print(json.load(open(sys.argv[1])).get('online_steps', 0))" "$run/config.json")
  if [ "$ZOO" = "--zoo" ] && [ "${short##*-s}" = "0" ] && [ "$online" = "0" ]; then  # (fine-tuned runs stay runs)
    preset=${short%-s0}; task=$(echo "$cell" | sed -E 's/^(.*-task[0-9])-.*/\1/')
    # a preset as it is enters the zoo; an ablation (lac-s-n_step1, ...) stays a run
    python -P -c "import sys; from lac.config import PRESETS; sys.exit(sys.argv[1] not in PRESETS)" "$preset" || continue
    # a new entry, or one carded from an earlier checkpoint of this run (e.g. at 40K of 100K) is replaced
    card="$LAC_ZOO_DIR/$task/$preset/card.json"
    if [ ! -f "$card" ] || python -P -c "import json, sys; sys.exit(json.load(open(sys.argv[1]))['training_step'] >= \
json.load(open(sys.argv[2]))['steps'])" "$card" "$run/config.json"; then
      lac zoo add "$run" --episodes 50 --seed 0
    fi
  fi
done
