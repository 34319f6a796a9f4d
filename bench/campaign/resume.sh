#!/usr/bin/env bash
# Restart every long job that is still under way, each detached in its own scheduler group, each resuming from
# its checkpoints (finished tasks are skipped). Run it first in a session, from the repository root:
#   CAMPAIGN=/work/campaign bash bench/campaign/resume.sh
# On a fresh machine (no $CAMPAIGN, or no worktrees) it first makes the pinned worktrees (bench/campaign/pins) and
# restores the campaign's state committed in bench/campaign/state/ (`modhub bench unpack`: finished tasks'
# artifacts and records, runs under way at their newest checkpoint); the venv must exist (`make test` or `make demo`
# makes it). The list is the campaign README's "State" table: edit both together when a job is started or finished.
set -u
C=${CAMPAIGN:-/work/campaign}
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
MODHUB=${MODHUB:-$ROOT/.venv/bin/modhub}
running() { pgrep -f "$1" > /dev/null; }
mkdir -p "$C"
git -C "$ROOT" worktree prune  # worktrees registered on a machine that is gone
while read -r name commit; do  # the pinned worktrees: NAME COMMIT per line
  case "$name" in ''|'#'*) continue;; esac
  [ -d "$C/$name" ] || git -C "$ROOT" worktree add --detach "$C/$name" "$commit" > /dev/null || exit 1
done < "$HERE/pins"
if [ -f "$HERE/state/pack.json" ] && ! running "bench/campaign/run-" && ! running "bench paper --preset"; then
  # before any job starts: unpack replaces run folders that a running sweep would be writing
  MODHUB_HOME=$C/home OMP_NUM_THREADS=1 "$MODHUB" bench unpack "$HERE/state" --home "$C/home" || exit 1
fi
start() {  # NAME SCRIPT LOG: one job, unless a process of it is already running
  # the wrapper script, not its python: a job can be in a stage before the sweep (AntMaze's data make)
  if running "bench/campaign/$2" || running "bench paper --preset $1"; then echo "$1: already running"; return; fi
  CAMPAIGN=$C setsid nohup bash "$HERE/$2" >> "$C/$3" 2>&1 < /dev/null &
  echo "$1: started ($HERE/$2, log $C/$3)"
}
start mid run-mid.sh paper-mid.log          # issue 16: the paper-mid campaign (autogroup -3)
start antmaze run-antmaze.sh paper-antmaze.log  # issue 13: the AntMaze rows (autogroup 0)
