#!/usr/bin/env bash
# Stop one campaign job so that every run under way keeps its newest step, and nothing new starts:
#   bash bench/campaign/stop.sh mid|antmaze
# Then re-pin (git -C $CAMPAIGN/<name>-src checkout --detach COMMIT, and bench/campaign/pins) and restart with
# resume.sh. A re-pin that keeps the runs under way must train what the old pin did: same_training.py checks it. Why not a plain Ctrl-C: a worker stopped by SIGINT checkpoints and returns, and the sweep would
# start the next task in its place (with the old code). So the sweep itself is frozen first (SIGSTOP), then its
# workers get SIGINT (each run saves a checkpoint after its current step, modhub.training.loop), and once they
# are idle the job's whole process group is killed; the frozen sweep records nothing for the stopped tasks.
set -u
PRESET=${1:?usage: stop.sh mid|antmaze}
SWEEP=$(pgrep -f "bench paper --preset $PRESET" | head -n 1)
[ -n "$SWEEP" ] || { echo "$PRESET: not running"; exit 0; }
GROUP=$(ps -o pgid= -p "$SWEEP" | tr -d ' ')
kill -STOP "$SWEEP"
WORKERS=$(pgrep -g "$GROUP" -f multiprocessing.spawn | tr '\n' ' ')
echo "$PRESET: sweep $SWEEP frozen; SIGINT to workers $WORKERS"
[ -z "$WORKERS" ] || kill -INT $WORKERS
# a worker is done once it idles (its run returned after saving, and it waits for the frozen sweep's next task):
# every worker asleep for 5 s in a row, up to 10 minutes (a worker mid-step sleeps only for moments)
idle=0
for _ in $(seq 600); do
  busy=0
  for w in $WORKERS; do
    state=$(ps -o stat= -p "$w" 2>/dev/null | cut -c1)
    [ "$state" = "R" ] || [ "$state" = "D" ] && busy=1
  done
  if [ $busy = 0 ]; then idle=$((idle + 1)); else idle=0; fi
  [ $idle -ge 5 ] && break
  sleep 1
done
[ $idle -ge 5 ] || echo "$PRESET: a worker was still busy after 10 minutes; killing anyway (it resumes from its last checkpoint)"
kill -KILL -- "-$GROUP"
echo "$PRESET: stopped (process group $GROUP); the runs' newest checkpoints:"
for run in "${CAMPAIGN:-/work/campaign}"/home/runs/*; do
  newest=$(ls "$run/checkpoints" 2>/dev/null | grep '^step-' | tail -n 1)
  echo "  $(basename "$run") ${newest:-(none)}"
done
