"""The budget rule (modhub.bench.budget): where a probe curve gains less than 3 points over its last third."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from modhub.bench.budget import combined_budget, flattening, read_curve
from modhub.errors import ConfigError, NotFound

RISE_THEN_FLAT = [10, 20, 30, 40, 50, 60, 60, 60, 60, 60, 60, 60]  # steps 10k ... 120k


def _points(scores: list[float], every: int = 10_000) -> list[dict[str, float]]:
    return [{"step": every * (i + 1), "eval/score": s} for i, s in enumerate(scores)]


def test_a_curve_that_rises_then_stays_flat() -> None:
    f = flattening(_points(RISE_THEN_FLAT), name="joint")
    smoothed = [round(r.smoothed, 2) for r in f.rows]
    assert smoothed == [15.0, 20.0, 30.0, 40.0, 50.0, 56.67, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0]
    gains = {r.step: None if r.gain is None else round(r.gain, 2) for r in f.rows}
    # 90k: from 60k (56.67) = +3.33, not flat; 100k: from 70k (nearest 66.7k) = 0
    assert gains[10_000] is None and gains[20_000] is None and gains[80_000] == 10.0
    assert gains[90_000] == 3.33 and gains[100_000] == 0.0
    assert f.budget == 100_000
    assert flattening(_points(RISE_THEN_FLAT), threshold=3.5).budget == 90_000  # the threshold is the rule's


def test_a_pause_before_a_second_climb_is_not_a_budget() -> None:
    f = flattening(_points([10, 20, 30, 30, 30, 30, 30, 30, 30, 40, 50, 60]))
    assert f.rows[7].flat is True and f.rows[-1].flat is False  # flat at 80k, then it climbs again
    assert f.budget is None


def test_points_without_a_score_are_skipped_and_twice_logged_steps_refused() -> None:
    pts = [*_points(RISE_THEN_FLAT), {"step": 130_000, "eval/return": 5.0}]
    assert flattening(pts).rows[-1].step == 120_000
    with pytest.raises(ConfigError, match=r"probe: the curve logs a step twice \(\[10000, 10000\]\)"):
        flattening([{"step": 10_000, "eval/score": 1.0}, {"step": 10_000, "eval/score": 2.0}], name="probe")


def test_combined_budget_is_the_largest_or_none() -> None:
    a = flattening(_points(RISE_THEN_FLAT))
    b = flattening(_points(RISE_THEN_FLAT, every=5_000))
    assert (a.budget, b.budget) == (100_000, 50_000) and combined_budget([a, b]) == 100_000
    assert combined_budget([a, flattening(_points([10, 20, 30, 40]))]) is None
    with pytest.raises(ConfigError, match="no curves to choose a budget from"):
        combined_budget([])


def _run_folder(root: Path, scores: list[float]) -> Path:
    (root / "checkpoints").mkdir(parents=True)
    (root / "checkpoints" / "metrics.json").write_text(json.dumps({"evals": _points(scores), "history": []}))
    return root


def test_read_curve_from_a_run_folder(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "diffusion-probe-abc", [1.0, 2.0])
    assert read_curve(str(run)) == ("diffusion-probe-abc", _points([1.0, 2.0]))
    assert read_curve(str(run / "checkpoints" / "metrics.json"))[0] == "diffusion-probe-abc"
    (tmp_path / "empty").mkdir()
    with pytest.raises(NotFound, match=r"no checkpoints/metrics\.json in this run folder"):
        read_curve(str(tmp_path / "empty"))
    with pytest.raises(NotFound, match="no such file or folder"):
        read_curve(str(tmp_path / "nowhere"))


def test_cli_writes_the_choice_and_exits_1_until_every_curve_is_flat(tmp_path: Path) -> None:
    from modhub.cli import app

    flat = _run_folder(tmp_path / "joint", RISE_THEN_FLAT)
    rising = _run_folder(tmp_path / "gfdt", [10, 20, 30, 40])
    out = tmp_path / "budget.md"
    res = CliRunner().invoke(app, ["bench", "budget", str(flat), "--out", str(out), "--home", str(tmp_path / "h")])
    assert res.exit_code == 0, res.output
    assert "joint: 12 points to step 120000 (last score 60.0); flat from step 100000" in res.output
    md = out.read_text(encoding="utf-8")
    assert "| 90000 | 60.0 | 60.0 | +3.3 | no |" in md and "| 100000 | 60.0 | 60.0 | +0.0 | yes |" in md
    assert md.rstrip().endswith("**100000** steps (the largest of the curves' budgets).")
    res = CliRunner().invoke(app, ["bench", "budget", str(flat), str(rising), "--json", "--home", str(tmp_path / "h")])
    assert res.exit_code == 1
    assert json.loads(res.output)["budget"] is None


def test_a_members_run_folder_reads_as_the_mean_of_its_kept_members(tmp_path: Path) -> None:
    """Seeds 0 and 1 at every step, a diverged third left out; steps not logged by every kept member dropped."""
    members = [{"evals": _points([10.0, 20.0, 30.0]), "history": [], "diverged": None},
               {"evals": _points([30.0, 40.0]), "history": [], "diverged": None},
               {"evals": _points([99.0]), "history": [], "diverged": {"step": 12_000, "metric": "loss"}}]
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "metrics.json").write_text(
        json.dumps({"evals": [], "history": [], "members": members}))
    name, points = read_curve(str(tmp_path / "run"))
    assert name == "run (mean of 2 of 3 members)"
    assert points == [{"step": 10_000, "eval/score": 20.0}, {"step": 20_000, "eval/score": 30.0}]


def test_critic_history_script_averages_the_logged_critic_over_windows(tmp_path: Path) -> None:
    """bench/probes/critic_history.py: the guidance budget's evidence (mean Q per window of steps)."""
    import subprocess
    import sys

    run = tmp_path / "guidance-x"
    (run / "checkpoints").mkdir(parents=True)
    history = [{"step": s, "q": float(s), "critic_loss": 1.0, "bc_loss": 0.5} for s in range(100, 401, 100)]
    (run / "checkpoints" / "metrics.json").write_text(json.dumps({"history": history}), encoding="utf-8")
    script = Path(__file__).resolve().parents[1] / "bench" / "probes" / "critic_history.py"
    out = subprocess.run([sys.executable, str(script), str(run), "--window", "200"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out == ["| steps | mean q | mean critic_loss | mean bc_loss |", "|---|---|---|---|",
                   "| 0-200 | 150.0 | 1.0 | 0.500 |", "| 200-400 | 350.0 | 1.0 | 0.500 |"]
    # a members run: the mean over its members, a diverged one left out
    shifted = [{**h, "q": h["q"] + 100.0} for h in history]
    members = [{"history": history}, {"history": shifted}, {"history": [], "diverged": True}]
    (run / "checkpoints" / "metrics.json").write_text(json.dumps({"history": history, "members": members}))
    out = subprocess.run([sys.executable, str(script), str(run), "--window", "200"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[2:] == ["| 0-200 | 200.0 | 1.0 | 0.500 |", "| 200-400 | 400.0 | 1.0 | 0.500 |"]
