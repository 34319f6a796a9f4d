"""The published per-task settings (issue 16, part 1): each test fails on the settings modhub had before.

- EDP: raw rewards on locomotion, min-max to [−1, 1] only on Kitchen/Adroit (sail-sg/edp ``trainer.py``).
- DQL ``main.py``'s gradient-norm table on actor and critic, for DQL and EDP, by the dataset's task name.
- A constant learning rate by default (DQL, EDP), cosine only when asked.
- IDQL: rewards × 1000/(max − min episode return) and batch 512.
- ``td --backup max-q``: the paper's Algorithm 1 stage-1 target as a named preset.
- A policy rebuilt from artifacts ranks candidates with the critic its recipe's ``act()`` used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from modhub.algos.domains import domain_settings
from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.algos.idql import IDQL, IDQLConfig
from modhub.algos.tasks import DQL_TASKS, reward_domain, task_name
from modhub.algos.td import TDConfig
from modhub.artifacts import read_artifact
from modhub.artifacts.codecs import decode_modules
from modhub.compose.policy import compose, load_guidance
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, ManifestError
from modhub.training.checkpoint import CHECKPOINTS, latest_checkpoint, load_checkpoint
from modhub.training.run import train_diffusion, train_guidance

OBS, ACT = 3, 2
TINY: dict[str, Any] = {"hidden": 8, "steps": 4, "diffusion_steps": 3, "ckpt_every": None}


def _named(name: str | None, **kw: Any) -> Any:
    ds = toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=20, **kw)
    return ds if name is None else ds.replace(metadata={**ds.metadata, "name": name})


# ---------------------------------------------------------------------------------------------- the table
def test_dql_table_is_main_py_entry_by_entry() -> None:
    """Every locomotion row of DQL ``main.py`` (== EDP ``hps.py``): gn, η, lr, max-Q backup."""
    gn = {"halfcheetah-medium": 9, "hopper-medium": 9, "walker2d-medium": 1,
          "halfcheetah-medium-replay": 2, "hopper-medium-replay": 4, "walker2d-medium-replay": 4,
          "halfcheetah-medium-expert": 7, "hopper-medium-expert": 5, "walker2d-medium-expert": 5}
    for task, clip in gn.items():
        row = DQL_TASKS[task]
        assert (row.grad_clip, row.eta, row.lr, row.max_q_backup) == (clip, 1.0, 3e-4, False), task
    for task in ("hopper-expert", "walker2d-random", "halfcheetah-expert"):
        assert task not in DQL_TASKS  # neither reference has a row: no clipping
    assert (DQL_TASKS["antmaze-large-play"].eta, DQL_TASKS["antmaze-large-play"].max_q_backup) == (4.5, True)
    assert DQL_TASKS["antmaze-medium-play"].lr == 1e-3 and DQL_TASKS["pen-human"].lr == 3e-5


def test_task_name_and_domain() -> None:
    assert task_name({"name": "hopper-medium-replay"}) == "hopper-medium-replay"
    assert task_name({"source": {"file": "walker2d-medium-v2.hdf5"}}) == "walker2d-medium"
    assert task_name({"source": {"file": "Hopper_Medium_Expert-v2.hdf5"}}) == "hopper-medium-expert"
    assert task_name({}) is None
    assert reward_domain("hopper-medium") == "locomotion" and reward_domain(None, "Walker2d-v5") == "locomotion"
    assert reward_domain("kitchen-mixed") == "kitchen" and reward_domain("pen-human") == "adroit"
    assert reward_domain("antmaze-umaze") == "antmaze" and reward_domain(None, "AdroitHandDoor-v1") == "adroit"
    assert reward_domain(None, "Toy-v0") == "locomotion"

    def edp_reward(task: str | None, env_id: str = "") -> str | None:
        return domain_settings("edp", env_id, task)[1].reward or "raw"

    assert edp_reward("antmaze-large-play") == "center_x4"  # EDP's (r - 0.5) * 4 for its TD3 loss
    assert edp_reward("hopper-medium") == "raw" and edp_reward(None, "Hopper-v5") == "raw"
    assert edp_reward("kitchen-partial") == "minmax" and edp_reward("door-cloned") == "minmax"


# ---------------------------------------------------------------------------------------------- EDP rewards
def test_edp_rewards_raw_on_locomotion_minmax_only_on_kitchen_and_adroit() -> None:
    assert EDPConfig.create(11, 3).data.reward == "raw"
    assert EDPConfig.create(11, 3, task="hopper-medium", env_id="Hopper-v5").data.reward == "raw"
    assert EDPConfig.create(17, 6, task="walker2d-medium-replay").data.reward == "raw"
    assert EDPConfig.create(59, 9, task="kitchen-mixed").data.reward == "minmax"
    assert EDPConfig.create(45, 24, env_id="AdroitHandPen-v1").data.reward == "minmax"


# ---------------------------------------------------------------------------------------------- clipping
@pytest.mark.parametrize("cls", [DQLConfig, EDPConfig])
def test_grad_clip_by_task_on_actor_and_critic(cls: Any) -> None:
    for task, clip in (("hopper-medium", 9.0), ("walker2d-medium", 1.0), ("hopper-medium-replay", 4.0),
                       ("walker2d-medium-expert", 5.0)):
        cfg = cls.create(11, 3, task=task)
        assert cfg.task == task
        assert cfg.actor.optim.grad_clip == clip and cfg.critic_training.optim.grad_clip == clip
        assert cls.create(11, 3, task=task, mode="gfdt").actor.optim.grad_clip == clip
    none = cls.create(11, 3, task="hopper-expert")
    assert none.task is None and none.actor.optim.grad_clip is None
    assert none.critic_training.optim.grad_clip is None
    assert cls.create(11, 3, task="hopper-medium", grad_clip=2.5).actor.optim.grad_clip == 2.5
    cd = cls.create(11, 3, task="hopper-medium", conventions="cleandiffuser")  # CD has no per-task table
    assert cd.task is None and cd.actor.optim.grad_clip is None


@pytest.mark.parametrize("algo", ["dql", "edp"])
def test_train_diffusion_applies_and_records_the_task_clip(algo: str, tmp_path: Path) -> None:
    data = _named("walker2d-medium")
    (diff, critic) = train_diffusion(data, algo=algo, mode="joint", seed=0, out_dir=tmp_path / "a", **TINY)
    t = diff.manifest.training
    assert t["recipe"]["task"] == "walker2d-medium"
    assert t["recipe"]["actor"]["optim"]["grad_clip"] == 1.0
    assert t["recipe"]["critic_training"]["optim"]["grad_clip"] == 1.0
    assert t["loop"]["grad_clip"] == {"actor": 1.0, "critic": 1.0}
    assert critic.manifest.training["loop"]["grad_clip"] == {"actor": 1.0, "critic": 1.0}
    assert t["normaliser"]["reward"] == "raw" and t["normaliser"]["reward_shift"] == 0.0
    # overridable, like every recipe key (--set actor.optim.grad_clip=...; null switches it off)
    (diff2, _) = train_diffusion(data, algo=algo, mode="joint", seed=0, out_dir=tmp_path / "b",
                                 overrides={"actor.optim.grad_clip": 3.0, "critic_training.optim.grad_clip": None},
                                 **TINY)
    assert diff2.manifest.training["loop"]["grad_clip"] == {"actor": 3.0}


# ---------------------------------------------------------------------------------------------- lr schedule
@pytest.mark.parametrize("cls", [DQLConfig, EDPConfig])
def test_lr_constant_by_default_cosine_on_request(cls: Any) -> None:
    cfg = cls.create(11, 3, total_steps=300_000)
    assert cfg.actor.optim.schedule == "constant" and cfg.critic_training.optim.schedule == "constant"
    assert cfg.actor.optim.decay_steps is None
    cos = cls.create(11, 3, total_steps=300_000, lr_schedule="cosine")
    assert (cos.actor.optim.schedule, cos.actor.optim.decay_steps) == ("cosine", 300_000)
    assert (cos.critic_training.optim.schedule, cos.critic_training.optim.decay_steps) == ("cosine", 300_000)
    with pytest.raises(ConfigError, match="lr_schedule='cosine' anneals over the run: give total_steps"):
        cls.create(11, 3, lr_schedule="cosine")
    recipe = (DQL if cls is DQLConfig else EDP)(cfg)
    assert recipe.schedulers == {}  # nothing decays the rate


# ---------------------------------------------------------------------------------------------- IDQL
def test_idql_return_range_rewards_and_batch_512(tmp_path: Path) -> None:
    cfg = IDQLConfig.create(11, 3)
    assert cfg.data.reward == "return_range" and cfg.iql.data.reward == "return_range" and cfg.batch_size == 512
    assert IDQLConfig.create(11, 3, conventions="cleandiffuser").batch_size == 256
    data = toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=20)
    (diff, _) = train_diffusion(data, algo="idql", mode="joint", seed=0, out_dir=tmp_path / "i", **TINY)
    t = diff.manifest.training
    assert t["loop"]["batch_size"] == 512 and t["recipe"]["batch_size"] == 512
    rets = data.episode_returns
    assert t["normaliser"]["reward"] == "return_range"
    assert t["normaliser"]["reward_scale"] == pytest.approx(1000.0 / float(rets.max() - rets.min()), rel=1e-5)
    (given, _) = train_diffusion(data, algo="idql", mode="joint", seed=0, out_dir=tmp_path / "j", batch_size=64,
                                 **TINY)
    assert given.manifest.training["loop"]["batch_size"] == 64 == given.manifest.training["recipe"]["batch_size"]


# ---------------------------------------------------------------------------------------------- max-Q preset
def test_td_backup_max_q_is_a_named_preset(tmp_path: Path) -> None:
    assert TDConfig.create(11, 3).training.max_q_backup is False
    assert TDConfig.create(11, 3, backup="max-q").training.max_q_backup is True
    with pytest.raises(ConfigError, match="unknown TD backup 'max'; choose one of policy, max-q"):
        TDConfig.create(11, 3, backup="max")  # type: ignore[arg-type]
    data = toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=20)
    out = train_guidance(data, algo="td", steps=2, hidden=8, batch_size=16, backup="max-q", out_dir=tmp_path / "t",
                         ckpt_every=None)
    rec = out.manifest.training["recipe"]["training"]
    assert rec["max_q_backup"] is True and rec["backup_samples"] == 10
    with pytest.raises(ConfigError, match="--backup max-q is a TD target; IQL backs up its value network"):
        train_guidance(data, algo="iql", steps=2, backup="max-q", out_dir=tmp_path / "q")


# ---------------------------------------------------------------------------------------------- evaluation critic
@pytest.mark.parametrize("algo", ["dql", "edp", "idql"])
def test_artifact_policy_acts_exactly_as_the_recipe(algo: str, tmp_path: Path) -> None:
    """Rebuilt from its artifacts, a joint policy ranks with the critic its ``act()`` uses (the target)."""
    data = _named("hopper-medium")
    out = tmp_path / algo
    # a fast online critic and a slow target (decay 0.9 per step), so the two rank candidates differently;
    # greedy selection, because softmax over Q values this close to 0 is nearly uniform whichever critic ranks
    fast = {"dql": {"critic_training.optim.lr": 0.01, "critic_training.target.decay": 0.9, "eta": 0.05,
                    "inference.selection": "argmax"},
            "edp": {"critic_training.optim.lr": 0.01, "critic_training.target.decay": 0.9, "eta": 0.05,
                    "inference.selection": "argmax"},
            "idql": {"iql.critic_optim.lr": 0.03, "iql.target.decay": 0.9}}[algo]
    (diff_out, critic_out) = train_diffusion(data, algo=algo, mode="joint", seed=3, out_dir=out, hidden=8,
                                             steps=20, diffusion_steps=3, batch_size=16, ckpt_every=None,
                                             overrides=fast)
    diff = read_artifact(diff_out.path, expected_sha256=diff_out.sha256)
    critic = read_artifact(critic_out.path, expected_sha256=critic_out.sha256)
    assert diff.manifest.details["selection_critic"] == {"sha256": critic.sha256, "network": "q_target"}
    assert critic.manifest.details["q_network"] == "online"
    assert critic.manifest.details["target_network"] == "q_target"
    assert set(decode_modules(critic)) >= {"q", "q_target"}

    cls = {"dql": (DQLConfig, DQL), "edp": (EDPConfig, EDP), "idql": (IDQLConfig, IDQL)}[algo]
    recipe = cls[1](cls[0].model_validate(diff.manifest.training["recipe"]))
    ckpt = latest_checkpoint(out / "checkpoints", CHECKPOINTS)
    assert ckpt is not None
    load_checkpoint(ckpt, modules=recipe.modules, emas=recipe.emas)
    online = recipe.critic
    target = recipe.inference_critic()
    assert target is not online and target is not None
    states = torch.randn(6, OBS, generator=torch.Generator().manual_seed(0))
    states = states * 0.3 + torch.as_tensor(data.observations.mean(axis=0))
    policy = compose(diff, [critic], native=True, seed=11)
    rebuilt = policy(states.numpy())  # raw conventions: the frame is the identity
    expected = recipe.act(states, torch.Generator().manual_seed(11)).detach().numpy()
    np.testing.assert_array_equal(rebuilt, expected)
    # ranked by the online critic instead, the same draw picks other actions: the test can tell them apart
    by_online = recipe.policy(critic=online).act(states, torch.Generator().manual_seed(11)).detach().numpy()
    assert not np.array_equal(by_online, expected)

    # the same critic artifact guiding another policy is its online network, as trained and frozen
    assert torch.equal(load_guidance(critic).critic.q_min(states, torch.zeros(6, ACT)),
                       online.q_min(states, torch.zeros(6, ACT)))
    with pytest.raises(ManifestError, match="has no 'q_target' module"):
        iql = train_guidance(data, algo="iql", steps=2, hidden=8, batch_size=16, out_dir=tmp_path / "g",
                             ckpt_every=None)
        load_guidance(read_artifact(iql.path), "q_target")
