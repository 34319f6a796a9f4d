#!/usr/bin/env bash
# Issue 13: antmaze-umaze (recipe 2) if it is not registered yet, then the AntMaze paper sweep, both from the
# pinned worktree $CAMPAIGN/antmaze-src (its commit is in bench/campaign/pins; resume.sh makes it). Rerunning
# resumes: registered data is taken, finished tasks are skipped, runs continue from checkpoints.
# Start detached: CAMPAIGN=/work/campaign setsid nohup bash bench/campaign/run-antmaze.sh >> LOG 2>&1 < /dev/null &
set -u
# one block, read whole before it runs: bash reads a script as it goes, so an edit to this file while a
# campaign runs would otherwise be read by the running shell when its python exits
{
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
HERE=$(cd "$(dirname "$0")" && pwd)
CAMPAIGN=$C SRC=$C/antmaze-src NAMES=antmaze-umaze PY=$PY bash "$HERE/make-antmaze.sh"
# two sweep workers at the default weight (1024): half the paper-mid campaign's share, since issue 16's
# hopper-medium cells come first on this machine
CAMPAIGN=$C PY=$PY bash "$HERE/run-paper.sh" antmaze antmaze-src 0
exit
}
