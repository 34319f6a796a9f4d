"""CLI of the composer: compose (ref last, --json), compat show/matrix/ls, eval (stored, reused), report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from composefixtures import diffusion_source, guidance_source, hopper_random, toy
from typer.testing import CliRunner

from modhub.artifacts import Manifest
from modhub.cli import app
from modhub.errors import ConfigError, IncompatibleComposition, ManifestError
from modhub.hub import Hub

runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), prog_name="modhub")
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture()
def home(tmp_path: Path) -> str:
    root = tmp_path / "hub"
    with Hub(home=root) as h:
        same = toy(seed=0)
        h.push("diffusion", "dql", diffusion_source(same))
        h.push("guidance", "iql", guidance_source(same))
        h.push("guidance", "far", guidance_source(toy(seed=3, shift=6.0), seed=1))
    return str(root)


def test_compose_prints_the_report_then_the_ref(home: str) -> None:
    code, out, err = _run("compose", "--guidance", "iql", "--diffusion", "dql", "--lambda", "0.1", "--home", home)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert lines[0].startswith("PASS") and lines[-1] == "policy/dql-with-iql:v1"
    code, out, _ = _run("compose", "-g", "iql", "-d", "dql", "--mode", "select", "--candidates", "4", "--name", "sel",
                        "--json", "--home", home)
    obj = json.loads(out)
    assert code == 0 and obj["ref"] == "policy/sel:v1" and obj["verdict"] == "PASS" and obj["forced"] is False
    assert obj["settings"]["mode"] == "select" and obj["settings"]["candidates"] == 4
    assert (obj["settings"]["selection"], obj["settings"]["temperature"]) == ("softmax", 1.0)  # DQL's, not greedy
    code, out, _ = _run("compose", "-g", "iql", "-d", "dql", "--mode", "select", "--candidates", "4", "--selection",
                        "argmax", "--temperature", "0.25", "--name", "greedy", "--json", "--home", home)
    greedy = json.loads(out)["settings"]
    assert code == 0 and (greedy["selection"], greedy["temperature"], greedy["candidates"]) == ("argmax", 0.25, 4)
    code, _, err = _run("compose", "-g", "iql", "-d", "dql", "--selection", "softmax", "--home", home)
    assert code == ConfigError.exit_code
    assert err == "error: --selection: for choosing among candidates, so with --mode select or both, not --mode " \
                  "gradient\n"  # a softmax asked for is never silently a gradient shift
    code, _, err = _run("compose", "-g", "iql", "-d", "dql", "--mode", "both", "--selection", "softmax",
                        "--temperature", "0", "--home", home)
    assert code == ConfigError.exit_code and err == "error: --temperature must be above 0 (softmax over Q/T), got 0\n"
    code, out, err = _run("compose", "-g", "far", "-d", "dql", "--home", home)
    assert code == IncompatibleComposition.exit_code and out == ""
    assert err.startswith("error: refusing to compose: FAIL") and len(err.strip().splitlines()) == 1
    code, out, _ = _run("compose", "-g", "far", "-d", "dql", "--force", "--json", "--home", home)
    obj = json.loads(out)
    assert code == 0 and obj["verdict"] == "FAIL" and obj["forced"] is True
    code, out, _ = _run("show", obj["ref"], "--json", "--home", home)
    assert json.loads(out)["manifest"]["details"]["composition"]["forced"] is True


def test_mode_native_uses_the_diffusion_models_own_rule(home: str) -> None:
    """--mode native: the swapped guidance selects as the model's own critic did (DQL: softmax over 50)."""
    from modhub.guidance.configs import SelectionConfig

    rule = SelectionConfig(n_candidates=7, mode="softmax", temperature=0.5).model_dump(mode="json")
    with Hub(home=home) as h:
        h.push("diffusion", "dqlsel", diffusion_source(toy(seed=0), inference=rule))
    code, out, err = _run("compose", "-g", "iql", "-d", "dqlsel", "--mode", "native", "--candidates", "3",
                          "--json", "--home", home)
    assert code == 0, err
    got = json.loads(out)["settings"]
    assert (got["mode"], got["candidates"], got["selection"], got["temperature"]) == ("select", 7, "softmax", 0.5)
    code, out, err = _run("compose", "-g", "iql", "-d", "dql", "--mode", "native", "--json", "--home", home)
    assert code == 0, err
    assert json.loads(out)["settings"]["mode"] == "gradient"  # no rule recorded: plain gradient guidance
    code, out, err = _run("compat", "show", "iql", "dqlsel", "--mode", "native", "--json", "--home", home)
    assert code == 0 and json.loads(out)["verdict"] == "PASS", err
    code, _, err = _run("compose", "-g", "iql", "-d", "iql", "--mode", "native", "--home", home)
    assert code != 0 and "the diffusion model must be a diffusion artifact; 'iql' is guidance/iql:v1" in err
    # a bc model's native rule is its recipe's gai rule, read off its recorded recipe config; without one, it says so
    tensors, manifest = diffusion_source(toy(seed=0))
    with Hub(home=home) as h:
        h.push("diffusion", "bare-bc", (tensors, manifest.model_copy(update={"training": {"mode": "bc"}})))
    code, _, err = _run("compose", "-g", "iql", "-d", "bare-bc", "--mode", "native", "--home", home)
    assert code == ManifestError.exit_code and err == (
        "error: diffusion/bare-bc:v1: a bc model whose manifest records no recipe config: its recipe's guided rule "
        "(GAI) cannot be read; give the rule (--mode select ...)\n")


def test_compat_show_matrix_and_ls(home: str) -> None:
    code, out, _ = _run("compat", "show", "iql", "dql", "--json", "--home", home)
    first = json.loads(out)
    assert code == 0 and first["verdict"] == "PASS" and first["computed"] is True
    code, out, _ = _run("compat", "show", "--home", home, "iql", "dql", "--json")  # options anywhere after show
    again = json.loads(out)
    assert again["verdict"] == "PASS" and again["computed"] is False and again["created_at"] == first["created_at"]
    code, out, _ = _run("compat", "show", "far", "dql", "--home", home)
    assert code == 0 and out.startswith("FAIL") and "coverage" in out and "stored" in out
    code, out, _ = _run("compat", "matrix", "--json", "--home", home)
    m = json.loads(out)
    assert m["verdicts"] == {"guidance/far:v1": {"diffusion/dql:v1": "FAIL"},
                             "guidance/iql:v1": {"diffusion/dql:v1": "PASS"}}
    assert m["computed"] == 0  # both were answered above
    code, out, _ = _run("compat", "matrix", "--guidance", "i*", "--home", home)
    assert code == 0 and "guidance/iql:v1" in out and "far" not in out and "PASS" in out
    code, out, _ = _run("compat", "ls", "--verdict", "fail", "--json", "--home", home)
    rows = json.loads(out)
    assert [(r["guidance_ref"], r["verdict"]) for r in rows] == [("guidance/far:v1", "FAIL")]
    code, out, _ = _run("compat", "ls", "--home", home)
    assert code == 0 and "guidance/iql:v1" in out and "guidance/far:v1" in out
    code, _, err = _run("compat", "ls", "--verdict", "maybe", "--home", home)
    assert code == 2 and err.startswith("error: verdict must be one of")
    code, _, err = _run("compat", "show", "nope", "dql", "--home", home)
    assert code == 3 and err.startswith("error: no artifact named 'nope'")


def test_compat_without_a_sub_command_is_a_usage_error(home: str) -> None:
    # the bare form `compat G D` (once routed to `show`) is refused before any report is made
    code, out, err = _run("compat", "iql", "dql", "--home", home)
    assert code == 2 and out == "" and "No such command 'iql'" in err
    code, out, _ = _run("compat", "ls", "--json", "--home", home)
    assert code == 0 and json.loads(out) == []


def test_eval_on_hopper_stored_and_reused_and_report(tmp_path: Path) -> None:
    root = tmp_path / "hub"
    data = hopper_random(300)
    with Hub(home=root) as h:
        h.push("diffusion", "dql", diffusion_source(data))
        h.push("guidance", "idql", guidance_source(data))
        t, m = guidance_source(data, seed=1)
        curve = {"windows": 3, "points": [{"step": s, "loss/q": 1.0 / s, "time/step_ms": 2.0} for s in (10, 20, 30)]}
        h.push("guidance", "idql", (t, Manifest.model_validate({**m.model_dump(mode="json"),
                                                                 "details": {**m.details, "curve": curve}})))
        h.push("diffusion", "dql", diffusion_source(data, seed=2),
               lineage=[("guided_by", "idql:v1", {"frozen": True})])  # dql:v2 trained with idql:v1
    home = str(root)
    code, out, err = _run("compose", "-g", "idql:v1", "-d", "dql:v1", "--home", home)
    assert code == 0, err
    policy = out.strip().splitlines()[-1]
    args = ("--episodes", "2", "--envs", "2", "--seed", "3", "--json", "--home", home)
    code, out, err = _run("eval", policy, *args)
    assert code == 0, err
    first = json.loads(out)
    assert first["normalized_score"] is not None and len(first["returns"]) == 2 and first["seeds"] == [3, 4]
    assert first["env_version"] == "v5" and first["env_id"] == "Hopper-v5" and len(first["normalized_ci95"]) == 2
    assert first["reused"] is False and first["normalized_std"] >= 0
    code, out, _ = _run("eval", "--guidance", "idql:v1", "--diffusion", "dql:v1", *args)
    pair = json.loads(out)
    assert pair["reused"] is True and pair["returns"] == first["returns"]
    code, out, _ = _run("eval", "-g", "idql:v2", "-d", "dql:v1", *args)
    assert json.loads(out)["reused"] is False and json.loads(out)["guidance_ref"] == "guidance/idql:v2"
    code, out, _ = _run("eval", "dql:v2", *args)  # a diffusion model alone: its own guidance (guided_by)
    own = json.loads(out)
    assert code == 0 and own["guidance_ref"] == "guidance/idql:v1" and own["diffusion_ref"] == "diffusion/dql:v2"
    code, out, _ = _run("eval", policy, "--episodes", "2", "--envs", "2", "--seed", "3", "--home", home)
    assert code == 0 and "Hopper-v5" in out and "stored result" in out
    code, _, err = _run("eval", policy, "--guidance", "idql", "--home", home)
    assert code == 2 and err.startswith("error: eval takes either REF")
    code, out, err = _run("report", "--out", str(tmp_path / "rep"), "--json", "--home", home)
    assert code == 0, err
    rep = json.loads(out)
    assert rep["scores"] == 3 and (tmp_path / "rep" / "scores.png").stat().st_size > 1000
    assert rep["curves"] == 1 and (tmp_path / "rep" / "curve-guidance-idql-v2.png").stat().st_size > 1000
    table = (tmp_path / "rep" / "scores.md").read_text()
    assert "guidance/idql:v2 + diffusion/dql:v1" in table and policy in table
