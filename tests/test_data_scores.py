"""D4RL reference returns, pinned to D4RL's literal values.

``d4rl/infos.py`` (Farama-Foundation/D4RL, commit 89141a6; copied in modhub/data/scores.py's
docstring): REF_MIN_SCORE / REF_MAX_SCORE per environment family. Written out here by hand, not
read from ``D4RL_REF_SCORES``, so that changing any number in the source fails a test.
"""

from __future__ import annotations

import numpy as np
import pytest

from modhub.data.scores import D4RL_REF_SCORES, env_family, normalized_score
from modhub.errors import ConfigError

D4RL_INFOS: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
    "antmaze": (0.0, 1.0),  # sparse goal reward: the normalised score is the success rate x 100
    # d4rl/hand_manipulation_suite/__init__.py: *_RANDOM_SCORE, *_EXPERT_SCORE
    "pen": (96.262799, 3076.8331017826877),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
    "door": (-56.512833, 2880.5693087298737),
}


def test_every_family_has_d4rls_literal_pair() -> None:
    # Equality of the whole table: a new family must be pinned here too.
    assert D4RL_REF_SCORES == D4RL_INFOS


@pytest.mark.parametrize(("env_id", "family"), [
    ("Hopper-v5", "hopper"), ("hopper-medium-v2", "hopper"), ("HalfCheetah-v5", "halfcheetah"),
    ("halfcheetah-expert-v2", "halfcheetah"), ("Walker2d-v5", "walker2d"), ("walker2d-random-v2", "walker2d"),
    ("Ant-v5", "ant"), ("ant-medium-replay-v2", "ant"), ("antmaze-large-diverse-v2", "antmaze"),
    ("D4RLAntMaze_UMaze-v5", "antmaze"), ("AdroitHandPen-v1", "pen"), ("hammer-expert-v1", "hammer"),
    ("relocate-cloned-v1", "relocate"), ("AdroitHandDoor-v1", "door"),
])
def test_random_scores_0_and_expert_scores_100(env_id: str, family: str) -> None:
    lo, hi = D4RL_INFOS[family]
    assert env_family(env_id) == family
    np.testing.assert_allclose(normalized_score(env_id, [lo, hi, (lo + hi) / 2]), [0.0, 100.0, 50.0], atol=1e-9)


def test_unknown_family_names_itself_and_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"no D4RL reference scores for env 'Humanoid-v5'; known families: ant, "):
        env_family("Humanoid-v5")
