"""A multi-step learning test where a reward shift changes the optimal policy: an alive bonus with terminals.

Why: every other policy test is a one-step bandit, where any affine reward transform leaves the
best action unchanged, so a recipe that trains on shifted rewards passes them. Locomotion is not
like that: each step pays an alive bonus, and falling ends the episode. Shifting the rewards
(EDP's min-max to [−1, 1], which modhub once applied on locomotion) turns the bonus negative, and
then a policy that ends episodes early is *optimal* in the critic's frame.

The problem (:func:`alive_dataset`): a ring of :data:`RING` positions, observation = position in
[−1, 1]; the action is one number in [−1, 1]. ``a ≥ 0`` walks on (reward 1, never terminal); ``a <
0`` falls (reward :data:`FALL_REWARD` > 1, terminal). With raw rewards and γ = 0.99, walking is
worth ~1/(1 − γ) = 100 and falling 1.2; min-max shifted, walking pays −1 forever and falling +1. The
behaviour data is uniform in the action, so the critic must bootstrap through non-terminal
transitions to see it (falling pays more *per step*: only the bootstrapped future makes walking
better). The whole recipe path runs (``train_diffusion``: the recipe's reward frame, its joint
critic, its actor loss and its ``act()`` rule), for DQL and EDP.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.data.dataset import OfflineDataset
from modhub.training.checkpoint import CHECKPOINTS, latest_checkpoint, load_checkpoint
from modhub.training.run import train_diffusion

RING = 8
FALL_REWARD = 1.2
HORIZON = 40


def _obs(pos: np.ndarray) -> np.ndarray:
    return (2.0 * pos / (RING - 1) - 1.0).astype(np.float32).reshape(-1, 1)


def alive_dataset(n: int = 4096, seed: int = 0) -> OfflineDataset:
    """Uniform behaviour on the ring: each transition from a uniform position with a uniform action."""
    rng = np.random.default_rng(seed)
    pos = rng.integers(0, RING, n)
    act = rng.uniform(-1.0, 1.0, (n, 1)).astype(np.float32)
    falls = act[:, 0] < 0
    return OfflineDataset(observations=_obs(pos), actions=act,
                          rewards=np.where(falls, FALL_REWARD, 1.0).astype(np.float32),
                          next_observations=_obs(np.where(falls, pos, (pos + 1) % RING)),
                          terminals=falls, timeouts=np.zeros(n, dtype=np.bool_), env_id="AliveRing-v0",
                          metadata={"generator": "tests/test_algos_alive.py"})


def rollout_return(act: Any, episodes: int = 8, seed: int = 0) -> float:
    """Mean raw return over ``episodes`` of at most :data:`HORIZON` steps from position 0, acting by ``act``."""
    g = torch.Generator().manual_seed(seed)
    total = 0.0
    alive = np.ones(episodes, dtype=np.bool_)
    pos = np.zeros(episodes, dtype=np.int64)
    for _ in range(HORIZON):
        a = act(torch.from_numpy(_obs(pos)), g).detach().numpy()[:, 0]
        falls = alive & (a < 0)
        total += float(np.where(falls, FALL_REWARD, 0.0).sum() + (alive & ~falls).sum())
        alive &= ~falls
        pos = (pos + 1) % RING
    return total / episodes


@pytest.mark.parametrize("algo", ["dql", "edp"])
def test_alive_bonus_policy_keeps_walking(algo: str, tmp_path: Path) -> None:
    """The joint recipe walks (return near the horizon); one that trained on shifted rewards falls at once."""
    data = alive_dataset()
    fast = {"critic_training.target.decay": 0.95, "critic_training.optim.lr": 1e-3}  # a target that keeps up
    (diff, _) = train_diffusion(data, algo=algo, mode="joint", steps=400, seed=0, hidden=32, diffusion_steps=5,
                                batch_size=64, out_dir=tmp_path / algo, ckpt_every=None, overrides=fast)
    recipe_cfg = diff.manifest.training["recipe"]
    assert recipe_cfg["data"]["reward"] == "raw"
    cls = {"dql": (DQLConfig, DQL), "edp": (EDPConfig, EDP)}[algo]
    recipe = cls[1](cls[0].model_validate(recipe_cfg))
    ckpt = latest_checkpoint(tmp_path / algo / "checkpoints", CHECKPOINTS)
    assert ckpt is not None
    load_checkpoint(ckpt, modules=recipe.modules, emas=recipe.emas)

    # the critic has bootstrapped: walking is worth more than falling at every position
    states = torch.from_numpy(_obs(np.arange(RING)))
    with torch.no_grad():
        q_walk = recipe.inference_critic().q_min(states, torch.full((RING, 1), 0.5))
        q_fall = recipe.inference_critic().q_min(states, torch.full((RING, 1), -0.5))
    assert (q_walk > q_fall + 0.5).all(), (q_walk, q_fall)
    # and the policy walks: a falling-first policy returns 1.2, the walking one up to the horizon (40).
    # Measured at this budget: DQL 30.6, EDP 27.1 with raw rewards; both 1.2 when trained min-max shifted
    # (``data.reward = "minmax"``, EDP's old default): the critic then values falling 0.7-0.8, walking about -1.
    ret = rollout_return(recipe.act)
    assert ret > HORIZON / 4, ret
