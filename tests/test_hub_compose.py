"""Hub composer: stored compatibility reports, policy artifacts, stored evaluations (SQLite and PostgreSQL)."""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from composefixtures import diffusion_source, guidance_source, hopper_random, toy
from hubfixtures import db_url, hub, pg_db_url  # noqa: F401  (fixtures)

import modhub.compose.policy as compose_policy
from modhub.compose.checks import Status
from modhub.compose.policy import ComposeSettings, compose
from modhub.errors import ConfigError, IncompatibleComposition, MissingDependency
from modhub.hub import Hub


@pytest.fixture()
def calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """Every real compatibility computation the hub makes (the check still runs)."""
    seen: list[tuple[str, str]] = []
    real = compose_policy.check_pair  # the hub imports it when it computes a report (torch), so patch it there

    def counting(*args: Any, **kwargs: Any) -> Any:
        seen.append((kwargs["guidance_ref"], kwargs["diffusion_ref"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(compose_policy, "check_pair", counting)
    return seen


@pytest.fixture()
def toy_hub(hub: Hub) -> Hub:
    same = toy(seed=0)
    hub.push("diffusion", "dql", diffusion_source(same))
    hub.push("guidance", "iql", guidance_source(same))
    hub.push("guidance", "far", guidance_source(toy(seed=3, shift=6.0), seed=1))
    return hub


def test_compat_is_computed_once_and_reused(toy_hub: Hub, calls: list[tuple[str, str]]) -> None:
    first = toy_hub.compat_record("iql", "dql")
    assert first.computed and first.report.verdict is Status.PASS, first.report.summary()
    again = toy_hub.compat_record("guidance/iql:v1", "diffusion/dql@sha256:" + toy_hub.resolve("dql").sha256[:12])
    assert not again.computed and again.report == first.report
    assert calls == [("guidance/iql:v1", "diffusion/dql:v1")]
    # selection needs another critic capability (Q, not ∇Q): another question, computed once too
    sel = toy_hub.compat("iql", "dql", settings=ComposeSettings(mode="select"))
    assert sel.strategy_requires == ("q",) and len(calls) == 2
    toy_hub.compat("iql", "dql", settings=ComposeSettings(mode="select", lam=0.3, candidates=4))
    assert len(calls) == 2  # λ and candidate count do not change the answer
    assert [r.requires for r in toy_hub.compat_ls(verdict="pass")] == [("q_grad",), ("q",)]


def test_fail_is_refused_unless_forced_and_forced_is_recorded(toy_hub: Hub) -> None:
    report = toy_hub.compat("far", "dql")
    assert report.verdict is Status.FAIL and report.check("coverage").status is Status.FAIL, report.summary()
    with pytest.raises(IncompatibleComposition, match=r"refusing to compose.*--force"):
        toy_hub.compose("far", "dql")
    assert toy_hub.ls("policy") == []
    forced = toy_hub.compose("far", "dql", force=True)
    rec = toy_hub.composition_of(forced)
    assert forced.ref == "policy/dql-with-far:v1"
    assert rec["forced"] is True and rec["verdict"] == "FAIL" and rec["reports"][0]["verdict"] == "FAIL"
    assert rec["guidance"][0]["sha256"] == toy_hub.resolve("far").sha256
    ok = toy_hub.compose("iql", "dql", mode="select", candidates=4, name="paired")
    rec = toy_hub.composition_of(ok)
    assert rec["forced"] is False and rec["verdict"] == "PASS"
    assert rec["settings"]["mode"] == "select" and rec["settings"]["candidates"] == 4
    assert rec["diffusion"] == {"kind": "diffusion", "name": "dql", "version": 1,
                                "sha256": toy_hub.resolve("dql").sha256}
    edges = {(e.parent_ref, e.attrs["role"]) for e in toy_hub.lineage(ok.ref)}
    assert edges == {("diffusion/dql:v1", "diffusion"), ("guidance/iql:v1", "guidance")}
    assert toy_hub.compose("iql", "dql", mode="select", candidates=4, name="paired").existed
    assert toy_hub.compose("iql", "dql", mode="gradient", name="paired").version == 2
    with pytest.raises(ConfigError, match="must be a guidance"):
        toy_hub.compose("dql", "dql")


def test_matrix_and_ls(toy_hub: Hub, calls: list[tuple[str, str]]) -> None:
    toy_hub.push("diffusion", "idql", diffusion_source(toy(seed=0), seed=5))
    m = toy_hub.compat_matrix()
    assert m.guidance == ("guidance/far:v1", "guidance/iql:v1")
    assert m.diffusion == ("diffusion/dql:v1", "diffusion/idql:v1")
    assert m.verdicts["guidance/iql:v1"] == {"diffusion/dql:v1": "PASS", "diffusion/idql:v1": "PASS"}
    assert m.verdicts["guidance/far:v1"] == {"diffusion/dql:v1": "FAIL", "diffusion/idql:v1": "FAIL"}
    assert m.computed == 4 and len(calls) == 4
    again = toy_hub.compat_matrix("i*", "dql")
    assert again.guidance == ("guidance/iql:v1",) and again.diffusion == ("diffusion/dql:v1",)
    assert again.computed == 0 and len(calls) == 4
    assert [(r.report.guidance_ref, r.report.diffusion_ref) for r in toy_hub.compat_ls(verdict="FAIL")] == [
        ("guidance/far:v1", "diffusion/dql:v1"), ("guidance/far:v1", "diffusion/idql:v1")]
    with pytest.raises(ConfigError, match="verdict must be one of"):
        toy_hub.compat_ls(verdict="maybe")


def test_stored_reports_pin_their_blobs_against_gc(toy_hub: Hub) -> None:
    toy_hub.compat("iql", "dql")
    g, d = toy_hub.resolve("iql"), toy_hub.resolve("dql")
    toy_hub.rm("iql:v1")
    toy_hub.rm("dql:v1")
    report = toy_hub.gc(grace_s=0)
    assert g.sha256 not in report.removed_blobs and d.sha256 not in report.removed_blobs
    assert toy_hub.registry.blobs.exists(g.sha256) and toy_hub.registry.blobs.exists(d.sha256)
    assert toy_hub.resolve("far").sha256 not in report.removed_blobs  # live
    assert {r.report.guidance_sha256 for r in toy_hub.compat_ls()} == {g.sha256}


def test_load_policy_from_a_policy_or_a_diffusion_model_alone(toy_hub: Hub) -> None:
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    pol = toy_hub.compose("iql", "dql", lam=0.3)
    direct = compose(toy_hub.load("dql"), [toy_hub.load("iql")], ComposeSettings(lam=0.3), seed=5)
    np.testing.assert_array_equal(toy_hub.load_policy(pol.ref, seed=5)(obs), direct(obs))
    # a diffusion model alone without guided_by: plain sampling
    plain = compose(toy_hub.load("dql"), [], ComposeSettings(mode="none"), seed=5)
    np.testing.assert_array_equal(toy_hub.load_policy("dql", seed=5)(obs), plain(obs))
    # one trained with a guidance: guided by it
    t, m = diffusion_source(toy(seed=0), seed=9)
    toy_hub.push("diffusion", "gfdt", (t, m), lineage=[("guided_by", "iql", {"frozen": True})])
    own = compose(toy_hub.load("gfdt"), [toy_hub.load("iql")], ComposeSettings(), seed=5)
    np.testing.assert_array_equal(toy_hub.load_policy("gfdt", seed=5)(obs), own(obs))
    with pytest.raises(ConfigError, match="evaluate a policy or a diffusion model"):
        toy_hub.load_policy("iql")


def test_eval_on_hopper_stored_by_composition(hub: Hub, tmp_path: Path) -> None:
    data = hopper_random(300)
    hub.push("diffusion", "dql", diffusion_source(data))
    hub.push("guidance", "idql", guidance_source(data, seed=0))
    hub.push("guidance", "idql", guidance_source(data, seed=1))  # v2: other weights, same data
    pol = hub.compose("idql:v1", "dql")
    first = hub.evaluate(pol.ref, episodes=2, seed=0, num_envs=2)
    assert not first.reused and first.env_id == "Hopper-v5" and first.env_version == "v5"
    assert first.seeds == (0, 1) and len(first.returns) == 2 and first.normalized_score is not None
    assert first.normalized_score == pytest.approx(float(np.mean(first.result.normalized_scores)))
    assert first.guidance_ref == "guidance/idql:v1" and first.policy_ref == pol.ref
    again = hub.evaluate(pol.ref, episodes=2, seed=0, num_envs=2)
    assert again.reused and again.returns == first.returns and again.eval_key == first.eval_key
    # the same composition asked as a pair is the same question
    pair = hub.evaluate(("idql:v1", "dql"), episodes=2, seed=0, num_envs=2)
    assert pair.reused and pair.composition_key == first.composition_key
    # another guidance version is another composition; other seeds another evaluation
    v2 = hub.evaluate(("idql:v2", "dql"), episodes=2, seed=0, num_envs=2)
    assert not v2.reused and v2.composition_key != first.composition_key and v2.guidance_ref == "guidance/idql:v2"
    other_seeds = hub.evaluate(pol.ref, episodes=2, seed=10, num_envs=2)
    assert not other_seeds.reused and other_seeds.seeds == (10, 11)
    assert [r.eval_key for r in hub.eval_ls(pol.ref)] == [first.eval_key, other_seeds.eval_key]
    assert [r.guidance_ref for r in hub.eval_ls(guidance="idql:v2")] == ["guidance/idql:v2"]
    assert len(hub.eval_ls(diffusion="dql")) == 3
    rerun = hub.evaluate(pol.ref, episodes=2, seed=0, num_envs=2, rerun=True)
    assert not rerun.reused and rerun.eval_key == first.eval_key and len(hub.eval_ls()) == 3
    assert rerun.returns == first.returns  # seeded environment and policy: the same episodes
    blobs = {pol.sha256, hub.resolve("idql:v1").sha256, hub.resolve("dql").sha256}
    assert blobs <= hub.registry.pinned_blobs()
    try:
        clip = hub.evaluate(pol.ref, episodes=2, seed=0, num_envs=2, video=tmp_path / "ep.gif")
    except MissingDependency as exc:  # no EGL / OSMesa on this machine
        pytest.skip(f"no OpenGL backend for MuJoCo here: {exc}")
    assert clip.reused and clip.video is not None and clip.video.seed == 0 and clip.video.frames > 0
    assert (tmp_path / "ep.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")


def test_training_alignment_report_is_stored_and_shared_with_the_composer(hub: Hub,
                                                                        calls: list[tuple[str, str]]) -> None:
    """GFDT's pre-training check is stored and reused by the composer.

    It lands in compat_reports keyed by (guidance, dataset); a rerun and the composer's question about the
    same pair reuse it, and it is in the guidance's frame either way.
    """
    from modhub.data.synthetic import toy_dataset

    data = hub.add_dataset(toy_dataset(20, seed=0), "toy")
    iql = hub.train_guidance(data.ref, algo="iql", steps=3, hidden=16)
    assert hub.compat_ls() == []
    (diff,) = hub.train_diffusion(data.ref, algo="dql", mode="gfdt", guidance_ref=iql.ref, steps=3, hidden=16)
    assert calls == [(iql.ref, data.ref)]
    (rec,) = hub.compat_ls()
    assert (rec.report.guidance_sha256, rec.report.diffusion_sha256) == (iql.sha256, data.sha256)
    assert rec.requires == ("q_grad",)
    assert diff.manifest.training["alignment"]["verdict"] == rec.report.verdict.value
    norm = next(c for c in rec.report.checks if c.name == "normalisation")
    assert norm.status is Status.PASS  # the dataset side was put in the guidance's conventions
    # a rerun (another name, so it really trains again) and the composer's question compute nothing
    hub.train_diffusion(data.ref, algo="dql", mode="gfdt", guidance_ref=iql.ref, steps=3, hidden=16, name="again")
    assert hub.check_training_alignment(iql.ref, data.ref) == rec.report
    again = hub.compat_record(iql.ref, data.ref)
    assert not again.computed and again.report == rec.report
    assert calls == [(iql.ref, data.ref)] and len(hub.compat_ls()) == 1


def test_composer_answers_a_dataset_side_question_in_the_guidance_frame(hub: Hub,
                                                                     calls: list[tuple[str, str]]) -> None:
    """Asked first through ``compat``, the (guidance, dataset) report is the one training would compute."""
    from modhub.data.synthetic import toy_dataset

    data = hub.add_dataset(toy_dataset(20, seed=0), "toy")
    iql = hub.train_guidance(data.ref, algo="iql", steps=3, hidden=16)
    first = hub.compat_record(iql.ref, data.ref)
    assert first.computed
    assert next(c for c in first.report.checks if c.name == "normalisation").status is Status.PASS
    assert hub.check_training_alignment(iql.ref, data.ref) == first.report
    assert calls == [(iql.ref, data.ref)] and len(hub.compat_ls()) == 1


def test_unfreeze_model_acts_with_the_critic_it_went_on_training(tmp_path: Path) -> None:
    """An unfreeze diffusion model acts with the critic it trained.

    It is guided_by both the pretrained guidance and its trained critic; alone it must act with the trained
    one (one critic, not two).
    """
    from modhub.data.synthetic import toy_dataset

    with Hub(home=tmp_path / "hub") as h:
        data = h.add_dataset(toy_dataset(20, seed=0), "toy")
        iql = h.train_guidance(data.ref, algo="iql", steps=3, hidden=16)
        diff, critic = h.train_diffusion(data.ref, algo="dql", mode="unfreeze", guidance_ref=iql.ref, steps=3,
                                         hidden=16)
        plan = h._plan(diff.ref, guidance2=None, settings=None, force=False)
        assert [g.sha256 for g in plan.guidance] == [critic.sha256]
        policy = h.load_policy(diff.ref)
        assert policy(np.zeros((2, 3), dtype=np.float32)).shape == (2, 2)
