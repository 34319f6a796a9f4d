"""The CLI: thin commands, refs as the last line, --json objects, one-line errors with exit codes."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from modhub.artifacts import Manifest, write_artifact
from modhub.cli import app

runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), prog_name="modhub")
    return res.exit_code, res.stdout, res.stderr


def _file(tmp_path: Path, seed: int) -> Path:
    import numpy as np

    p = tmp_path / f"g{seed}.safetensors"
    write_artifact(p, {"w": np.full(3, seed, np.float32)}, Manifest(kind="guidance", algo="iql", seed=seed))
    return p


def test_push_ls_show_alias_lineage_rm(tmp_path: Path) -> None:
    home = str(tmp_path / "hub")
    code, out, _ = _run("push", "guidance", "iql", str(_file(tmp_path, 1)), "--home", home)
    assert code == 0 and out.strip().splitlines()[-1] == "guidance/iql:v1"
    code, out, _ = _run("push", "guidance", "iql", str(_file(tmp_path, 1)), "--home", home)
    assert "already stored" in out and out.strip().splitlines()[-1] == "guidance/iql:v1"
    code, out, _ = _run("push", "guidance", "iql", str(_file(tmp_path, 2)), "--alias", "best", "--json", "--home", home)
    assert code == 0 and json.loads(out)["ref"] == "guidance/iql:v2"
    code, out, _ = _run("push", "diffusion", "dql", str(_file(tmp_path, 3)), "--home", home)
    assert code == 2  # the file's manifest says guidance
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps({"kind": "diffusion", "algo": "dql"}))
    code, out, _ = _run("push", "diffusion", "dql", str(_file(tmp_path, 3)), "--manifest", str(manifest),
                        "--guided-by", "iql@best", "--home", home)
    assert code == 0 and out.strip().splitlines()[-1] == "diffusion/dql:v1"
    code, out, _ = _run("ls", "--json", "--home", home)
    rows = json.loads(out)
    assert [(r["kind"], r["name"], r["version"], r["ref"]) for r in rows] == [
        ("diffusion", "dql", 1, "diffusion/dql:v1"), ("guidance", "iql", 1, "guidance/iql:v1"),
        ("guidance", "iql", 2, "guidance/iql:v2")]
    assert all(len(r["sha256"]) == 64 for r in rows)
    code, out, _ = _run("ls", "guidance", "--home", home)
    assert code == 0 and "guidance/iql:v2" in out and "dql" not in out
    code, out, _ = _run("show", "dql", "--json", "--home", home)
    assert json.loads(out)["parents"][0]["parent_ref"] == "guidance/iql:v2"
    code, out, _ = _run("lineage", "guidance/iql:v2", "--down", "--home", home)
    assert code == 0 and "diffusion/dql:v1" in out
    code, out, _ = _run("alias", "set", "iql:v1", "best", "--expect", "v2", "--home", home)
    assert code == 0 and out.strip() == "guidance/iql@best -> guidance/iql:v1"
    code, out, _ = _run("rm", "iql:v1", "--home", home)
    assert code == 0
    code, out, _ = _run("pull", "iql", "--out", str(tmp_path / "x.safetensors"), "--home", home)
    assert code == 0 and (tmp_path / "x.safetensors").read_bytes() == _file(tmp_path, 2).read_bytes()
    code, out, _ = _run("verify", "--all", "--home", home)
    assert code == 0 and out.strip().endswith("ok")


def test_errors_are_one_line_with_exit_codes(tmp_path: Path) -> None:
    home = str(tmp_path / "hub")
    cases = [
        (("show", "nope"), 3, "error: no artifact named 'nope'"),
        (("show", "Bad Ref"), 2, "error: ref 'Bad Ref' contains whitespace"),
        (("push", "guidance", "x", str(tmp_path / "missing.safetensors")), 3, "error: file"),
        (("alias", "set", "x:v1", "latest"), 2, "error: "),
        (("gc", "--grace", "soon"), 2, "error: invalid duration"),
        (("verify",), 2, "error: verify needs either a REF or --all"),
    ]
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(b"\x80\x04\x95" + b"\x00" * 20)
    cases.append((("push", "guidance", "x", str(evil)), 4, "error: "))
    for args, code, start in cases:
        got, out, err = _run(*args, "--home", home)
        assert got == code, (args, out, err)
        assert err.startswith(start) and len(err.strip().splitlines()) == 1, (args, err)
        assert "Traceback" not in out + err


def test_export_import_and_db_commands(tmp_path: Path) -> None:
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    _run("push", "guidance", "iql", str(_file(tmp_path, 1)), "--home", a)
    bundle = tmp_path / "bundle.tar"
    code, out, _ = _run("export", "iql", "--out", str(bundle), "--home", a)
    assert code == 0 and bundle.exists()
    code, out, _ = _run("import", str(bundle), "--home", b)
    assert code == 0 and out.strip().splitlines()[-1] == "guidance/iql:v1"
    code, out, _ = _run("import", str(bundle), "--json", "--home", b)
    assert json.loads(out)["ref"] == "guidance/iql:v1" and json.loads(out)["imported"][0]["existed"]
    code, out, _ = _run("db", "status", "--json", "--home", b)
    assert json.loads(out)["up_to_date"] is True
    code, out, _ = _run("db", "upgrade", "--home", b)
    assert code == 0 and "already at" in out


def test_quickstart_story_on_a_tiny_budget(tmp_path: Path) -> None:
    """The main job end to end: same-data swap composes, foreign guidance is refused, scores stored."""
    args = ("quickstart", "--home", str(tmp_path / "qs"), "--size", "600", "--guidance-steps", "20",
            "--diffusion-steps", "10", "--episodes", "1", "--hidden", "32", "--no-zoo")  # the zoo: tests/test_zoo.py
    code, out, err = _run(*args, "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["swap_verdict"] in ("PASS", "WARN") and res["foreign_verdict"] == "FAIL"
    assert res["ref"].startswith("policy/") and len(res["scores"]) == 3
    assert all(s["normalized_score"] is not None for s in res["scores"])
    code, out, err = _run(*args, "--json")  # rerun on the same hub: identical datasets are reused, not copied
    assert code == 0, err
    again = json.loads(out)
    assert (again["refs"]["medium"], again["refs"]["random"]) == (res["refs"]["medium"], res["refs"]["random"])
    code, out, err = _run(*args)
    assert code == 0, err
    assert "Short run (10 diffusion steps, not converged)" in out and "the behaviour data itself" in out
    assert out.strip().splitlines()[-1].startswith("policy/hopper-medium-n600-dql-with-hopper-medium-n600-iql:v")

