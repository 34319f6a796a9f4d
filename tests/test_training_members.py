"""Members (issue 12): S seeds trained as one stacked model reproduce S single-seed runs.

Every case builds each member exactly as the single-seed run builds itself (``seed_everything``
then the recipe), trains the single runs and the stacked run through the one loop, and compares
every logged metric of every step: within 1e-4 relative (the stacked matmuls and LayerNorms
reduce in another order, so bitwise equality is not expected).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from modhub.algos.common import OptimConfig
from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.algos.idql import IDQL, IDQLConfig
from modhub.algos.iql import IQL, IQLConfig
from modhub.algos.members import Members
from modhub.algos.td import TD, TDConfig
from modhub.config import seed_everything
from modhub.data.sampler import BatchSampler, MemberBatchSampler
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.members import member_state_dict
from modhub.training.loop import LoopConfig, train

OBS, ACT, WIDTH, BATCH, STEPS = 3, 2, 32, 32, 50
SEEDS = (0, 1, 2)
DATA = toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=30, seed=3)


def _frozen_critic() -> TwinQ:
    torch.manual_seed(123)
    return TwinQ(TwinQConfig.dql(OBS, ACT).model_copy(update={"hidden": (WIDTH,) * 3}))


def _seeded_critic() -> TwinQ:
    """A pretrained critic of the current seed: called after ``seed_everything(s)``, each member gets its own."""
    return TwinQ(TwinQConfig.dql(OBS, ACT).model_copy(update={"hidden": (WIDTH,) * 3}))


CRITIC = _frozen_critic()
CLIP = OptimConfig(grad_clip=0.5)

BUILDERS: dict[str, Callable[[], Any]] = {
    "dql-joint": lambda: DQL(DQLConfig.create(OBS, ACT, hidden=WIDTH, grad_clip=0.5)),
    "dql-gfdt": lambda: DQL(DQLConfig.create(OBS, ACT, mode="gfdt", hidden=WIDTH), critic=CRITIC),
    "edp-joint": lambda: EDP(EDPConfig.create(OBS, ACT, hidden=WIDTH, steps=5)),
    "edp-gfdt": lambda: EDP(EDPConfig.create(OBS, ACT, mode="gfdt", hidden=WIDTH, steps=5), critic=CRITIC),
    # per-member guidance (the paper's cells: each seed guided by its own seed's critic), stacked frozen
    "dql-gfdt-own": lambda: DQL(DQLConfig.create(OBS, ACT, mode="gfdt", hidden=WIDTH), critic=_seeded_critic()),
    "edp-gfdt-own": lambda: EDP(EDPConfig.create(OBS, ACT, mode="gfdt", hidden=WIDTH, steps=5),
                                critic=_seeded_critic()),
    "dql-unfreeze": lambda: DQL(DQLConfig.create(OBS, ACT, mode="unfreeze", hidden=WIDTH),
                                critic=_frozen_critic()),  # a fresh pretrained critic per member: it trains on
    "idql": lambda: IDQL(IDQLConfig.create(OBS, ACT, hidden=WIDTH, total_steps=STEPS)),
    "iql": lambda: IQL(IQLConfig.create(OBS, ACT, hidden=WIDTH)),
    "td": lambda: TD(TDConfig.create(OBS, ACT, hidden=WIDTH)),
}


def _loop(algo: Any, seed: int, **kw: Any) -> LoopConfig:
    clip = dict(getattr(algo, "grad_clip", {}) or {}) or None
    return LoopConfig(steps=STEPS, batch_size=BATCH, seed=seed, log_every=1, grad_clip=clip, **kw)


def _single(build: Callable[[], Any], seed: int) -> tuple[Any, Any]:
    seed_everything(seed)
    algo = build()
    res = train(algo, BatchSampler(DATA, BATCH, seed=seed), _loop(algo, seed))
    return algo, res


def _members(build: Callable[[], Any], seeds: tuple[int, ...] = SEEDS) -> Members:
    recipes = []
    for s in seeds:
        seed_everything(s)
        recipes.append(build())
    return Members(recipes, seeds)


def _close(a: float, b: float, rel: float = 1e-4) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-3)


@pytest.mark.parametrize("case", sorted(BUILDERS))
def test_members_match_single_seed_runs(case: str) -> None:
    build = BUILDERS[case]
    members = _members(build)
    res = train(members, MemberBatchSampler(DATA, BATCH, seeds=list(SEEDS)), _loop(members, SEEDS[0]))
    assert res.members is not None and len(res.members) == len(SEEDS)
    for m, seed in enumerate(SEEDS):
        single, ref = _single(build, seed)
        got = res.members[m].history
        assert len(got) == len(ref.history) == STEPS
        for step, (g, r) in enumerate(zip(got, ref.history, strict=True)):
            keys = [k for k in r if not k.startswith(("time/", "mem/")) and k != "step"]
            assert keys and set(keys) <= set(g)
            bad = {k: (g[k], r[k]) for k in keys if not _close(g[k], r[k])}
            assert not bad, f"{case} member {m} (seed {seed}) step {step}: {bad}"
        # the member's weights leave as the single run's (same names, shapes, dtypes; values within tolerance)
        out = members.member(m)
        for name, module in single.modules.items():
            want = module.state_dict()
            have = out.modules[name].state_dict()
            assert list(have) == list(want)
            for k, v in want.items():
                assert have[k].shape == v.shape and have[k].dtype == v.dtype
                torch.testing.assert_close(have[k], v, rtol=1e-3, atol=1e-4)


def test_member_slices_are_the_single_shapes_and_seeds_must_differ() -> None:
    members = _members(BUILDERS["dql-joint"], (4, 5))
    seed_everything(4)
    single = BUILDERS["dql-joint"]()
    stacked = members.modules["actor"].state_dict()
    assert {k: tuple(v.shape[1:]) for k, v in stacked.items()} == \
        {k: tuple(v.shape) for k, v in single.modules["actor"].state_dict().items()}
    # before any step member 0 is exactly the seed-4 initialisation
    for k, v in member_state_dict(members.modules["actor"], 0).items():
        assert torch.equal(v, single.modules["actor"].state_dict()[k])
    with pytest.raises(ConfigError, match="seeds must differ"):
        _members(BUILDERS["iql"], (1, 1))
    shared = _frozen_critic()
    with pytest.raises(ConfigError, match="shared by several members"):
        Members([DQL(DQLConfig.create(OBS, ACT, mode="unfreeze", hidden=WIDTH), critic=shared) for _ in range(2)],
                [0, 1])


def test_frozen_guidance_is_shared_when_equal_and_stacked_per_member_when_not() -> None:
    shared = _members(BUILDERS["dql-gfdt"])
    assert shared.stacked_frozen == frozenset()
    assert shared.modules["critic"] is CRITIC  # one critic guides every member, unstacked
    own = _members(BUILDERS["dql-gfdt-own"], (0, 1))
    assert own.stacked_frozen == frozenset({"critic"})
    assert not any(p.requires_grad for p in own.modules["critic"].parameters())
    opt_params = {id(p) for opt in own.optimizers.values() for g in opt.param_groups for p in g["params"]}
    assert not opt_params & {id(p) for p in own.modules["critic"].parameters()}  # in no optimiser
    seed_everything(1)
    want = _seeded_critic().state_dict()
    for k, v in member_state_dict(own.modules["critic"], 1).items():
        assert torch.equal(v, want[k])  # member 1's slice is seed 1's critic
    with torch.no_grad():  # a write into member 1's frozen slice is found when the members are split
        next(own.modules["critic"].parameters())[1].add_(1.0)
    own.member(0)
    with pytest.raises(ConfigError, match="member 1's frozen module 'critic' changed during training"):
        own.member(1)


def test_one_member_diverging_stops_only_that_member() -> None:
    members = _members(BUILDERS["iql"], (0, 1))
    with torch.no_grad():  # poison member 1's value network: its loss is NaN from the first step
        members.modules["value"].net[-1].weight[1].fill_(float("nan"))
    res = train(members, MemberBatchSampler(DATA, BATCH, seeds=[0, 1]), _loop(members, 0, ckpt_every=None))
    assert res.members is not None
    assert res.members[0].summary["diverged"] is None and len(res.members[0].history) == STEPS
    stop = res.members[1].summary["diverged"]
    assert stop is not None and stop["step"] == 0 and "loss" in stop["metric"]
    assert res.members[1].history == []


def test_members_resume_exactly(tmp_path: Path) -> None:
    build = BUILDERS["dql-joint"]

    def run(steps: int, ckpt: Path) -> Members:
        members = _members(build, (0, 1))
        cfg = _loop(members, 0, ckpt_every=10).model_copy(update={"steps": steps})
        train(members, MemberBatchSampler(DATA, BATCH, seeds=[0, 1]), cfg, checkpoint_dir=ckpt)
        return members

    whole = run(30, tmp_path / "whole")
    run(20, tmp_path / "cut")  # interrupted after 20 steps (checkpoint at 20)
    resumed = run(30, tmp_path / "cut")
    for name, module in whole.modules.items():
        for k, v in module.state_dict().items():
            assert torch.equal(v, resumed.modules[name].state_dict()[k]), f"{name}.{k} differs after resume"


# ---------------------------------------------------------------------------------------------- artifacts
def _dataset_artifact(tmp: Path) -> Any:
    from modhub.artifacts import read_artifact, write_artifact
    from modhub.artifacts.codecs import dataset_to_artifact

    tensors, manifest = dataset_to_artifact(DATA)
    write_artifact(tmp / "data.safetensors", tensors, manifest)
    return read_artifact(tmp / "data.safetensors")


def _same_layout(member: Any, single: Any) -> None:
    """Same tensor names, shapes and dtypes, same manifest fields; values within float tolerance."""
    from modhub.artifacts import read_artifact

    a, b = read_artifact(member.path, expected_sha256=member.sha256), read_artifact(single.path)
    assert {k: (tuple(v.shape), v.dtype) for k, v in a.tensors.items()} == \
        {k: (tuple(v.shape), v.dtype) for k, v in b.tensors.items()}
    for k, v in b.tensors.items():
        torch.testing.assert_close(a.tensors[k], v, rtol=1e-3, atol=1e-4)
    ma, mb = a.manifest.model_dump(mode="json"), b.manifest.model_dump(mode="json")
    assert set(ma) == set(mb) and ma["seed"] == mb["seed"] and ma["architecture"] == mb["architecture"]
    assert ma["training"] == mb["training"]
    assert set(ma["details"]) - set(mb["details"]) == {"members"}
    assert [p.relation for p in member.lineage] == [p.relation for p in single.lineage]


def test_member_artifacts_are_single_seed_artifacts(tmp_path: Path) -> None:
    from modhub.training.run import (
        member_dir,
        train_diffusion,
        train_diffusion_members,
        train_guidance,
        train_guidance_members,
    )

    data = _dataset_artifact(tmp_path)
    tiny: dict[str, Any] = {"hidden": 8, "batch_size": 16, "steps": 4, "ckpt_every": 2}
    g = train_guidance_members(data, algo="iql", seeds=[2, 5], out_dir=tmp_path / "g", **tiny)
    assert [x.path.parent for x in g] == [member_dir(tmp_path / "g", s) for s in (2, 5)]
    assert [x.manifest.seed for x in g] == [2, 5]
    assert g[0].manifest.details["members"]["seeds"] == [2, 5]
    assert g[0].manifest.details["members"]["run"] == g[1].manifest.details["members"]["run"]
    _same_layout(g[1], train_guidance(data, algo="iql", seed=5, out_dir=tmp_path / "g5", **tiny))

    d = train_diffusion_members(data, algo="dql", mode="joint", seeds=[0, 3], out_dir=tmp_path / "d", **tiny)
    assert [[x.role for x in member] for member in d] == [["diffusion", "critic"]] * 2
    single = train_diffusion(data, algo="dql", mode="joint", seed=3, out_dir=tmp_path / "d3", **tiny)
    for got, want in zip(d[1], single, strict=True):
        _same_layout(got, want)
    # a member's diffusion names its own critic, by sha256
    assert d[1][0].lineage[-1].sha256 == d[1][1].sha256
    # the same call again resumes the finished run and rewrites the same weights (timings in the manifest differ)
    from modhub.artifacts import read_artifact

    first = [read_artifact(x.path).tensors for m in d for x in m]
    again = train_diffusion_members(data, algo="dql", mode="joint", seeds=[0, 3], out_dir=tmp_path / "d", **tiny)
    for t0, x in zip(first, [x for m in again for x in m], strict=True):
        t1 = read_artifact(x.path).tensors
        assert all(torch.equal(t0[k], t1[k]) for k in t0)
    with pytest.raises(ConfigError, match="seeds must differ"):
        train_diffusion_members(data, algo="dql", mode="joint", seeds=[1, 1], out_dir=tmp_path / "x", **tiny)


def test_a_members_run_continues_to_a_longer_budget_bit_for_bit(tmp_path: Path) -> None:
    """Two stacked DQL members trained 4 steps, continued to 6, equal the stacked run trained 6 in one go."""
    from modhub.artifacts import read_artifact
    from modhub.training.run import train_diffusion_members

    data = _dataset_artifact(tmp_path)
    opts: dict[str, Any] = {"algo": "dql", "mode": "joint", "seeds": [0, 3], "hidden": 8, "batch_size": 16}
    train_diffusion_members(data, steps=4, out_dir=tmp_path / "m4", **opts)
    cont = train_diffusion_members(data, steps=6, out_dir=tmp_path / "m6", continue_from=tmp_path / "m4", **opts)
    whole = train_diffusion_members(data, steps=6, out_dir=tmp_path / "w6", **opts)
    for got, want in zip([x for m in cont for x in m], [x for m in whole for x in m], strict=True):
        t0, t1 = read_artifact(got.path).tensors, read_artifact(want.path).tensors
        assert sorted(t0) == sorted(t1) and all(torch.equal(t0[k], t1[k]) for k in t0)
        assert got.manifest.details["continued_from"]["steps"] == 4


def test_a_members_run_guided_by_one_guidance_per_seed_is_each_seeds_single_run(tmp_path: Path) -> None:
    """GFDT members, each member on its own seed's pretrained guidance: member s is the single run of seed s."""
    from modhub.artifacts import read_artifact
    from modhub.training.run import train_diffusion, train_diffusion_members, train_guidance_members

    data = _dataset_artifact(tmp_path)
    tiny: dict[str, Any] = {"hidden": 8, "batch_size": 16, "steps": 4}
    guides = [read_artifact(x.path, expected_sha256=x.sha256)
              for x in train_guidance_members(data, algo="iql", seeds=[2, 5], out_dir=tmp_path / "g", **tiny)]
    assert guides[0].sha256 != guides[1].sha256
    d = train_diffusion_members(data, algo="dql", mode="gfdt", seeds=[2, 5], guidance=guides, force=True,
                                out_dir=tmp_path / "d", **tiny)
    single = train_diffusion(data, algo="dql", mode="gfdt", seed=5, guidance=guides[1], force=True,
                             out_dir=tmp_path / "d5", **tiny)
    _same_layout(d[1][0], single[0])
    for member, g in zip(d, guides, strict=True):
        diffusion = member[0]
        assert diffusion.manifest.details["guidance"]["sha256"] == g.sha256
        assert [(p.relation, p.sha256) for p in diffusion.lineage if p.source == "guidance"] == \
            [("guided_by", g.sha256)]
    run = (tmp_path / "d" / "run.json").read_text()
    assert guides[0].sha256 in run and guides[1].sha256 in run  # the run is pinned to both guidance artifacts
    with pytest.raises(ConfigError, match=r"2 guidance refs for 3 seeds \(0,1,2\): give one per seed"):
        train_diffusion_members(data, algo="dql", mode="gfdt", seeds=[0, 1, 2], guidance=guides, force=True,
                                out_dir=tmp_path / "x", **tiny)
    other = read_artifact(train_guidance_members(data, algo="iql", seeds=[0, 1], out_dir=tmp_path / "g16",
                                                 **{**tiny, "hidden": 16})[0].path)
    with pytest.raises(ConfigError, match="has another critic architecture than member 0's"):
        train_diffusion_members(data, algo="dql", mode="gfdt", seeds=[2, 5], guidance=[guides[0], other],
                                force=True, out_dir=tmp_path / "y", **tiny)
