"""The algorithms' per-domain settings (modhub.algos.domains): the references' values, and each recipe applying them.

The table is pinned to the references' numbers; the wiring tests build each recipe's config (and
one run end to end) on data of each domain, so removing a recipe's use of its row fails here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modhub.algos.domains import DOMAIN_SETTINGS, domain_settings, run_domain
from modhub.algos.dql import DQLConfig
from modhub.algos.edp import EDPConfig
from modhub.algos.idql import IDQLConfig
from modhub.algos.iql import IQLConfig
from modhub.algos.td import TDConfig
from modhub.data.normstats import NormStats
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError
from modhub.training.run import train_diffusion, train_guidance

ANTMAZE, ADROIT, HOPPER = "D4RLAntMaze_UMaze-v5", "AdroitHandPen-v1", "Hopper-v5"


def test_antmaze_settings_are_the_references() -> None:
    domain, iql = domain_settings("iql", ANTMAZE)
    assert domain == "antmaze" and iql.expectile == 0.9 and iql.reward == "minus_one"  # IQL's r - 1
    idql = domain_settings("idql", "D4RLAntMaze_Large-v5")[1]
    assert idql.reward == "minus_one" and idql.expectile == 0.9  # IDQL's launcher: critic_hyperparam 0.9
    dql = domain_settings("dql", "D4RLAntMaze_Medium-v5")[1]
    assert dql.backup_samples == 10 and dql.reward == "center_x4"  # (r - 0.5) * 4, 10 max-Q samples
    assert domain_settings("edp", "", "antmaze-large-play")[1].reward == "center_x4"
    assert domain_settings("td", ANTMAZE)[1].reward == "center_x4"


def test_adroit_kitchen_and_locomotion_settings() -> None:
    dql = domain_settings("dql", ADROIT)[1]
    assert dql.reward == "zscore" and dql.eta_sweep == (0.0, 0.05, 0.1, 1.0)  # the paper's Table 8
    assert domain_settings("edp", "AdroitHandDoor-v1")[1].reward == "minmax"
    assert domain_settings("edp", "", "kitchen-mixed")[1].reward == "minmax"
    assert domain_settings("iql", "AdroitHandHammer-v1")[1].expectile == 0.7
    assert domain_settings("idql", ADROIT)[1].reward == "raw"  # IDQL normalises returns on locomotion only
    domain, loco = domain_settings("dql", HOPPER)
    assert domain == "locomotion" and loco.reward is None and loco.backup_samples is None
    assert all(s.source for s in DOMAIN_SETTINGS.values())
    assert domain_settings("iql", ANTMAZE)[1].record("antmaze")["reward"] == "minus_one"
    assert run_domain(HOPPER, domain="antmaze") == "antmaze"
    with pytest.raises(ConfigError, match="unknown domain 'moon'"):
        run_domain(HOPPER, domain="moon")


def test_reward_conventions_are_the_references_transforms() -> None:
    ds = toy_dataset(6, obs_dim=3, act_dim=2, max_len=15)
    ds = ds.replace(rewards=(np.arange(len(ds.rewards)) % 2).astype(np.float32))  # sparse 0/1, as AntMaze's
    r = ds.rewards.astype(np.float64)
    for convention, want in (("minus_one", r - 1.0), ("center_x4", (r - 0.5) * 4.0),
                             ("zscore", (r - r.mean()) / r.std(ddof=1))):
        stats = NormStats.compute(ds, obs="raw", reward=convention)
        np.testing.assert_allclose(stats.normalize_reward(r.astype(np.float32)), want, rtol=1e-5, atol=1e-6)
        assert stats.reward_convention == convention
    flat = ds.replace(rewards=np.ones(len(ds.rewards), dtype=np.float32))
    with pytest.raises(ConfigError, match="'zscore' needs rewards that vary"):
        NormStats.compute(flat, obs="raw", reward="zscore")


@pytest.mark.parametrize("env_id", [ANTMAZE, ADROIT, HOPPER])
def test_every_recipe_applies_its_domain_row(env_id: str) -> None:
    """Each recipe's config carries its row's reward rule, expectile and max-Q samples, and names the domain."""
    domain = run_domain(env_id)
    for algo, cfg in (("iql", IQLConfig.create(11, 3, env_id=env_id)), ("td", TDConfig.create(11, 3, env_id=env_id)),
                      ("dql", DQLConfig.create(11, 3, env_id=env_id)), ("edp", EDPConfig.create(11, 3, env_id=env_id)),
                      ("idql", IDQLConfig.create(11, 3, env_id=env_id))):
        row = domain_settings(algo, env_id)[1]
        assert cfg.domain == domain, algo
        default_reward = "return_range" if algo == "idql" else "raw"
        assert cfg.data.reward == (row.reward or default_reward), algo
        if algo == "iql":
            assert cfg.expectile == (row.expectile or 0.7)
        if algo == "idql":
            assert cfg.iql is not None and cfg.iql.expectile == (row.expectile or 0.7)
            assert cfg.iql.data.reward == cfg.data.reward
        if algo in ("dql", "td"):
            training = cfg.critic_training if algo == "dql" else cfg.training
            assert training is not None and training.backup_samples == (row.backup_samples or 10)


def test_dql_antmaze_takes_the_task_row_and_domain_rules_and_overrides_win() -> None:
    umaze = DQLConfig.create(29, 8, task="antmaze-umaze", env_id=ANTMAZE)
    assert (umaze.eta, umaze.actor.optim.grad_clip, umaze.data.reward) == (0.5, 2.0, "center_x4")
    assert umaze.critic_training is not None and umaze.critic_training.max_q_backup is False  # umaze: off
    medium = DQLConfig.create(29, 8, task="antmaze-medium-play", env_id="D4RLAntMaze_Medium-v5")
    assert medium.critic_training is not None and medium.critic_training.max_q_backup is True
    assert medium.critic_training.backup_samples == 10 and medium.actor.optim.lr == 1e-3 and medium.eta == 2.0
    assert DQLConfig.create(29, 8, task="antmaze-umaze", env_id=ANTMAZE, eta=3.0).eta == 3.0  # --eta wins
    raw = DQLConfig.create(29, 8, env_id=ANTMAZE, data={"reward": "raw"})  # --set data.reward=raw
    assert raw.data.reward == "raw" and raw.domain == "antmaze"
    forced = DQLConfig.create(11, 3, env_id=HOPPER, domain="antmaze")
    assert forced.domain == "antmaze" and forced.data.reward == "center_x4"
    cd = DQLConfig.create(29, 8, env_id=ANTMAZE, conventions="cleandiffuser")  # CD has its own frame
    assert cd.data.reward == "return_range" and cd.domain == "antmaze"


def test_runs_train_in_the_domains_frame_and_record_it(tmp_path: Path) -> None:
    """End to end: an AntMaze-shaped dataset trains IQL on r - 1 and DQL on (r - 0.5) * 4; the manifests say why."""
    ds = toy_dataset(8, obs_dim=3, act_dim=2, max_len=20)
    ds = ds.replace(env_id=ANTMAZE, rewards=(np.arange(len(ds.rewards)) % 3 == 0).astype(np.float32))
    tiny = {"hidden": 8, "batch_size": 16, "steps": 2}
    iql = train_guidance(ds, algo="iql", out_dir=tmp_path / "iql", **tiny)
    training = iql.manifest.training
    assert training["normaliser"]["reward"] == "minus_one" and training["normaliser"]["reward_shift"] == -1.0
    assert training["recipe"]["expectile"] == 0.9 and training["recipe"]["domain"] == "antmaze"
    assert training["domain"]["domain"] == "antmaze" and "IQL" in training["domain"]["source"]
    (diff, _critic) = train_diffusion(ds, algo="dql", mode="joint", diffusion_steps=2, out_dir=tmp_path / "dql",
                                      **tiny)
    norm = diff.manifest.training["normaliser"]
    assert (norm["reward"], norm["reward_scale"], norm["reward_shift"]) == ("center_x4", 4.0, -2.0)
    assert diff.manifest.training["recipe"]["critic_training"]["backup_samples"] == 10
    (raw, _) = train_diffusion(ds, algo="dql", mode="joint", diffusion_steps=2, out_dir=tmp_path / "dql-raw",
                               overrides={"data.reward": "raw"}, **tiny)
    assert raw.manifest.training["normaliser"]["reward"] == "raw"  # the domain's rule is overridable
