#!/usr/bin/env bash
# Issue 16 part 2: the paper-mid campaign (`bench paper --preset mid`, 100k steps measured by the budget probe,
# bench/results/paper-mid/budget.md), from the pinned worktree $CAMPAIGN/mid-src (its commit is in
# bench/campaign/pins; resume.sh makes it). The sweep takes the D4RL-size datasets registered in $CAMPAIGN/home
# (bench/campaign/make-data.sh; Hub.made_dataset) and makes the missing ones. Rerunning resumes: finished tasks
# are skipped, runs continue from their checkpoints.
# Start detached: CAMPAIGN=/work/campaign setsid nohup bash bench/campaign/run-mid.sh >> LOG 2>&1 < /dev/null &
set -u
# one block, read whole before it runs: bash reads a script as it goes, so an edit to this file while a
# campaign runs would otherwise be read by the running shell when its python exits
{
# issue 16 comes first on this machine (the zoo and `make demo` wait on hopper-medium's cells): twice the
# AntMaze sweep's share (autogroup nice -3 = weight 1991 against its 1024)
bash "$(cd "$(dirname "$0")" && pwd)/run-paper.sh" mid mid-src -3
exit
}
