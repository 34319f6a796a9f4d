#!/usr/bin/env bash
# D4RL-size datasets for the paper-mid campaign (issue 16), into the campaign hub.
# CAMPAIGN: the folder whose home/ is the campaign hub; MODHUB: the modhub command.
set -euo pipefail
C=${CAMPAIGN:-/work/campaign}
MODHUB=${MODHUB:-/work/main/.venv/bin/modhub}
export OMP_NUM_THREADS=1 MODHUB_THREADS=1
for n in hopper-medium hopper-medium-replay walker2d-medium walker2d-medium-replay hopper-medium-expert; do
  echo "== $n $(date -Is)"
  "$MODHUB" data make "$n" --home "$C/home" --json > "$C/data-$n.json"
done
echo "== done $(date -Is)"
