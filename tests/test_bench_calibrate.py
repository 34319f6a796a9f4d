from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from modhub.bench.calibrate import calibrate, shipped_dataset, write_calibration
from modhub.data.dataset import OfflineDataset
from modhub.data.synthetic import toy_dataset
from modhub.errors import NotFound


def _make(name: str, size: int, seed: int) -> OfflineDataset:
    if name == "missing":
        raise NotFound("no shipped policy for 'missing'")
    base = toy_dataset(40, seed=seed)
    if name == "far":  # another behaviour: states and actions elsewhere
        return base.replace(observations=base.observations + 3, next_observations=base.next_observations + 3)
    if name == "elsewhere":  # the same states in another environment (as two mazes share the ant frame)
        return base.replace(env_id="Other-v0")
    return base


def test_calibration_separates_aligned_from_shifted_pairs(tmp_path: Path) -> None:
    cal = calibrate(["near", "far", "missing"], size=1000, seeds=(0, 1), make=_make)
    assert set(cal.datasets) == {"near@seed0", "near@seed1", "far@seed0", "far@seed1"}
    aligned = [p for p in cal.pairs if p.relation == "aligned"]
    shifted = [p for p in cal.pairs if p.relation == "shifted"]
    assert len(aligned) == 4 and len(shifted) == 8
    assert min(p.coverage for p in aligned) > max(p.coverage for p in shifted)
    assert all(p.verdict == "FAIL" for p in shifted)
    path = write_calibration(cal, tmp_path / "calibration.md", "modhub bench calibrate --test")
    text = path.read_text()
    assert "modhub bench calibrate --test" in text and "| far@seed0 | near@seed0 | shifted |" in text
    assert path.with_suffix(".json").exists()
    assert {p.env for p in cal.pairs} == {"PASS"}


def test_calibration_shows_the_env_check_beside_the_metrics(tmp_path: Path) -> None:
    """Same states, another environment: the metrics pass, the composer's env check refuses the pair."""
    cal = calibrate(["near", "elsewhere"], size=1000, seeds=(0,), make=_make)
    assert cal.env_ids == {"near@seed0": "Toy-v0", "elsewhere@seed0": "Other-v0"}
    assert [(p.verdict, p.env) for p in cal.pairs] == [("PASS", "FAIL"), ("PASS", "FAIL")]
    text = write_calibration(cal, tmp_path / "c.md", "modhub bench calibrate --test").read_text()
    assert "| near@seed0 | elsewhere@seed0 | shifted | 1.000 | -0.0007 | 0.000 | PASS | FAIL |" in text
    assert "verdicts {'PASS': 2, 'WARN': 0, 'FAIL': 0}; refused by the env check: 2" in text


@pytest.mark.gym
@pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None, reason="needs gymnasium-robotics")
def test_default_maker_rolls_out_the_shipped_policy_of_each_domain() -> None:
    """AntMaze names go to the shipped goal-reaching ant (29-d frame), locomotion names to the SAC policies."""
    import json

    from modhub.behaviour.collect import ASSETS_DIR

    ant = shipped_dataset("antmaze-umaze", 30, 0)
    shipped = json.loads((ASSETS_DIR / "antgoal.json").read_text())["policies"]["goal-reaching"]
    assert ant.env_id == "D4RLAntMaze_UMaze-v5" and ant.observations.shape == (30, 29)
    assert ant.metadata["behaviour_policy"]["sha256"] == shipped["sha256"]
    hopper = shipped_dataset("hopper-medium", 30, 0)
    assert hopper.env_id == "Hopper-v5" and hopper.observations.shape == (30, 11)
