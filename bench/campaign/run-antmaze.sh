#!/usr/bin/env bash
# Issue 13: antmaze-umaze (recipe 2) if it is not registered yet, then the AntMaze paper sweep, both from the
# worktree pinned at the commit that set the preset's 100k budget ($CAMPAIGN/antmaze-paper3-src; git worktree add
# --detach $CAMPAIGN/antmaze-paper3-src COMMIT, the commit in
# bench/campaign/README.md). Rerunning resumes: registered data is taken, finished tasks are skipped, runs
# continue from checkpoints.
# Start detached: CAMPAIGN=/work/campaign setsid nohup bash bench/campaign/run-antmaze.sh >> LOG 2>&1 < /dev/null &
set -u
# one block, read whole before it runs: bash reads a script as it goes, so an edit to this file while a
# campaign runs would otherwise be read by the running shell when its python exits
{
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
HERE=$(cd "$(dirname "$0")" && pwd)
# two sweep workers in this session's group at the default weight (1024): half the paper-mid campaign's share,
# since issue 16's hopper-medium cells come first on this machine (bench/campaign/README.md)
echo 0 > /proc/self/autogroup 2>/dev/null || echo "run-antmaze: could not set the autogroup weight (not root?)"
CAMPAIGN=$C SRC=$C/antmaze-paper3-src NAMES=antmaze-umaze PY=$PY bash "$HERE/make-antmaze.sh"
cd "$C/antmaze-paper3-src" || exit 1
echo "antmaze paper at $(git rev-parse --short HEAD) $(date -Is)"
MODHUB_HOME=$C/home OMP_NUM_THREADS=1 MODHUB_THREADS=1 "$PY" -c 'from modhub.cli import main; main()' \
  bench paper --preset antmaze --workers 2 --home "$C/home"
echo "antmaze paper stopped $(date -Is)"
exit
}
