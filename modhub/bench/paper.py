"""``modhub bench paper``: the GFDT paper's tables 3-7, section 5 and figure 2, measured on our own datasets.

Why a sweep underneath: every number here comes from artifacts trained and evaluated through the
hub by :mod:`modhub.bench.sweep` (one task graph, guidance trained once per dataset and seed, every
finished task skipped on a rerun), so an interrupted ``bench paper`` resumes, and a reader can rerun
the exact command written at the top of each file. Nothing is hard-coded; the paper's claims are
quoted beside our measurements only as the statements being tested.

Reporting rules (what is "honest" here):

- **Last checkpoint over a fixed budget.** Every model is the artifact at the end of its
  ``steps``; no checkpoint or hyperparameter is picked by its evaluation score.
- **Seeds.** Each cell is trained with every seed of the preset (at least 3 for ``small`` and
  ``full``); a cell's score is the mean D4RL-normalised score of the final evaluation's episodes
  (episode seeds 0, 1, ...). Tables give the mean over training seeds and a 95 % Student-t interval
  over those seeds (mean ± t·s/√n; with n = 3, t = 4.30): it is wide because three seeds say little.
- **Evaluation environment.** Learning curves (Table 5, Figure 2) are rolled out on the evaluation
  environment during training, with other episode seeds (10000, ...) than the final scores; they
  are measurements, never used to choose anything, and are labelled as such.

Presets: ``mid`` (issue 16 part 2: Hopper and Walker2d, medium and medium-replay, plus
hopper-medium-expert, D4RL-size datasets, width 256, the published settings of issue 16 part 1
(per-task clipping, constant lr, EDP raw rewards, IDQL batch 512 and return-range rewards, each
recipe's own batch), 3 seeds; cells DQL joint / GFDT (stage-1 TD guidance and IQL guidance) / BC /
GAI / Unfreeze, EDP joint / GFDT, and IDQL joint with the DGID/IGDD swaps on hopper-medium only; curves
every 10k steps over 10 episodes, final score over 20; the sweep runs hopper-medium's cells first,
then hopper-medium-replay, walker2d-medium, walker2d-medium-replay, hopper-medium-expert, and the
cross-dataset cells last. Its ``steps`` = 100k is the budget probe's measurement: the DQL joint seed
on hopper-medium flattens from 100k, ``bench/results/paper-mid/budget.md``; a cell whose own curve
still gains there is extended, not cut; ``budget-check.md`` says which. Its stage-1 guidance trains
200k steps, the reference code's stage-1 budget: at 100k the TD critics' mean Q had settled but their
ranking of a state's candidates had not (``budget.md``, "Guidance budget")); ``small``
(Hopper, medium and medium-replay, 50k transitions, width 128, 3000 steps, 3 seeds; expert and random
data made only to pretrain cross-dataset guidance: 84 diffusion training runs. Sized from the first
run's measured task times, about 1.3 s of one core per diffusion step summed over the grid, to about
an hour with ``--workers 2``); ``full`` (three environments × four levels at D4RL size, the published
widths, 1M steps; for big machines);
``adroit`` (Table 8: default DQL on the four expert Adroit tasks at guidance weights η = 0 (its BC
mode), 0.05, 0.1 and 1, the published 1M steps; D4RL's Adroit data cannot be made here, so its
dataset tasks take the files a user imported, :meth:`modhub.hub.Hub.imported_dataset`);
``micro`` (hidden, for tests: tiny everything, numbers meaningless).

GAI (BC training, guidance only at inference) has no training run of its own for DQL and EDP: their gai
run trains their bc model weight for weight (:attr:`modhub.algos.base.GuidedDiffusion.gai_is_bc`), so a
GAI cell is an evaluation of the same seed's BC model composed with that seed's guidance under the
recipe's own selection rule (the sweep's ``gai`` cells). It costs a table column its evaluations only,
and its learning curve is not drawn: the BC run's curve is BC's.

The small preset shortens the policies' EMA window with its budget. The published schedules hold
the EMA copy (which is what acts) at its initial weights for 1000 steps and then average over
about 1000 steps (DQL/EDP: 0.995 every 5 steps; IDQL: 0.999 every step); at a few thousand steps
that evaluates a policy that is still mostly its initialisation (at 1200 steps, the first small
run's budget, DQL's acting copy was 82 % initial weights). ``small`` uses 0.99 every step from
step 0, a 100-step window; ``full`` keeps the published schedules. (BC still scored highest at
3000 steps with the short window: the window was not the reason guided modes trailed.)
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from modhub.algos.recipes import recipes
from modhub.bench.budget import GAIN, flattening, mean_curve
from modhub.bench.sweep import (
    Cell,
    EtaSweep,
    Plan,
    RunProgress,
    SweepConfig,
    SweepReport,
    cell_results,
    parse_config,
    plan,
    read_record,
    run_sweep,
    runs_under_way,
)
from modhub.config import FrozenConfig, code_version
from modhub.errors import ConfigError, MissingDependency
from modhub.training.run import short_budget_ema

MODE_COLUMNS: tuple[tuple[str, str], ...] = (("joint", "Baseline (joint)"), ("gfdt", "GFDT"), ("gai", "GAI"),
                                             ("bc", "BC"), ("unfreeze", "Unfreeze"))
#: columns of guided cells trained with another guidance recipe (``SweepConfig.extra_guided``), shown when planned
EXTRA_COLUMNS: tuple[tuple[str, str], ...] = (("gfdt-iql", "GFDT (IQL guidance)"), ("gfdt-td", "GFDT (TD guidance)"))
DROP = 0.10  # section 5: "score dropped by more than 10 %"
REACH = 0.95  # Table 5: steps to reach 95 % of the baseline's final score


class PaperPreset(FrozenConfig):
    """Everything a preset decides; the sweep and the measurements are derived from it."""

    name: str
    envs: tuple[str, ...]
    datasets: tuple[str, ...]
    dataset_size: int | None
    seeds: tuple[int, ...]
    guidance_steps: int = Field(ge=1)
    steps: int = Field(ge=1)
    hidden: int | None = None
    batch_size: int = 256
    eval_every: int = Field(ge=1)
    curve_episodes: int = Field(3, ge=1)
    final_episodes: int = Field(10, ge=1)
    widths: tuple[int, ...] = (128, 256, 512)
    width_target_s: float = Field(1.0, ge=0.0, description="Table 6: aim for each timed repeat to last this long")
    width_repeats: int = Field(3, ge=1)
    cross: bool = True
    swaps: bool = Field(True, description="the DGID/IGDD plug-and-play cells (they need IDQL joint in the grid)")
    cross_guidance_datasets: tuple[str, ...] = ()  # levels made only to pretrain cross-dataset guidance
    train_overrides: dict[str, Any] = Field(default_factory=dict)  # recipe keys for every diffusion run
    members: bool = Field(False, description="train the seeds of a cell as one stacked members run (the sweep's "
                                             "members; changes the task keys, so a campaign under way keeps it off)")
    train_batch_size: int | None = Field(None, description="diffusion runs' batch; None: batch_size, or with "
                                                           "published_batch each recipe's own (IDQL 512)")
    published_batch: bool = False
    modes: dict[str, tuple[str, ...]] | None = Field(None, description="algo -> modes (None: DQL/EDP every "
                                                                       "mode, IDQL joint)")
    extra_guided: tuple[dict[str, str], ...] = ()  # SweepConfig.extra_guided entries
    dataset_order: tuple[str, ...] | None = None  # SweepConfig.dataset_order: which datasets, in run order
    only_on: dict[str, tuple[str, ...]] = Field(default_factory=dict)  # SweepConfig.only_on
    budget_note: str = ""  # how the budget was chosen (printed beside every table)
    eta_sweep: dict[str, Any] | None = None  # SweepConfig.eta_sweep (Table 8): {algo, mode, etas}


#: a 100-step EMA window for budgets of a few thousand steps (see the module docstring)
SHORT_BUDGET_EMA: dict[str, Any] = short_budget_ema(100)

PRESETS: dict[str, PaperPreset] = {
    "small": PaperPreset(name="small", envs=("hopper",), datasets=("medium", "medium-replay"), dataset_size=50_000,
                         seeds=(0, 1, 2), guidance_steps=3000, steps=3000, hidden=128, eval_every=500,
                         curve_episodes=2, final_episodes=10, cross_guidance_datasets=("expert", "random"),
                         train_overrides=SHORT_BUDGET_EMA),
    "full": PaperPreset(name="full", envs=("hopper", "halfcheetah", "walker2d"),
                        datasets=("medium", "medium-replay", "medium-expert", "expert"), dataset_size=None,
                        seeds=(0, 1, 2), guidance_steps=1_000_000, steps=1_000_000, hidden=None, eval_every=20_000,
                        curve_episodes=10, final_episodes=10),
    # Issue 16 part 2: Hopper and Walker2d at D4RL size, published settings (issue 16 part 1), width 256.
    # Budget 100k steps, measured: the budget probe's DQL joint seed on hopper-medium (curve every 10k, 10
    # episodes) gains less than 3 points over its last third from 100k to 120k (`modhub bench budget`,
    # bench/results/paper-mid/budget.md). GFDT's curve is the campaign's own 3-seed GFDT cell: if a cell
    # still gains at 100k (`bench budget` on its run folder), raising `steps` continues it from its last
    # checkpoint (the sweep keeps run folders), so a longer budget never retrains the first 100k.
    # Guidance 200k (raised from 100k in the fifteenth session, while the TD members were at 80k, which the
    # 200k task continues: `sweep.abandoned_run`): the reference code's stage 1, and 100k critics ranked EDP's
    # candidates far worse than a 300k one (budget.md, "Guidance budget").
    "mid": PaperPreset(name="mid", envs=("hopper", "walker2d"), datasets=("medium", "medium-replay", "medium-expert"),
                       dataset_size=None, seeds=(0, 1, 2), guidance_steps=200_000, steps=100_000, hidden=256,
                       eval_every=10_000, curve_episodes=10, final_episodes=20, published_batch=True,
                       modes={"dql": ("joint", "gfdt", "bc", "gai", "unfreeze"), "edp": ("joint", "gfdt"),
                              "idql": ("joint",)},
                       extra_guided=({"algo": "dql", "mode": "gfdt", "guidance": "iql"},),
                       dataset_order=("hopper-medium", "hopper-medium-replay", "walker2d-medium",
                                      "walker2d-medium-replay", "hopper-medium-expert"),
                       only_on={"idql": ("hopper-medium",), "dgid": ("hopper-medium",), "igdd": ("hopper-medium",)},
                       budget_note="Budget 100k steps: where the budget probe's DQL joint curve (hopper-medium, "
                                   "seed 0, every 10k) flattens, bench/results/paper-mid/budget.md; a cell whose "
                                   "curve still gains there is extended by continuation. Guidance 200k: the "
                                   "reference code's stage 1 (100k critics ranked candidates worse, budget.md).",
                       members=True),  # issue 12: a cell's 3 seeds as one stacked run (on from the campaign's start)
    # Issue 13: the paper's AntMaze rows (Tables 3 and 4) on the mazes this machine can afford, data made
    # here by the shipped goal-reaching ant (`modhub data make antmaze-umaze`), each recipe's AntMaze
    # settings (modhub.algos.domains). Budget 100k steps: PROVISIONAL (the references train 1M); the
    # learning check on antmaze-umaze sets it, as the mid probe does for locomotion: a curve point every
    # 10k steps (10 episodes of at most 700 steps: small next to 10k training steps). It starts short
    # because the sweep extends a finished run by continuation (a longer `steps` trains only the new
    # steps) but cannot shorten one; a 3-seed DQL joint step on umaze took 0.4-0.65 s of wall time while
    # four processes shared this machine's two cores (bench/campaign/README.md): 200k steps were ~30 h a cell.
    "antmaze": PaperPreset(name="antmaze", envs=("antmaze",), datasets=("umaze", "umaze-diverse"),
                           dataset_size=None, seeds=(0, 1, 2), guidance_steps=100_000, steps=100_000, hidden=256,
                           eval_every=10_000, curve_episodes=10, final_episodes=50, published_batch=True,
                           modes={"dql": ("joint", "gfdt", "bc", "gai"), "edp": ("joint", "gfdt")}, swaps=False,
                           # umaze's cells first (the learning check: DQL joint, its TD guidance, GFDT, BC),
                           # then umaze-diverse's; the same tasks and keys as without an order
                           dataset_order=("antmaze-umaze", "antmaze-umaze-diverse"),
                           budget_note="Budget 100k steps: provisional, until the umaze learning check (DQL joint "
                                       "and GFDT against BC) shows where the success rate flattens; a cell "
                                       "still gaining at 100k is extended by continuation.",
                           members=True),
    # Issue 13: the paper's Table 8, default DQL on expert Adroit at guidance weights 0 (BC), 0.05, 0.1, 1.
    # Adroit data cannot be made here (modhub.hub.data.adroit_make_message): import D4RL's files first
    # (`modhub data import pen-expert-v1.hdf5`, ...); the dataset tasks take those imports. DQL's published
    # budget (main.py: 1000 epochs x 1000 steps) and each recipe's Adroit settings (DQL z-scored rewards).
    "adroit": PaperPreset(name="adroit", envs=("pen", "door", "hammer", "relocate"), datasets=("expert",),
                          dataset_size=None, seeds=(0, 1, 2), guidance_steps=1_000_000, steps=1_000_000, hidden=256,
                          eval_every=50_000, curve_episodes=10, final_episodes=20, published_batch=True,
                          modes={"dql": ("bc",)}, eta_sweep={"algo": "dql", "mode": "joint", "etas": [0.05, 0.1, 1.0]},
                          cross=False, swaps=False, members=True,
                          budget_note="Budget 1M steps: DQL's published one (main.py, 1000 epochs of 1000 steps)."),
    # micro's medium-replay needs several complete episodes with different returns: IDQL scales its rewards by
    # 1000 / (max − min episode return), and 400 transitions of the replay buffer held one episode
    "micro": PaperPreset(name="micro", envs=("hopper",), datasets=("medium", "medium-replay"), dataset_size=1000,
                         seeds=(0, 1), guidance_steps=4, steps=4, hidden=8, batch_size=16, eval_every=2,
                         curve_episodes=1, final_episodes=1, widths=(8, 16), width_target_s=0.0, width_repeats=1),
}


def get_preset(name: str) -> PaperPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}") from None


def sweep_config(preset: PaperPreset) -> SweepConfig:
    """The sweep behind the tables: DQL and EDP in every mode, IDQL joint, the two swaps, the cross matrix."""
    modes = [m for m, _ in MODE_COLUMNS]
    algos = ({a: list(ms) for a, ms in preset.modes.items()} if preset.modes is not None
             else {"dql": modes, "edp": modes, "idql": ["joint"]})
    train_batch = preset.train_batch_size or (None if preset.published_batch else preset.batch_size)
    extra: dict[str, Any] = {}
    if preset.extra_guided:
        extra["extra_guided"] = [dict(x) for x in preset.extra_guided]
    if preset.dataset_order is not None:
        extra["dataset_order"] = list(preset.dataset_order)
    if preset.only_on:
        extra["only_on"] = {k: list(v) for k, v in preset.only_on.items()}
    return parse_config({
        "name": f"paper-{preset.name}", "envs": list(preset.envs), "datasets": list(preset.datasets),
        "dataset_size": preset.dataset_size, "seeds": list(preset.seeds), "algos": algos, **extra,
        "guidance": {"steps": preset.guidance_steps, "hidden": preset.hidden, "batch_size": preset.batch_size},
        "train": {"steps": preset.steps, "hidden": preset.hidden, "batch_size": train_batch,
                  "eval_every": preset.eval_every, "eval_episodes": preset.curve_episodes,
                  "eval_envs": min(preset.curve_episodes, 5), "overrides": dict(preset.train_overrides)},
        "eval": {"episodes": preset.final_episodes, "num_envs": min(preset.final_episodes, 5)},
        "swaps": [{"name": "dgid", "guidance": {"algo": "dql", "mode": "joint"},
                   "diffusion": {"algo": "idql", "mode": "joint"}},
                  {"name": "igdd", "guidance": {"algo": "idql", "mode": "joint"},
                   "diffusion": {"algo": "dql", "mode": "joint"}}] if preset.swaps else [],
        **({"cross": {"algo": "dql", "mode": "gfdt", "guidance_datasets": list(preset.cross_guidance_datasets)}}
           if preset.cross and len(preset.datasets) + len(preset.cross_guidance_datasets) > 1 else {}),
        **({"members": True} if preset.members else {}),
        **({"eta_sweep": dict(preset.eta_sweep)} if preset.eta_sweep is not None else {}),
    }, source=f"paper preset {preset.name}")


# ---------------------------------------------------------------------------------------------- statistics
def _t_cdf(t: float, df: int) -> float:
    """Student-t CDF by Simpson integration of the density (no scipy needed; exact to ~1e-9 here)."""
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    n = 4000
    h = abs(t) / n
    xs = np.linspace(0.0, abs(t), n + 1)
    ys = c * (1.0 + xs * xs / df) ** (-(df + 1) / 2)
    area = h / 3 * (ys[0] + ys[-1] + 4 * ys[1:-1:2].sum() + 2 * ys[2:-1:2].sum())
    return 0.5 + math.copysign(float(area), t)


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on :func:`_t_cdf`)."""
    if not 0.5 <= p < 1.0 or df < 1:
        raise ConfigError(f"t_quantile needs 0.5 <= p < 1 and df >= 1, got p={p}, df={df}")
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(80):
        mid = (lo + hi) / 2
        if _t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


@dataclass(frozen=True)
class SeedStat:
    """Mean over training seeds and the 95 % t-interval half-width (None with a single seed)."""

    mean: float
    half: float | None
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> SeedStat | None:
        x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
        if x.size == 0:
            return None
        half = t_quantile(0.975, x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size) if x.size > 1 else None
        return cls(float(x.mean()), half, int(x.size))

    def fmt(self, digits: int = 1) -> str:
        ci = f" ± {self.half:.{digits}f}" if self.half is not None else ""
        return f"{self.mean:.{digits}f}{ci} (n={self.n})"


def auc(scores: Sequence[float], labels: Sequence[bool]) -> float | None:
    """Area under the ROC curve of ``scores`` for ``labels`` (Mann-Whitney U / (P·N), ties count ½).

    None when one class is absent: then no ranking can be judged.
    """
    if len(scores) != len(labels):
        raise ConfigError(f"auc: {len(scores)} scores but {len(labels)} labels")
    pos = [s for s, y in zip(scores, labels, strict=True) if y]
    neg = [s for s, y in zip(scores, labels, strict=True) if not y]
    if not pos or not neg:
        return None
    wins = sum(1.0 if p > q else 0.5 if p == q else 0.0 for p in pos for q in neg)
    return wins / (len(pos) * len(neg))


def steps_to_reach(points: Sequence[Mapping[str, float]], threshold: float, key: str = "eval/score") -> int | None:
    """The first logged step whose curve value reaches ``threshold`` (None: never within the budget)."""
    for p in sorted(points, key=lambda q: q["step"]):
        v = p.get(key)
        if v is not None and v >= threshold:
            return int(p["step"])
    return None


# ---------------------------------------------------------------------------------------------- results
@dataclass
class Results:
    """The sweep's finished cells, indexed the way the tables read them."""

    cells: list[tuple[Cell, dict[str, Any], dict[str, Any]]]
    missing: list[str] = field(default_factory=list)
    planned: set[tuple[str, str]] = field(default_factory=set)  # (algo, mode) of every planned grid cell

    def columns(self, algo: str) -> tuple[tuple[str, str], ...]:
        """The mode columns of ``algo``'s table: the planned standard modes (all, when nothing says what is
        planned), plus planned extra-guidance cells. A column of a mode the preset never trains would read
        as cells not run yet."""
        standard = tuple(c for c in MODE_COLUMNS if not self.planned or (algo, c[0]) in self.planned)
        return standard + tuple(c for c in EXTRA_COLUMNS if (algo, c[0]) in self.planned)

    def grid(self, dataset: str, algo: str, mode: str) -> list[tuple[Cell, dict[str, Any], dict[str, Any]]]:
        return [c for c in self.cells if c[0].kind == "grid" and (c[0].dataset, c[0].algo, c[0].mode)
                == (dataset, algo, mode)]

    def swap(self, dataset: str, name: str) -> list[tuple[Cell, dict[str, Any], dict[str, Any]]]:
        return [c for c in self.cells if c[0].kind == "swap" and (c[0].dataset, c[0].swap) == (dataset, name)]

    def cross(self) -> list[tuple[Cell, dict[str, Any], dict[str, Any]]]:
        return [c for c in self.cells if c[0].kind == "cross"]

    def datasets(self) -> list[str]:
        return list(dict.fromkeys(c[0].dataset for c in self.cells))

    def scores(self, rows: Iterable[tuple[Cell, dict[str, Any], dict[str, Any]]]) -> dict[int, float]:
        return {c.seed: ev["score"] for c, ev, _ in rows if ev.get("score") is not None}


def collect(p: Plan, home: str | os.PathLike[str]) -> Results:
    out = Results(cells=[], planned={(c.algo, c.mode) for c in p.cells if c.kind == "grid"})
    for cell, ev, diff in cell_results(p, home):
        if ev is None or diff is None:
            out.missing.append(f"{cell.kind} {cell.dataset} {cell.algo} {cell.mode} s{cell.seed}")
        else:
            out.cells.append((cell, ev, diff))
    return out


# ---------------------------------------------------------------------------------------------- tables
def _md(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _fmt(stat: SeedStat | None, digits: int = 1) -> str:
    return stat.fmt(digits) if stat is not None else "-"


def _avg_over_datasets(per_dataset: Sequence[Mapping[int, float]]) -> SeedStat | None:
    """Average over datasets per seed (seeds present in every dataset), then the interval over seeds."""
    if not per_dataset:
        return None
    seeds = set.intersection(*(set(d) for d in per_dataset))
    return SeedStat.of(float(np.mean([d[s] for d in per_dataset])) for s in sorted(seeds))


def cells_table(p: Plan, home: str | os.PathLike[str]) -> str:
    """Any sweep's cells as one Markdown table: mean score over seeds with its 95 % interval, the
    per-seed scores, and training speed (what ``modhub sweep --table`` writes)."""
    res = collect(p, home)
    groups = _group(res.cells, lambda c: (c[0].kind, c[0].dataset, c[0].algo, c[0].mode, c[0].swap,
                                          c[0].guidance_dataset))
    rows = []
    for (kind, ds, algo, mode, swap, g_ds), cells in groups.items():
        label = swap or f"{algo} {mode}" + (f" (guidance from {g_ds})" if g_ds else "")
        per_seed = res.scores(cells)
        speeds = [d["metrics"].get("steps_per_s") for _, _, d in cells if d.get("metrics")]
        rows.append([kind, ds, label, _fmt(SeedStat.of(per_seed.values())),
                     ", ".join(f"s{k}: {v:.1f}" for k, v in sorted(per_seed.items())),
                     _num(float(np.mean([x for x in speeds if x is not None]))) if any(speeds) else "-"])
    out = _md(["cell", "dataset", "what", "score (mean ± 95 % CI)", "per seed", "train steps/s"], rows)
    if res.missing:
        out += f"\n{len(res.missing)} cells unfinished: {', '.join(res.missing)}\n"
    return out


def table_modes(res: Results, algo: str) -> tuple[str, list[str]]:
    """Tables 3/4: one row per dataset, a column per mode, the average row, and GFDT − baseline (paired)."""
    columns = res.columns(algo)
    header = ["dataset", *(label for _, label in columns), "GFDT − baseline (paired)"]
    rows: list[list[str]] = []
    per_mode: dict[str, list[dict[int, float]]] = {m: [] for m, _ in columns}
    wins = comparable = 0
    gai_vs_gfdt: list[tuple[str, SeedStat]] = []
    over_bc: list[str] = []  # issue 13's learning check: does guidance beat BC-diffusion on the same data?
    for ds in res.datasets():
        s = {m: res.scores(res.grid(ds, algo, m)) for m, _ in columns}
        for m in per_mode:
            if s[m]:
                per_mode[m].append(s[m])
        gfdt, joint = s.get("gfdt", {}), s.get("joint", {})
        diff = _paired(gfdt, joint)
        if diff is not None:
            comparable += 1
            wins += int(diff.mean > 1e-9)  # a tie (identical scores) is not a win
        gai = _paired(s.get("gai", {}), gfdt)
        if gai is not None:
            gai_vs_gfdt.append((ds, gai))
        lifts = [f"{m} {d.fmt()}" for m in ("joint", "gfdt") if (d := _paired(s.get(m, {}), s.get("bc", {})))]
        if lifts:
            over_bc.append(f"{ds}: " + ", ".join(lifts))
        rows.append([ds, *(_fmt(SeedStat.of(s[m].values())) for m, _ in columns), _fmt(diff)])
    avg = {m: _avg_over_datasets(v) for m, v in per_mode.items()}
    rows.append(["**average**", *(_fmt(avg[m]) for m, _ in columns), ""])
    findings = [f"GFDT's mean is above the joint baseline's on {wins} of {comparable} datasets "
                f"(paper, {algo.upper()}: GFDT above baseline on {'11/12' if algo == 'dql' else '8/12'} MuJoCo "
                "datasets)."]
    g, j = avg.get("gfdt"), avg.get("joint")
    if g is not None and j is not None and g.half is not None and j.half is not None:
        overlap = abs(g.mean - j.mean) <= g.half + j.half
        findings.append(f"Average: GFDT {g.mean:.1f} vs baseline {j.mean:.1f}; the intervals "
                        f"{'overlap: the difference is not resolved by these seeds' if overlap else 'do not overlap'}.")
    if over_bc:
        findings.append("Guided training against BC-diffusion, paired over seeds (mode − BC): " + "; ".join(over_bc)
                        + ".")
    if gai_vs_gfdt:  # the paper's ablation: guidance only at inference against guidance in training
        below = sum(int(d.mean < -1e-9) for _, d in gai_vs_gfdt)
        findings.append(f"GAI's mean is below GFDT's on {below} of {len(gai_vs_gfdt)} datasets (paper, "
                        f"{algo.upper()}: below on 12/12 MuJoCo datasets); GAI − GFDT paired over seeds: "
                        + "; ".join(f"{ds} {d.fmt()}" for ds, d in gai_vs_gfdt) + ".")
    return _md(header, rows), findings


def _paired(a: Mapping[int, float], b: Mapping[int, float]) -> SeedStat | None:
    """a − b over the seeds both have (None when they share none)."""
    return SeedStat.of(a[k] - b[k] for k in sorted(set(a) & set(b)))


def table_eta(res: Results, sweep: EtaSweep) -> tuple[str, list[str]]:
    """Table 8: one row per guidance weight (η = 0 is the algorithm's BC mode), one column per dataset."""
    datasets = res.datasets()
    rows_of = [("η = 0 (BC)", "bc"), *((f"η = {eta:g}", sweep.label(eta)) for eta in sweep.etas)]
    per_row = {mode: {ds: res.scores(res.grid(ds, sweep.algo, mode)) for ds in datasets} for _, mode in rows_of}
    rows = [[label, *(_fmt(SeedStat.of(per_row[mode][ds].values())) for ds in datasets)] for label, mode in rows_of]
    findings: list[str] = []
    for ds in datasets:
        bc = per_row["bc"][ds]
        for eta in sweep.etas:
            guided = per_row[sweep.label(eta)][ds]
            both = sorted(set(bc) & set(guided))
            diff = SeedStat.of(guided[k] - bc[k] for k in both)
            if diff is not None:
                findings.append(f"{ds}, η = {eta:g} − BC (paired over seeds {both}): {diff.fmt()}.")
    findings.append("Paper (Table 8, expert Adroit; relocate / pen / hammer / door): BC 105.9 / 144.8 / 129.3 / "
                    "105.9; η = 0.05 and 0.1 within 1 point of BC except pen (141.9, 130.4); η = 1 collapses: "
                    "-0.3 / 36.7 / 0.1 / -0.1.")
    return _md(["guidance weight", *datasets], rows), findings


def table_steps(res: Results, guidance_steps: int) -> tuple[str, list[str]]:
    """Table 5: steps to reach 95 % of the joint baseline's final curve value, GFDT vs joint, per dataset and algo."""
    header = ["dataset", "algo", "baseline final (curve)", "threshold (95 %)", "joint: steps (reached)",
              "GFDT: steps (reached)", "GFDT / joint", "GFDT guidance pretraining"]
    rows: list[list[str]] = []
    ratios: list[float] = []
    for ds in res.datasets():
        for algo in ("dql", "edp"):
            joint, gfdt = res.grid(ds, algo, "joint"), res.grid(ds, algo, "gfdt")
            finals = [d["evals"][-1].get("eval/score") for _, _, d in joint if d["evals"]]
            final = SeedStat.of(f for f in finals if f is not None)
            if final is None or final.mean <= 0:
                rows.append([ds, algo, _fmt(final), "-", "-", "-", "-", f"{guidance_steps}"])
                continue
            thr = REACH * final.mean

            def reach(cells: Sequence[tuple[Cell, dict[str, Any], dict[str, Any]]], _t: float = thr) -> tuple[
                    list[int], int]:
                hits = [steps_to_reach(d["evals"], _t) for _, _, d in cells]
                return [h for h in hits if h is not None], len(hits)

            jh, jn = reach(joint)
            gh, gn = reach(gfdt)
            jm = float(np.mean(jh)) if jh else None
            gm = float(np.mean(gh)) if gh else None
            ratio = f"{100 * gm / jm:.0f} %" if jm and gm is not None and len(jh) == jn and len(gh) == gn else "-"
            if ratio != "-":
                ratios.append(gm / jm)  # type: ignore[operator]
            rows.append([ds, algo, _fmt(final), f"{thr:.1f}",
                         f"{jm:.0f} ({len(jh)}/{jn})" if jm is not None else f"not reached (0/{jn})",
                         f"{gm:.0f} ({len(gh)}/{gn})" if gm is not None else f"not reached (0/{gn})",
                         ratio, f"{guidance_steps}"])
    finding = (f"Where every seed of both reached the threshold, GFDT needed {100 * float(np.mean(ratios)):.0f} % of "
               f"the joint baseline's steps on average over {len(ratios)} dataset×algo pairs (paper: 34 % for DQL, "
               "72 % for EDP on MuJoCo)." if ratios else
               "No dataset×algo pair had every seed of both GFDT and joint reach the threshold within the budget.")
    return _md(header, rows), [finding, "Steps count diffusion training only, as in the paper; GFDT's guidance is "
                                        "pretrained once (last column) and shared by DQL and EDP."]


def table_flat(res: Results, steps: int) -> tuple[str, list[str]]:
    """Has each grid cell flattened at the budget? The budget probe's rule on the cell's mean-over-seeds curve.

    Why: a preset's budget is measured on the probe's curves (``modhub bench budget``), but every cell
    has its own curve, and a GFDT or BC cell may still climb where the joint probe had flattened. A
    cell that still gains at its last point is one to extend (raise ``steps``: the sweep continues its
    finished runs from their last checkpoint); its table entry understates it until then.
    """
    header = ["dataset", "algo", "cell", "seeds", "last step", "mean score there", "gain over last third",
              "flat at the budget", "rule's budget"]
    rows: list[list[str]] = []
    still, judged = [], 0
    for ds in res.datasets():
        for algo in recipes("diffusion"):
            for mode, label in res.columns(algo):
                curves = [d["evals"] for _, _, d in res.grid(ds, algo, mode) if d["evals"]]
                points = mean_curve(curves)
                if not points:
                    continue
                f = flattening(points, name=f"{ds} {algo} {mode}")
                last = f.rows[-1]
                flat = "-" if last.flat is None else "yes" if last.flat else "**no: extend**"
                if last.flat is not None:
                    judged += 1
                    if not last.flat:
                        still.append(f"{ds} {algo.upper()} {label}")
                rows.append([ds, algo.upper(), label, str(len(curves)), str(last.step), f"{last.score:.1f}",
                             "-" if last.gain is None else f"{last.gain:+.1f}", flat,
                             "-" if f.budget is None else str(f.budget)])
    findings = [f"Rule (`modhub/bench/budget.py`, as `modhub bench budget`): a curve has flattened at step N when its "
                f"smoothed mean over seeds gains less than {GAIN:g} points from 2N/3 to N; budget {steps} "
                "steps."]
    if judged:
        findings.append(f"{judged - len(still)} of {judged} cells are flat at their last point"
                        + (f"; still gaining: {', '.join(still)}: raise the preset's `steps` and rerun (finished runs "
                           "continue from their last checkpoint, so only the new steps are trained)." if still
                           else "."))
    return _md(header, rows), findings


def _hours_left(run: RunProgress) -> str:
    """The training steps still to run at the run's own last rate, in hours (its evaluations not counted).

    Why: a campaign is planned in sessions of a few hours; this says which tasks end within one.
    """
    if run.steps_per_s is None or run.steps_per_s <= 0:
        return "-"
    return f"{max(run.planned - run.steps, 0) / run.steps_per_s / 3600:.1f}"


def table_progress(runs: Sequence[RunProgress]) -> tuple[str, list[str]]:
    """The training tasks started but not finished (:func:`modhub.bench.sweep.runs_under_way`)."""
    header = ["task", "steps (last checkpoint)", "last curve point", "steps/s (its process)", "hours left at that rate",
              "run folder"]
    rows = [[r.label, f"{r.steps:,} / {r.planned:,}",
             f"{r.curve[1]:.1f} at {r.curve[0]:,}" if r.curve else "-",
             f"{r.steps_per_s:.2f}" if r.steps_per_s is not None else "-", _hours_left(r), r.folder.name]
            for r in runs]
    findings = [f"{len(runs)} training tasks under way (started, not finished); each resumes from its last "
                "checkpoint when the sweep is rerun." if runs else "No training task is under way.",
                "Curve points are 10-episode measurements on the evaluation environment (a members run: the mean "
                "of its seeds); steps/s is each process's own rate on a machine shared with the campaign's other "
                "jobs, not a speed figure (those are in bench/results/speed.md)."]
    return _md(header, rows), findings


def table_plug(res: Results) -> tuple[str, list[str]]:
    """Table 7: DQL, IDQL, DGID (DQL guidance + IDQL diffusion), IGDD (IDQL guidance + DQL diffusion)."""
    header = ["dataset", "DQL", "IDQL", "DGID (DQL critic + IDQL diffusion)", "IGDD (IDQL critic + DQL diffusion)"]
    rows: list[list[str]] = []
    cols: dict[str, list[dict[int, float]]] = {k: [] for k in ("dql", "idql", "dgid", "igdd")}
    for ds in res.datasets():
        s = {"dql": res.scores(res.grid(ds, "dql", "joint")), "idql": res.scores(res.grid(ds, "idql", "joint")),
             "dgid": res.scores(res.swap(ds, "dgid")), "igdd": res.scores(res.swap(ds, "igdd"))}
        for k, v in s.items():
            if v:
                cols[k].append(v)
        rows.append([ds, *(_fmt(SeedStat.of(s[k].values())) for k in cols)])
    avg = {k: _avg_over_datasets(v) for k, v in cols.items()}
    rows.append(["**average**", *(_fmt(avg[k]) for k in cols)])
    findings = ["Swapped pairs are composed at inference only (no training), each with the diffusion model's own "
                "stored inference rule (candidates, selection) and the other recipe's critic."]
    if all(avg[k] is not None for k in cols):
        best = max(("dql", "idql"), key=lambda k: avg[k].mean)  # type: ignore[union-attr]
        findings.append(f"Averages: DQL {avg['dql'].mean:.1f}, IDQL {avg['idql'].mean:.1f}, DGID "  # type: ignore[union-attr]
                        f"{avg['dgid'].mean:.1f}, IGDD {avg['igdd'].mean:.1f} (paper, MuJoCo: both swaps at or above "  # type: ignore[union-attr]
                        f"the better baseline, here {best.upper()}).")
    return _md(header, rows), findings


def _distance(alignment: Mapping[str, Any] | None, name: str) -> float | None:
    checks = (alignment or {}).get("checks") or {}
    v = (checks.get(name) or {}).get("value")
    return float(v) if isinstance(v, int | float) else None


def section5(res: Results) -> tuple[str, str, list[str]]:
    """The cross-dataset matrix with verdicts and alignment numbers, then how well they predict a >10 % drop."""
    header = ["guidance trained on", "diffusion trained on", "in-distribution GFDT", "cross GFDT", "change",
              "dropped >10 % (seeds)", "verdict", "coverage", "Fréchet/dim", "MMD²"]
    rows: list[list[str]] = []
    points: list[tuple[dict[str, float | None], bool, str]] = []
    for (g_ds, d_ds), cells in _group(res.cross(), lambda c: (c[0].guidance_dataset, c[0].dataset)).items():
        home = res.scores(res.grid(d_ds, cells[0][0].algo, cells[0][0].mode))
        cross = res.scores(cells)
        al = cells[0][2].get("alignment")
        dist = {"1 − coverage": (1 - c) if (c := _distance(al, "coverage")) is not None else None,
                "Fréchet/dim": _distance(al, "frechet_per_dim"), "MMD²": _distance(al, "mmd")}
        verdict = (al or {}).get("verdict", "-")
        dropped = []
        for seed, score in cross.items():
            if seed in home:
                lab = score < (1 - DROP) * home[seed]
                dropped.append(lab)
                points.append((dist, lab, verdict))
        h, x = SeedStat.of(home.values()), SeedStat.of(cross.values())
        change = f"{100 * (x.mean - h.mean) / abs(h.mean):+.0f} %" if h and x and h.mean else "-"
        rows.append([g_ds or "-", d_ds, _fmt(h), _fmt(x), change, f"{sum(dropped)}/{len(dropped)}", verdict,
                     _num(_distance(al, "coverage")), _num(dist["Fréchet/dim"]), _num(dist["MMD²"])])
    matrix = _md(header, rows)
    a_rows = []
    labels = [lab for _, lab, _ in points]
    for name in ("1 − coverage", "Fréchet/dim", "MMD²"):
        usable = [(d[name], lab) for d, lab, _ in points if d[name] is not None]
        a = auc([u[0] for u in usable], [u[1] for u in usable]) if usable else None  # type: ignore[misc]
        a_rows.append([name, f"{a:.2f}" if a is not None else "n/a (one class only)", str(len(usable)),
                       str(sum(u[1] for u in usable))])
    pred = [v in ("WARN", "FAIL") for _, _, v in points]
    tp = sum(p and y for p, y in zip(pred, labels, strict=True))
    fp = sum(p and not y for p, y in zip(pred, labels, strict=True))
    fn = sum(not p and y for p, y in zip(pred, labels, strict=True))
    tn = len(points) - tp - fp - fn
    a_rows.append(["verdict WARN/FAIL (as a yes/no)", f"TP {tp}, FP {fp}, FN {fn}, TN {tn}", str(len(points)),
                   str(sum(labels))])
    aucs = _md(["predictor of 'score dropped by more than 10 %'", "AUC", "points (cell × seed)", "dropped"], a_rows)
    n_drop = sum(labels)
    findings = [f"{n_drop} of {len(points)} cross-dataset (cell, seed) points dropped by more than 10 % against the "
                "same seed's in-distribution GFDT (paper: 28 of 36 models, 78 %, degraded).",
                "Alignment numbers are the composer's training-time check of the guidance against the diffusion "
                "model's dataset (the same check GFDT makes before its first step); they do not depend on the seed, "
                "so points of one cell share a score."]
    return matrix, aucs, findings


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def _group(rows: Iterable[Any], key: Callable[[Any], Any]) -> dict[Any, list[Any]]:
    out: dict[Any, list[Any]] = {}
    for r in rows:
        out.setdefault(key(r), []).append(r)
    return out


# ---------------------------------------------------------------------------------------------- Table 6
def table_params(preset: PaperPreset, log: Callable[[str], None]) -> tuple[str, list[str]]:
    """Table 6: parameters of the diffusion and guidance parts per width, and each training step's cost.

    Figures come from :mod:`modhub.bench.speed` (one source for measuring a training step): the
    DQL recipe at Hopper's dimensions (obs 11, act 3, T = 5, batch 256), joint vs GFDT (frozen
    critic), and the TD stage-1 critic GFDT pretrains; synthetic data (costs do not depend on it).
    """
    from modhub.bench.speed import SpeedConfig, build_algorithm, measure_train_case

    header = ["width", "diffusion params", "guidance params", "joint step: state MiB / activations MiB / GFLOP / "
              "steps/s", "GFDT step: same", "guidance pretraining step: same", "GFDT / joint compute (GFLOP)",
              "GFDT peak state / joint"]
    rows = []
    for w in preset.widths:
        cfg = SpeedConfig(hidden=w, batch=preset.batch_size if preset.name == "micro" else 256, dataset_size=20_000,
                          repeats=preset.width_repeats, warmup=2, target_s=preset.width_target_s, min_calls=3,
                          isolate=False, sections=("train",))
        algo = build_algorithm("dql", "joint", cfg)
        params = {k: sum(p.numel() for p in m.parameters()) for k, m in algo.modules.items()}
        diff_p, guid_p = params.get("actor", 0), params.get("critic", 0)
        total = diff_p + guid_p
        case: dict[str, dict[str, float]] = {}
        for a, mode in (("dql", "joint"), ("dql", "gfdt"), ("td", "stage1")):
            log(f"table 6: width {w}, {a} {mode}")
            recs = measure_train_case(a, mode, cfg)
            case[mode] = {r.metric: r.value for r in recs}
            case[mode]["gflop"] = float(recs[0].params["gflop_per_step"])

        def cost(m: str, _case: Mapping[str, Mapping[str, float]] = case) -> str:
            c = _case[m]
            return (f"{c['state_mb']:.2f} / {c['activations_peak_mb']:.2f} / {c['gflop']:.3f} / "
                    f"{c['train_steps_per_s']:.1f}")

        peak_gfdt = max(case["gfdt"]["state_mb"], case["stage1"]["state_mb"])
        rows.append([str(w), f"{diff_p:,} ({100 * diff_p / total:.1f} %)", f"{guid_p:,} ({100 * guid_p / total:.1f} %)",
                     cost("joint"), cost("gfdt"), cost("stage1"),
                     f"{100 * case['gfdt']['gflop'] / case['joint']['gflop']:.0f} %",
                     f"{100 * peak_gfdt / case['joint']['state_mb']:.0f} %"])
    findings = ["State = parameters, gradients, Adam moments, EMA/target copies and frozen modules (exact tensor "
                "bytes); activations = peak bytes autograd saves for backward in one step. GFDT's peak state is the "
                "larger of its two stages (pretraining the guidance, then diffusion with the guidance frozen).",
                "steps/s are single-thread figures on this machine while it ran other work; FLOPs are counted matmul "
                "FLOPs and do not depend on load."]
    return _md(header, rows), findings


# ---------------------------------------------------------------------------------------------- Figure 2
def figure2(res: Results, out: Path, command: str) -> list[Path]:
    """One PNG per dataset: the mean learning curve over seeds (band: min-max) of every trained cell."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependency(f"bench paper draws figure 2 with matplotlib ({exc}): pip install 'modhub[plot]'") \
            from None
    files = []
    for ds in res.datasets():
        algos = [a for a in recipes("diffusion") if any(c.algo == a and c.dataset == ds and c.kind == "grid"
                                                          for c, _, _ in res.cells)]
        fig, axes = plt.subplots(1, len(algos), figsize=(5 * len(algos), 4), squeeze=False)
        for ax, algo in zip(axes[0], algos, strict=True):
            for mode, label in res.columns(algo):
                cells = res.grid(ds, algo, mode)
                curves = [[(p["step"], p.get("eval/score")) for p in d["evals"]] for _, _, d in cells if d["evals"]]
                if not curves:
                    continue
                steps = sorted({s for c in curves for s, _ in c})
                table = np.array([[dict(c).get(s, np.nan) for s in steps] for c in curves], dtype=float)
                mean = np.nanmean(table, axis=0)
                ax.plot(steps, mean, label=f"{label} ({len(curves)} seeds)")
                if len(curves) > 1:
                    ax.fill_between(steps, np.nanmin(table, axis=0), np.nanmax(table, axis=0), alpha=0.15)
            ax.set_title(f"{ds}: {algo.upper()}")
            ax.set_xlabel("gradient step")
            ax.set_ylabel("normalised score (eval env, curve seeds)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.text(0.01, 0.005, command, fontsize=6, family="monospace")
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        path = out / f"fig2-{ds}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path)
    return files


# ---------------------------------------------------------------------------------------------- driver
@dataclass
class PaperReport:
    out: Path
    files: list[Path]
    sweep: dict[str, Any]
    missing: list[str]
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "files": [str(f) for f in self.files], "sweep": self.sweep,
                "missing": self.missing, "wall_s": self.wall_s}


def _header(title: str, command: str, preset: PaperPreset) -> str:
    return (f"# {title}\n\nMade by `{command}` (preset `{preset.name}`, modhub {code_version()}).\n\n")


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def run_paper(preset: PaperPreset | str, *, out: str | os.PathLike[str] = "bench/results",
              home: str | os.PathLike[str] | None = None, workers: int = 1, backend: str = "local",
              address: str | None = None, command: str | None = None, skip_table6: bool = False,
              log: Callable[[str], None] | None = None, train: bool = True) -> PaperReport:
    """Run (or resume) the preset's sweep, then write every table and figure under ``out/paper-<preset>/``.

    ``train=False`` writes the tables from the cells finished so far and trains nothing (a campaign
    that runs for days commits its tables as cells finish; Table 6's timings are left out, since
    they would be measured beside the campaign's own processes).
    """
    from modhub.settings import get_settings

    p_ = get_preset(preset) if isinstance(preset, str) else preset
    say = log or (lambda _m: None)
    cmd = command or f"modhub bench paper --preset {p_.name} --out {out}"
    t0 = time.time()
    the_plan = plan(sweep_config(p_))
    settings = get_settings(home=home)
    if train:
        report = run_sweep(the_plan, home=settings.home, db_url=settings.db_url, workers=workers,
                           backend=backend, address=address, log=say)  # type: ignore[arg-type]
    else:
        report = SweepReport(name=the_plan.config.name, planned=len(the_plan.tasks),
                             skipped=sum(read_record(settings.home, k) is not None for k in the_plan.tasks))
        skip_table6 = True
    res = collect(the_plan, settings.home)
    dest = Path(out) / f"paper-{p_.name}"
    dest.mkdir(parents=True, exist_ok=True)
    note = ("Scores: D4RL-normalised, final artifact after a fixed budget (no checkpoint selection), mean over "
            f"training seeds {list(p_.seeds)} ± 95 % Student-t half-width over seeds; each seed's score is the mean "
            f"of {p_.final_episodes} evaluation episodes. Budget: {p_.steps} diffusion steps, {p_.guidance_steps} "
            f"guidance steps, width {p_.hidden or 'published'}, datasets of "
            f"{p_.dataset_size or 'D4RL-size'} transitions made by `Hub.make_dataset`."
            + (f" {p_.budget_note}" if p_.budget_note else "")
            + (f" Recipe overrides for every diffusion run: {json.dumps(p_.train_overrides)} (the policy EMA "
               "window scaled to the budget; see `modhub/bench/paper.py`)." if p_.train_overrides else "")
            + "\n\n")
    if res.missing:
        note += (f"**Incomplete:** {len(res.missing)} cells have no result yet (failed or not run): rerun to resume"
                 + (" (these tables were written while the campaign runs, from the cells finished so far)"
                    if not train else "") + ".\n\n")
    files: list[Path] = []

    def bullets(items: Sequence[str]) -> str:
        return "".join(f"- {x}\n" for x in items)

    for algo, num in (("dql", 3), ("edp", 4)):
        md, fnd = table_modes(res, algo)
        files.append(_write(dest / f"table{num}-{algo}.md", _header(
            f"Table {num}: {algo.upper()}: baseline (joint) vs GFDT vs GAI vs BC vs Unfreeze", cmd, p_)
            + note + md + "\n" + bullets(fnd)))
    md, fnd = table_steps(res, p_.guidance_steps)
    files.append(_write(dest / "table5-steps.md", _header("Table 5: gradient steps to reach 95 % of the baseline's "
                                                         "final score", cmd, p_) + note
                        + f"Curves: every {p_.eval_every} steps, {p_.curve_episodes} episodes on the **evaluation "
                          "environment** (episode seeds 10000+, the recipe's own inference rule); a measurement only, "
                          "nothing is selected on it. Threshold = 95 % of the mean over seeds of the joint baseline's "
                          "last curve point; steps = mean over the seeds that reached it.\n\n" + md + "\n"
                        + bullets(fnd)))
    md, fnd = table_progress(runs_under_way(the_plan, settings.home))
    when = datetime.now(UTC).isoformat(timespec="minutes")
    files.append(_write(dest / "progress.md", _header("Training tasks under way", cmd, p_)
                        + f"Snapshot taken {when} (UTC), from the run folders' last checkpoints.\n\n" + md + "\n"
                        + bullets(fnd)))
    md, fnd = table_flat(res, p_.steps)
    files.append(_write(dest / "budget-check.md", _header("Budget check: has every cell flattened at the budget?",
                                                         cmd, p_) + note + md + "\n" + bullets(fnd)))
    if not skip_table6:
        md, fnd = table_params(p_, say)
        files.append(_write(dest / "table6-params.md", _header("Table 6: parameters, memory and compute per step "
                                                               "by width (DQL, Hopper dimensions)", cmd, p_)
                            + md + "\n" + bullets(fnd)))
    sweep_eta = the_plan.config.eta_sweep
    if sweep_eta is not None:
        md, fnd = table_eta(res, sweep_eta)
        files.append(_write(dest / "table8-guidance-strength.md", _header(
            f"Table 8: {sweep_eta.algo.upper()} ({sweep_eta.mode}) at different guidance strengths η", cmd, p_)
            + note + md + "\n" + bullets(fnd)))
    md, fnd = table_plug(res)
    files.append(_write(dest / "table7-plug-and-play.md", _header("Table 7: plug-and-play compositions", cmd, p_)
                        + note + md + "\n" + bullets(fnd)))
    if res.cross():
        matrix, aucs, fnd = section5(res)
        files.append(_write(dest / "section5-cross-dataset.md", _header(
            "Section 5: guidance trained on one dataset, diffusion (DQL, GFDT) on another", cmd, p_) + note
            + "Change = cross score vs the in-distribution GFDT cell on the diffusion model's dataset (same seeds); "
              "training was forced past a FAIL verdict and the verdict recorded.\n\n" + matrix
            + "\n## Does the composer's verdict predict degradation?\n\n"
              "In-distribution pairs are left out (their distance is 0 by construction and their change 0), so the "
              "AUC only judges ranking among the cross-dataset pairs.\n\n" + aucs + "\n" + bullets(fnd)))
    figs = figure2(res, dest, cmd)
    files += figs
    raw = [{"cell": c.__dict__, "eval": ev, "diffusion": {k: v for k, v in d.items() if k != "inference"}}
           for c, ev, d in res.cells]
    files.append(_write(dest / "results.json", json.dumps(
        {"command": cmd, "preset": p_.model_dump(mode="json"), "code_version": code_version(),
         "machine": {"platform": platform.platform(), "cores": os.cpu_count()}, "sweep": report.to_json(),
         "missing": res.missing, "cells": raw}, indent=1, sort_keys=True, default=str)))
    index = _header(f"The GFDT paper's tables on our data (preset {p_.name})", cmd, p_) + note + "".join(
        f"- [{f.name}]({f.name})\n" for f in files) + f"\nSweep: {report.summary()}\n"
    files.insert(0, _write(dest / "README.md", index))
    return PaperReport(out=dest, files=files, sweep=report.to_json(), missing=res.missing, wall_s=time.time() - t0)


__all__ = [
    "PRESETS",
    "PaperPreset",
    "PaperReport",
    "SeedStat",
    "auc",
    "collect",
    "get_preset",
    "run_paper",
    "section5",
    "steps_to_reach",
    "sweep_config",
    "t_quantile",
    "table_eta",
    "table_flat",
    "table_modes",
    "table_params",
    "table_plug",
    "table_progress",
    "table_steps",
]
