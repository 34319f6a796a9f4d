#!/usr/bin/env bash
# AntMaze datasets (issue 13), 1M transitions each, made by the shipped goal-reaching ant into the campaign hub,
# from a worktree pinned at the commit that shipped it ($CAMPAIGN/antmaze-src; git worktree add --detach
# $CAMPAIGN/antmaze-src 0cbbd44). Datasets already registered are skipped; each one's trajectory picture and
# goal-reaching rate go to bench/behaviour/ (bench/behaviour/antmaze_pictures.py, run from main afterwards).
# CAMPAIGN: the folder with home/ and antmaze-src/; SRC: another pinned worktree instead of antmaze-src;
# PY: a Python with modhub's dependencies; NAMES: which datasets.
set -u
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-/work/main/.venv/bin/python}
NAMES=${NAMES:-antmaze-umaze antmaze-umaze-diverse antmaze-medium-play antmaze-medium-diverse}
cd "${SRC:-$C/antmaze-src}"
export MODHUB_HOME=$C/home OMP_NUM_THREADS=1 MODHUB_THREADS=1
M() { "$PY" -c 'from modhub.cli import main; main()' "$@"; }
echo "antmaze data at $(git rev-parse --short HEAD) $(date -Is)"
for n in $NAMES; do
  if "$PY" -c "import sys; from modhub.hub import Hub; sys.exit(Hub().made_dataset('$n') is None)" 2>/dev/null; then
    echo "== $n: registered already (this recipe, the shipped policy)"; continue
  fi
  echo "== $n $(date -Is)"
  M data make "$n" --json > "$C/data-$n.json" || echo "== $n FAILED"
done
echo "== done $(date -Is)"
