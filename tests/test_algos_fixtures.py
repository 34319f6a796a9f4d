"""Tiny offline-RL problems with known answers, shared by the ``test_algos_*`` learning tests.

Two in-memory datasets, small enough that a learning test takes seconds on one CPU thread:

- :func:`bandit`: a one-step problem (every transition terminal) whose behaviour actions are
  bimodal, 70% near −0.5 and 30% near +0.5, with reward ``r = a + 0.5`` (0 at the frequent mode,
  1 at the rare one). BC must reproduce both modes in their proportions; a guided policy must
  pick the rare high-reward mode. A smooth reward gives the critic a usable action gradient, so
  inference-time gradient guidance has something to follow.
- :func:`chain`: a deterministic 5-state chain, one-hot observations, actions −1 (left) and +1
  (right), reward 1 for stepping into the terminal right end. Its values are computed exactly
  (:func:`chain_q_policy`, :func:`chain_q_expectile`) to check in-sample critics against.

The file also holds :func:`train`, a minimal driver with the training loop's contract (update,
then each EMA in name order), so the learning tests do not depend on checkpointing machinery.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

import numpy as np
import torch
from torch import Tensor

from modhub.training.loop import Precision, precision_context

CHAIN_STATES = 5  # states 0..4; 4 is terminal and never a start state
CHAIN_GAMMA = 0.9
BANDIT_LOW, BANDIT_HIGH, BANDIT_P_HIGH = -0.5, 0.5, 0.3


def bandit(n: int = 2048, obs_dim: int = 2, seed: int = 0) -> dict[str, Tensor]:
    """One-step bimodal bandit: obs ~ N(0, I) (irrelevant), a ≈ ±0.5, r = a + 0.5, all terminal."""
    g = torch.Generator().manual_seed(seed)
    high = torch.rand(n, 1, generator=g) < BANDIT_P_HIGH
    act = torch.where(high, BANDIT_HIGH, BANDIT_LOW) + 0.05 * torch.randn(n, 1, generator=g)
    act = act.clamp(-1.0, 1.0)
    obs = torch.randn(n, obs_dim, generator=g)
    return {"obs": obs, "act": act, "rew": act + 0.5, "next_obs": torch.randn(n, obs_dim, generator=g),
            "not_done": torch.zeros(n, 1)}


def chain_step(s: int, a: int) -> tuple[int, float, bool]:
    """Deterministic chain dynamics: move by ``a`` (−1 or +1), walls at 0; entering the last state pays 1 and ends."""
    s2 = min(max(s + a, 0), CHAIN_STATES - 1)
    done = s2 == CHAIN_STATES - 1
    return s2, float(done), done


def chain(copies: int = 64) -> dict[str, Tensor]:
    """Every (state, action) pair of the chain, each ``copies`` times: a uniform behaviour policy."""
    rows: list[tuple[int, int, int, float, bool]] = []
    for s in range(CHAIN_STATES - 1):
        for a in (-1, 1):
            s2, r, done = chain_step(s, a)
            rows += [(s, a, s2, r, done)] * copies
    eye = torch.eye(CHAIN_STATES)
    return {
        "obs": eye[[r[0] for r in rows]],
        "act": torch.tensor([[float(r[1])] for r in rows]),
        "rew": torch.tensor([[r[3]] for r in rows]),
        "next_obs": eye[[r[2] for r in rows]],
        "not_done": torch.tensor([[0.0 if r[4] else 1.0] for r in rows]),
    }


def chain_obs(states: list[int]) -> Tensor:
    return torch.eye(CHAIN_STATES)[states]


def chain_q_policy(p_right: Callable[[int], float], gamma: float = CHAIN_GAMMA) -> np.ndarray:
    """Exact Q^π[s, i] (i = 0 for left, 1 for right) of a policy moving right with probability ``p_right(s)``."""
    q = np.zeros((CHAIN_STATES - 1, 2))
    for _ in range(2000):  # contraction by gamma: 2000 sweeps are exact to float precision
        v = np.array([(1 - p_right(s)) * q[s, 0] + p_right(s) * q[s, 1] for s in range(CHAIN_STATES - 1)])
        new = np.zeros_like(q)
        for s in range(CHAIN_STATES - 1):
            for i, a in enumerate((-1, 1)):
                s2, r, done = chain_step(s, a)
                new[s, i] = r + (0.0 if done else gamma * v[s2])
        q = new
    return q


def chain_q_expectile(tau: float, gamma: float = CHAIN_GAMMA) -> tuple[np.ndarray, np.ndarray]:
    """IQL's fixed point on the chain under the uniform behaviour policy: Q = r + γV(s'), V = expectile_τ of Q.

    For two equally likely actions the τ-expectile (τ ≥ 0.5) of {q_lo, q_hi} solves
    τ(q_hi − v) = (1 − τ)(v − q_lo), i.e. v = τ·q_hi + (1 − τ)·q_lo.
    """
    q = np.zeros((CHAIN_STATES - 1, 2))
    v = np.zeros(CHAIN_STATES - 1)
    for _ in range(2000):
        v = tau * q.max(axis=1) + (1 - tau) * q.min(axis=1)
        new = np.zeros_like(q)
        for s in range(CHAIN_STATES - 1):
            for i, a in enumerate((-1, 1)):
                s2, r, done = chain_step(s, a)
                new[s, i] = r + (0.0 if done else gamma * v[s2])
        q = new
    return q, v


def batches(data: Mapping[str, Tensor], batch_size: int, seed: int) -> Iterator[dict[str, Tensor]]:
    """Endless seeded uniform batches with replacement (the shape contract of ``modhub.data.sampler``)."""
    g = torch.Generator().manual_seed(seed)
    n = next(iter(data.values())).shape[0]
    while True:
        idx = torch.randint(0, n, (batch_size,), generator=g)
        yield {k: v[idx] for k, v in data.items()}


def train(algo: object, data: Mapping[str, Tensor], steps: int, batch_size: int = 128, seed: int = 0,
          start: int = 0, precision: Precision = "fp32") -> list[Mapping[str, float]]:
    """Drive ``algo`` for ``steps`` steps as the training loop does.

    ``update`` (in the loop's precision context), then EMAs in name order.
    """
    torch.manual_seed(seed)
    stream = batches(data, batch_size, seed)
    logs = []
    for step in range(start, start + steps):
        with precision_context(precision):
            logs.append(algo.update(next(stream), step))  # type: ignore[attr-defined]
        for name in sorted(algo.emas):  # type: ignore[attr-defined]
            algo.emas[name].update(step)  # type: ignore[attr-defined]
    return logs


# -- the fixtures' own checks: the known answers must be right before anything is tested against them --


def test_chain_policy_values_by_hand() -> None:
    q = chain_q_policy(lambda s: 1.0)
    g = CHAIN_GAMMA
    assert np.allclose(q[:, 1], [g**3, g**2, g, 1.0])
    assert np.allclose(q[:, 0], [g**4, g**4, g**3, g**2])  # left from 0 bumps the wall and stays at 0


def test_chain_expectile_bounds() -> None:
    q_star = chain_q_policy(lambda s: 1.0)
    q_beh = chain_q_policy(lambda s: 0.5)
    q_07, _ = chain_q_expectile(0.7)
    q_05, _ = chain_q_expectile(0.5)
    assert np.allclose(q_05, q_beh)  # the 0.5-expectile is the mean: SARSA of the behaviour policy
    assert (q_beh - 1e-9 <= q_07).all() and (q_07 <= q_star + 1e-9).all()
    assert np.allclose(chain_q_expectile(1.0)[0], q_star)


def test_bandit_modes() -> None:
    d = bandit(4096)
    high = (d["act"] > 0).float().mean().item()
    assert abs(high - BANDIT_P_HIGH) < 0.03
    assert torch.allclose(d["rew"], d["act"] + 0.5)
    assert (d["not_done"] == 0).all()
