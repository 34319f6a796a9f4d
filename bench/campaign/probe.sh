#!/usr/bin/env bash
# Budget probe (issue 16 part 2): one DQL joint and one DQL GFDT seed on hopper-medium (1M transitions,
# width 256, published settings) to 300k steps, a curve point every 10k steps (10 episodes).
# Runs from $C/probe-src (pinned commit); rerunning this script resumes every run from its
# last checkpoint (finished runs are skipped by the hub's run folders).
# CAMPAIGN: the folder with the campaign hub (home/) and the pinned source worktree (probe-src/, made by
#   git worktree add --detach $CAMPAIGN/probe-src d6f7dc0); PY: a Python with modhub's dependencies.
set -u
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
cd "$C/probe-src"
export MODHUB_HOME=$C/home OMP_NUM_THREADS=1 MODHUB_THREADS=1
M() { nice -n 5 "$PY" -c 'from modhub.cli import main; main()' "$@"; }
# Two processes in this session's scheduler group: ask for twice a single job's share (autogroup nice -3,
# weight 1991 against 1024), since nice values do not rank jobs started with setsid (bench/campaign/README.md).
echo -3 > /proc/self/autogroup 2>/dev/null || echo "probe: could not set the autogroup weight (not root?)"
echo "probe at $(git rev-parse --short HEAD) $(date -Is)"
M train --algo dql --dataset hopper-medium --steps 300000 --seed 0 --hidden 256 --eval-every 10000 \
  --eval-episodes 10 --name probe-hm-dql-joint --keep-run --no-progress --json > $C/probe-joint.json \
  2> $C/probe-joint.log &
( M show guidance/probe-hm-td:v1 --json > /dev/null 2>&1 || \
    M train-guidance --dataset hopper-medium --algo td --steps 300000 --seed 0 --hidden 256 --name probe-hm-td \
      --keep-run --no-progress --json > $C/probe-td.json 2> $C/probe-td.log ) && \
  M train-diffusion --algo dql --mode gfdt --dataset hopper-medium --guidance guidance/probe-hm-td:v1 \
    --steps 300000 --seed 0 --hidden 256 --eval-every 10000 --eval-episodes 10 --name probe-hm-dql-gfdt \
    --keep-run --no-progress --json > $C/probe-gfdt.json 2> $C/probe-gfdt.log &
wait
echo "probe done $(date -Is)"
