"""The algorithms' per-domain settings table (modhub.algos.domains): pinned to the references' values."""

from __future__ import annotations

import numpy as np
import pytest

from modhub.algos.domains import DOMAIN_SETTINGS, RewardTransform, domain_settings
from modhub.errors import ConfigError


def test_antmaze_settings_are_the_references() -> None:
    domain, iql = domain_settings("iql", "D4RLAntMaze_UMaze-v5")
    assert domain == "antmaze" and iql.expectile == 0.9 and iql.temperature == 10.0
    assert iql.reward.apply([0.0, 1.0]).tolist() == [-1.0, 0.0]  # IQL's r - 1
    assert domain_settings("idql", "D4RLAntMaze_Large-v5")[1].reward.apply([1.0]).tolist() == [0.0]
    dql = domain_settings("dql", "D4RLAntMaze_Medium-v5")[1]
    assert dql.max_q_backup_samples == 10 and dql.reward.apply([0.0, 1.0]).tolist() == [-2.0, 2.0]  # (r - .5) * 4
    assert domain_settings("edp", "antmaze-large-play-v2")[1].reward.apply([1.0]).tolist() == [2.0]


def test_adroit_and_locomotion_settings() -> None:
    dql = domain_settings("dql", "AdroitHandPen-v1")[1]
    assert dql.eta_sweep == (0.0, 0.05, 0.1, 1.0)  # the paper's Table 8
    z = dql.reward.apply([1.0, 2.0, 3.0])
    assert z.mean() == pytest.approx(0.0) and z.std() == pytest.approx(1.0)
    m = domain_settings("edp", "AdroitHandDoor-v1")[1].reward.apply([2.0, 4.0, 6.0])
    assert m.tolist() == [-1.0, 0.0, 1.0]
    assert domain_settings("iql", "AdroitHandHammer-v1")[1].expectile == 0.7
    domain, loco = domain_settings("dql", "Hopper-v5")
    assert domain == "locomotion" and loco.reward.apply([3.0]).tolist() == [3.0] and loco.max_q_backup_samples is None
    assert all(s.source for s in DOMAIN_SETTINGS.values())
    assert domain_settings("iql", "D4RLAntMaze_UMaze-v5")[1].as_config()["reward"] == \
        {"kind": "affine", "scale": 1.0, "shift": -1.0}
    with pytest.raises(ConfigError, match="unknown reward transform"):
        RewardTransform(kind="log").apply(np.ones(2))
