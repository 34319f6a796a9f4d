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
# issue 16 comes first on this machine (the zoo and `make demo` wait on hopper-medium's cells): twice the
# AntMaze sweep's share (autogroup nice -3 = weight 1991 against its 1024)
bash "$(cd "$(dirname "$0")" && pwd)/run-paper.sh" mid mid-src -3
exit
}
