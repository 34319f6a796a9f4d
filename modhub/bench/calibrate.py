"""Calibrate the composer's distribution thresholds on real cross-dataset pairs.

The composer's coverage, MMD and Fréchet thresholds (:class:`modhub.compose.checks.Thresholds`)
must separate "trained on the distribution this policy acts in" from "trained elsewhere". This
module measures every ordered pair of D4RL-style datasets made by :mod:`modhub.behaviour.collect`
(same recipe with two seeds: *aligned*; different levels: *shifted*), from their sketches exactly
as the composer sees them, and writes the table with the thresholds' verdict on each pair to
``bench/results/calibration.md``. The defaults in ``Thresholds`` are read off that table
(see :data:`CALIBRATION_RULE`); rerun the command after changing behaviour policies.

Score degradation (the ground truth) comes from trained policies: ``modhub bench paper``'s
cross-dataset matrix reports how well the verdict predicts it.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from modhub.compose.checks import Status, Thresholds, distribution_metrics, env_check
from modhub.data.dataset import OfflineDataset
from modhub.data.sketch import DatasetSketch
from modhub.errors import NotFound

CALIBRATION_RULE = (
    "coverage PASS >= coverage_pass: an aligned pair (same recipe, other seed) lands near the 95% "
    "nearest-neighbour radius quantile by construction, and the margin absorbs sketch sampling noise; "
    "coverage FAIL < coverage_warn: set so that guidance from random data on SAC data, and from one SAC level "
    "on another it does not contain, fails; MMD and Fréchet warnings sit between the aligned pairs' values and "
    "the shifted pairs' (ranges in the summary below)"
)


class PairMetrics(BaseModel):
    guidance_data: str
    diffusion_data: str
    relation: str
    frechet_per_dim: float
    mmd: float
    coverage: float
    verdict: str
    #: the composer's env check on the two datasets' environments: FAIL refuses the pair whatever the metrics say
    env: str = Status.PASS.value


class Calibration(BaseModel):
    datasets: dict[str, dict[str, float]]
    env_ids: dict[str, str] = {}
    pairs: list[PairMetrics]
    thresholds: dict[str, float | str | int]
    rule: str
    size: int
    seconds: float


def _verdict(m: dict[str, float], th: Thresholds) -> str:
    if m["coverage"] < th.coverage_warn:
        return Status.FAIL.value
    if m["coverage"] < th.coverage_pass or m["mmd"] > th.mmd_warn or m["frechet_per_dim"] > th.frechet_per_dim_warn:
        return Status.WARN.value
    return Status.PASS.value


def shipped_dataset(name: str, size: int, seed: int) -> OfflineDataset:
    """Roll out the shipped behaviour policy of ``name``: the goal-reaching ant for ``antmaze-*``, else SAC."""
    from modhub.behaviour import data_recipe

    dataset: OfflineDataset = data_recipe(name).make_dataset(name, size, seed)
    return dataset


def calibrate(names: Sequence[str], *, size: int = 20_000, seeds: Sequence[int] = (0, 1),
              make: Callable[[str, int, int], OfflineDataset] | None = None,
              thresholds: Thresholds | None = None, progress: Callable[[str], None] | None = None) -> Calibration:
    """Measure all ordered pairs among ``names`` × ``seeds`` (datasets without a shipped policy are skipped).

    ``make(name, size, seed)`` defaults to :func:`shipped_dataset`.
    Medium-replay is one fixed buffer whatever the seed, so it appears once.
    """
    make = make or shipped_dataset
    th = thresholds or Thresholds()
    t0 = time.perf_counter()
    sketches: dict[str, DatasetSketch] = {}
    stats: dict[str, dict[str, float]] = {}
    env_ids: dict[str, str] = {}
    for name in names:
        for seed in seeds:
            if name.endswith("medium-replay") and seed != seeds[0]:
                continue
            key = f"{name}@seed{seed}"
            try:
                ds = make(name, size, seed)
            except NotFound as exc:
                if progress:
                    progress(f"skip {key}: {exc}")
                break
            sketches[key] = DatasetSketch.from_dataset(ds)
            env_ids[key] = ds.env_id
            rs = ds.return_stats()
            stats[key] = {"size": float(len(ds)), "episodes": float(ds.num_episodes),
                          "return_mean": float(rs.get("return_mean") or np.nan)}
            if progress:
                progress(f"{key}: {len(ds)} transitions, return {stats[key]['return_mean']:.1f}")
    pairs: list[PairMetrics] = []
    for g, d in itertools.permutations(sketches, 2):
        m = distribution_metrics(sketches[g], sketches[d], max_points=th.max_points,
                                 coverage_quantile=th.coverage_quantile)
        relation = "aligned" if g.split("@")[0] == d.split("@")[0] else "shifted"
        pairs.append(PairMetrics(guidance_data=g, diffusion_data=d, relation=relation,
                                 frechet_per_dim=m["frechet_per_dim"], mmd=m["mmd"], coverage=m["coverage"],
                                 verdict=_verdict(m, th), env=env_check(env_ids[g], env_ids[d]).status.value))
    keep = ("coverage_pass", "coverage_warn", "coverage_quantile", "frechet_per_dim_warn", "mmd_warn", "max_points")
    return Calibration(datasets=stats, env_ids=env_ids, pairs=pairs, thresholds={k: getattr(th, k) for k in keep},
                       rule=CALIBRATION_RULE, size=size, seconds=time.perf_counter() - t0)


def to_markdown(cal: Calibration, command: str) -> str:
    lines = [f"# Composer threshold calibration\n\nMade by `{command}` ({cal.seconds:.0f} s).\n",
             f"Rule: {cal.rule}.\n", "Thresholds: " + ", ".join(f"`{k}={v}`" for k, v in cal.thresholds.items()) + "\n",
             "## Datasets\n", "| dataset | transitions | episodes | mean return |", "|---|---|---|---|"]
    lines += [f"| {k} | {int(v['size'])} | {int(v['episodes'])} | {v['return_mean']:.1f} |"
              for k, v in cal.datasets.items()]
    lines += ["\n## Pairs (guidance trained on the first, diffusion model on the second)\n",
              "The verdict is the distribution thresholds' alone; the env column is the composer's env check, "
              "which refuses a pair from another environment (another maze) whatever the metrics say.\n",
              "| guidance data | diffusion data | relation | coverage | MMD² | Fréchet/dim | verdict | env |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {p.guidance_data} | {p.diffusion_data} | {p.relation} | {p.coverage:.3f} | {p.mmd:.4f} | "
              f"{p.frechet_per_dim:.3f} | {p.verdict} | {p.env} |" for p in cal.pairs]
    lines.append("\n## Summary\n")
    for relation in ("aligned", "shifted"):
        group = [p for p in cal.pairs if p.relation == relation]
        if not group:
            continue
        counts = {v: sum(p.verdict == v for p in group) for v in ("PASS", "WARN", "FAIL")}
        lines.append(f"- {relation} pairs: {len(group)}; coverage {min(p.coverage for p in group):.3f}-"
                     f"{max(p.coverage for p in group):.3f}, MMD² {min(p.mmd for p in group):.4f}-"
                     f"{max(p.mmd for p in group):.4f}, Fréchet/dim {min(p.frechet_per_dim for p in group):.3f}-"
                     f"{max(p.frechet_per_dim for p in group):.3f}; verdicts {counts}; refused by the env check: "
                     f"{sum(p.env == Status.FAIL.value for p in group)}")
    return "\n".join(lines) + "\n"


def write_calibration(cal: Calibration, out: str | Path, command: str) -> Path:
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_markdown(cal, command), encoding="utf-8")
    path.with_suffix(".json").write_text(cal.model_dump_json(indent=1), encoding="utf-8")
    return path
