"""The rollout engine on real MuJoCo Hopper-v5: seeding, vectorisation independence, transition layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modhub.errors import ConfigError, MissingDependency, RolloutError, ShapeMismatch
from modhub.eval import (
    RandomPolicy,
    TorchPolicy,
    collect_transitions,
    env_spec,
    make_env,
    run_episodes,
)
from modhub.nn.mlp import mlp

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def spec():
    return env_spec(ENV)


def _random(spec) -> RandomPolicy:
    return RandomPolicy(spec.action_low, spec.action_high)


def _mlp_policy(obs_dim: int, act_dim: int) -> TorchPolicy:
    torch.manual_seed(0)
    return TorchPolicy(mlp(obs_dim, act_dim, [32, 32], "relu", output_act="tanh"))


def test_env_spec_records_versions_and_spaces(spec) -> None:
    assert (spec.obs_dim, spec.act_dim) == (11, 3)
    assert spec.action_low == [-1.0, -1.0, -1.0] and spec.action_high == [1.0, 1.0, 1.0]
    assert spec.max_episode_steps == 1000 and spec.version == "v5"
    assert spec.gymnasium_version.startswith("1.") and spec.mujoco_version is not None
    assert env_spec(ENV, max_episode_steps=50).kwargs == {"max_episode_steps": 50}


def test_make_env_errors_are_clear() -> None:
    with pytest.raises(ConfigError, match="unknown gymnasium environment"):
        make_env("NoSuchEnv-v1")
    with pytest.raises(ConfigError, match="bad keyword"):
        make_env(ENV, not_a_kwarg=1)
    with pytest.raises(MissingDependency, match="-v5"):
        make_env("Hopper-v2")


@pytest.mark.parametrize("policy_kind", ["random", "mlp"])
def test_returns_do_not_depend_on_num_envs(spec, policy_kind: str) -> None:
    def make():
        return _random(spec) if policy_kind == "random" else _mlp_policy(spec.obs_dim, spec.act_dim)

    one = run_episodes(make(), ENV, 7, seed=11, num_envs=1)
    three = run_episodes(make(), ENV, 7, seed=11, num_envs=3)
    again = run_episodes(make(), ENV, 7, seed=11, num_envs=3)
    np.testing.assert_array_equal(one.lengths, three.lengths)
    if policy_kind == "random":
        np.testing.assert_array_equal(one.returns, three.returns)
    else:
        # a batched matmul rounds differently for batch 1 and 3 (float32 kernels), nothing more
        np.testing.assert_allclose(one.returns, three.returns, rtol=1e-5)
    np.testing.assert_array_equal(three.returns, again.returns)
    assert one.seeds.tolist() == list(range(11, 18))
    other = run_episodes(make(), ENV, 7, seed=12, num_envs=3)
    # shifting the base seed by one shifts the episodes by one: episode i+1 of seed 11 is episode i of 12
    np.testing.assert_allclose(other.returns[:-1], one.returns[1:], rtol=1e-5)
    assert len(set(one.returns.tolist())) == 7, "different seeds must give different episodes"


def test_episode_matches_a_plain_gymnasium_loop(spec) -> None:
    """Engine episode == hand-written single-env loop with the same seed and actions (true final obs)."""
    tr = collect_transitions(_random(spec), ENV, 60, seed=3, num_envs=4)
    first_len = int(tr.dataset.episode_lengths[0])
    env = make_env(ENV)
    obs, _ = env.reset(seed=3)
    for t in range(first_len):
        np.testing.assert_array_equal(tr.dataset.observations[t], obs.astype(np.float32))
        obs, rew, term, trunc, _ = env.step(tr.dataset.actions[t])
        np.testing.assert_array_equal(tr.dataset.next_observations[t], obs.astype(np.float32))
        assert tr.dataset.rewards[t] == np.float32(rew)
        assert (tr.dataset.terminals[t], tr.dataset.timeouts[t]) == (term, trunc and not term)
    assert term or trunc
    env.close()
    # the next episode starts from its own reset, not from the final observation
    assert not np.array_equal(tr.dataset.observations[first_len], tr.dataset.next_observations[first_len - 1])


def test_transition_structure_terminals_timeouts_and_cut(spec) -> None:
    tr = collect_transitions(_random(spec), ENV, 400, seed=0, num_envs=5, env_kwargs={"max_episode_steps": 18},
                             record_physics=True)
    d = tr.dataset  # the transitions: one OfflineDataset, nothing to convert
    n = len(tr)
    assert n == 400 and tr.env.kwargs == {"max_episode_steps": 18}
    assert d.observations.shape == (n, 11) and d.next_observations.shape == (n, 11)
    assert d.actions.shape == (n, 3) and d.observations.dtype == np.float32
    assert tr.qpos is not None and tr.qpos.shape == (n, 6) and tr.qvel is not None and tr.qvel.shape == (n, 6)
    assert not np.any(d.terminals & d.timeouts), "a timeout is never a terminal"
    ends = d.terminals | d.timeouts
    assert int(ends.sum()) == d.episode_starts.size
    assert d.episode_lengths.sum() == n and np.all(d.episode_lengths <= 18)
    # shorter complete episodes end in a terminal; at the limit, a timeout unless it also fell then
    last = (d.episode_starts + d.episode_lengths - 1)[:-1]
    full = d.episode_lengths[:-1] == 18
    assert full.any() and (~full).any(), "this seed range should give both outcomes"
    assert np.all(d.terminals[last][~full]) and not np.any(d.timeouts[last][~full])
    assert np.all(d.timeouts[last][full] ^ d.terminals[last][full]) and d.timeouts[last][full].any()
    # continuity: inside an episode next_obs[t] == obs[t+1]; across a boundary, not
    inside = ~ends[:-1]
    np.testing.assert_array_equal(d.next_observations[:-1][inside], d.observations[1:][inside])
    assert d.env_id == tr.env.env_id and d.num_episodes == tr.episode_seeds.size and d.tail_length == 0
    # the recorded physical state is the observation's state (Hopper obs = qpos[1:], clip(qvel))
    np.testing.assert_allclose(d.observations[:, :5], tr.qpos[:, 1:], atol=1e-6)
    assert tr.episode_seeds.tolist() == list(range(d.episode_starts.size))
    # vectorisation-independent dataset
    solo = collect_transitions(_random(spec), ENV, 400, seed=0, num_envs=1, env_kwargs={"max_episode_steps": 18})
    np.testing.assert_array_equal(solo.dataset.actions, d.actions)
    np.testing.assert_array_equal(solo.dataset.next_observations, d.next_observations)
    np.testing.assert_array_equal(solo.dataset.timeouts, d.timeouts)


def test_cut_last_episode_is_a_timeout(spec) -> None:
    full = collect_transitions(_random(spec), ENV, 100, seed=1, num_envs=2)
    k = int(full.dataset.episode_starts[1]) + 3  # stop 3 steps into the second episode
    cut = collect_transitions(_random(spec), ENV, k, seed=1, num_envs=2)
    assert cut.last_episode_cut and cut.dataset.timeouts[-1] and not cut.dataset.terminals[-1]
    assert cut.dataset.episode_lengths.tolist() == [int(full.dataset.episode_lengths[0]), 3]
    np.testing.assert_array_equal(cut.dataset.observations, full.dataset.observations[:k])


def test_bad_policies_get_clear_errors(spec) -> None:
    with pytest.raises(ShapeMismatch, match=r"expected \(2, 3\)"):
        run_episodes(lambda obs: np.zeros((obs.shape[0], 2)), ENV, 2, num_envs=2)
    with pytest.raises(RolloutError, match="non-finite"):
        run_episodes(lambda obs: np.full((obs.shape[0], 3), np.nan), ENV, 1, num_envs=1)
    with pytest.raises(ConfigError):
        run_episodes(_random(spec), ENV, 0)
    with pytest.raises(ConfigError):
        run_episodes(_random(spec), ENV, 1, seed=-1)


def test_actions_are_clipped_to_bounds(spec) -> None:
    tr = collect_transitions(lambda obs: np.full((obs.shape[0], 3), 5.0), ENV, 20, num_envs=2)
    assert np.all(tr.dataset.actions == 1.0)


def test_random_policy_stream_is_per_episode_and_chunk_independent() -> None:
    obs = np.zeros((2, 11), np.float32)
    small, big = RandomPolicy([-1.0, 0.0], [1.0, 2.0], chunk=3), RandomPolicy([-1.0, 0.0], [1.0, 2.0], chunk=256)
    for p in (small, big):
        p.on_episode_start(np.array([0, 1]), np.array([5, 6]))
    a = np.stack([small(obs) for _ in range(10)])
    b = np.stack([big(obs) for _ in range(10)])
    np.testing.assert_array_equal(a, b)
    assert a.shape == (10, 2, 2) and np.all(a[..., 0] >= -1) and np.all(a[..., 1] >= 0) and np.all(a[..., 1] <= 2)
    # slot 1 restarted with slot 0's seed replays slot 0's actions
    big.on_episode_start(np.array([1]), np.array([5]))
    np.testing.assert_array_equal(np.stack([big(obs)[1] for _ in range(10)]), a[:, 0])
    with pytest.raises(ConfigError):
        RandomPolicy([0.0], [np.inf])


def test_an_env_spec_can_stand_for_the_environment(spec) -> None:
    limited = env_spec(ENV, max_episode_steps=5)
    stats = run_episodes(lambda o: np.zeros((o.shape[0], 3), np.float32), limited, 2, num_envs=2)
    assert stats.lengths.tolist() == [5, 5] and stats.env == limited
    with pytest.raises(ConfigError, match="pass one"):
        run_episodes(_random(spec), limited, 1, env_kwargs={"max_episode_steps": 3})
