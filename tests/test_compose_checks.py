from __future__ import annotations

import numpy as np
import pytest

from modhub.compose.checks import (
    CHECKER_VERSION,
    CompatReport,
    ComponentFacts,
    QStats,
    Status,
    check_alignment,
    parse_env_id,
)
from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.data.synthetic import toy_dataset
from modhub.diffusion.configs import VPScheduleConfig
from modhub.errors import IncompatibleComposition


def _facts(kind: str, data: OfflineDataset, norm: NormStats, **kw: object) -> ComponentFacts:
    base: dict[str, object] = dict(
        ref=f"{kind}/x:v1", sha256=("a" if kind == "guidance" else "b") * 64, kind=kind, env_id="Toy-v0",
        obs_dim=data.obs_dim, act_dim=data.act_dim, action_low=(-1.0,) * data.act_dim,
        action_high=(1.0,) * data.act_dim, dataset_digest=data.digest(), normstats_digest=norm.digest(),
        capabilities=frozenset({"q", "q_grad", "v"}) if kind == "guidance" else frozenset(),
        schedule=VPScheduleConfig(steps=5) if kind == "diffusion" else None,
    )
    base.update(kw)
    return ComponentFacts(**base)  # type: ignore[arg-type]


def _shifted(data: OfflineDataset, obs_shift: float, act_shift: float) -> OfflineDataset:
    return data.replace(observations=data.observations + obs_shift,
                        next_observations=data.next_observations + obs_shift,
                        actions=np.clip(data.actions + act_shift, -1, 1))


@pytest.fixture(scope="module")
def halves() -> tuple[OfflineDataset, OfflineDataset]:
    data = toy_dataset(120, seed=0)
    mid = int(data.episode_ends[59]) + 1  # first 60 episodes vs the rest: same policy, different samples
    return data.subset(np.arange(mid)), data.subset(np.arange(mid, len(data)))


def _run(g_data: OfflineDataset, d_data: OfflineDataset, **kw: object) -> CompatReport:
    gn, dn = NormStats.compute(g_data), NormStats.compute(d_data)
    g = _facts("guidance", g_data, gn, **kw.pop("g_kw", {}))  # type: ignore[arg-type]
    d = _facts("diffusion", d_data, dn, **kw.pop("d_kw", {}))  # type: ignore[arg-type]
    return check_alignment(g, d, guidance_normstats=gn, diffusion_normstats=dn,
                           guidance_sketch=DatasetSketch.from_dataset(g_data),
                           diffusion_sketch=DatasetSketch.from_dataset(d_data), **kw)  # type: ignore[arg-type]


def test_same_dataset_passes_without_distance_work(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    report = _run(a, a)
    assert report.verdict is Status.PASS
    assert report.check("coverage").threshold == "same dataset"
    assert report.check("normalisation").value == "same digest"
    assert report.checker_version == CHECKER_VERSION


def test_same_policy_other_samples_passes_by_coverage(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, b = halves
    report = _run(a, b)
    cov = report.check("coverage")
    assert cov.status is Status.PASS, report.summary()
    assert isinstance(cov.value, float) and cov.value > 0.8
    assert any("each module's own frame" in n for n in report.notes)
    assert report.verdict in (Status.PASS, Status.WARN)


def test_other_behaviour_distribution_fails(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, b = halves
    report = _run(a, _shifted(b, obs_shift=2.5, act_shift=0.6))
    assert report.verdict is Status.FAIL
    cov = report.check("coverage")
    assert cov.status is Status.FAIL and "another distribution" in cov.reason
    assert report.check("mmd").status is Status.WARN
    assert report.check("frechet_per_dim").status is Status.WARN


def test_mismatched_dimensions_fail_with_clear_reason(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    other = toy_dataset(10, obs_dim=4, seed=1)
    report = _run(a, other)
    assert report.verdict is Status.FAIL
    assert "guidance expects obs_dim 3, diffusion model has 4" in report.check("obs_dim").reason
    assert all(c.name != "coverage" for c in report.checks)


def test_missing_critic_capability_and_schedule_fail(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    report = _run(a, a, g_kw={"capabilities": frozenset({"q"})}, d_kw={"schedule": None}, requires=("q_grad",))
    assert report.check("critic_interface").status is Status.FAIL
    assert "q_grad" in report.check("critic_interface").reason
    assert report.check("schedule").status is Status.FAIL
    ok = _run(a, a, g_kw={"capabilities": frozenset({"q"})}, requires=("q",))
    assert ok.check("critic_interface").status is Status.PASS


def test_env_family_and_version(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    assert parse_env_id("Hopper-v5") == ("hopper", "5")
    assert parse_env_id("halfcheetah") == ("halfcheetah", None)
    assert _run(a, a, d_kw={"env_id": "Walker2d-v5"}).check("env").status is Status.FAIL
    assert _run(a, a, d_kw={"env_id": "Toy-v1"}).check("env").status is Status.WARN


def test_q_scale_check(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    own = np.random.default_rng(0).normal(10.0, 1.0, 5000)
    stats = QStats.of(own)
    same = _run(a, a, g_kw={"q_stats": stats}, q_on_diffusion_data=own[:1000] + 0.1)
    assert same.check("q_scale").status is Status.PASS
    off = _run(a, a, g_kw={"q_stats": stats}, q_on_diffusion_data=own[:1000] + 5.0)
    assert off.check("q_scale").status is Status.WARN
    assert _run(a, a).check("q_scale").status is Status.SKIP


def test_report_is_json_round_trippable(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, b = halves
    report = _run(a, _shifted(b, 2.5, 0.6))
    again = type(report).model_validate_json(report.model_dump_json())
    assert again == report
    assert again.verdict is Status.FAIL


def test_cross_domain_pairs_are_refused_with_the_reason(halves: tuple[OfflineDataset, OfflineDataset]) -> None:
    a, _ = halves
    report = _run(a, a, g_kw={"env_id": "D4RLAntMaze_UMaze-v5"}, d_kw={"env_id": "Hopper-v5"})
    env = report.check("env")
    assert env.status is Status.FAIL and env.threshold == "same domain"
    assert "antmaze domain" in env.reason and "from locomotion" in env.reason
    assert "observation layouts and reward conventions differ" in env.reason
    assert _run(a, a, g_kw={"env_id": "AdroitHandPen-v1"}, d_kw={"env_id": "D4RLAntMaze_UMaze-v5"}).check(
        "env").threshold == "same domain"
    maze = _run(a, a, g_kw={"env_id": "D4RLAntMaze_UMaze-v5"}, d_kw={"env_id": "D4RLAntMaze_Medium-v5"}).check("env")
    assert maze.status is Status.FAIL and maze.threshold == "same family"  # another maze: same domain, other task
    same = _run(a, a, g_kw={"env_id": "D4RLAntMaze_Large-v5"}, d_kw={"env_id": "D4RLAntMaze_Large-v5"}).check("env")
    assert same.status is Status.PASS


@pytest.mark.parametrize(("verdict", "force", "forced"), [
    (Status.PASS, False, False), (Status.WARN, False, False), (Status.PASS, True, False), (Status.FAIL, True, True),
])
def test_one_decision_refuses_only_an_unforced_fail(verdict: Status, force: bool, forced: bool) -> None:
    # composing (hub/compose.py) and frozen-guidance training (training/run.py) both decide through it
    assert IncompatibleComposition.refuse_fail(verdict, force, "why") is forced
    with pytest.raises(IncompatibleComposition, match=r"^refused: the reason$"):
        IncompatibleComposition.refuse_fail(Status.FAIL, False, "refused: the reason")
