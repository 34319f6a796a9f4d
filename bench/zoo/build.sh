#!/usr/bin/env bash
# Build the shipped pretrained zoo (issue 16 part 3) from the paper-mid campaign hub, into modhub/assets/zoo/.
# Each entry is seed 0's last checkpoint of one campaign cell, scored by the campaign's stored final evaluation
# (20 episodes); one bundle per dataset, no datasets (they are remade by `modhub data make`, checked by digest).
# Run from the repository root once the cells are finished (see bench/zoo/README.md):
#   CAMPAIGN=/work/campaign bash bench/zoo/build.sh                                          # hopper-medium
#   CAMPAIGN=/work/campaign DATASETS="hopper-medium walker2d-medium" bash bench/zoo/build.sh   # both
# CAMPAIGN: the folder whose home/ is the campaign hub; PY: a Python with modhub installed;
# MATCH: a name glob, only if a query matches several evaluated artifacts (the error lists them); OUT: where to
# write (default modhub/assets/zoo); ONLY: which entries (below).
set -euo pipefail
C=${CAMPAIGN:-/work/campaign}
PY=${PY:-.venv/bin/python}
DATASETS=${DATASETS:-hopper-medium}
SEED=${SEED:-0}
OUT=${OUT:-modhub/assets/zoo}
# ONLY: the entries to build, by their name after the dataset (default: all of them). A partial zoo ships what the
# campaign has finished so far, e.g. ONLY="td dql-gfdt dql-joint": the demo then swaps the TD guidance in.
ONLY=${ONLY:-iql td dql-gfdt dql-gfdt-iql dql-joint dql-bc edp-gfdt idql}
ARGS=()
entry() {  # NAME SELECTOR: add the entry $D-NAME unless ONLY leaves it out
  case " $ONLY " in *" $1 "*) ARGS+=(--entry "$D-$1=$2") ;; esac
}
for D in $DATASETS; do
  entry iql "guidance:iql@$D"
  entry td "guidance:td@$D"
  entry dql-gfdt "diffusion:dql:gfdt:td@$D"
  entry dql-gfdt-iql "diffusion:dql:gfdt:iql@$D"
  entry dql-joint "diffusion:dql:joint@$D"
  entry dql-bc "diffusion:dql:bc@$D"  # the demo shows it alone and as GAI (with the TD entry at inference only)
  entry edp-gfdt "diffusion:edp:gfdt:td@$D"
  if [ "$D" = hopper-medium ]; then  # the campaign trains IDQL on hopper-medium only (PRESETS["mid"].only_on)
    entry idql "diffusion:idql:joint@$D"
  fi
done
if [ ${#ARGS[@]} -eq 0 ]; then echo "build.sh: ONLY=\"$ONLY\" names no entry" >&2; exit 2; fi
export OMP_NUM_THREADS=1 MODHUB_THREADS=1
"$PY" -m modhub zoo build --from-home "$C/home" --seed "$SEED" ${MATCH:+--match "$MATCH"} --out "$OUT" "${ARGS[@]}"
