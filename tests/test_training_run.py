"""modhub.training.run: every algorithm in every mode writes artifacts that rebuild, compose and say their lineage.

Tiny networks (width 8), a handful of steps on a toy dataset: these tests check the plumbing
(frames, manifests, lineage, the alignment gate, resume pinning), not learning, which the
``test_algos_*`` files cover.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from modhub.artifacts import Artifact, read_artifact
from modhub.artifacts.codecs import dataset_to_artifact, decode_modules, normstats_from_artifact, sketch_from_artifact
from modhub.compose.checks import QStats, Status
from modhub.compose.policy import check_pair, compose, q_on_sketch
from modhub.config import hash_file
from modhub.data.dataset import OfflineDataset
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, IncompatibleComposition
from modhub.guidance.critic import Critic
from modhub.guidance.inference import parse_inference_config
from modhub.nn.critics import TwinQ, VNetwork
from modhub.training.loop import module_digest
from modhub.training.run import (
    TrainedArtifact,
    TrainingData,
    apply_overrides,
    guidance_inference,
    train_diffusion,
    train_guidance,
)

OBS, ACT = 3, 2
TINY: dict[str, Any] = {"hidden": 8, "batch_size": 16, "steps": 3}
MODES = ("joint", "gfdt", "unfreeze", "bc", "gai")


def _artifact(ds: OfflineDataset, tmp: Path, name: str) -> Artifact:
    from modhub.artifacts import write_artifact

    tensors, manifest = dataset_to_artifact(ds)
    path = tmp / f"{name}.safetensors"
    write_artifact(path, tensors, manifest)
    return read_artifact(path)


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("run")


@pytest.fixture(scope="module")
def data(work: Path) -> Artifact:
    return _artifact(toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=20), work, "toy")


@pytest.fixture(scope="module")
def far(work: Path) -> Artifact:
    """The same environment, states far outside the toy data: a guidance from one must not steer the other."""
    ds = toy_dataset(8, obs_dim=OBS, act_dim=ACT, max_len=20, seed=7)
    ds = ds.replace(observations=ds.observations * 4 + 15, next_observations=ds.next_observations * 4 + 15)
    return _artifact(ds, work, "far")


@pytest.fixture(scope="module")
def iql(data: Artifact, work: Path) -> Artifact:
    out = train_guidance(data, algo="iql", seed=1, out_dir=work / "iql", **TINY)
    return read_artifact(out.path, expected_sha256=out.sha256)


def _report(guidance: Artifact, dataset: Artifact) -> Any:
    from modhub.algos.common import DataConventions

    frame = normstats_from_artifact(guidance)
    own = TrainingData.of(dataset).normstats(DataConventions(obs=frame.obs_convention, reward=frame.reward_convention))
    return check_pair(guidance, dataset, guidance_ref="guidance/g:v1", diffusion_ref="dataset/d:v1",
                      diffusion_normstats=own)


def test_guidance_artifacts_rebuild_and_record_their_facts(data: Artifact, iql: Artifact, work: Path) -> None:
    m = iql.manifest
    ds = TrainingData.of(data)
    assert (m.kind, m.algo, m.env_id, m.obs_dim, m.act_dim, m.seed) == ("guidance", "iql", "Toy-v0", OBS, ACT, 1)
    assert m.dataset_digest == ds.dataset.digest() == data.manifest.dataset_digest
    assert (m.action_low, m.action_high) == (data.manifest.action_low, data.manifest.action_high)
    assert m.normstats_digest == normstats_from_artifact(iql).digest()
    assert m.code_version and {"steps", "steps_per_s", "peak_rss_mb", "final/critic_loss"} <= set(m.metrics)
    assert m.training["critic_architecture"]["name"] == "twin_q" and m.training["normaliser"]["obs"] == "raw"
    assert m.details["curve"]["points"][-1]["step"] == TINY["steps"]
    modules = decode_modules(iql)
    assert isinstance(modules["q"], TwinQ) and isinstance(modules["v"], VNetwork)
    # q_stats: the composer's own estimator on the guidance's own sketch, in QStats form
    critic = Critic(modules["q"], modules["v"])
    q = q_on_sketch(critic, normstats_from_artifact(iql), sketch_from_artifact(iql))
    assert QStats.model_validate(m.details["q_stats"]) == QStats.of(q)

    td = train_guidance(data, algo="td", seed=1, out_dir=work / "td", **TINY)
    assert td.manifest.algo == "td" and td.manifest.training["next_actions"] == "stage1_bc_actor"
    assert sorted(decode_modules(read_artifact(td.path))) == ["q"]
    assert [(p.relation, p.source) for p in td.lineage] == [("trained_on", "dataset")]


def test_same_seed_same_weights(data: Artifact, work: Path) -> None:
    a = train_guidance(data, algo="iql", seed=3, out_dir=work / "det-a", **TINY)
    b = train_guidance(data, algo="iql", seed=3, out_dir=work / "det-b", **TINY)
    c = train_guidance(data, algo="iql", seed=4, out_dir=work / "det-c", **TINY)
    ta, tb, tc = (read_artifact(x.path).tensors for x in (a, b, c))
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    assert not all(torch.equal(ta[k], tc[k]) for k in ta if k.startswith("q/"))


@pytest.mark.parametrize("algo", ["dql", "edp", "idql"])
@pytest.mark.parametrize("mode", MODES)
def test_every_algo_and_mode(algo: str, mode: str, data: Artifact, iql: Artifact, work: Path) -> None:
    given = iql if mode in ("gfdt", "unfreeze", "gai") else None
    report = _report(iql, data) if given is not None else None
    if given is not None:
        assert report.verdict is Status.PASS, report.summary()
    outs = train_diffusion(data, algo=algo, mode=mode, guidance=given, alignment=report, seed=2,
                           diffusion_steps=3, out_dir=work / f"{algo}-{mode}", **TINY)
    roles = [o.role for o in outs]
    assert roles == (["diffusion", "critic"] if mode in ("joint", "unfreeze") else ["diffusion"])
    diff = read_artifact(outs[0].path, expected_sha256=outs[0].sha256)
    m = diff.manifest
    assert (m.kind, m.algo, m.obs_dim, m.act_dim, m.seed) == ("diffusion", algo, OBS, ACT, 2)
    assert m.training["mode"] == mode and m.training["schedule"]["steps"] == 3
    assert m.details["schedule"]["steps"] == 3 and "steps_per_s" in m.metrics
    denoiser = decode_modules(diff)["denoiser"]
    assert denoiser.config.obs_dim == OBS
    inference = parse_inference_config(m.details["inference"])
    assert (inference.name == "none") == (mode == "bc")
    # the composer can run it with its native rule (critics attached where it needs one)
    critics = [iql] if mode != "bc" else []
    if mode in ("joint", "unfreeze"):
        critics = [read_artifact(outs[1].path)]
    policy = compose(diff, critics, native=True)
    act = policy(np.zeros((4, OBS), dtype=np.float32))
    assert act.shape == (4, ACT) and np.isfinite(act).all()

    lineage = {(p.relation, p.source): p.attrs for p in outs[0].lineage}
    assert ("trained_on", "dataset") in lineage
    if given is not None:
        frozen = mode != "unfreeze"
        assert lineage[("guided_by", "guidance")]["frozen"] is frozen
        assert m.training["alignment"] == {"verdict": "PASS", "forced": False, "summary": report.summary()}
        assert m.normstats_digest == iql.manifest.normstats_digest  # trained in the guidance's frame
    if mode in ("joint", "unfreeze"):
        critic = outs[1]
        assert lineage[("guided_by", "output")] == {"frozen": False, "trained_jointly": True}
        assert critic.kind == "guidance" and critic.manifest.algo == ("iql" if algo == "idql" else "td")
        assert "q_stats" in critic.manifest.details and "q" in decode_modules(read_artifact(critic.path))
        parents = {(p.relation, p.source) for p in critic.lineage}
        assert parents == ({("trained_on", "dataset"), ("init_from", "guidance")} if mode == "unfreeze"
                           else {("trained_on", "dataset")})


def test_gfdt_leaves_the_frozen_guidance_bit_identical(data: Artifact, iql: Artifact, work: Path) -> None:
    path = work / "iql" / "guidance.safetensors"
    before_file = hash_file(path)
    before = module_digest(decode_modules(iql)["q"])
    (out,) = train_diffusion(data, algo="dql", mode="gfdt", guidance=iql, alignment=_report(iql, data),
                             out_dir=work / "frozen", **{**TINY, "steps": 6})
    assert out.manifest.details["guidance"] == {"sha256": iql.sha256, "frozen": True, "module_digest": before}
    assert module_digest(decode_modules(iql)["q"]) == before and hash_file(path) == before_file


def test_guidance_from_another_distribution_is_refused_unless_forced(far: Artifact, iql: Artifact,
                                                                     work: Path) -> None:
    report = _report(iql, far)
    assert report.verdict is Status.FAIL
    with pytest.raises(IncompatibleComposition, match="another data distribution"):
        train_diffusion(far, algo="dql", mode="gfdt", guidance=iql, alignment=report, out_dir=work / "far-1", **TINY)
    assert not (work / "far-1").exists()  # refused before anything was made
    (out,) = train_diffusion(far, algo="dql", mode="gfdt", guidance=iql, alignment=report, force=True,
                             out_dir=work / "far-2", **TINY)
    assert out.manifest.training["alignment"]["verdict"] == "FAIL"
    assert out.manifest.training["alignment"]["forced"] is True
    with pytest.raises(IncompatibleComposition, match="without an alignment report"):
        train_diffusion(far, algo="edp", mode="gfdt", guidance=iql, out_dir=work / "far-3", **TINY)
    (out,) = train_diffusion(far, algo="edp", mode="gai", guidance=iql, force=True, out_dir=work / "far-4", **TINY)
    assert out.manifest.training["alignment"] == {"verdict": "UNCHECKED", "forced": True,
                                                  "summary": "no alignment check was run"}


def test_warmup_ramps_eta_and_is_refused_where_there_is_none(data: Artifact, work: Path) -> None:
    (out,) = train_diffusion(data, algo="edp", mode="joint", warmup_steps=8, diffusion_steps=3, log_every=1,
                             out_dir=work / "warm", **{**TINY, "steps": 4})[:1]
    etas = [p["eta"] for p in out.manifest.details["curve"]["points"] if "eta" in p]
    assert etas == pytest.approx([2.0 * s / 8 for s in (1, 2, 3)])  # step 0 has η = 0: no guidance pass
    assert out.manifest.training["recipe"]["warmup"]["steps"] == 8
    with pytest.raises(ConfigError, match="no η"):
        train_diffusion(data, algo="idql", mode="joint", warmup_steps=5, out_dir=work / "warm-idql", **TINY)
    with pytest.raises(ConfigError, match="BC alone"):
        train_diffusion(data, algo="dql", mode="bc", warmup_steps=5, out_dir=work / "warm-bc", **TINY)


def test_mode_guidance_mismatches_are_clear(data: Artifact, iql: Artifact, work: Path) -> None:
    with pytest.raises(ConfigError, match="needs a pretrained guidance"):
        train_diffusion(data, algo="dql", mode="gfdt", out_dir=work / "x1", **TINY)
    with pytest.raises(ConfigError, match="takes no guidance"):
        train_diffusion(data, algo="dql", mode="joint", guidance=iql, out_dir=work / "x2", **TINY)
    with pytest.raises(ConfigError, match="unknown diffusion algorithm"):
        train_diffusion(data, algo="sac", mode="bc", out_dir=work / "x3", **TINY)  # type: ignore[arg-type]
    td = read_artifact(train_guidance(data, algo="td", out_dir=work / "x-td", **TINY).path)
    with pytest.raises(ConfigError, match="value network"):
        train_diffusion(data, algo="idql", mode="unfreeze", guidance=td, force=True, out_dir=work / "x4", **TINY)


def test_td_critic_of_a_given_policy(data: Artifact, work: Path) -> None:
    (bc,) = train_diffusion(data, algo="dql", mode="bc", diffusion_steps=3, out_dir=work / "pol", **TINY)
    policy = read_artifact(bc.path)
    out = train_guidance(data, algo="td", policy=policy, out_dir=work / "td-pol", **TINY)
    assert out.manifest.training["next_actions"] == "policy"
    assert [(p.relation, p.source, p.sha256) for p in out.lineage][1] == ("composed_of", "policy", policy.sha256)
    with pytest.raises(ConfigError, match="needs no policy"):
        train_guidance(data, algo="iql", policy=policy, out_dir=work / "iql-pol", **TINY)


def test_run_dir_resumes_its_own_run_and_refuses_another(data: Artifact, work: Path) -> None:
    a = train_guidance(data, algo="iql", seed=5, out_dir=work / "pin", ckpt_every=2, **TINY)
    again = train_guidance(data, algo="iql", seed=5, out_dir=work / "pin", ckpt_every=2, **TINY)  # finished: reloads
    ta, tb = read_artifact(a.path).tensors, read_artifact(again.path).tensors
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    with pytest.raises(ConfigError, match="another training run"):
        train_guidance(data, algo="iql", seed=6, out_dir=work / "pin", **TINY)


def test_overrides_and_inference_translation() -> None:
    from modhub.algos.iql import IQLConfig
    from modhub.algos.policy import InferenceConfig

    cfg = apply_overrides(IQLConfig.create(OBS, ACT), {"expectile": 0.9, "critic_optim.lr": 1e-3})
    assert cfg.expectile == 0.9 and cfg.critic_optim.lr == 1e-3
    with pytest.raises(ConfigError, match="expectil"):
        apply_overrides(IQLConfig.create(OBS, ACT), {"expectil": 0.9})
    with pytest.raises(ConfigError, match="not a section"):
        apply_overrides(IQLConfig.create(OBS, ACT), {"expectile.x": 1})
    softmax = guidance_inference(InferenceConfig(candidates=50, selection="softmax", temperature=100.0))
    assert parse_inference_config(softmax).temperature == pytest.approx(0.01)
    shift = parse_inference_config(guidance_inference(InferenceConfig(candidates=1, selection="none",
                                                                      grad_shift=0.1)))
    assert shift.name == "gradient_shift" and shift.scale == 0.1 and shift.select is None


@pytest.mark.parametrize("algo", ["dql", "edp", "idql"])
def test_short_budget_ema_acts_with_trained_weights(algo: str) -> None:
    """The published EMA schedules act with mostly initial weights after 1500 steps; the override does not."""
    from modhub.algos.dql import DQLConfig
    from modhub.algos.edp import EDPConfig
    from modhub.algos.idql import IDQLConfig
    from modhub.nn.ema import EMA
    from modhub.training.run import apply_overrides, short_budget_ema

    def init_share(ema_cfg: Any, steps: int = 1500) -> float:
        torch.manual_seed(0)
        src = torch.nn.Linear(4, 4)
        ema = EMA(src, ema_cfg)
        start = src.weight.detach().clone()
        target = torch.randn(4, 4)
        with torch.no_grad():
            src.weight.copy_(target)  # the source jumps to its trained weights at once
        for step in range(steps):
            ema.update(step)
        shadow = next(iter(ema.parameters())).detach()
        return float((shadow - target).norm() / (start - target).norm())  # 1: initial, 0: trained

    published = {"dql": DQLConfig, "edp": EDPConfig, "idql": IDQLConfig}[algo].create(11, 3)
    short = apply_overrides(published, short_budget_ema(100))
    assert short.actor.ema.decay == 0.99 and short.actor.ema.every == 1 and short.actor.ema.start == 0
    assert init_share(published.actor.ema) > 0.2  # DQL/EDP: 0.61, IDQL: 0.22
    assert init_share(short.actor.ema) < 1e-3
    with pytest.raises(ConfigError, match="at least one step"):
        short_budget_ema(0)


def test_default_precision_leaves_run_identities_unchanged() -> None:
    """Runs interrupted under a modhub without ``precision`` resume: fp32 is absent from both identities."""
    from modhub.training.request import TrainRequest
    from modhub.training.run import RunOptions

    assert "precision" not in RunOptions(steps=5).identity()
    assert RunOptions(steps=5, precision="bf16").identity()["precision"] == "bf16"
    fp32 = TrainRequest.of(algo="iql", steps=5, hidden=8, precision="fp32").identity()
    assert fp32 == {"recipe": {"algo": "iql", "hidden": 8}, "options": {"steps": 5}}
    bf16 = TrainRequest.of(algo="iql", steps=5, hidden=8, precision="bf16").identity()
    assert bf16["options"] == {"steps": 5, "precision": "bf16"}


def test_guidance_per_member_seed_in_a_request() -> None:
    """``REF,REF`` with ``--seeds``: one guidance ref per seed, in seed order; a single ref keeps its identity."""
    from modhub.training.request import TrainRequest

    one = TrainRequest.of(algo="dql", mode="gfdt", steps=5, guidance="guidance/td:v1", dataset="d")
    assert one.guidance == "guidance/td:v1" and one.identity()["guidance"] == "guidance/td:v1"
    per = TrainRequest.of(algo="dql", mode="gfdt", steps=5, seeds="0,1", guidance="td:v1, td:v2", dataset="d")
    assert per.guidance == ("td:v1", "td:v2") and per.identity()["guidance"] == ["td:v1", "td:v2"]
    assert TrainRequest.of(algo="dql", mode="gfdt", steps=5, seeds=[0, 1], guidance=["a", "b"]).guidance == ("a", "b")
    for kw, message in (
            ({"guidance": "a,b"}, "invalid training request: 2 guidance refs name one per member seed; give the "
                                  "members' seeds (--seeds S,S,...) or a single --guidance REF"),
            ({"guidance": "a,b", "seeds": "0,1,2"}, "invalid training request: 2 guidance refs for 3 seeds (0,1,2): "
                                                    "give one per seed, in seed order"),
            ({"guidance": "a,,b", "seeds": "0,1,2"}, "invalid training request: an empty guidance ref in 'a,,b'")):
        with pytest.raises(ConfigError) as err:
            TrainRequest.of(algo="dql", mode="gfdt", steps=5, **kw)
        assert str(err.value) == message


def _same_weights(got: Sequence[TrainedArtifact], want: Sequence[TrainedArtifact]) -> None:
    """Artifact for artifact, the same tensors bit for bit (a continuation against the run made in one go)."""
    for a, b in zip(got, want, strict=True):
        ta, tb = read_artifact(a.path).tensors, read_artifact(b.path).tensors
        assert sorted(ta) == sorted(tb) and all(torch.equal(ta[k], tb[k]) for k in ta)


def test_a_longer_budget_continues_a_kept_run_bit_for_bit(data: Artifact, work: Path) -> None:
    """DQL joint to 4 steps continued to 7 is DQL joint trained to 7 in one go (constant lr: no budget in it)."""
    opts: dict[str, Any] = {"algo": "dql", "mode": "joint", "seed": 2, "hidden": 8, "batch_size": 16, "ckpt_every": 3}
    train_diffusion(data, steps=4, out_dir=work / "cont-4", **opts)
    cont = train_diffusion(data, steps=7, out_dir=work / "cont-7", continue_from=work / "cont-4", **opts)
    whole = train_diffusion(data, steps=7, out_dir=work / "whole-7", **opts)
    _same_weights(cont, whole)
    assert cont[0].manifest.details["continued_from"] == {"run": "cont-4", "steps": 4, "checkpoint": "step-000000004"}
    assert cont[0].manifest.metrics["steps"] == 7 and "continued_from" not in whole[0].manifest.details
    again = train_diffusion(data, steps=7, out_dir=work / "cont-7", continue_from=work / "cont-4", **opts)
    assert again[0].manifest.details["continued_from"]["steps"] == 4  # a finished continuation reloads as itself
    with pytest.raises(ConfigError, match="checkpoint is at step 4, and this run asks for 4; a continuation must"):
        train_diffusion(data, steps=4, out_dir=work / "cont-same", continue_from=work / "cont-4", **opts)
    with pytest.raises(ConfigError, match=r"another run, not this one at another budget \(options\.seed: 2 -> 3"):
        train_diffusion(data, steps=7, out_dir=work / "cont-s3", continue_from=work / "cont-4", **(opts | {"seed": 3}))
    with pytest.raises(ConfigError, match=r"no readable run\.json"):
        train_diffusion(data, steps=7, out_dir=work / "cont-none", continue_from=work / "nowhere", **opts)
    assert not (work / "cont-s3" / "checkpoints").exists()  # a refused continuation copies nothing


def test_a_longer_run_stopped_early_gives_a_shorter_budget_bit_for_bit(data: Artifact, work: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A 12-step run stopped after its step-4 checkpoint, continued to 6, is the 6-step run (the probe's case)."""
    import modhub.training.loop as loop

    opts: dict[str, Any] = {"algo": "dql", "mode": "joint", "seed": 2, "hidden": 8, "batch_size": 16, "ckpt_every": 4}
    real_save = loop.save_checkpoint

    def save_then_stop(directory: Path, step: int, **kw: Any) -> Path:
        path = real_save(directory, step, **kw)
        if step == 4:
            raise KeyboardInterrupt("stopped after the step-4 checkpoint")
        return path

    monkeypatch.setattr(loop, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_diffusion(data, steps=12, out_dir=work / "long-12", **opts)
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    cont = train_diffusion(data, steps=6, out_dir=work / "from-12", continue_from=work / "long-12", **opts)
    whole = train_diffusion(data, steps=6, out_dir=work / "whole-6", **opts)
    _same_weights(cont, whole)
    assert cont[0].manifest.details["continued_from"] == {"run": "long-12", "steps": 4, "checkpoint": "step-000000004"}
    with pytest.raises(ConfigError, match="newest checkpoint is at step 4, and this run asks for 3; a continuation"):
        train_diffusion(data, steps=3, out_dir=work / "from-12-3", continue_from=work / "long-12", **opts)


def test_a_budget_dependent_recipe_is_not_continued(data: Artifact, work: Path) -> None:
    """CleanDiffuser's conventions anneal the learning rate over the run: 4 steps continued to 7 is another run."""
    opts: dict[str, Any] = {"algo": "dql", "mode": "joint", "seed": 2, "hidden": 8, "batch_size": 16,
                            "conventions": "cleandiffuser"}
    train_diffusion(data, steps=4, out_dir=work / "cd-4", **opts)
    with pytest.raises(ConfigError, match=r"decay_steps: 4 -> 7"):
        train_diffusion(data, steps=7, out_dir=work / "cd-7", continue_from=work / "cd-4", **opts)


@pytest.mark.parametrize("algo", ["dql", "edp"])
def test_gai_trains_what_bc_trains(algo: str, data: Artifact, iql: Artifact, work: Path) -> None:
    """A gai run is its bc run, weight for weight: why a sweep scores GAI with the bc model.

    The bc config's gai_rule gives back the rule the gai run records.
    """
    from modhub.algos.recipes import get_recipe

    opts: dict[str, Any] = {**TINY, "steps": 6, "seed": 2, "diffusion_steps": 3}
    (bc,) = train_diffusion(data, algo=algo, mode="bc", out_dir=work / f"{algo}-bc-vs-gai", **opts)
    (gai,) = train_diffusion(data, algo=algo, mode="gai", guidance=iql, force=True, out_dir=work / f"{algo}-gai-vs-bc",
                             **opts)
    _same_weights([bc], [gai])
    recipe = get_recipe(algo, "diffusion")
    assert recipe.cls.gai_is_bc is True and get_recipe("idql", "diffusion").cls.gai_is_bc is False
    bc_config = recipe.config.model_validate(bc.manifest.training["recipe"])
    gai_config = recipe.config.model_validate(gai.manifest.training["recipe"])
    assert bc_config.inference.candidates == 1 and bc_config.inference.selection == "none"
    assert bc_config.gai_rule() == gai_config.inference  # type: ignore[attr-defined]
    assert gai_config.inference.candidates == 50 and gai_config.inference.selection == "softmax"
