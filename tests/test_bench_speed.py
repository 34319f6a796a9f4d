"""modhub bench speed: the harness runs, its records are well formed, and its counters count what they claim."""

from __future__ import annotations

import itertools
import json
import math
import shutil

import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from modhub.bench import speed
from modhub.bench.speed import (
    SavedTensorTracker,
    SpeedConfig,
    build_algorithm,
    records_json,
    render_markdown,
    run_speed,
    state_bytes,
    step_flops,
)
from modhub.errors import ConfigError

RATE_UNITS = {"steps/s", "batches/s", "transitions/s", "GFLOP/s"}


def _check_records(records: list[dict]) -> None:
    for r in records:
        assert {"section", "metric", "value", "unit"} <= set(r), r
        assert isinstance(r["value"], float) and math.isfinite(r["value"]), r
        if r["unit"] in RATE_UNITS or r["unit"] == "ms":
            assert r["value"] > 0, r
            assert 0 < r["min"] <= r["value"] <= r["max"], r
        else:
            assert r["value"] >= 0, r
        if r["section"] == "train":
            assert r["algo"] and r["steps_per_s"] == r["value"] > 0
            assert r["params"]["gflop_per_step"] > 0


def test_quick_run_records_and_markdown() -> None:
    cfg = SpeedConfig.quick_preset(hidden=32, algos=("dql",), modes=("joint", "gfdt"),
                                   sections=("limit", "sampling", "train", "latency"), latency_batches=(1,))
    report = run_speed(cfg)
    recs = records_json(report)
    json.dumps(recs, allow_nan=False)
    _check_records(recs)
    train = {r["mode"]: r for r in recs if r["metric"] == "train_steps_per_s"}
    assert set(train) == {"joint", "gfdt"}
    assert train["joint"]["params"]["cost_vs_joint"] == 1.0
    assert train["gfdt"]["params"]["cost_vs_joint"] > 0
    # GFDT has no critic step: fewer FLOPs than the joint step, counted not assumed.
    assert train["gfdt"]["params"]["gflop_per_step"] < train["joint"]["params"]["gflop_per_step"]
    assert all(r["params"]["share_of_limit"] > 0 for r in train.values())
    metrics = {(r["section"], r["metric"]) for r in recs}
    assert {("limit", "matmul_gflops"), ("sampling", "batches_per_s"), ("memory", "state_mb"),
            ("memory", "activations_peak_mb"), ("memory", "rss_peak_mb"), ("latency", "act_ms")} <= metrics
    assert {r["algo"] for r in recs if r["metric"] == "act_ms"} == {"dql", "compose"}
    md = render_markdown(report, "modhub bench speed --quick")
    assert "`modhub bench speed --quick`" in md and "| dql | gfdt |" in md and "load average" in md


def test_flops_are_counted_from_layer_shapes() -> None:
    """A 2-layer MLP step: forward 2·in·out per layer and sample; backward weight grads both, input grad layer 2."""
    b, i, h, o = 8, 5, 7, 3
    net = nn.Sequential(nn.Linear(i, h), nn.Tanh(), nn.Linear(h, o))

    class Step:
        def update(self, batch: dict, step: int) -> dict:
            net(batch["obs"]).square().mean().backward()
            return {}

    flops = step_flops(Step(), {"obs": torch.randn(b, i)}, 0)
    forward = 2 * b * (i * h + h * o)
    assert flops == forward + forward + 2 * b * h * o


def test_saved_tensor_tracker_counts_activations_once_and_releases() -> None:
    w = nn.Parameter(torch.randn(16, 16))
    x = torch.randn(64, 16)
    tracker = SavedTensorTracker({w.untyped_storage().data_ptr()})
    with torch.autograd.graph.saved_tensors_hooks(tracker.pack, tracker.unpack):
        y = torch.tanh(x @ w)  # mm saves x (w excluded); tanh saves its output
        loss = y.sum()
        assert tracker.now == x.nbytes + y.nbytes
        loss.backward()
    del y, loss
    assert tracker.peak == x.nbytes + 64 * 16 * 4
    assert tracker.now == 0


def test_state_bytes_is_params_grads_moments_and_targets() -> None:
    cfg = SpeedConfig.quick_preset(hidden=8)
    iql = build_algorithm("iql", None, cfg)
    batch = {"obs": torch.randn(4, 11), "act": torch.rand(4, 3), "rew": torch.randn(4, 1),
             "next_obs": torch.randn(4, 11), "not_done": torch.ones(4, 1)}
    iql.update(batch, 0)
    critic = sum(p.nbytes for p in iql.critic.parameters())
    value = sum(p.nbytes for p in iql.value.parameters())
    n_tensors = len(list(iql.critic.parameters())) + len(list(iql.value.parameters()))
    # params + grads + Adam's two moments for both networks, the target critic, one 4-byte step per tensor
    assert state_bytes(iql) == 4 * (critic + value) + critic + 4 * n_tensors


def test_bad_section_or_algo_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="section"):
        SpeedConfig(sections=("nope",))
    with pytest.raises(ConfigError, match="algo"):
        SpeedConfig(algos=("sac",))


def test_cli_json_is_a_list_of_records(tmp_path) -> None:
    from modhub.cli import app

    out = tmp_path / "speed.md"
    res = CliRunner().invoke(app, ["bench", "speed", "--quick", "--json", "--algo", "iql", "--section", "train",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    recs = json.loads(res.stdout)
    assert isinstance(recs, list) and recs
    _check_records(recs)
    assert [r["algo"] for r in recs if r["section"] == "train"] == ["iql"]
    assert "| iql |" in out.read_text()


def test_bf16_autocast_is_measured_beside_fp32() -> None:
    cfg = SpeedConfig.quick_preset(hidden=16, algos=("edp",), modes=("bc",), sections=("limit", "train"), bf16=True)
    recs = records_json(run_speed(cfg))
    _check_records(recs)
    train = {r["params"]["precision"]: r for r in recs if r["section"] == "train"}
    assert set(train) == {"fp32", "bf16"}
    assert train["bf16"]["params"]["speedup_vs_fp32"] > 0 and train["bf16"]["params"]["share_of_limit"] > 0
    mem = [r for r in recs if r["metric"] == "activations_peak_mb"]
    assert {r["params"]["precision"] for r in mem} == {"fp32", "bf16"}


@pytest.mark.parametrize(("flags", "native"), [({"avx2", "fma"}, False), ({"avx512f", "avx512_bf16"}, True),
                                               ({"amx_bf16", "amx_tile"}, True)])
def test_emulated_bf16_skips_the_large_bf16_square(monkeypatch: pytest.MonkeyPatch, flags: set[str],
                                                   native: bool) -> None:
    # an emulated 2048-square bf16 matmul takes minutes: it must not be timed on such a CPU, and the file says why
    monkeypatch.setattr(speed, "_cpu_flags", lambda: flags)
    assert speed.native_bf16() is native and speed.native_bf16("cuda") is True
    report = run_speed(SpeedConfig.quick_preset(hidden=8, sections=("limit",)))
    limits = {(r["params"]["shape"], r["params"]["dtype"]) for r in records_json(report)}
    assert (("large", "bf16") in limits) is native
    assert {("large", "fp32"), ("step", "bf16")} <= limits
    assert report.machine["bf16"] == ("native" if native else "emulated")
    md = render_markdown(report, "modhub bench speed")
    assert ("the large bf16 square is not timed" in md) is (not native)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile's inductor needs a C++ compiler")
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")  # torch's own import
def test_compiled_networks_are_measured_beside_eager() -> None:
    cfg = SpeedConfig.quick_preset(hidden=8, algos=("iql",), sections=("train",), compile=True)
    report = run_speed(cfg)
    recs = records_json(report)
    _check_records(recs)
    train = {r["params"]["compiled"]: r for r in recs if r["section"] == "train"}
    assert set(train) == {False, True}
    eager, compiled = train[False]["params"], train[True]["params"]
    assert compiled["speedup_vs_fp32"] > 0 and compiled["compile_s"] > 0 and "compile_s" not in eager
    assert compiled["gflop_per_step"] == eager["gflop_per_step"] > 0  # the same products, counted once eagerly
    assert {r["params"]["precision"] for r in recs if r["section"] == "memory"} == {"fp32"}  # eager only
    assert "| iql |  | fp32 compiled |" in render_markdown(report, "test")
    assert f"| {compiled['compile_s']:.3g} |" in render_markdown(report, "test")


@pytest.mark.gym
def test_eval_section_runs_hopper() -> None:
    pytest.importorskip("mujoco")
    cfg = SpeedConfig.quick_preset(sections=("eval",), eval_envs=(2,), repeats=1)
    recs = records_json(run_speed(cfg))
    _check_records(recs)
    assert [(r["metric"], r["params"]["envs"]) for r in recs] == [("env_steps_per_s", 2)]


@pytest.mark.slow
def test_isolated_case_runs_in_a_fresh_process() -> None:
    cfg = SpeedConfig.quick_preset(hidden=16, algos=("iql",), sections=("train",), isolate=True)
    recs = records_json(run_speed(cfg))
    _check_records(recs)
    assert all(r["params"]["isolated"] for r in recs if r["section"] == "memory")


def test_members_section_reports_member_steps_and_the_ratio() -> None:
    from modhub.bench.speed import render_markdown

    cfg = SpeedConfig.quick_preset(hidden=8, algos=("iql", "dql"), modes=("gfdt",), sections=("limit", "members"),
                                   members=(1, 3))
    report = run_speed(cfg)
    recs = report.find("members", "member_steps_per_s")
    assert {(r.algo, r.mode, r.params["members"]) for r in recs} == {("iql", None, 1), ("iql", None, 3),
                                                                      ("dql", "gfdt", 1), ("dql", "gfdt", 3)}
    for r in recs:
        assert r.value == pytest.approx(r.params["members"] * r.params["stacked_steps_per_s"])
        assert r.params["ratio_vs_single"] > 0 and r.params["share_of_limit"] > 0
        if r.params["members"] == 1:
            assert r.params["ratio_vs_single"] == pytest.approx(1.0)
    three = next(r for r in recs if r.algo == "iql" and r.params["members"] == 3)
    one = next(r for r in recs if r.algo == "iql" and r.params["members"] == 1)
    assert three.params["gflop_per_step"] == pytest.approx(3 * one.params["gflop_per_step"], rel=1e-6)
    assert "Members: S seeds as one stacked model" in render_markdown(report, "modhub bench speed")
    with pytest.raises(ConfigError, match="members sizes"):
        SpeedConfig(members=(1, 1))


def test_profile_section_lists_the_top_operators_of_the_dql_steps() -> None:
    cfg = SpeedConfig.quick_preset(hidden=8, algos=("dql",), sections=("profile",), profile_steps=2, profile_top=5)
    recs = run_speed(cfg).find("profile", "op_self_ms_per_step")
    assert {(r.algo, r.mode) for r in recs} == {("dql", "joint"), ("dql", "gfdt")}
    for mode in ("joint", "gfdt"):
        rows = [r for r in recs if r.mode == mode]
        assert [r.params["rank"] for r in rows] == [1, 2, 3, 4, 5]
        assert all(a.value >= b.value for a, b in itertools.pairwise(rows))
        assert 0 < sum(r.params["share_of_step"] for r in rows) <= 1.0 + 1e-9
    assert any(r.params["op"] in ("aten::addmm", "aten::mm") for r in recs)  # the matmuls are there


def test_latency_targets_time_each_backend_and_check_identical_actions() -> None:
    cfg = SpeedConfig.quick_preset(hidden=16, algos=("dql", "idql"), sections=("latency",), latency_batches=(1,),
                                   latency_backends=("reference", "auto", "eager"))
    recs = [r for r in records_json(run_speed(cfg)) if r["metric"] == "target_ms"]
    _check_records(recs)
    assert {(r["params"]["figure"], r["params"]["backend"]) for r in recs} == {
        (f, b) for f in ("dql_rule", "one_action", "batch_256", "idql_rule") for b in ("reference", "auto", "eager")}
    assert all(r["params"]["identical"] for r in recs)
    assert all(r["params"]["top_ops"] and r["params"]["top_ops"][0][0].startswith("aten::") for r in recs)
    # auto traces the small chains (50 candidates, one action) and runs the 256-row ones eagerly
    assert {r["params"]["figure"]: r["params"]["resolved"] for r in recs if r["params"]["backend"] == "auto"} == {
        "dql_rule": "trace", "one_action": "trace", "batch_256": "eager", "idql_rule": "eager"}
    targets = {r["params"]["figure"]: r["params"]["target_ms"] for r in recs}
    assert targets == {"dql_rule": 1.5, "one_action": 0.4, "batch_256": 5.0, "idql_rule": 10.0}
    with pytest.raises(ConfigError, match="unknown latency backend jit"):
        SpeedConfig(latency_backends=("jit",))


def test_top_ops_name_the_arithmetic_of_a_matmul_loop() -> None:
    from modhub.bench.speed import top_ops

    a, b = torch.randn(64, 64), torch.randn(64, 64)
    ops = top_ops(lambda: torch.mm(a, b), calls=3, k=2)
    assert ops[0][0] == "aten::mm" and 0.5 < ops[0][1] <= 1.0


def test_issue_targets_say_what_stands_in_the_way() -> None:
    """Facts in, rows out: the bound is FLOPs at the measured rate; a met target gives no reason."""
    R = speed.Record
    recs = [
        R("limit", "matmul_gflops", 60.0, "GFLOP/s", params={"shape": "step", "dtype": "fp32"}),
        R("train", "train_steps_per_s", 15.0, "steps/s", algo="dql", mode="joint",
          params={"precision": "fp32", "gflop_per_step": 2.4, "achieved_gflops": 36.0}),
        R("train", "train_steps_per_s", 31.0, "steps/s", algo="dql", mode="gfdt",
          params={"precision": "fp32", "gflop_per_step": 1.2, "achieved_gflops": 37.2}),
        R("profile", "matmul_share_of_step", 0.6, "share", algo="dql", mode="joint", params={}),
        R("profile", "op_self_ms_per_step", 20.0, "ms", algo="dql", mode="joint",
          params={"op": "aten::mm", "share_of_step": 0.3}),
        R("profile", "op_self_ms_per_step", 6.0, "ms", algo="dql", mode="joint",
          params={"op": "aten::copy_", "share_of_step": 0.09}),
        R("members", "member_steps_per_s", 10.0, "member-steps/s", algo="iql", mode=None,
          params={"members": 1, "precision": "fp32", "achieved_gflops": 24.0, "ratio_vs_single": 1.0}),
        R("members", "member_steps_per_s", 21.0, "member-steps/s", algo="iql", mode=None,
          params={"members": 8, "precision": "fp32", "achieved_gflops": 50.4, "ratio_vs_single": 2.1}),
        R("latency", "target_ms", 3.7, "ms", params={"what": "rule", "backend": "auto", "target_ms": 1.5,
                                                     "met": False, "matmul_floor_ms": 1.6,
                                                     "top_ops": [["aten::addmm", 0.6]]}),
        R("memory", "rss_peak_mb", 500.0, "MiB", algo="dql", mode="joint",
          params={"precision": "fp32", "dataset_size": 1_000_000}),
        R("memory", "rss_delta_mb", 60.0, "MiB", algo="dql", mode="joint", params={"precision": "fp32"}),
    ]
    speed._add_limit_shares(recs)
    rows = {r[0]: r[1:] for r in speed.issue_targets(recs)}
    assert rows["dql joint steps/s"] == [
        "15", "≥ 20", "no", "25 steps/s",
        "matmuls are 60% of the profiled step, the largest other op aten::copy_ 9%"]
    assert rows["dql gfdt steps/s"] == ["31", "≥ 30", "yes", "50 steps/s", ""]
    assert rows["dql joint share of the matmul rate"][:3] == ["60%", "≥ 55%", "yes"]
    assert rows["iql members S = 8"][:4] == ["2.1×", "≥ 2×", "yes", "2.5× (S = 1 at the rate)"]
    assert rows["rule [auto]"] == ["3.7 ms", "≤ 1.5 ms", "no", "1.6 ms",
                                   "the goal is below the arithmetic floor (1.6 ms); top ops addmm 60%"]
    assert rows["peak RSS, worst training case (dql joint)"] == [
        "500 MiB", "≤ 450 MiB", "no", "",
        "before the case the process already holds 440 MiB (torch and modhub imported; the 1,000,000-transition "
        "dataset made, then only the sampler's copy of it kept); the case adds 60 MiB (networks, optimiser state "
        "with the torch._dynamo import torch.optim makes, activations)"]
    # a goal above the bound says so first
    recs[1].params["gflop_per_step"] = 4.0
    why = {r[0]: r[-1] for r in speed.issue_targets(recs)}["dql joint steps/s"]
    assert why.startswith("the goal is above the arithmetic bound: its 4 GFLOP at the measured 60 GFLOP/s alone "
                          "take 66.7 ms; matmuls are 60%")
