#!/usr/bin/env bash
# Build the shipped pretrained zoo (issue 16 part 3) from the paper-mid campaign hub, into modhub/assets/zoo/.
# Each entry is seed 0's last checkpoint of one campaign cell, scored by the campaign's stored final evaluation
# (20 episodes); one bundle per dataset, no datasets (they are remade by `modhub data make`, checked by digest).
# Run from the repository root once the cells are finished (see bench/zoo/README.md):
#   CAMPAIGN=/work/campaign bash bench/zoo/build.sh                                          # hopper-medium
#   CAMPAIGN=/work/campaign DATASETS="hopper-medium walker2d-medium" bash bench/zoo/build.sh   # both
# CAMPAIGN: the folder whose home/ is the campaign hub; PY: a Python with modhub installed;
# MATCH: a name glob, only if a query matches several evaluated artifacts (the error lists them).
set -euo pipefail
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-.venv/bin/python}
DATASETS=${DATASETS:-hopper-medium}
SEED=${SEED:-0}
ARGS=()
for D in $DATASETS; do
  ARGS+=(--entry "$D-iql=guidance:iql@$D")
  ARGS+=(--entry "$D-td=guidance:td@$D")
  ARGS+=(--entry "$D-dql-gfdt=diffusion:dql:gfdt:td@$D")
  ARGS+=(--entry "$D-dql-gfdt-iql=diffusion:dql:gfdt:iql@$D")
  ARGS+=(--entry "$D-dql-joint=diffusion:dql:joint@$D")
  ARGS+=(--entry "$D-edp-gfdt=diffusion:edp:gfdt:td@$D")
  if [ "$D" = hopper-medium ]; then  # the campaign trains IDQL on hopper-medium only (PRESETS["mid"].only_on)
    ARGS+=(--entry "$D-idql=diffusion:idql:joint@$D")
  fi
done
export OMP_NUM_THREADS=1 MODHUB_THREADS=1
"$PY" -m modhub zoo build --from-home "$C/home" --seed "$SEED" ${MATCH:+--match "$MATCH"} --out modhub/assets/zoo \
  "${ARGS[@]}"
