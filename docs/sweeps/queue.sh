#!/bin/bash
# The experiment queue: one lane per core walks an order file (default docs/sweeps/queue_order.txt) top to bottom,
# one cell at a time (one process on one core at nice 19, `lac sweep SPEC --only CELL`), and after each cell copies
# what finished into the working repository (docs/sweeps/harvest.sh: small files to docs/results/runs/PREFIX-*,
# each finished run's actor exported beside its checkpoints, the spec's [zoo_seed] of each preset into the zoo,
# default 0, false for none). Two lanes share the list: a cell the other lane holds answers busy and is passed
# over, a finished one is skipped, an interrupted one resumes from its checkpoint. Sweep directories live outside
# the work tree, in ROOT/<spec name>. The lanes run the code of a snapshot (a git worktree at a commit), so that
# edits in the working repository never reach a cell halfway through the queue. Whenever work begins:
#   git worktree add --detach ~/lac-sweeps/src HEAD     # once per machine (later: git -C ~/lac-sweeps/src checkout --detach COMMIT)
#   export LAC_RESULTS_REPO=$PWD                        # where harvested files go: this repository
#   nohup bash ~/lac-sweeps/src/docs/sweeps/queue.sh ~/lac-sweeps 0 > ~/lac-sweeps/lane0.log 2>&1 &
#   nohup bash ~/lac-sweeps/src/docs/sweeps/queue.sh ~/lac-sweeps 1 > ~/lac-sweeps/lane1.log 2>&1 &
# Pause both while something is timed: pkill -STOP -f lac.sweep.cell (and -CONT to go on).
# Where each cell stands: python docs/sweeps/queue_status.py (--specs 'scene_*' for those specs' cells only).
set -uo pipefail
ROOT=$(realpath "${1:-$HOME/lac-sweeps}"); CPU=${2:-0}
SRC=$(cd "$(dirname "$0")/../.." && pwd)
export PYTHONPATH=$SRC${PYTHONPATH:+:$PYTHONPATH}  # this snapshot's packages before any installed ones
export LAC_RESULTS_REPO=${LAC_RESULTS_REPO:-$SRC}
export LAC_GENERATE_NO_WAIT=1  # a cell whose dataset the other lane is generating is left to that lane
cd "$SRC"
ORDER=${3:-docs/sweeps/queue_order.txt}
finished() {  # the run directory $1 has its summary at all its steps (offline and online)
  python -P "$SRC/docs/sweeps/queue_status.py" --finished "$1"
}
harvested() {  # cell $1 of prefix $2 was finished and harvested earlier, perhaps on another machine: its copy in the
  # results repository is complete (a machine that was not kept loses its sweep directories, not docs/results/runs)
  local cell=$1 prefix=$2
  finished "$LAC_RESULTS_REPO/docs/results/runs/$prefix-${cell#*-task[0-9]-}"
}
# The order file is read again after every cell this lane trains, so a line added (or moved) while the queue runs
# is seen at the next cell; a pass that trains nothing (every cell finished, failed here, or held by the other
# lane) ends the lane.
declare -A settled  # cells finished, or failed in this lane (not retried by it)
while :; do
  trained=0
  while read -r -u 3 spec prefix cell rest; do
    case "$spec" in ''|'#'*) continue ;; esac
    cell=${cell%$'\r'}
    if [ -z "$cell" ]; then echo "skipped a line without a cell: $spec $prefix" >&2; continue; fi
    [ -n "${settled[$cell]:-}" ] && continue
    name=$(python -P -c "import sys, tomllib; print(tomllib.load(open(sys.argv[1], 'rb'))['name'])" "docs/sweeps/$spec")
    dir="$ROOT/$name"
    if harvested "$cell" "$prefix" && [ ! -d "$dir/runs/$cell" ]; then settled[$cell]=1; continue; fi
    if finished "$dir/runs/$cell"; then
      settled[$cell]=1
      taskset -c "$CPU" nice -n 19 bash docs/sweeps/harvest.sh "$dir" "$prefix" --zoo </dev/null
      continue
    fi
    [ -f "$dir/runs/$cell/.lock" ] && ! flock -n "$dir/runs/$cell/.lock" true && continue  # the other lane's
    echo "$(date -u +%FT%TZ) lane $CPU: $cell ($spec, code $(git rev-parse --short HEAD))"
    taskset -c "$CPU" nice -n 19 lac sweep "docs/sweeps/$spec" --dir "$dir" --only "$cell" \
      --jobs 1 --cpus-per-run 1 --no-progress </dev/null
    rc=$?
    if finished "$dir/runs/$cell"; then
      settled[$cell]=1; trained=1
      taskset -c "$CPU" nice -n 19 bash docs/sweeps/harvest.sh "$dir" "$prefix" --zoo </dev/null
      break  # read the order again
    fi
    # busy (the other lane holds the run's lock: tried again on a later pass), or failed (this lane leaves it)
    if flock -n "$dir/runs/$cell/.lock" true 2>/dev/null; then
      echo "$(date -u +%FT%TZ) lane $CPU: $cell did not finish (exit $rc); this lane leaves it"; settled[$cell]=1
    fi
  done 3< "$ORDER"
  [ "$trained" = 1 ] || break
done
echo "$(date -u +%FT%TZ) lane $CPU: nothing left to train"
