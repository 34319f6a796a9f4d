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
