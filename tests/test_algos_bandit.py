"""Learning on the bimodal bandit: BC keeps both modes, guided policies pick the high-reward one.

The bandit (``test_algos_fixtures.bandit``): 70% of actions near −0.5 (reward 0), 30% near +0.5
(reward 1), ``r = a + 0.5``, every transition terminal. Tiny networks (width 32), T = 5, a few
hundred steps: each test takes seconds on one thread.
"""

from __future__ import annotations

import copy
from typing import Any

import pytest
import torch
from test_algos_fixtures import BANDIT_P_HIGH, bandit, train

from modhub.algos.common import OptimConfig
from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.algos.idql import IDQL, IDQLConfig
from modhub.algos.iql import IQL, IQLConfig
from modhub.errors import ConfigError
from modhub.nn.critics import TwinQ
from modhub.nn.ema import EMAConfig

OBS, ACT, WIDTH, STEPS, BATCH = 2, 1, 32, 150, 64
FAST = OptimConfig(lr=1e-3)
RECIPES: dict[str, tuple[Any, Any]] = {"dql": (DQLConfig, DQL), "edp": (EDPConfig, EDP), "idql": (IDQLConfig, IDQL)}


def _config(name: str, mode: str, critic: TwinQ | None = None) -> Any:
    """Reference config at test scale: faster learning rates and averaging (the recipe's logic untouched)."""
    cfg_cls, _ = RECIPES[name]
    extra: dict[str, Any] = {"steps": 5}
    if critic is not None:
        extra["critic"] = critic.config
    cfg = cfg_cls.create(OBS, ACT, mode=mode, hidden=WIDTH, **extra)
    upd: dict[str, Any] = {"actor": cfg.actor.model_copy(update={"optim": FAST, "ema": EMAConfig.polyak(0.01)})}
    if getattr(cfg, "critic_training", None) is not None:
        upd["critic_training"] = cfg.critic_training.model_copy(update={"optim": FAST,
                                                                         "target": EMAConfig.polyak(0.05)})
    if getattr(cfg, "iql", None) is not None:
        upd["iql"] = cfg.iql.model_copy(update={"critic_optim": FAST, "value_optim": FAST,
                                                "target": EMAConfig.polyak(0.05)})
    return cfg_cls.model_validate({**cfg.model_dump(), **{k: v.model_dump() for k, v in upd.items()}})


def _high_share(algo: Any, seed: int = 1, n: int = 500, **policy_kw: Any) -> float:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    actions = algo.policy(**policy_kw).act(obs, g) if policy_kw else algo.act(obs, g)
    assert actions.shape == (n, ACT)
    return (actions > 0).float().mean().item()


@pytest.fixture(scope="module")
def iql_guidance() -> IQL:
    """A pretrained in-sample guidance: IQL on the bandit data alone (GFDT's stage 1, no policy)."""
    torch.manual_seed(0)
    cfg = IQLConfig.create(OBS, ACT, hidden=WIDTH, critic_optim=FAST, value_optim=FAST, target=EMAConfig.polyak(0.05))
    algo = IQL(cfg)
    train(algo, bandit(), STEPS, batch_size=BATCH, seed=3)
    with torch.no_grad():
        q = algo.critic.q_min(torch.zeros(2, OBS), torch.tensor([[-0.5], [0.5]]))
    assert abs(q[0].item() - 0.0) < 0.15 and abs(q[1].item() - 1.0) < 0.15
    return algo


@pytest.fixture(scope="module")
def iql_critic(iql_guidance: IQL) -> TwinQ:
    return iql_guidance.critic


def test_bc_reproduces_both_modes() -> None:
    torch.manual_seed(0)
    algo = IDQL(_config("idql", "bc"))
    assert set(algo.modules) == {"actor"} and set(algo.optimizers) == {"actor"}
    train(algo, bandit(), 2 * STEPS, batch_size=BATCH)
    g = torch.Generator().manual_seed(1)
    a = algo.act(torch.randn(1000, OBS, generator=g), g)
    high = (a > 0).float().mean().item()
    assert abs(high - BANDIT_P_HIGH) < 0.1, high
    near_mode = ((a - 0.5).abs() < 0.25) | ((a + 0.5).abs() < 0.25)
    assert near_mode.float().mean().item() > 0.55  # a 5-step chain at width 32 smooths the modes somewhat


# bf16: the speed-up `bench speed --bf16` measures is kept only if these learning checks hold under it
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("name", ["dql", "edp", "idql"])
def test_joint_picks_high_reward_mode(name: str, precision: str) -> None:
    torch.manual_seed(0)
    algo = RECIPES[name][1](_config(name, "joint"))
    assert {"critic", "actor"} <= set(algo.optimizers) and "critic_target" in algo.emas
    train(algo, bandit(), STEPS, batch_size=BATCH, precision=precision)  # type: ignore[arg-type]
    assert all(p.dtype == torch.float32 for p in algo.actor.model.parameters())  # fp32 master weights
    assert _high_share(algo) >= 0.9


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("name", ["dql", "edp", "idql"])
def test_gfdt_picks_high_mode_with_frozen_critic(name: str, precision: str, iql_critic: TwinQ) -> None:
    torch.manual_seed(0)
    critic = copy.deepcopy(iql_critic)
    before = {k: v.clone() for k, v in critic.state_dict().items()}
    algo = RECIPES[name][1](_config(name, "gfdt", critic), critic=critic)
    # by construction: the GFDT recipe owns no critic optimiser, no target, no TD machinery
    assert set(algo.optimizers) == {"actor"} and set(algo.emas) == {"actor_ema"}
    assert algo.frozen == frozenset({"critic"}) and getattr(algo, "trainer", None) is None
    assert not any(p.requires_grad for p in critic.parameters()) and not critic.training
    calls: list[int] = []
    critic.register_forward_hook(lambda m, i, o: calls.append(o.shape[-1]))
    logs = train(algo, bandit(), STEPS, batch_size=BATCH, precision=precision)  # type: ignore[arg-type]
    # DQL/EDP: exactly one critic forward per step (the Q-loss); IDQL: none (selection only at inference)
    assert calls == ([BATCH] * STEPS if name != "idql" else [])
    assert all("critic_loss" not in m for m in logs)
    after = critic.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert _high_share(algo) >= 0.9


@pytest.mark.parametrize("name", ["dql", "edp", "idql"])
def test_unfreeze_keeps_training_the_pretrained_critic_and_picks_high_mode(name: str, iql_guidance: IQL) -> None:
    torch.manual_seed(0)
    critic = copy.deepcopy(iql_guidance.critic)
    before = {k: v.clone() for k, v in critic.state_dict().items()}
    extra = {"value": copy.deepcopy(iql_guidance.value)} if name == "idql" else {}
    algo = RECIPES[name][1](_config(name, "unfreeze", critic), critic=critic, **extra)
    # unfreeze: the given critic itself is trained (own optimiser and target), nothing is frozen
    assert algo.critic is critic and {"critic", "actor"} <= set(algo.optimizers) and "critic_target" in algo.emas
    assert algo.frozen == frozenset() and all(p.requires_grad for p in critic.parameters())
    logs = train(algo, bandit(), STEPS, batch_size=BATCH)
    assert any("critic_loss" in m for m in logs)
    assert any(not torch.equal(before[k], v) for k, v in critic.state_dict().items())
    assert _high_share(algo) >= 0.9


def test_gai_and_gradient_shift_move_bc_samples_toward_high_mode(iql_critic: TwinQ) -> None:
    torch.manual_seed(0)
    critic = copy.deepcopy(iql_critic)
    algo = DQL(_config("dql", "gai", critic), critic=critic)
    logs = train(algo, bandit(), 300, batch_size=BATCH)
    assert all("q_loss" not in m for m in logs)  # GAI trains by BC alone
    plain = algo.config.inference.without_critic()
    base = _high_share(algo, inference=plain)
    assert base < 0.45  # the BC model itself is unguided: the low mode dominates
    shifted = _high_share(algo, inference=plain.model_copy(update={"grad_shift": 0.15}))
    assert shifted > base + 0.2
    # DQL's own rule (50 candidates, softmax over min Q at temperature 1) is near-uniform when Q spans
    # only [0, 1], as on this bandit; greedy selection over the same candidates must find the high mode.
    greedy = algo.config.inference.model_copy(update={"selection": "argmax"})
    assert _high_share(algo, inference=greedy) >= 0.9
    assert _high_share(algo) > base  # the softmax rule still leans the right way


def test_same_seed_same_actions_after_rebuild() -> None:
    torch.manual_seed(0)
    cfg = _config("dql", "joint")
    algo = DQL(cfg)
    train(algo, bandit(), 20, batch_size=BATCH)
    obs = torch.randn(7, OBS)
    a1 = algo.act(obs, torch.Generator().manual_seed(5))
    assert torch.equal(a1, algo.act(obs, torch.Generator().manual_seed(5)))
    assert not torch.equal(a1, algo.act(obs, torch.Generator().manual_seed(6)))
    clone = DQL(DQLConfig.model_validate(cfg.model_dump(mode="json")))
    for name, module in algo.modules.items():
        clone.modules[name].load_state_dict(module.state_dict())
    for name, ema in algo.emas.items():
        clone.emas[name].load_state_dict(ema.state_dict())
    assert torch.equal(a1, clone.act(obs, torch.Generator().manual_seed(5)))


def test_warmup_ramps_eta_and_zero_eta_skips_the_chain() -> None:
    cfg = DQLConfig.model_validate({**_config("dql", "joint").model_dump(), "warmup": {"steps": 10}})
    algo = DQL(cfg)
    assert [algo.eta_at(s) for s in (0, 5, 10, 50)] == [0.0, 0.5, 1.0, 1.0]
    batch = {k: v[:BATCH] for k, v in bandit().items()}
    sampled: list[bool] = []
    original = algo.actor.sample
    algo.actor.sample = lambda *a, **k: (sampled.append(k.get("grad", False)), original(*a, **k))[1]  # type: ignore
    m0 = algo.update(batch, 0)
    assert "q_loss" not in m0 and sampled == [False]  # η = 0: only the TD target's no-grad sample
    m5 = algo.update(batch, 5)
    assert m5["eta"] == 0.5 and sampled == [False, False, True]


def test_modes_are_checked() -> None:
    with pytest.raises(ConfigError):
        DQL(_config("dql", "gfdt", TwinQ(IQLConfig.create(OBS, ACT, hidden=WIDTH).critic)))  # critic not passed
    critic = TwinQ(DQLConfig.create(OBS, ACT, hidden=WIDTH).critic)
    with pytest.raises(ConfigError):
        DQL(_config("dql", "joint"), critic=critic)
    with pytest.raises(ConfigError):  # architecture recorded in the config must be the given critic's
        DQL(_config("dql", "gfdt", TwinQ(IQLConfig.create(OBS, ACT, hidden=WIDTH).critic)), critic=critic)
    with pytest.raises(ValueError):
        DQLConfig.create(OBS, ACT, mode="bc", critic=critic.config)


class TensorSampler:
    """The loop's sampler protocol over in-memory tensors, with a saveable generator."""

    def __init__(self, tensors: dict[str, torch.Tensor], seed: int, batch_size: int = 32) -> None:
        self.tensors, self.generator, self.batch_size = tensors, torch.Generator().manual_seed(seed), batch_size

    def sample(self, batch_size: int | None = None) -> dict[str, torch.Tensor]:
        n = batch_size or self.batch_size
        idx = torch.randint(len(self.tensors["obs"]), (n,), generator=self.generator)
        return {k: v[idx] for k, v in self.tensors.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


def test_loop_resume_equals_uninterrupted(tmp_path: Any) -> None:
    """Through the shared loop: 5 steps, a fresh process resumes to 10 == 10 steps straight."""
    from modhub.training.loop import LoopConfig
    from modhub.training.loop import train as loop_train

    def fresh() -> tuple[DQL, TensorSampler]:
        torch.manual_seed(0)
        return DQL(_config("dql", "joint")), TensorSampler(bandit(256), seed=0)

    def run(algo: DQL, sampler: TensorSampler, steps: int, ckpt: Any) -> None:
        loop_train(algo, sampler, LoopConfig(steps=steps, batch_size=32, seed=0, ckpt_every=5), checkpoint_dir=ckpt,
                   progress=False)

    straight, sampler = fresh()
    run(straight, sampler, 10, tmp_path / "a")
    first, sampler = fresh()
    run(first, sampler, 5, tmp_path / "b")
    resumed, sampler = fresh()
    run(resumed, sampler, 10, tmp_path / "b")
    for name, module in straight.modules.items():
        for key, value in module.state_dict().items():
            assert torch.equal(value, resumed.modules[name].state_dict()[key]), f"{name}.{key}"
    for name, ema in straight.emas.items():
        assert all(torch.equal(v, resumed.emas[name].state_dict()[k]) for k, v in ema.state_dict().items())


def test_recipe_inference_runs_the_guidance_strategy(iql_critic: TwinQ) -> None:
    """``act`` is ``modhub.guidance.inference`` under the recipe's config: same actions, same seed, one source."""
    from modhub.algos.policy import InferenceConfig
    from modhub.guidance.critic import Critic
    from modhub.guidance.inference import GradientShiftConfig, NoGuidanceConfig, SelectionConfig, build_inference

    critic = copy.deepcopy(iql_critic)
    algo = DQL(_config("dql", "gai", critic), critic=critic)
    inf = algo.config.inference.model_copy(update={"grad_shift": 0.1, "temperature": 4.0})
    strategy = inf.guidance()
    assert isinstance(strategy, GradientShiftConfig) and strategy.at == "x_t" and strategy.scale == 0.1
    assert strategy.select == SelectionConfig(n_candidates=50, mode="softmax", temperature=0.25)
    obs = torch.randn(6, OBS)
    mine = algo.policy(inference=inf).act(obs, torch.Generator().manual_seed(3))
    ref = build_inference(strategy).act(algo.actor.model, obs, algo.actor.schedule, [Critic(critic)],
                                        generator=torch.Generator().manual_seed(3), sampler=algo.config.actor.sampler,
                                        act_dim=ACT)
    assert torch.equal(mine, ref)
    plain = InferenceConfig(candidates=1, selection="softmax")
    assert isinstance(plain.guidance(), NoGuidanceConfig) and not plain.needs_critic
    with pytest.raises(ConfigError, match="no critic is attached"):
        DQL(_config("dql", "bc")).policy(inference=inf)
