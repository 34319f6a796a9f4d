"""Where a learning curve flattens: the measured training budget of a paper preset (issue 16 part 2).

Why a rule written down: the ``mid`` preset's budget is chosen from the budget probe's curves, and
a budget picked by eye from noisy 10-episode points can be argued either way. The rule (issue 16):
a curve has flattened at step N when it gains **less than 3 points over the last third**, i.e.
from step 2N/3 to N. Applied here exactly so:

- **Smoothing.** Each point is the mean of itself and its neighbours (a centred window of 3
  points; 2 at the ends). A 10-episode score moves by several points between evaluations, so a
  single point would decide the rule by noise. The raw scores are printed beside it.
- **Gain at N** = smoothed(N) − smoothed(the logged step nearest 2N/3, earlier on ties). Checked at
  every logged N from the third point on (a "last third" needs points to span it).
- **Budget** = the first N at which the gain is below the threshold *and stays below it at every
  later logged step*: a curve that pauses and climbs again has not flattened at the pause. A curve
  that still gains at its last point has no budget yet (``None``): run it longer.
- **Several curves** (DQL joint and GFDT): the budget is the largest of theirs, since one budget
  serves every cell; ``None`` if any of them has not flattened.

Curves are read from a finished artifact's ``details.evals.points`` or a run folder's
``checkpoints/metrics.json`` (an unfinished run: how far it has got); a members run folder (S seeds
stacked) gives the mean of its members' curves.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from modhub.errors import ConfigError, NotFound

GAIN = 3.0  # points: "less than +3 points over the last third"
KEY = "eval/score"


@dataclass(frozen=True)
class CurveRow:
    step: int
    score: float
    smoothed: float
    gain: float | None  # smoothed gain over the last third ending here (None: too early)
    flat: bool | None


@dataclass(frozen=True)
class Flattening:
    """One curve read by the rule: every row, and the budget (None: it still gains at its last point)."""

    name: str
    rows: list[CurveRow]
    budget: int | None
    threshold: float

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "budget": self.budget, "threshold": self.threshold,
                "rows": [r.__dict__ for r in self.rows]}


def _smooth(values: Sequence[float]) -> list[float]:
    return [sum(values[max(0, i - 1):i + 2]) / len(values[max(0, i - 1):i + 2]) for i in range(len(values))]


def flattening(points: Sequence[Mapping[str, Any]], *, name: str = "curve", threshold: float = GAIN,
               key: str = KEY) -> Flattening:
    """Apply the rule (module docstring) to one curve's points (``{"step": N, key: score}``)."""
    pts = sorted((int(p["step"]), float(p[key])) for p in points if p.get(key) is not None)
    if len({s for s, _ in pts}) != len(pts):
        raise ConfigError(f"{name}: the curve logs a step twice ({[s for s, _ in pts]})")
    steps = [s for s, _ in pts]
    smoothed = _smooth([v for _, v in pts])
    rows: list[CurveRow] = []
    for i, (step, score) in enumerate(pts):
        gain: float | None = None
        if i >= 2:
            start = min(range(i), key=lambda j: (abs(steps[j] - 2 * step / 3), steps[j]))
            gain = smoothed[i] - smoothed[start]
        rows.append(CurveRow(step, score, smoothed[i], gain, None if gain is None else gain < threshold))
    # the first row from which every row is flat (``flat`` None, too early to judge, is not flat)
    budget = next((r.step for i, r in enumerate(rows) if all(x.flat for x in rows[i:])), None)
    return Flattening(name=name, rows=rows, budget=budget, threshold=threshold)


def combined_budget(curves: Sequence[Flattening]) -> int | None:
    """The one budget that serves every curve: the largest, or None while any curve still gains."""
    if not curves:
        raise ConfigError("no curves to choose a budget from")
    budgets = [c.budget for c in curves]
    return None if any(b is None for b in budgets) else max(b for b in budgets if b is not None)


def read_curve(source: str, *, hub: Any = None) -> tuple[str, list[dict[str, Any]]]:
    """A curve's name and points: a run folder or its ``metrics.json`` (a path), else a diffusion ref in ``hub``."""
    path = Path(source)
    if path.exists():
        metrics = path / "checkpoints" / "metrics.json" if path.is_dir() else path
        if not metrics.is_file():
            raise NotFound(f"{source}: no checkpoints/metrics.json in this run folder (it has not checkpointed yet)")
        try:
            saved = json.loads(metrics.read_text(encoding="utf-8"))
            return metrics_curve((path if path.is_dir() else path.parent.parent).name, saved)
        except (json.JSONDecodeError, AttributeError) as exc:
            raise ConfigError(f"{metrics}: not a run's metrics.json ({exc})") from None
    if hub is None:
        raise NotFound(f"{source}: no such file or folder (pass a hub to read it as an artifact ref)")
    version = hub.resolve(source)
    evals = version.manifest.details.get("evals") or {}
    return version.ref, list(evals.get("points") or [])


def metrics_curve(name: str, saved: Mapping[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """The curve a run's parsed ``metrics.json`` holds: its ``evals``, or a members run's mean of its members."""
    if saved.get("members"):
        return _members_mean(name, saved["members"])
    return name, list(saved.get("evals") or [])


def mean_curve(curves: Sequence[Sequence[Mapping[str, Any]]], key: str = KEY) -> list[dict[str, Any]]:
    """Several seeds' curves as one: at each step every curve logged, the mean of their scores.

    Why the mean: each seed's point is its own 10 episodes, so the mean of S seeds is an
    S×10-episode point, steadier for the rule than any one seed. Steps some seed did not log are
    left out, so the mean never mixes different sets of seeds.
    """
    by_step: list[dict[int, float]] = [{int(p["step"]): float(p[key]) for p in c if p.get(key) is not None}
                                       for c in curves]
    steps = sorted(set.intersection(*(set(d) for d in by_step))) if by_step else []
    return [{"step": s, key: sum(d[s] for d in by_step) / len(by_step)} for s in steps]


def _members_mean(name: str, members: Sequence[Mapping[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    """A members run's curve: the mean of its kept members' curves (:func:`mean_curve`).

    A member that diverged is left out (its curve stops there), and the name says how many are in.
    """
    kept = [m for m in members if not m.get("diverged")]
    points = mean_curve([m.get("evals") or [] for m in kept])
    return f"{name} (mean of {len(kept)} of {len(members)} members)", points


def budget_markdown(curves: Sequence[Flattening], *, command: str, code: str) -> str:
    """The curves as tables, each with its budget, then the one budget and how it was chosen."""
    out = [f"# Budget: where the probe curves flatten\n\nMade by `{command}` (modhub {code}).\n\n"
           f"Rule (`modhub/bench/budget.py`): gain over the last third (smoothed score at N minus at the logged step "
           f"nearest 2N/3; each point smoothed with its neighbours) below {curves[0].threshold:g} points at N and at "
           "every later step. Scores are D4RL-normalised, 10-episode curve points on the evaluation environment.\n"]
    for c in curves:
        out.append(f"\n## {c.name}\n\n| step | score | smoothed | gain over last third | flat |\n"
                   "|---|---|---|---|---|\n")
        for r in c.rows:
            gain = "-" if r.gain is None else f"{r.gain:+.1f}"
            flat = "-" if r.flat is None else "yes" if r.flat else "no"
            out.append(f"| {r.step} | {r.score:.1f} | {r.smoothed:.1f} | {gain} | {flat} |\n")
        last = c.rows[-1].step if c.rows else 0
        out.append(f"\nBudget: **{c.budget}** steps.\n" if c.budget is not None else
                   f"\nBudget: none yet: the curve still gains at its last point (step {last}); run it longer.\n")
    chosen = combined_budget(curves)
    out.append(f"\n## Chosen\n\n**{chosen}** steps (the largest of the curves' budgets).\n" if chosen is not None
               else "\n## Chosen\n\nNone yet: not every curve has flattened.\n")
    return "".join(out)


def probe_budget(sources: Sequence[str], *, home: str | os.PathLike[str] | None = None,
                 threshold: float = GAIN) -> list[Flattening]:
    """Read each source's curve (:func:`read_curve`) and apply the rule."""
    from modhub.hub import Hub

    curves: list[Flattening] = []
    hub: Any = None
    try:
        for src in sources:
            if not Path(src).exists() and hub is None:
                hub = Hub(home=home)
            name, points = read_curve(src, hub=hub)
            if not points:
                raise NotFound(f"{src}: holds no learning-curve points (train with --eval-every)")
            curves.append(flattening(points, name=name, threshold=threshold))
    finally:
        if hub is not None:
            hub.close()
    return curves


__all__ = ["GAIN", "CurveRow", "Flattening", "budget_markdown", "combined_budget", "flattening", "mean_curve",
           "metrics_curve", "probe_budget", "read_curve"]
