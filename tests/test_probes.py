"""The bench/probes/ scripts on the tiny zoo: each reads what it claims to read, seeded, stored results reused."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from zoofixtures import DATASET, TinyZoo

from modhub.compose.settings import ComposeSettings
from modhub.hub import Hub

PROBES = Path(__file__).resolve().parents[1] / "bench" / "probes"


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, check=check)


def _copy_hub(tiny_zoo: TinyZoo, tmp_path: Path) -> Path:
    """A private copy of the shared source hub: these probes store evaluations in the hub they read."""
    home = tmp_path / "hub"
    shutil.copytree(tiny_zoo.source, home)
    return home


def test_swap_ranking_probe_reads_each_critic_against_the_models_own(tiny_zoo: TinyZoo) -> None:
    """bench/probes/swap_ranking.py: the own critic agrees with itself (1.00, regret 0); a swap is read beside it."""
    r = tiny_zoo.refs
    script = PROBES / "swap_ranking.py"
    args = [sys.executable, str(script), "--home", str(tiny_zoo.source), "--diffusion", r["joint"], "--own",
            r["critic"], "--swapped", r["iql"], "--dataset", DATASET, "--states", "16", "--candidates", "8"]
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| `")]
    assert [row[0] for row in rows] == [f"| `{r['critic']} (own)`", f"| `{r['iql']}`"]
    own, swapped = rows
    assert (own[7], own[8]) == ("1.00", "0.00")  # agreement with itself, no regret
    assert 1.0 <= float(swapped[5]) <= 8.0 and -1.0 <= float(swapped[7]) <= 1.0 and float(swapped[8]) <= 0.0
    for row in rows:  # shares: the saturated top candidates, then the off-data ratio (dataset states only)
        assert 0.0 <= float(row[9]) <= 1.0 and float(row[10][:-2]) > 0.0
    again = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    assert again == out  # seeded: the same states, candidates and table
    rolled = subprocess.run([*args, "--rollouts", "2", "--rollout-guidance", r["iql"]], capture_output=True,
                            text=True, check=True).stdout
    assert "16 states drawn from the " in rolled and f"2 episodes (seeds 0-1) of the model steered by `{r['iql']}`" \
        in rolled
    rows = [line.split(" | ") for line in rolled.splitlines() if line.startswith("| `")]
    assert [len(row) for row in rows] == [10, 10] and (rows[0][7], rows[0][8]) == ("1.00", "0.00")  # no off-data column
    assert rolled != out  # other states


def test_swap_rollouts_probe_scores_each_rule_and_its_own_rule_is_the_models(tiny_zoo: TinyZoo,
                                                                            tmp_path: Path) -> None:
    """bench/probes/swap_rollouts.py: one row per rule and critic; the own rule's row is the model's own evaluation."""
    r = tiny_zoo.refs
    home = _copy_hub(tiny_zoo, tmp_path)
    script = PROBES / "swap_rollouts.py"
    args = [sys.executable, str(script), "--home", str(home), "--model", f"J={r['joint']},{r['critic']}",
            "--guidance", f"I={r['iql']}", "--episodes", "2", "--candidates", "2"]
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| J ")]
    with Hub(home=home) as hub:
        native = hub.native_settings(r["joint"])
        own = hub.evaluate(r["joint"], episodes=2)  # the model alone, by its lineage and stored rule
    n = native.candidates
    t = f"T={native.temperature:g}"
    rule = f"own rule ({native.selection} of {n}, {t})"
    assert [(row[1], row[2]) for row in rows] == [
        ("(not asked)", "one candidate (no choice)"),
        *((c, r_) for c in ("own critic", "I") for r_ in (rule, f"greedy of {n}", f"softmax of 2, {t}", "greedy of 2"))]
    assert own.reused and rows[1][3].startswith(f"{own.normalized_score:.1f} [")  # the same rollouts, stored once
    assert subprocess.run(args, capture_output=True, text=True, check=True).stdout == out  # answered from the store
    bad = subprocess.run([*args[:4], "--model", "J=diffusion/nope:v1,x"], capture_output=True, text=True)
    assert bad.returncode == 0 and "Skipped (not in this hub):\n- J: " in bad.stdout


def test_gai_probe_pairs_bc_and_guidance_by_seed_under_the_guided_cells_rule(tiny_zoo: TinyZoo,
                                                                              tmp_path: Path) -> None:
    """bench/probes/gai_rollouts.py: BC seed i with guidance seed i, by the rule of --rule-from; refusals say why."""
    r = tiny_zoo.refs
    home = _copy_hub(tiny_zoo, tmp_path)
    script = str(PROBES / "gai_rollouts.py")
    base = [script, "--home", str(home), "--bc", r["bc"], "--episodes", "2"]
    out = _run(*base, "--guidance", r["iql"], "--rule-from", r["joint"]).stdout
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| 0 |")]
    assert [(row[1], row[2]) for row in rows] == [(f"`{r['bc']}`", f"`{r['iql']}`")]
    with Hub(home=home) as hub:
        rule = hub.native_settings(r["joint"])
        gai = hub.evaluate((r["iql"], r["bc"]), episodes=2, settings=rule)
        one = ComposeSettings(mode="select", candidates=1, selection="argmax")
        alone = hub.evaluate((r["iql"], r["bc"]), episodes=2, settings=one)
    assert gai.reused and alone.reused  # the probe stored exactly these two rollouts
    assert rows[0][3:6] == [f"{alone.normalized_score:.1f}", f"{gai.normalized_score:.1f}",
                            f"{gai.normalized_score - alone.normalized_score:+.1f} |"]
    assert f"| mean | | | {alone.normalized_score:.1f} (n=1) | " in out
    two = _run(*base, "--guidance", r["iql"], r["other"], "--rule-from", r["joint"], check=False)
    assert two.returncode != 0
    assert f"{r['iql']} and {r['other']} both record seed 0; name one version each" in two.stderr
    # by default the rule is the BC model's own native one, its recipe's gai rule: DQL's, as the joint model's here
    assert _run(*base, "--guidance", r["iql"]).stdout.split("\n", 4)[4] == out.split("\n", 4)[4]
    with Hub(home=home) as hub:  # a model whose rule shifts by the gradient, no candidates: refused
        (shift, *_) = hub.train_diffusion(r["dataset"], algo="dql", mode="gfdt", guidance_ref=r["iql"], steps=2,
                                          seed=0, hidden=16, name="shift", overrides={
                                              "inference": {"candidates": 1, "selection": "none", "grad_shift": 0.05}})
    not_select = _run(*base, "--guidance", r["iql"], "--rule-from", shift.ref, check=False)
    assert not_select.returncode != 0
    assert f"{shift.ref}'s rule is not a selection among candidates" in not_select.stderr
