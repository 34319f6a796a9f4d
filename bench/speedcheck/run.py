"""Issue 12, rule 4: do the speed-ups train the same policies? A short real-data check.

Same data, same frozen guidance, same seeds, two ways:

- ``unchanged``: the code paths as they were before the speed-ups: one process per seed (no
  member stacking) and ATen's Mish (``MODHUB_FUSED_MISH=off``);
- ``fast``: the seeds as one stacked model (``--seeds 0,1,2``) with the fused Mish kernel.

Each policy is evaluated the same way (``modhub eval``, 10 episodes from seed 0). The check
passes when the fast mean lies inside the unchanged runs' 95 % interval (over seeds, Student t)
and vice versa. The inference fast path is not a variable here: ``bench speed``'s latency table
checks it gives identical actions for a fixed generator.

The recipe is EDP GFDT (DQL's networks and chain loss with EDP's one-step action approximation,
a third of DQL's step cost) with IQL guidance, on D4RL-size hopper-medium made by ``modhub
data make``. Every step is skipped when its artifact already exists, so rerunning resumes.

Run (hours of one core; never beside a timing)::

    MODHUB_HOME=/path/to/hub python bench/speedcheck/run.py --out bench/results/speed-check.md
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

SEEDS = (0, 1, 2)
STEPS = 20_000
GUIDANCE_STEPS = 20_000
EPISODES = 10
DATASET = "hopper-medium"
T95 = {2: 4.303, 3: 3.182, 4: 2.776}  # Student t, 97.5 % quantile, by number of seeds (df = n - 1)


def modhub(*args: str, fused: str = "on", check: bool = True) -> dict[str, Any] | None:
    """Run one CLI command in a fresh process (as a user would) and parse its ``--json``."""
    env = os.environ | {"MODHUB_FUSED_MISH": fused, "OMP_NUM_THREADS": "1", "MODHUB_THREADS": "1"}
    cmd = [sys.executable, "-m", "modhub", *args, "--json"]
    print("$", " ".join(cmd[2:]), f"[MODHUB_FUSED_MISH={fused}]", flush=True)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        if not check:
            return None
        raise SystemExit(f"failed ({proc.returncode}): {' '.join(args)}\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


def exists(ref: str) -> bool:
    """Whether ``ref`` resolves in the hub already (so a rerun skips its training)."""
    return modhub("show", ref, check=False) is not None


def interval(xs: list[float]) -> tuple[float, float, float]:
    """Mean and 95 % Student-t interval over seeds."""
    m = statistics.fmean(xs)
    half = T95[len(xs)] * statistics.stdev(xs) / math.sqrt(len(xs))
    return m, m - half, m + half


def main() -> None:
    """Train what is missing, evaluate every policy, write the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results/speed-check.md"))
    ap.add_argument("--steps", type=int, default=STEPS)
    args = ap.parse_args()

    if not exists(f"dataset/{DATASET}"):
        modhub("data", "make", DATASET)
    guidance = "guidance/speedcheck-hm-iql"
    if not exists(guidance):
        modhub("train-guidance", "--dataset", DATASET, "--algo", "iql", "--steps", str(GUIDANCE_STEPS),
               "--seed", "0", "--name", "speedcheck-hm-iql", "--no-progress")
    common = ["train-diffusion", "--algo", "edp", "--mode", "gfdt", "--dataset", DATASET, "--guidance", guidance,
              "--steps", str(args.steps), "--no-progress"]
    refs: dict[str, list[str]] = {"unchanged": [], "fast": []}
    for seed in SEEDS:
        name = f"speedcheck-edp-unchanged-s{seed}"
        if not exists(f"diffusion/{name}"):
            modhub(*common, "--seed", str(seed), "--name", name, fused="off")
        refs["unchanged"].append(f"diffusion/{name}")
    fast = "speedcheck-edp-fast"  # one name, one version per member in seed order (v1, v2, v3)
    refs["fast"] = [f"diffusion/{fast}:v{i + 1}" for i in range(len(SEEDS))]
    if not exists(refs["fast"][-1]):
        out = modhub(*common, "--seeds", ",".join(map(str, SEEDS)), "--name", fast, fused="on")
        assert out is not None and [r for r in out["refs"] if r.startswith("diffusion/")] == refs["fast"], out["refs"]

    rows: dict[str, list[dict[str, Any]]] = {}
    for way, way_refs in refs.items():
        rows[way] = []
        for ref in way_refs:
            res = modhub("eval", ref, "--episodes", str(EPISODES), "--seed", "0")
            assert res is not None
            shown = modhub("show", ref)
            assert shown is not None
            manifest = shown["manifest"]
            rows[way].append({"ref": ref, "seed": manifest["seed"], "score": res["normalized_score"],
                              "steps_per_s": manifest.get("metrics", {}).get("steps_per_s")})
    write_table(args.out, rows, args.steps)


def write_table(path: Path, rows: dict[str, list[dict[str, Any]]], steps: int) -> None:
    """The Markdown table beside ``bench/results/speed.md``, with the verdict."""
    stats = {way: interval([r["score"] for r in rs]) for way, rs in rows.items()}
    (um, ulo, uhi), (fm, flo, fhi) = stats["unchanged"], stats["fast"]
    passed = ulo <= fm <= uhi and flo <= um <= fhi
    lines = [
        "# Speed-ups against the unchanged code paths (issue 12, rule 4)",
        "",
        f"Made by `python bench/speedcheck/run.py` ({steps:,} steps of EDP GFDT with IQL guidance on D4RL-size "
        f"{DATASET}, seeds {', '.join(map(str, SEEDS))}, {EPISODES} evaluation episodes each; see its docstring).",
        "",
        "| way | seed | D4RL-normalised score | training steps/s (its process) | ref |",
        "|---|---|---|---|---|",
    ]
    for way, rs in rows.items():
        for r in rs:
            sps = f"{r['steps_per_s']:.2f}" if r["steps_per_s"] else ""
            lines.append(f"| {way} | {r['seed']} | {r['score']:.1f} | {sps} | `{r['ref']}` |")
    lines += ["", "| way | mean | 95 % interval over seeds |", "|---|---|---|"]
    for way, (m, lo, hi) in stats.items():
        lines.append(f"| {way} | {m:.1f} | {lo:.1f} – {hi:.1f} |")
    lines += ["", f"Verdict: {'PASS' if passed else 'FAIL'}: each mean lies inside the other's interval"
              if passed else f"Verdict: FAIL: fast {fm:.1f} vs unchanged {um:.1f} [{ulo:.1f}, {uhi:.1f}]", ""]
    path.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
