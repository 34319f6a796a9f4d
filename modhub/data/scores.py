"""D4RL-normalised scores.

``score = 100 * (return - random) / (expert - random)`` with D4RL's reference returns.

Source: ``d4rl/infos.py`` (Farama-Foundation/D4RL, commit 89141a6): REF_MIN_SCORE is the mean
return of a uniform-random policy, REF_MAX_SCORE that of D4RL's expert policy. The same pair is
used for every dataset level (random, medium, medium-replay, medium-expert, expert) and for the
v0/v1/v2 dataset ids. D4RL returns a fraction; papers (and modhub) print it x100. AntMaze's pair is (0, 1), so its score
is the success rate x 100; Adroit's pairs are D4RL's for its ``*-v0``/``*-v1`` datasets.

modhub rolls out gymnasium's MuJoCo **v5** environments, not the mujoco-py v2 ones behind D4RL.
v5 differs in small ways (Hopper/Walker2d reward details at termination, Walker2d foot friction,
default frame skips unchanged, observation layout unchanged), so a v5 score is "D4RL-normalised"
by convention: comparable in scale, not bit-for-bit with published D4RL numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from modhub.errors import ConfigError

#: env family -> (REF_MIN_SCORE, REF_MAX_SCORE) from d4rl/infos.py
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
    # AntMaze: the return of an evaluation episode is 1 if the goal was reached (sparse reward, the
    # episode ends there), so the normalised score is the success rate x 100.
    "antmaze": (0.0, 1.0),
    # Adroit (d4rl/infos.py, the same pair for human, cloned and expert)
    "pen": (96.262799, 3076.8331017826877),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
    "door": (-56.512833, 2880.5693087298737),
}

#: gymnasium env id prefix -> D4RL env family
_ENV_FAMILIES: dict[str, str] = {
    "hopper": "hopper",
    "halfcheetah": "halfcheetah",
    "walker2d": "walker2d",
    "ant": "ant",
    "antmaze": "antmaze",
    "d4rlantmazeumaze": "antmaze",  # modhub's AntMaze evaluation ids (modhub.data.domains.EVAL_ENV)
    "d4rlantmazemedium": "antmaze",
    "d4rlantmazelarge": "antmaze",
    "pen": "pen", "hammer": "hammer", "relocate": "relocate", "door": "door",
    "adroithandpen": "pen", "adroithandhammer": "hammer", "adroithandrelocate": "relocate", "adroithanddoor": "door",
}


def env_family(env_id: str) -> str:
    """Map ``Hopper-v5``, ``hopper-medium-v2``, ``hopper`` ... to the D4RL family ``hopper``."""
    key = env_id.lower().split("-")[0].replace("_", "")
    family = _ENV_FAMILIES.get(key)
    if family is None:
        known = ", ".join(sorted(D4RL_REF_SCORES))
        raise ConfigError(f"no D4RL reference scores for env {env_id!r}; known families: {known}")
    return family


def normalized_score(env_id: str, returns: float | Sequence[float] | np.ndarray) -> np.ndarray:
    """D4RL-normalised score(s), x100, for raw episode return(s) in ``env_id``."""
    lo, hi = D4RL_REF_SCORES[env_family(env_id)]
    return 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)
