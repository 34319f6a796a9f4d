"""modhub.bench.paper: the statistics on hand-made inputs, and a micro preset end to end (files and their commands)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from modhub.bench import paper as pp
from modhub.bench.sweep import Cell
from modhub.errors import ConfigError


def test_auc_hand_made() -> None:
    assert pp.auc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert pp.auc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert pp.auc([0.5, 0.5], [True, False]) == 0.5  # a tie counts half
    assert pp.auc([0.3, 0.1, 0.2], [True, False, True]) == 1.0
    assert pp.auc([0.3, 0.1, 0.2, 0.15], [True, False, False, True]) == pytest.approx(0.75)
    assert pp.auc([0.1, 0.2], [False, False]) is None  # one class: nothing to rank
    with pytest.raises(ConfigError):
        pp.auc([0.1], [True, False])


def test_t_quantile_and_seed_interval() -> None:
    assert pp.t_quantile(0.975, 1) == pytest.approx(12.7062, abs=1e-3)
    assert pp.t_quantile(0.975, 2) == pytest.approx(4.3027, abs=1e-3)
    assert pp.t_quantile(0.975, 30) == pytest.approx(2.0423, abs=1e-3)
    s = pp.SeedStat.of([1.0, 2.0, 3.0])
    assert s is not None and s.mean == 2.0 and s.half == pytest.approx(4.3027 * 1.0 / 3 ** 0.5, rel=1e-4)
    one = pp.SeedStat.of([5.0])
    assert one is not None and one.half is None and one.fmt() == "5.0 (n=1)"
    assert pp.SeedStat.of([]) is None


def test_steps_to_reach() -> None:
    pts = [{"step": 200, "eval/score": 40.0}, {"step": 100, "eval/score": 10.0}, {"step": 300, "eval/score": 80.0}]
    assert pp.steps_to_reach(pts, 35.0) == 200
    assert pp.steps_to_reach(pts, 10.0) == 100
    assert pp.steps_to_reach(pts, 81.0) is None


def _cell(kind: str, ds: str, seed: int, score: float, *, g_ds: str | None = None, mode: str = "gfdt",
          coverage: float | None = None, verdict: str = "PASS") -> tuple[Cell, dict[str, Any], dict[str, Any]]:
    al = None if coverage is None else {"verdict": verdict, "checks": {"coverage": {"value": coverage},
                                                                       "frechet_per_dim": {"value": 1 - coverage},
                                                                       "mmd": {"value": 0.01}}}
    c = Cell(kind, "hopper", ds, seed, "dql", mode, f"e-{kind}-{ds}-{g_ds}-{seed}", "d", guidance_dataset=g_ds)  # type: ignore[arg-type]
    return c, {"score": score}, {"evals": [], "alignment": al}


def test_section5_on_hand_made_cells() -> None:
    # in-distribution GFDT: 100 on A, 50 on B (two seeds each)
    cells = [_cell("grid", "A", s, 100.0) for s in (0, 1)] + [_cell("grid", "B", s, 50.0) for s in (0, 1)]
    # guidance from B on A: far (coverage 0.2, FAIL), drops to 60 (-40 %); from A on B: close (0.9), 48 (-4 %)
    cells += [_cell("cross", "A", s, 60.0, g_ds="B", coverage=0.2, verdict="FAIL") for s in (0, 1)]
    cells += [_cell("cross", "B", s, 48.0, g_ds="A", coverage=0.9) for s in (0, 1)]
    matrix, aucs, findings = pp.section5(pp.Results(cells=cells))
    assert "| B | A | 100.0 ± 0.0 (n=2) | 60.0 ± 0.0 (n=2) | -40 % | 2/2 | FAIL | 0.2 |" in matrix
    assert "| A | B | 50.0 ± 0.0 (n=2) | 48.0 ± 0.0 (n=2) | -4 % | 0/2 | PASS | 0.9 |" in matrix
    assert "| 1 − coverage | 1.00 | 4 | 2 |" in aucs
    assert "TP 2, FP 0, FN 0, TN 2" in aucs
    assert findings[0].startswith("2 of 4 cross-dataset")


def test_table_modes_on_hand_made_cells() -> None:
    cells = []
    for mode, base in (("joint", 50.0), ("gfdt", 60.0), ("gai", 40.0), ("bc", 30.0), ("unfreeze", 55.0)):
        cells += [_cell("grid", "A", s, base + s, mode=mode) for s in (0, 1, 2)]
    md, findings = pp.table_modes(pp.Results(cells=cells), "dql")
    assert "| A | 51.0 ± 2.5 (n=3) | 61.0 ± 2.5 (n=3) | 41.0 ± 2.5 (n=3) | 31.0 ± 2.5 (n=3) | 56.0 ± 2.5 (n=3) " \
           "| 10.0 ± 0.0 (n=3) |" in md
    assert "on 1 of 1 datasets" in findings[0] and "do not overlap" in findings[1]
    assert findings[2] == ("Guided training against BC-diffusion, paired over seeds (mode − BC): A: joint 20.0 ± 0.0 "
                           "(n=3), gfdt 30.0 ± 0.0 (n=3).")
    assert findings[3] == ("GAI's mean is below GFDT's on 1 of 1 datasets (paper, DQL: below on 12/12 MuJoCo "
                           "datasets); GAI − GFDT paired over seeds: A -20.0 ± 0.0 (n=3).")
    no_gai = [c for c in cells if c[0].mode not in ("gai", "bc")]
    assert len(pp.table_modes(pp.Results(cells=no_gai), "dql")[1]) == 2  # no GAI or BC cells: neither finding


def test_budget_check_names_the_cells_still_gaining() -> None:
    """The probe's rule per cell on its mean-over-seeds curve: a cell still climbing at the budget is flagged."""
    cells = []
    for mode, curve in (("joint", lambda k: 50.0), ("gfdt", lambda k: 10.0 * k)):
        for s in (0, 1, 2):
            c, ev, d = _cell("grid", "A", s, 0.0, mode=mode)
            d["evals"] = [{"step": 10_000 * k, "eval/score": curve(k) + s} for k in range(1, 7)]
            cells.append((c, ev, d))
    md, findings = pp.table_flat(pp.Results(cells=cells), 60_000)
    # joint: mean 51 everywhere, flat from the third point; GFDT: smoothed (51+61)/2 - (31+41+51)/3 = +15 at 60k
    assert "| A | DQL | Baseline (joint) | 3 | 60000 | 51.0 | +0.0 | yes | 30000 |" in md
    assert "| A | DQL | GFDT | 3 | 60000 | 61.0 | +15.0 | **no: extend** | - |" in md
    assert "gains less than 3 points" in findings[0] and "budget 60000 steps" in findings[0]
    assert findings[1].startswith("1 of 2 cells are flat at their last point; still gaining: A DQL GFDT: raise")


def test_mean_curve_keeps_only_the_steps_every_seed_logged() -> None:
    from modhub.bench.budget import mean_curve

    a = [{"step": 10, "eval/score": 1.0}, {"step": 20, "eval/score": 3.0}]
    b = [{"step": 10, "eval/score": 3.0}, {"step": 20, "eval/score": None}, {"step": 30, "eval/score": 9.0}]
    assert mean_curve([a, b]) == [{"step": 10, "eval/score": 2.0}]
    assert mean_curve([]) == []


def test_micro_preset_end_to_end(_isolated_home: Path, tmp_path: Path) -> None:
    pytest.importorskip("gymnasium", reason="bench paper makes datasets and evaluates in MuJoCo")
    pytest.importorskip("mujoco")
    pytest.importorskip("matplotlib", reason="figure 2 is drawn with matplotlib")
    preset = pp.PRESETS["micro"].model_copy(update={"seeds": (0,), "widths": (8,)})
    rep = pp.run_paper(preset, out=tmp_path, home=_isolated_home, command="modhub bench paper --preset micro")
    assert not rep.missing, rep.missing
    names = sorted(f.name for f in rep.files)
    assert names == sorted(["README.md", "table3-dql.md", "table4-edp.md", "table5-steps.md", "budget-check.md",
                            "progress.md", "table6-params.md", "table7-plug-and-play.md", "section5-cross-dataset.md",
                            "fig2-hopper-medium.png", "fig2-hopper-medium-replay.png", "results.json"])
    for f in rep.files:
        if f.suffix == ".md":
            assert "Made by `modhub bench paper --preset micro`" in f.read_text(encoding="utf-8"), f
    t3 = (rep.out / "table3-dql.md").read_text(encoding="utf-8")
    assert "| hopper-medium |" in t3 and "| **average** |" in t3
    assert "| hopper-medium | DQL | Baseline (joint) | 1 | 4 |" in (rep.out / "budget-check.md").read_text("utf-8")
    raw = json.loads((rep.out / "results.json").read_text(encoding="utf-8"))
    assert raw["command"] == "modhub bench paper --preset micro" and len(raw["cells"]) == 28
    # a second run trains nothing: every task is finished
    again = pp.run_paper(preset, out=tmp_path, home=_isolated_home, skip_table6=True)
    assert sum(again.sweep["ran"].values()) == 0
    # --report-only: the same tables from the finished cells, nothing trained, no timings
    report = pp.run_paper(preset, out=tmp_path / "report", home=_isolated_home, train=False)
    assert report.sweep["skipped"] == report.sweep["planned"] and sum(report.sweep["ran"].values()) == 0
    assert sorted(f.name for f in report.files) == sorted(set(names) - {"table6-params.md"})
    assert (report.out / "table3-dql.md").read_text(encoding="utf-8").split("\n", 3)[3] == t3.split("\n", 3)[3]
    progress = (report.out / "progress.md").read_text(encoding="utf-8")
    assert "- No training task is under way." in progress and "Snapshot taken 20" in progress
    # a task whose record is gone (as if stopped with the machine) is found by its kept run folder
    from modhub.bench.sweep import plan, runs_under_way, sweeps_dir

    p = plan(pp.sweep_config(preset))
    joint = next(t for t in p.tasks.values() if t.kind == "diffusion" and t.label == "hopper-medium dql joint s0")
    (sweeps_dir(_isolated_home) / "tasks" / f"{joint.key}.json").unlink()
    (run,) = runs_under_way(p, _isolated_home)
    assert (run.label, run.steps, run.planned) == ("hopper-medium dql joint s0", 4, 4)
    assert run.folder.name.startswith(f"diffusion-hopper-medium-n1000-dql-joint-s0-{joint.key[:8]}-")  # the made name
    assert run.curve is not None and run.curve[0] == 4
    md, findings = pp.table_progress([run])
    assert f"| hopper-medium dql joint s0 | 4 / 4 | {run.curve[1]:.1f} at 4 | {run.steps_per_s:.2f} | 0.0 |" in md
    assert findings[0].startswith("1 training tasks under way")
    # a continued run holds only the checkpoint it started from until its loop writes metrics.json: still listed
    (run.folder / "checkpoints" / "metrics.json").unlink()
    (bare,) = runs_under_way(p, _isolated_home)
    assert (bare.label, bare.steps, bare.planned, bare.curve, bare.steps_per_s) == (
        "hopper-medium dql joint s0", 4, 4, None, None)


def test_mid_shaped_micro_end_to_end(tmp_path: Path) -> None:
    """The mid preset's own settings at micro budgets: every cell finishes.

    Members, the published batch, its modes, GFDT on IQL guidance, IDQL and the swaps only on hopper-medium: a
    setting the campaign would fail on days in fails here first.
    """
    pytest.importorskip("gymnasium", reason="bench paper makes datasets and evaluates in MuJoCo")
    pytest.importorskip("matplotlib", reason="figure 2 is drawn with matplotlib")
    mid = pp.PRESETS["mid"]
    preset = pp.PRESETS["micro"].model_copy(update={
        "name": "mid-micro", "members": True, "published_batch": True, "modes": mid.modes,
        "extra_guided": mid.extra_guided, "widths": (8,),
        "only_on": {k: ("hopper-medium",) for k in mid.only_on}})
    rep = pp.run_paper(preset, out=tmp_path / "out", home=tmp_path / "h", skip_table6=True)
    assert not rep.missing, rep.missing
    t3 = (rep.out / "table3-dql.md").read_text(encoding="utf-8")
    assert "| Baseline (joint) | GFDT | GAI | BC | Unfreeze | GFDT (IQL guidance) | GFDT − baseline (paired) |" in t3
    # GAI is scored on the BC cell's models (no run of its own): as many seeds as BC, in every dataset's row
    for line in (x for x in t3.splitlines() if x.startswith("| hopper-medium")):
        assert line.split(" | ")[3].endswith("(n=2)") and line.split(" | ")[4].endswith("(n=2)"), line
    t7 = (rep.out / "table7-plug-and-play.md").read_text(encoding="utf-8")
    swaps = [line for line in t7.splitlines() if line.startswith("| hopper-medium")]
    assert len(swaps) == 2 and swaps[0].count("(n=2)") == 4 and swaps[1].count("(n=2)") == 1  # IDQL: medium only
    runs = sorted(p.name.rsplit("-", 2)[0] for p in (tmp_path / "h" / "runs").glob("diffusion-*-m-*"))
    assert [r for r in runs if "idql" in r] == ["diffusion-hopper-medium-n1000-idql-joint-m"]


@pytest.mark.slow
def test_antmaze_preset_at_micro_budgets_end_to_end(tmp_path: Path) -> None:
    """The AntMaze preset at micro budgets: every cell finishes (about 100 s here: slow, in CI's slow pass).

    Data made by the goal-reaching ant, each recipe's AntMaze settings, cross cells between the two umaze schedules.
    """
    pytest.importorskip("gymnasium_robotics", reason="AntMaze needs gymnasium-robotics")
    pytest.importorskip("matplotlib", reason="figure 2 is drawn with matplotlib")
    preset = pp.PRESETS["antmaze"].model_copy(update={
        "name": "antmaze-micro", "dataset_size": 1500, "seeds": (0, 1), "guidance_steps": 4, "steps": 4, "hidden": 8,
        "batch_size": 16, "published_batch": False, "eval_every": 2, "curve_episodes": 1, "final_episodes": 1,
        "widths": (8,), "width_target_s": 0.0, "width_repeats": 1})
    rep = pp.run_paper(preset, out=tmp_path / "out", home=tmp_path / "h", skip_table6=True)
    assert not rep.missing, rep.missing
    t3 = (rep.out / "table3-dql.md").read_text(encoding="utf-8")
    assert "| antmaze-umaze | " in t3 and "| antmaze-umaze-diverse | " in t3
    assert (rep.out / "section5-cross-dataset.md").exists()


def test_report_only_on_a_campaign_not_started_trains_nothing_and_says_so(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib", reason="figure 2 is drawn with matplotlib")
    preset = pp.PRESETS["micro"].model_copy(update={"seeds": (0,)})
    rep = pp.run_paper(preset, out=tmp_path / "out", home=tmp_path / "home", train=False)
    assert rep.sweep["skipped"] == 0 and sum(rep.sweep["ran"].values()) == 0 and len(rep.missing) == 28
    t3 = (rep.out / "table3-dql.md").read_text(encoding="utf-8")
    assert "**Incomplete:** 28 cells have no result yet (failed or not run): rerun to resume (these tables were " \
           "written while the campaign runs, from the cells finished so far)." in t3
    assert not (tmp_path / "home" / "sweeps").exists()  # nothing was run or recorded


def test_cli_rejects_unknown_preset(_isolated_home: Path) -> None:
    from modhub.cli import app

    res = CliRunner().invoke(app, ["bench", "paper", "--preset", "huge", "--home", str(_isolated_home)])
    assert res.exit_code != 0 and "huge" in res.output


def test_mid_preset_plan() -> None:
    """Issue 16 part 2: the cells, the datasets in their run order, the published batch, the curve settings."""
    from modhub.bench.sweep import plan

    preset = pp.get_preset("mid")
    assert (preset.steps, preset.guidance_steps, preset.hidden) == (100_000, 200_000, 256)  # budget.md
    assert (preset.eval_every, preset.curve_episodes, preset.final_episodes) == (10_000, 10, 20)
    assert preset.dataset_size is None and preset.seeds == (0, 1, 2) and "paper-mid/budget.md" in preset.budget_note
    cfg = pp.sweep_config(preset)
    assert cfg.train.batch_size is None  # each recipe's own: 256, IDQL 512
    assert cfg.members is True  # issue 12: the campaign trains each cell's seeds as one stacked run
    p = plan(cfg)
    order = ["hopper-medium", "hopper-medium-replay", "walker2d-medium", "walker2d-medium-replay",
             "hopper-medium-expert"]
    names = [t.spec["name"] for t in p.tasks.values() if t.kind == "dataset"]
    assert names == order  # no walker2d-medium-expert; hopper-medium first
    grid = {(c.dataset, c.algo, c.mode) for c in p.cells if c.kind == "grid" and c.seed == 0}
    per_dataset = {("dql", "joint"), ("dql", "gfdt"), ("dql", "gfdt-iql"), ("dql", "bc"), ("dql", "gai"),
                   ("dql", "unfreeze"), ("edp", "joint"), ("edp", "gfdt")}
    assert grid == {(d, *am) for d in order for am in per_dataset} | {("hopper-medium", "idql", "joint")}
    swaps = {(c.dataset, c.swap) for c in p.cells if c.kind == "swap"}
    assert swaps == {("hopper-medium", "dgid"), ("hopper-medium", "igdd")}
    assert all(c.seed in (0, 1, 2) for c in p.cells)
    # GFDT with IQL guidance depends on an IQL guidance task, the TD one on the stage-1 critic
    gfdt = {c.mode: p.tasks[c.diffusion_key] for c in p.cells if c.kind == "grid" and c.seed == 0
            and c.dataset == "hopper-medium" and c.algo == "dql" and c.mode.startswith("gfdt")}
    assert {p.tasks[t.deps["guidance"]].spec["algo"] for t in gfdt.values()} == {"td", "iql"}
    # every cell of hopper-medium (grid, swaps) is scheduled before any task of another dataset's cells
    keys = list(p.tasks)
    first_other = min(keys.index(c.eval_key) for c in p.cells if c.dataset != "hopper-medium")
    assert all(keys.index(c.eval_key) < first_other for c in p.cells
               if c.dataset == "hopper-medium" and c.kind != "cross")
    assert all(all(keys.index(d) < keys.index(k) for d in t.deps.values()) for k, t in p.tasks.items())
    assert p.cells[-1].kind == "cross"  # section 5's cells run last
    spec = p.tasks[gfdt["gfdt"].key].spec
    assert (spec["eval_every"], spec["eval_episodes"], spec["batch_size"], spec["hidden"]) == (10_000, 10, None, 256)


def test_a_table_shows_only_the_modes_its_preset_trains() -> None:
    cells = [_cell("grid", "A", s, 50.0 + s, mode=m) for m in ("joint", "gfdt") for s in (0, 1)]
    res = pp.Results(cells=cells, planned={("dql", "joint"), ("dql", "gfdt"), ("dql", "bc")})
    header = pp.table_modes(res, "dql")[0].splitlines()[0]
    assert header == "| dataset | Baseline (joint) | GFDT | BC | GFDT − baseline (paired) |"
    bc_only = pp.Results(cells=[_cell("grid", "A", 0, 40.0, mode="bc")], planned={("dql", "bc")})
    md, _ = pp.table_modes(bc_only, "dql")  # no joint or GFDT column (Table 8's preset): no paired difference
    assert md.splitlines()[0] == "| dataset | BC | GFDT − baseline (paired) |" and "| A | 40.0 (n=1) | - |" in md


def test_mid_preset_table_has_the_iql_guidance_column() -> None:
    cells = [_cell("grid", "A", s, 50.0 + s, mode=m) for m in ("joint", "gfdt", "gfdt-iql") for s in (0, 1)]
    res = pp.Results(cells=cells, planned={("dql", "joint"), ("dql", "gfdt"), ("dql", "gfdt-iql")})
    md, _ = pp.table_modes(res, "dql")
    assert "GFDT (IQL guidance)" in md.splitlines()[0]
    assert "GFDT (IQL guidance)" not in pp.table_modes(pp.Results(cells=cells), "dql")[0].splitlines()[0]


def test_cli_accepts_the_mid_preset_name() -> None:
    from modhub.cli import app

    res = CliRunner().invoke(app, ["bench", "paper", "--help"])
    assert res.exit_code == 0 and "mid" in res.output


def test_antmaze_preset_plan() -> None:
    """Issue 13: the AntMaze rows of Tables 3/4 on umaze and umaze-diverse, no IDQL swaps, members on."""
    from modhub.bench.sweep import plan

    preset = pp.get_preset("antmaze")
    assert (preset.steps, preset.guidance_steps, preset.hidden, preset.final_episodes) == (100_000, 100_000, 256, 50)
    assert "provisional" in preset.budget_note and preset.swaps is False
    cfg = pp.sweep_config(preset)
    assert cfg.members is True and cfg.swaps == []
    p = plan(cfg)
    names = [t.spec["name"] for t in p.tasks.values() if t.kind == "dataset"]
    assert names == ["antmaze-umaze", "antmaze-umaze-diverse"]
    grid = {(c.dataset, c.algo, c.mode) for c in p.cells if c.kind == "grid" and c.seed == 0}
    assert grid == {(d, a, m) for d in names for a, m in (("dql", "joint"), ("dql", "gfdt"), ("dql", "bc"),
                                                          ("dql", "gai"), ("edp", "joint"), ("edp", "gfdt"))}
    gai = [c for c in p.cells if c.mode == "gai"]  # scored with the BC cell's models: no training task of its own
    assert len(gai) == 6 and all(c.reuses == "bc" and p.tasks[c.diffusion_key].spec["mode"] == "bc" for c in gai)
    cross = {(c.dataset, c.guidance_dataset) for c in p.cells if c.kind == "cross" and c.seed == 0}
    assert cross == {("antmaze-umaze", "antmaze-umaze-diverse"), ("antmaze-umaze-diverse", "antmaze-umaze")}
    # the learning check runs first: umaze's DQL joint, its TD guidance, GFDT and BC before anything of umaze-diverse
    order = [f"{t.kind} {t.label}" for t in p.tasks.values()]
    first = [order.index(x) for x in ("members antmaze-umaze dql joint s0,1,2", "members antmaze-umaze td s0,1,2",
                                      "diffusion antmaze-umaze dql gfdt s0", "members antmaze-umaze dql bc s0,1,2")]
    assert first == sorted(first) and max(first) < order.index("dataset antmaze-umaze-diverse")


def test_a_sweep_refuses_datasets_modhub_cannot_make() -> None:
    from modhub.bench.sweep import parse_config

    base = {"name": "x", "seeds": [0], "algos": {"dql": ["joint"]}, "guidance": {"steps": 2},
            "train": {"steps": 2}, "eval": {"episodes": 1}}
    with pytest.raises(ConfigError, match=r"antmaze-medium: no such dataset \(locomotion levels: random, medium, "
                                          r"medium-replay, expert, medium-expert; AntMaze: antmaze-umaze"):
        parse_config({**base, "envs": ["antmaze"], "datasets": ["medium"]}, source="test")
    with pytest.raises(ConfigError, match=r"hopper-umaze: no such dataset"):
        parse_config({**base, "envs": ["hopper", "antmaze"], "datasets": ["umaze"]}, source="test")
    ok = parse_config({**base, "envs": ["hopper", "antmaze"], "datasets": ["medium", "umaze"],
                       "dataset_order": ["hopper-medium", "antmaze-umaze"]}, source="test")
    assert ok.envs == ["hopper", "antmaze"]


def test_cli_lists_the_antmaze_preset() -> None:
    from modhub.cli import app

    res = CliRunner().invoke(app, ["bench", "paper", "--help"])
    assert res.exit_code == 0 and "<small|mid|antmaze|adroit|full>" in res.output


def test_progress_says_how_many_hours_each_task_has_left_at_its_own_rate(tmp_path: Path) -> None:
    """70,000 steps left at 3.5 steps/s is 5.6 h; a run with no rate yet (continued, no metrics) has none."""
    from modhub.bench.sweep import RunProgress

    under_way = RunProgress("hopper-medium dql joint s0,1,2", tmp_path / "run-a", 30_000, 100_000, (30_000, 74.9), 3.5)
    fresh = RunProgress("hopper-medium td s0,1,2", tmp_path / "run-b", 100_000, 200_000, None, None)
    md, _ = pp.table_progress([under_way, fresh])
    assert "| hopper-medium dql joint s0,1,2 | 30,000 / 100,000 | 74.9 at 30,000 | 3.50 | 5.6 | run-a |" in md
    assert "| hopper-medium td s0,1,2 | 100,000 / 200,000 | - | - | - | run-b |" in md
