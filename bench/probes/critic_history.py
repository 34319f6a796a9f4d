"""How a guidance run's critic settles: its logged Q, critic and BC losses averaged over step windows.

Why: the paper-mid preset trains stage-1 guidance for as many steps as the diffusion runs (100k,
the measured budget). A critic has no score curve to apply ``modhub bench budget``'s rule to, so this
reads what its run logged (``checkpoints/metrics.json`` of a kept run folder, ``history``): a critic whose
mean Q still climbs at the budget would hand GFDT a guidance that is not yet the one it converges to.
A members run's row is the mean over its (not diverged) members. Run:
``python bench/probes/critic_history.py RUN_FOLDER [--window 20000]`` (prints a Markdown table).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

KEYS = ("q", "critic_loss", "bc_loss")


def windows(history: list[dict[str, float]], width: int) -> list[tuple[int, int, dict[str, float]]]:
    """``(start, end, means)`` per window of ``width`` steps; a key a window never logged is left out."""
    last = max(int(h["step"]) for h in history)
    out = []
    for start in range(0, last, width):
        rows = [h for h in history if start < h["step"] <= start + width]
        means = {k: statistics.fmean(r[k] for r in rows if k in r) for k in KEYS if any(k in r for r in rows)}
        if rows:
            out.append((start, start + width, means))
    return out


def main() -> None:
    """Print the window table of one run folder."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("run", type=Path, help="a kept run folder (runs/guidance-...)")
    ap.add_argument("--window", type=int, default=20_000, help="steps per row")
    args = ap.parse_args()
    saved = json.loads((args.run / "checkpoints" / "metrics.json").read_text(encoding="utf-8"))
    # a members run (several seeds stacked) logs each member's history: pool them, so a row is the seeds' mean
    members = [m for m in saved.get("members") or [] if not m.get("diverged")]
    history = [h for m in members for h in m.get("history") or []] if members else saved["history"]
    rows = windows(history, args.window)
    keys = [k for k in KEYS if any(k in m for _, _, m in rows)]
    print("| steps | " + " | ".join(f"mean {k}" for k in keys) + " |")
    print("|---|" + "---|" * len(keys))
    for start, end, means in rows:
        cells = [f"{means[k]:.3f}" if k == "bc_loss" else f"{means[k]:.1f}" for k in keys]
        print(f"| {start:,}-{end:,} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
