#!/usr/bin/env bash
# The GPU check of issue 12, section 3: one script, under 8 minutes on one GPU machine, no internet.
#
# Here, first:   bash bench/device/wheels.sh        (pydantic & co. for the machine's Python 3.12)
# There (the device tool, repo root):  run  command="bash bench/device/run.sh"  carry=["bench/device/wheels"]
#                                            timeout_s=540
# It installs modhub from this tree (no venv: the machine's python3 has torch), then writes under $OUT
# (or bench/device/out):
#   summary.md           card, torch, what ran, the learning check's table, each step's exit status
#   speed.md/.json       bench speed --device cuda: matmul limit, sampling, every training case, latency
#                        (incl. issue 12's four targets per backend, each checked identical to the reference)
#   graphs.json          training cases again with --cuda-graphs (torch.compile mode reduce-overhead)
#   members.json         member-batched training cases (S = 1, 8, 32), when bench speed has --members
#   compile.json         the latency targets with the torch.compile backend (CUDA graphs on CUDA)
#   learning.json        bench/device/learning_check.py on cuda and cpu
#   run.log              everything printed
# Each step has its own timeout, so one that hangs or fails does not cost the others; budget ~7 min.
# Environment: DEVICE (cuda), PYTHON (python3), SITE (/tmp/modhub-site), SKIP="graphs compile ..." (steps to
# leave out), SPEED_EXTRA (more bench speed options). A CPU rehearsal of the mechanics, here:
#   DEVICE=cpu PYTHON=/work/main/.venv/bin/python SKIP="graphs compile members" SPEED_EXTRA="--quick --algo dql" \
#       OUT=/tmp/device-out bash bench/device/run.sh
set -uo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
OUT=${OUT:-$ROOT/bench/device/out}
mkdir -p "$OUT"
exec > >(tee -a "$OUT/run.log") 2>&1
PY=${PYTHON:-python3}
SITE=${SITE:-/tmp/modhub-site}
DEVICE=${DEVICE:-cuda}
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 MODHUB_THREADS=1 PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
START=$SECONDS
declare -a STATUS=()
step() {  # step NAME SECONDS OUTFILE CMD...: run with a timeout, stdout to OUTFILE ('-': the log), keep its status
    local name=$1 limit=$2 out=$3; shift 3
    if [[ " ${SKIP:-} " == *" $name "* ]]; then STATUS+=("$name: skipped (SKIP)"); return 0; fi
    echo "== $name (limit ${limit}s, at $((SECONDS - START))s)"
    if [ "$out" = - ]; then timeout "$limit" "$@"; else timeout "$limit" "$@" > "$out"; fi
    local rc=$?
    STATUS+=("$name: exit $rc after $((SECONDS - START))s")
    return 0
}
MODHUB=("$PY" -c "from modhub.cli import main; main()")

# 1. dependencies the machine lacks, then modhub itself, into $SITE
mkdir -p "$SITE"
if ! "$PY" -c "import pydantic" 2>/dev/null; then
    shopt -s nullglob
    wheels=("$ROOT"/bench/device/wheels/*.whl "$ROOT"/.whl/*.whl)
    if [ ${#wheels[@]} -eq 0 ]; then
        echo "no pydantic on this machine and no wheels: run bench/device/wheels.sh here and carry bench/device/wheels"
        exit 2
    fi
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" "${wheels[@]}"
fi
if ! "$PY" -m pip install -q --no-index --no-deps --no-build-isolation --no-cache-dir --target "$SITE" "$ROOT"; then
    echo "pip could not build modhub here; copying the package instead"
    cp -r "$ROOT/modhub" "$SITE/"
fi
cd "$OUT"  # import the installed copy, not the tree
"$PY" - <<'PY' || exit 3
import modhub, torch
print("modhub", modhub.__file__, "torch", torch.__version__, "cuda", torch.version.cuda,
      "gpu", torch.cuda.get_device_name() if torch.cuda.is_available() else None)
PY

# 2. bench speed on the GPU (members when main has them)
# shellcheck disable=SC2206
SPEED=(bench speed --device "$DEVICE" --no-isolate --repeats 3 --target-s 0.3 ${SPEED_EXTRA:-})
step speed 240 "$OUT/speed.json" "${MODHUB[@]}" "${SPEED[@]}" --section limit --section sampling --section train \
    --section latency --latency-backend reference --latency-backend auto --latency-backend eager \
    --out "$OUT/speed.md" --json
if [[ " ${SKIP:-} " != *" members "* ]] && "${MODHUB[@]}" bench speed --help | grep -q -- "--members"; then
    step members 150 "$OUT/members.json" "${MODHUB[@]}" "${SPEED[@]}" --section train --algo dql --algo iql \
        --members 1,8,32 --json
else
    echo "members: left out (SKIP, or bench speed has no --members option in this tree: S = 1 only)"
    STATUS+=("members: not run (S = 1 only: the plain training cases)")
fi
# 3. CUDA graphs for the step, and the compiled (CUDA-graph) inference backend
step graphs 150 "$OUT/graphs.json" "${MODHUB[@]}" "${SPEED[@]}" --cuda-graphs --section train --algo dql --algo iql \
    --json
step compile 120 "$OUT/compile.json" "${MODHUB[@]}" "${SPEED[@]}" --section latency --algo dql --algo idql \
    --latency-backend reference --latency-backend compile --json
# 4. does the device path learn? (on the GPU, and on the CPU for comparison)
devices=(--device "$DEVICE"); [ "$DEVICE" != cpu ] && devices+=(--device cpu)
step learning 150 - "$PY" "$ROOT/bench/device/learning_check.py" "${devices[@]}" --out "$OUT/learning.json"

# 5. summary
{
    echo "# bench/device/run.sh"
    echo
    "$PY" - "$OUT" <<'PY'
import json, platform, sys
from pathlib import Path
import torch
out = Path(sys.argv[1])
gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "none"
print(f"- card: {gpu}; torch {torch.__version__} (CUDA {torch.version.cuda}); Python {platform.python_version()}")
print()
try:
    rows = json.loads((out / "learning.json").read_text())
    print("| algo | device | high-mode share | data | needs | result | steps/s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['algo']} | {r['device']} | {r['high_share']:.3f} | {r['data_high_share']} | >= {r['threshold']} "
              f"| {'pass' if r['passed'] else 'FAIL'} | {r['steps_per_s']:.1f} |")
except (OSError, ValueError, KeyError) as exc:
    print(f"learning check: no result ({exc})")
for name in ("speed.json", "compile.json"):
    try:
        recs = json.loads((out / name).read_text())
    except (OSError, ValueError):
        continue
    tg = [r for r in recs if r.get("metric") == "target_ms"]
    if tg:
        print(f"\nLatency targets from {name} (ms, median of repeats):\n")
        print("| figure | backend | ms | target | identical |")
        print("|---|---|---|---|---|")
        for r in tg:
            p = r["params"]
            print(f"| {p['what']} | {p['backend']} ({p['resolved']}) | {r['value']:.3g} | {p['target_ms']} | "
                  f"{'yes' if p['identical'] else 'NO'} |")
PY
    echo
    echo "Steps:"
    for s in "${STATUS[@]}"; do echo "- $s"; done
    echo "- total: $((SECONDS - START)) s"
} > "$OUT/summary.md"
cat "$OUT/summary.md"
