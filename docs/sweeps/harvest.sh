#!/bin/bash
# Keep what a sweep has finished before its machine goes: every run of SWEEP_DIR whose summary.json is at its
# planned steps gets its small files (config, metadata, metrics, evaluations, summary, learning curve) copied to
# docs/results/runs/PREFIX-<preset>-s<seed>, once, and its actor exported beside its checkpoints (RUN/policy.onnx,
# `lac export`, parity-gated: the trained artifact Figure 1 times). With --zoo, a preset trained offline, at the seed
# the spec's [zoo_seed] names for it (default 0; false: none), not yet in the zoo or carded from fewer steps (an
# earlier checkpoint, another seed), becomes a zoo entry (`lac zoo add`: its ONNX artifact, 50 seeded episodes, a
# card and a video); the rule is zoo_due in queue_status.py. Idempotent: run it as often as you like.
#   bash docs/sweeps/harvest.sh SWEEP_DIR PREFIX [--zoo]
# Where they go: the repository this script is in, or $LAC_RESULTS_REPO (the queue runs from a snapshot of the code
# and harvests into the working repository).
set -uo pipefail
DIR=$(realpath "$1"); PREFIX=$2; ZOO=${3:-}
STATUS=$(cd "$(dirname "$0")" && pwd)/queue_status.py  # what "finished" means, and which run the zoo takes
cd "${LAC_RESULTS_REPO:-$(dirname "$0")/../..}"  # docs/results/runs and the zoo are the repository's
export LAC_ZOO_DIR=${LAC_ZOO_DIR:-$PWD/lac/runtime/zoo_entries}
exec 9>"$DIR/.harvest.lock" && flock 9  # two lanes never harvest one sweep at once
for run in "$DIR"/runs/*/; do
  run=${run%/}
  python -P "$STATUS" --finished "$run" || continue
  cell=$(basename "$run"); short=${cell#*-task[0-9]-}                    # puzzle-3x3-task1-fql-s1 -> fql-s1
  dest="docs/results/runs/$PREFIX-$short"
  if [ ! -d "$dest" ]; then  # copied whole into a hidden folder, then renamed: a kill never leaves half a copy
    part="docs/results/runs/.$PREFIX-$short.partial"
    rm -rf "$part" && mkdir -p "$part"
    for f in config.json metadata.json metrics.jsonl eval.jsonl summary.json learning_curve.png; do
      [ -f "$run/$f" ] && cp "$run/$f" "$part/"
    done
    mv -T "$part" "$dest" && echo "harvested $run -> $dest"
  fi
  # the trained artifact beside its checkpoints (Figure 1 times it): exported once, and again if a checkpoint is newer
  # (a run continued past an earlier export); a failed export is tried again on the next pass
  last=$(ls "$run"/checkpoints/ckpt_*.msgpack 2>/dev/null | tail -n 1)
  if [ ! -f "$run/policy.onnx" ] || { [ -n "$last" ] && [ "$last" -nt "$run/policy.onnx" ]; }; then
    lac export "$run" || echo "harvest: could not export $run; its files are copied, run lac export on it" >&2
  fi
  if [ "$ZOO" = "--zoo" ] && python -P "$STATUS" --zoo-due "$run" "$DIR/spec.toml" "$LAC_ZOO_DIR"; then
    lac zoo add "$run" --episodes 50 --seed 0
  fi
done
