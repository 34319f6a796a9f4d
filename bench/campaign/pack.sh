#!/usr/bin/env bash
# Last thing in a session: carry the campaign's state into bench/campaign/state/ (`modhub bench pack`: task
# records, every finished task's artifacts as a bundle, each run under way at its newest checkpoint), then commit
# that folder. A machine that is replaced loses $CAMPAIGN; resume.sh on the next one unpacks this. Safe while the
# jobs run (a run that writes a checkpoint mid-copy is copied again).
#   CAMPAIGN=/work/campaign bash bench/campaign/pack.sh && git add bench/campaign/state && git commit ...
set -eu
C=${CAMPAIGN:-/work/campaign}
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
MODHUB=${MODHUB:-$ROOT/.venv/bin/modhub}
MODHUB_HOME=$C/home OMP_NUM_THREADS=1 "$MODHUB" bench pack "$HERE/state" --home "$C/home"
du -sh "$HERE/state"
