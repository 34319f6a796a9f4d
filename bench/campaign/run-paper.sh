#!/usr/bin/env bash
# One `bench paper` campaign from its pinned worktree, at a CPU share: run-mid.sh and run-antmaze.sh call it.
#   bash bench/campaign/run-paper.sh PRESET WORKTREE AUTOGROUP_NICE   (WORKTREE: a folder under $CAMPAIGN)
# The sweep resumes: finished tasks are skipped, runs continue from their checkpoints. Why the weight is set
# through /proc/self/autogroup and not nice: bench/campaign/README.md ("Sharing the two cores").
set -u
# one block, read whole before it runs: bash reads a script as it goes, so an edit to this file while a
# campaign runs would otherwise be read by the running shell when its python exits
{
PRESET=$1 SRC=$2 WEIGHT=$3
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
echo "$WEIGHT" > /proc/self/autogroup 2>/dev/null || echo "$PRESET: could not set the autogroup weight (not root?)"
cd "$C/$SRC" || exit 1
echo "paper-$PRESET at $(git rev-parse --short HEAD) $(date -Is)"
MODHUB_HOME=$C/home OMP_NUM_THREADS=1 MODHUB_THREADS=1 "$PY" -c 'from modhub.cli import main; main()' \
  bench paper --preset "$PRESET" --workers 2 --home "$C/home"
echo "paper-$PRESET stopped $(date -Is)"
exit
}
