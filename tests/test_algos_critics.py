"""In-sample and TD critics on the chain MDP match exact values (issue 4, "tests that show learning")."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_algos_fixtures import CHAIN_GAMMA, chain, chain_obs, chain_q_expectile, chain_q_policy, train

from modhub.algos.common import OptimConfig
from modhub.algos.iql import IQL, IQLConfig, expectile_loss
from modhub.algos.td import TD, CriticTrainConfig, TDConfig
from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.ema import EMAConfig

FAST = OptimConfig(lr=1e-3)
FAST_TARGET = EMAConfig.polyak(0.05)  # the fixed point does not depend on τ; a faster target gets there in seconds


def _q_table(critic: torch.nn.Module) -> np.ndarray:
    """Learned min-Q as a (state, [left, right]) table over the chain's non-terminal states."""
    obs = chain_obs([0, 1, 2, 3] * 2)
    act = torch.tensor([[-1.0]] * 4 + [[1.0]] * 4)
    with torch.no_grad():
        return critic.q_min(obs, act).reshape(2, 4).T.numpy()


def test_expectile_loss_weights() -> None:
    d = torch.tensor([-2.0, 0.0, 3.0])
    assert torch.allclose(expectile_loss(d, 0.7), torch.tensor([0.3 * 4, 0.0, 0.7 * 9]))


def test_iql_matches_expectile_fixed_point() -> None:
    torch.manual_seed(0)
    cfg = IQLConfig.create(5, 1, hidden=32, discount=CHAIN_GAMMA, critic_optim=FAST, value_optim=FAST,
                           target=FAST_TARGET)
    algo = IQL(cfg)
    assert cfg.expectile == 0.7
    train(algo, chain(), 600, batch_size=64)
    q, v = chain_q_expectile(0.7)
    assert np.abs(_q_table(algo.critic) - q).max() < 0.06
    with torch.no_grad():
        v_hat = algo.value(chain_obs([0, 1, 2, 3])).numpy()
    assert np.abs(v_hat - v).max() < 0.06
    # the 0.7-expectile sits strictly between the behaviour value and the optimum: IQL is not SARSA
    assert (v > chain_q_policy(lambda s: 0.5).mean(axis=1) + 0.02).all()


def test_td_critic_of_given_policy() -> None:
    torch.manual_seed(0)
    cfg = TDConfig.create(5, 1, stage1=False, hidden=32,
                          training=CriticTrainConfig(discount=CHAIN_GAMMA, optim=FAST, target=FAST_TARGET))
    algo = TD(cfg, policy=lambda s: torch.ones(s.shape[0], 1))  # always right
    assert set(algo.modules) == {"critic"} and set(algo.optimizers) == {"critic"}
    train(algo, chain(), 600, batch_size=64)
    assert np.abs(_q_table(algo.critic) - chain_q_policy(lambda s: 1.0)).max() < 0.06


def test_td_max_q_backup_recovers_optimal_values() -> None:
    """Max over 10 uniform-random next actions ≈ max over both actions: Q* of the chain."""
    torch.manual_seed(0)
    cfg = TDConfig.create(5, 1, stage1=False, hidden=32,
                          training=CriticTrainConfig(discount=CHAIN_GAMMA, optim=FAST, target=FAST_TARGET,
                                                     max_q_backup=True))

    def coin(s: torch.Tensor) -> torch.Tensor:
        return torch.randint(0, 2, (s.shape[0], 1)).float() * 2 - 1

    algo = TD(cfg, policy=coin)
    train(algo, chain(), 600, batch_size=64)
    q_star = chain_q_policy(lambda s: 1.0)
    assert np.abs(_q_table(algo.critic) - q_star).max() < 0.06


@pytest.mark.slow
def test_stage1_behaviour_critic() -> None:
    """Stage 1: the BC diffusion actor learns the uniform behaviour; the critic its SARSA values."""
    torch.manual_seed(0)
    cfg = TDConfig.create(5, 1, stage1=True, hidden=32,
                          training=CriticTrainConfig(discount=CHAIN_GAMMA, optim=FAST, target=FAST_TARGET))
    cfg = cfg.model_copy(update={"behaviour": cfg.behaviour.model_copy(
        update={"optim": FAST, "ema": EMAConfig.polyak(0.05)})})
    algo = TD(cfg)
    assert set(algo.modules) == {"critic", "actor"}
    train(algo, chain(), 1500, batch_size=128)
    assert np.abs(_q_table(algo.critic) - chain_q_policy(lambda s: 0.5)).max() < 0.1


def test_td_needs_exactly_one_action_source() -> None:
    with pytest.raises(ConfigError):
        TD(TDConfig.create(5, 1, stage1=True), policy=lambda s: s[:, :1])
    with pytest.raises(ConfigError):
        TD(TDConfig.create(5, 1, stage1=False))


def test_td_rejects_bad_policy_shape() -> None:
    algo = TD(TDConfig.create(5, 1, stage1=False, hidden=16), policy=lambda s: torch.zeros(s.shape[0], 2))
    batch = {k: v[:8] for k, v in chain().items()}
    with pytest.raises(ShapeMismatch):
        algo.update(batch, 0)
