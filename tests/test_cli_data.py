"""``modhub data``: make / import / ls / show, refs as the last line, --json objects, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_hub_data import _flat
from typer.testing import CliRunner

from modhub.cli import app

runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), prog_name="modhub")
    return res.exit_code, res.stdout, res.stderr


def test_make_show_ls(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium")
    home = str(tmp_path / "hub")
    code, out, _ = _run("data", "make", "hopper-random", "--size", "2000", "--home", home)
    assert code == 0 and out.strip().splitlines()[-1] == "dataset/hopper-random-n2000:v1"
    assert "2000 transitions" in out
    code, out, _ = _run("data", "make", "hopper-random", "--size", "2000", "--json", "--home", home)
    made = json.loads(out)
    assert code == 0 and made["ref"] == "dataset/hopper-random-n2000:v1" and made["existed"] is True
    code, out, _ = _run("data", "show", "hopper-random-n2000", "--json", "--home", home)
    info = json.loads(out)
    same = set(made) - {"existed", "generated_by", "normstats"}  # make reports no lineage, show does
    assert code == 0 and {k: info[k] for k in same} == {k: made[k] for k in same}
    assert info["ref"] == "dataset/hopper-random-n2000:v1" and info["size"] == 2000 and info["env_id"] == "Hopper-v5"
    assert info["episodes"] == info["terminals"] + info["timeouts"] and info["episodes"] >= 10
    assert info["return_min"] <= info["return_mean"] <= info["return_max"]
    assert set(info["normalized_score"]) == {"mean", "min", "max"} and abs(info["normalized_score"]["mean"]) < 5
    assert len(info["digest"]) == 64 and len(info["sha256"]) == 64
    assert info["generated_by"] == ["policy/hopper-random-behaviour:v1"]
    assert info["normstats"] == ["normstats/hopper-random-n2000-zscore:v1"]
    assert info["behaviour_policy"]["kind"] == "uniform-random" and info["recipe"] == "hopper-random"
    code, out, _ = _run("data", "show", "hopper-random-n2000", "--home", home)
    assert code == 0 and "normalised score" in out and "generated_by     policy/hopper-random-behaviour:v1" in out
    code, out, _ = _run("data", "ls", "--json", "--home", home)
    assert [r["ref"] for r in json.loads(out)] == ["dataset/hopper-random-n2000:v1"]  # normstats/policy not listed
    code, out, _ = _run("data", "ls", "--home", home)
    assert code == 0 and "dataset/hopper-random-n2000:v1" in out and "Hopper-v5" in out


def test_import_and_bad_file(tmp_path: Path) -> None:
    home = str(tmp_path / "hub")
    good = tmp_path / "run.npz"
    np.savez(good, **_flat())
    code, out, _ = _run("data", "import", str(good), "--name", "mine", "--env-id", "hopper-medium-v2", "--json",
                        "--home", home)
    got = json.loads(out)
    assert code == 0 and got["ref"] == "dataset/mine:v1" and got["existed"] is False
    assert (got["size"], got["episodes"], got["return_mean"]) == (8, 3, 10.0)
    code, out, _ = _run("data", "import", str(good), "--home", home)
    assert code == 0 and out.strip().splitlines()[-1] == "dataset/run:v1"

    flat = _flat()
    flat["rewards"][2] = np.inf
    bad = tmp_path / "bad.npz"
    np.savez(bad, **flat)
    code, out, err = _run("data", "import", str(bad), "--home", home)
    assert code != 0 and out == ""
    assert err.strip().splitlines() == ["error: rewards: 1 non-finite value(s) (inf), first at row 2"]
    code, out, _ = _run("data", "ls", "--json", "--home", home)
    assert [r["ref"] for r in json.loads(out)] == ["dataset/mine:v1", "dataset/run:v1"]
    code, _, err = _run("data", "show", "nope", "--home", home)
    assert code != 0 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    code, _, err = _run("data", "make", "hopper-nope", "--home", home)
    assert code != 0 and "hopper-medium-replay" in err
