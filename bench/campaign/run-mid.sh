#!/usr/bin/env bash
# Issue 16 part 2: the paper-mid campaign (`bench paper --preset mid`, 100k steps measured by the budget probe,
# bench/results/paper-mid/budget.md), from the worktree pinned at the commit that set that budget
# ($CAMPAIGN/mid-src; git worktree add --detach $CAMPAIGN/mid-src COMMIT). The D4RL-size datasets are already in
# $CAMPAIGN/home (bench/campaign/make-data.sh); the sweep takes them (Hub.made_dataset). Rerunning resumes:
# finished tasks are skipped, runs continue from their checkpoints.
# Start detached: CAMPAIGN=/work/campaign setsid nohup bash bench/campaign/run-mid.sh >> LOG 2>&1 < /dev/null &
set -u
# one block, read whole before it runs: bash reads a script as it goes, so an edit to this file while a
# campaign runs would otherwise be read by the running shell when its python exits
{
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
# issue 16 comes first on this machine (the zoo and `make demo` wait on hopper-medium's cells): twice the
# AntMaze sweep's share (autogroup nice -3 = weight 1991 against its 1024; bench/campaign/README.md)
echo -3 > /proc/self/autogroup 2>/dev/null || echo "run-mid: could not set the autogroup weight (not root?)"
cd "$C/mid-src" || exit 1
echo "paper-mid at $(git rev-parse --short HEAD) $(date -Is)"
MODHUB_HOME=$C/home OMP_NUM_THREADS=1 MODHUB_THREADS=1 "$PY" -c 'from modhub.cli import main; main()' \
  bench paper --preset mid --workers 2 --home "$C/home"
echo "paper-mid stopped $(date -Is)"
exit
}
