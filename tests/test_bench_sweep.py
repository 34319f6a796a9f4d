"""modhub.bench.sweep: config validation, stable task keys, skip on rerun, resume, guidance reuse, backends.

Every grid is tiny (hopper datasets of 400 transitions, width-8 networks, a few steps, one
evaluation episode): these tests check the runner's bookkeeping, not learning.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from modhub.bench import sweep as sw
from modhub.errors import ConfigError
from modhub.hub import Hub

TINY_TRAIN: dict[str, Any] = {"steps": 4, "hidden": 8, "batch_size": 16, "eval_every": 2, "eval_episodes": 1,
                              "eval_envs": 1}


def _config(**over: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "name": "tiny", "envs": ["hopper"], "datasets": ["medium"], "dataset_size": 400, "seeds": [0],
        "algos": {"dql": ["gfdt"], "edp": ["gfdt"]},
        "guidance": {"steps": 4, "hidden": 8, "batch_size": 16},
        "train": dict(TINY_TRAIN), "eval": {"episodes": 1, "num_envs": 1},
    }
    base.update(over)
    return base


def _gym() -> None:
    pytest.importorskip("gymnasium", reason="sweeps make datasets and evaluate in MuJoCo: pip install 'modhub[gym]'")
    pytest.importorskip("mujoco")


# ---------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(("over", "needle"), [
    ({"extra_key": 1}, "extra_key"),
    ({"algos": {"dql": ["fancy"]}}, "algos.dql"),
    ({"algos": {"sac": ["joint"]}}, "algos"),
    ({"seeds": []}, "seeds"),
    ({"seeds": [0, 0]}, "seeds lists a value twice"),
    ({"datasets": ["medium"], "cross": {"algo": "dql"}}, "at least two datasets"),
    ({"swaps": [{"name": "x", "guidance": {"algo": "dql", "mode": "joint"},
                 "diffusion": {"algo": "dql", "mode": "gfdt"}}]}, "does not train"),
    ({"swaps": [{"name": "x", "guidance": {"algo": "dql", "mode": "gfdt"},
                 "diffusion": {"algo": "edp", "mode": "gfdt"}}]}, "trains no critic"),
    ({"train": {"steps": 0}}, "train.steps"),
    ({"datasets": ["medium", "expert"], "cross": {"guidance_datasets": ["expert"]}}, "repeats a level"),
    ({"datasets": ["medium"], "cross": {"guidance_datasets": ["expert"], "pairs": [["medium", "expert"]]}},
     "names a dataset the sweep does not make"),
])
def test_config_errors_name_the_field(over: dict[str, Any], needle: str) -> None:
    with pytest.raises(ConfigError, match="invalid sweep config") as info:
        sw.parse_config(_config(**over))
    assert needle in str(info.value)


def test_toml_and_json_files(tmp_path: Path) -> None:
    toml = tmp_path / "s.toml"
    toml.write_text('name = "t"\nenvs = ["hopper"]\ndatasets = ["medium"]\nseeds = [0, 1]\nalgos = ["dql", "edp"]\n'
                    'modes = ["joint", "bc"]\n[guidance]\nsteps = 3\n[train]\nsteps = 3\n', encoding="utf-8")
    cfg = sw.load_config(toml)
    assert cfg.algos == {"dql": ["joint", "bc"], "edp": ["joint", "bc"]}
    js = tmp_path / "s.json"
    js.write_text(json.dumps(cfg.model_dump(mode="json")), encoding="utf-8")
    assert sw.load_config(js) == cfg
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        sw.load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        sw.load_config(tmp_path / "missing.toml")


# ---------------------------------------------------------------------------------------------- keys
def test_task_keys_stable_distinct_and_shared() -> None:
    cfg = sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"], "edp": ["gfdt"]}))
    a, b = sw.plan(cfg), sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"],
                                                                               "edp": ["gfdt"]})))
    assert list(a.tasks) == list(b.tasks)  # stable across processes: a digest of the resolved config
    assert len(set(a.tasks)) == len(a.tasks)
    # one dataset, one guidance per seed shared by DQL and EDP gfdt, 3 diffusion + 3 evals per seed
    assert (a.count("dataset"), a.count("guidance"), a.count("diffusion"), a.count("eval")) == (1, 2, 6, 6)
    gfdt = [t for t in a.tasks.values() if t.kind == "diffusion" and t.spec["mode"] == "gfdt" and t.spec["seed"] == 0]
    assert len(gfdt) == 2 and gfdt[0].deps["guidance"] == gfdt[1].deps["guidance"]
    # more diffusion steps: new diffusion/eval keys, same dataset and guidance keys
    longer = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"], "edp": ["gfdt"]},
                                             train={**TINY_TRAIN, "steps": 5})))
    for kind, same in (("dataset", True), ("guidance", True), ("diffusion", False), ("eval", False)):
        ka = {k for k, t in a.tasks.items() if t.kind == kind}
        kb = {k for k, t in longer.tasks.items() if t.kind == kind}
        assert (ka == kb) is same, kind
    # recipe overrides are part of a diffusion task's identity; an empty table keeps the old keys
    empty = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"], "edp": ["gfdt"]},
                                            train={**TINY_TRAIN, "overrides": {}})))
    assert list(empty.tasks) == list(a.tasks)
    tuned = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"], "edp": ["gfdt"]},
                                            train={**TINY_TRAIN, "overrides": {"actor.ema.decay": 0.9}})))
    assert {k for k, t in tuned.tasks.items() if t.kind == "diffusion"}.isdisjoint(
        k for k, t in a.tasks.items() if t.kind == "diffusion")
    # dependencies come first
    seen: set[str] = set()
    for key, task in a.tasks.items():
        assert set(task.deps.values()) <= seen
        seen.add(key)


def test_members_group_the_seeds_of_a_cell_into_one_task() -> None:
    base = _config(seeds=[0, 1, 2], algos={"dql": ["joint", "gfdt"]}, train={**TINY_TRAIN, "eval_every": None})
    plain, grouped = sw.plan(sw.parse_config(base)), sw.plan(sw.parse_config({**base, "members": True}))
    assert plain.count("members") == 0
    # one members task per cell: the joint cell, the pretrained guidance, and the gfdt cell, whose members are
    # each guided by their own seed's guidance
    members = [t for t in grouped.tasks.values() if t.kind == "members"]
    assert sorted((t.spec["of"], t.spec.get("mode")) for t in members) == [
        ("diffusion", "gfdt"), ("diffusion", "joint"), ("guidance", None)]
    assert all(t.spec["seeds"] == [0, 1, 2] and "seed" not in t.spec for t in members)
    by_kind = {t.spec.get("mode", t.spec["of"]): t.key for t in members}
    joint = [t for t in grouped.tasks.values() if t.kind == "diffusion" and t.spec["mode"] == "joint"]
    gfdt = [t for t in grouped.tasks.values() if t.kind == "diffusion" and t.spec["mode"] == "gfdt"]
    assert len(joint) == len(gfdt) == 3
    assert all(t.deps["members"] == by_kind["joint"] for t in joint)
    assert all(t.deps["members"] == by_kind["gfdt"] for t in gfdt)
    guidance = {t.spec["seed"]: t.key for t in grouped.tasks.values() if t.kind == "guidance"}
    assert all(t.deps["guidance"] == guidance[t.spec["seed"]] for t in gfdt)  # each seed's own guidance
    assert grouped.tasks[by_kind["gfdt"]].deps == {"dataset": gfdt[0].deps["dataset"],
                                                   **{f"guidance:{s}": k for s, k in guidance.items()}}
    assert all(t.deps["members"] == by_kind["guidance"] for t in grouped.tasks.values() if t.kind == "guidance")
    order = [t.kind for t in grouped.tasks.values()]
    assert order.index("members") < order.index("guidance")  # dependencies first
    # grouping is opt-in: without it every key is what it was
    assert set(plain.tasks) == set(sw.plan(sw.parse_config({**base, "members": False})).tasks)


def test_gai_is_scored_with_the_bc_run_of_its_seed_not_trained_again() -> None:
    with_gai = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["bc", "gai"], "idql": ["gai"]},
                                               members=True)))
    cells = {(c.algo, c.mode, c.seed): c for c in with_gai.cells}
    guidance = {(t.spec["algo"], t.spec["seed"]): k for k, t in with_gai.tasks.items() if t.kind == "guidance"}
    for seed in (0, 1):
        gai, bc = cells["dql", "gai", seed], cells["dql", "bc", seed]
        assert gai.diffusion_key == bc.diffusion_key and (gai.reuses, bc.reuses) == ("bc", None)
        ev = with_gai.tasks[gai.eval_key]
        assert ev.spec["rule"] == "gai" and ev.spec["guidance_output"] == "ref"
        assert ev.deps == {"diffusion": bc.diffusion_key, "guidance": guidance["td", seed]}
        assert "rule" not in with_gai.tasks[bc.eval_key].spec
        # IDQL's gai artifact is not its bc one (it records the guidance's reward frame): it still trains
        idql = with_gai.tasks[cells["idql", "gai", seed].diffusion_key]
        assert idql.spec["mode"] == "gai" and cells["idql", "gai", seed].reuses is None
    assert sorted(t.spec["mode"] for t in with_gai.tasks.values() if t.kind == "diffusion") == [
        "bc", "bc", "gai", "gai"]
    # adding the gai cells adds their evaluations and the guidance they use; every other task keeps its key
    without = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["bc"], "idql": ["gai"]}, members=True)))
    assert set(without.tasks) < set(with_gai.tasks)
    assert sorted(with_gai.tasks[k].kind for k in set(with_gai.tasks) - set(without.tasks)) == [
        "eval", "eval", "guidance", "guidance", "members"]


def test_a_gai_cell_composes_the_bc_model_with_its_guidance(_isolated_home: Path) -> None:
    _gym()
    p = sw.plan(sw.parse_config(_config(algos={"dql": ["bc", "gai"]})))
    rep = sw.run_sweep(p, home=_isolated_home)
    assert rep.ok, rep.failed
    assert rep.ran == {"dataset": 1, "guidance": 1, "diffusion": 1, "eval": 2}  # one bc run serves both cells
    (g_key,) = [k for k, t in p.tasks.items() if t.kind == "guidance"]
    g_ref = sw.read_record(_isolated_home, g_key)["result"]["ref"]  # type: ignore[index]
    got = {c.mode: (ev, diff) for c, ev, diff in sw.cell_results(p, _isolated_home)}
    (bc_ev, bc_diff), (gai_ev, gai_diff) = got["bc"], got["gai"]
    assert gai_ev["diffusion"] == bc_diff["ref"] and bc_ev["guidance"] is None
    assert gai_ev["guidance"] == g_ref.split("@")[0]  # the record names the version; its sha256 pins the blob
    # DQL's own rule (a softmax draw over 50 candidates by min Q), as a gai run of DQL would record it
    assert {k: gai_ev["settings"][k] for k in ("mode", "candidates", "selection", "temperature")} == {
        "mode": "select", "candidates": 50, "selection": "softmax", "temperature": 1.0}
    assert gai_ev["alignment"]["verdict"] in ("PASS", "WARN")
    assert [pt["step"] for pt in bc_diff["evals"]] == [2, 4] and bc_diff["metrics"]
    assert gai_diff["evals"] == [] and gai_diff["metrics"] == {}  # the bc run's curve is not GAI's
    with Hub(home=_isolated_home) as hub:  # the bc model's native rule is GAI's: `compose --mode native` agrees
        assert hub.native_settings(bc_diff["ref"]).model_dump(mode="json") == gai_ev["settings"]



def test_a_finished_cell_is_scored_before_the_next_training_starts() -> None:
    """Ready evaluations (and seeds read off a finished members run) go first, whatever the plan's order."""
    p = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"]}, members=True)))
    kinds = {k: (t.kind, t.spec.get("mode"), t.spec.get("seed")) for k, t in p.tasks.items()}
    first = [k for k in p.tasks if kinds[k][0] in ("dataset", "members", "guidance")
             and not (kinds[k][0] == "members" and p.tasks[k].spec.get("mode") == "gfdt")]
    first += [k for k in p.tasks if kinds[k][:2] == ("diffusion", "joint")]
    pending = [k for k in p.tasks if k not in first]
    order = sw.ready_order(p, pending, set(first))
    # the joint cell's two evaluations, then the GFDT members run: in plan order that run comes before seed 1's eval
    assert [kinds[k] for k in order] == [("eval", None, 0), ("eval", None, 0), ("members", "gfdt", None)]
    assert [p.tasks[k].deps["diffusion"] for k in order[:2]] == [
        k for k in p.tasks if kinds[k][:2] == ("diffusion", "joint")]
    plan_order = [k for k in p.tasks if k in order]
    assert plan_order.index(order[2]) < plan_order.index(order[1])  # the plan alone would train first
    assert sw.ready_order(p, pending, set()) == []  # nothing is ready before its dependencies are done


def test_guidance_only_datasets_guide_every_grid_dataset() -> None:
    p = sw.plan(sw.parse_config(_config(datasets=["medium", "medium-replay"], algos={"dql": ["gfdt"]},
                                        cross={"guidance_datasets": ["expert", "random"]})))
    cross = {(c.guidance_dataset, c.dataset) for c in p.cells if c.kind == "cross"}
    levels = ("medium", "medium-replay", "expert", "random")
    assert cross == {(f"hopper-{g}", f"hopper-{d}") for g in levels for d in ("medium", "medium-replay") if g != d}
    assert p.count("dataset") == 4  # the guidance-only levels are made...
    grid = {c.dataset for c in p.cells if c.kind == "grid"}
    assert grid == {"hopper-medium", "hopper-medium-replay"}  # ...not trained on
    assert p.count("guidance") == 4  # one critic per dataset and seed, shared by its cross cells


def test_cross_and_swap_cells() -> None:
    cfg = sw.parse_config(_config(datasets=["medium", "medium-replay", "random"], algos={"dql": ["joint", "gfdt"],
                                  "idql": ["joint"]}, cross={"algo": "dql"},
                                  swaps=[{"name": "dgid", "guidance": {"algo": "dql", "mode": "joint"},
                                          "diffusion": {"algo": "idql", "mode": "joint"}}]))
    p = sw.plan(cfg)
    cross = [c for c in p.cells if c.kind == "cross"]
    assert len(cross) == 6 and all(c.guidance_dataset != c.dataset for c in cross)
    forced = [t for t in p.tasks.values() if t.kind == "diffusion" and t.spec["force"]]
    assert len(forced) == 6
    # cross cells borrow the in-distribution cells' guidance tasks: no extra guidance training
    assert p.count("guidance") == 3
    swaps = [c for c in p.cells if c.kind == "swap"]
    assert len(swaps) == 3 and {c.swap for c in swaps} == {"dgid"}


def test_native_settings() -> None:
    assert sw.native_settings({"name": "select", "n_candidates": 50, "mode": "softmax", "temperature": 1.0}) == {
        "candidates": 50, "selection": "softmax", "temperature": 1.0, "mode": "select"}
    assert sw.native_settings({"name": "gradient_shift", "scale": 0.1, "select": None}) == {"mode": "gradient",
                                                                                           "lam": 0.1}
    both = sw.native_settings({"name": "gradient_shift", "scale": 0.1,
                               "select": {"name": "select", "n_candidates": 8, "mode": "argmax", "temperature": 1}})
    assert both["mode"] == "both" and both["candidates"] == 8


def test_sqlite_refused_on_a_cluster(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="MODHUB_DB_URL=postgresql"):
        sw.check_cluster_storage("ray", "ray://head:10001", f"sqlite:///{tmp_path}/registry.db", tmp_path)
    assert sw.check_cluster_storage("ray", None, f"sqlite:///{tmp_path}/r.db", tmp_path) == []
    assert sw.check_cluster_storage("local", "x", f"sqlite:///{tmp_path}/r.db", tmp_path) == []
    (warn,) = sw.check_cluster_storage("ray", "ray://head:10001", "postgresql://u@db/modhub", tmp_path)
    assert str(tmp_path) in warn


def test_cluster_warning_names_a_local_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import modhub.registry.db as db

    for kind, needle in (("ext4", "looks local"), ("nfs4", "modhub cannot check"), (None, "modhub cannot check")):
        monkeypatch.setattr(db, "filesystem_type", lambda path, mounts=None, _k=kind: _k)
        (warn,) = sw.check_cluster_storage("ray", "ray://head:10001", "postgresql://u@db/modhub", tmp_path)
        assert needle in warn, kind


# ---------------------------------------------------------------------------------------------- running
def test_rerun_skips_and_guidance_is_trained_once(_isolated_home: Path) -> None:
    _gym()
    p = sw.plan(sw.parse_config(_config(train={**TINY_TRAIN, "overrides": {"actor.ema.start": 1}})))
    first = sw.run_sweep(p, home=_isolated_home)
    assert first.ok, first.failed
    assert first.ran == {"dataset": 1, "guidance": 1, "diffusion": 2, "eval": 2}
    with Hub(home=_isolated_home) as hub:
        guidance = [v for v in hub.ls("guidance") if "-td-" in v.name]
        assert len(guidance) == 1  # one TD critic for both DQL and EDP gfdt
        for cell, ev, diff in sw.cell_results(p, _isolated_home):
            assert ev is not None and diff is not None
            assert diff["guidance"] == guidance[0].pinned_ref
            assert [pt["step"] for pt in diff["evals"]] == [2, 4]  # the learning curve, every 2 steps
            assert diff["alignment"]["verdict"] == "PASS"
            assert ev["episodes"] == 1 and ev["score"] is not None, cell
            recipe = hub.show(diff["ref"]).version.manifest.training["recipe"]
            assert recipe["actor"]["ema"]["start"] == 1  # the sweep's override reached the recipe
    again = sw.run_sweep(p, home=_isolated_home)
    assert again.skipped == again.planned and sum(again.ran.values()) == 0
    # a record whose artifact was deleted is not finished: that task (and only it) runs again
    e_key = p.cells[0].eval_key
    d_rec = sw.read_record(_isolated_home, p.cells[0].diffusion_key)
    assert d_rec is not None
    with Hub(home=_isolated_home) as hub:
        hub.rm(d_rec["result"]["ref"])
    third = sw.run_sweep(p, home=_isolated_home)
    assert third.ran["diffusion"] == 1 and third.ran["guidance"] == 0
    assert sw.read_record(_isolated_home, e_key) is not None


def test_members_sweep_trains_every_seed_in_one_task(_isolated_home: Path) -> None:
    _gym()
    cfg = _config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"]}, members=True)
    p = sw.plan(sw.parse_config(cfg))
    said: list[str] = []
    rep = sw.run_sweep(p, home=_isolated_home, log=said.append)
    assert rep.ok, rep.failed
    starts = [line for line in said if line.startswith("start ")]
    # the joint cell is scored (both seeds) before the GFDT members run trains: sw.ready_order
    gfdt = starts.index("start members: hopper-medium dql gfdt s0,1")
    assert gfdt > max(starts.index(f"start eval: hopper-medium dql joint s{s}") for s in (0, 1))
    # three stacked runs: the joint cell, the TD guidance, the GFDT cell (each member on its own seed's guidance)
    assert rep.ran == {"dataset": 1, "guidance": 2, "diffusion": 4, "eval": 4, "members": 3}
    guidance = {t.spec["seed"]: sw.read_record(_isolated_home, k)["result"]["ref"]  # type: ignore[index]
                for k, t in p.tasks.items() if t.kind == "guidance"}
    with Hub(home=_isolated_home) as hub:
        seeds = []
        for cell, ev, diff in sw.cell_results(p, _isolated_home):
            assert ev is not None and diff is not None
            m = hub.show(diff["ref"]).version.manifest
            assert m.seed == cell.seed and m.details["members"]["seeds"] == [0, 1]
            assert [pt["step"] for pt in diff["evals"]] == [2, 4]  # each member's own learning curve
            if cell.mode == "joint":
                assert diff["critic"] is not None
                seeds.append(m.seed)
                continue
            assert diff["guidance"] == guidance[cell.seed] and diff["alignment"]["verdict"] in ("PASS", "WARN")
            own = hub.resolve(guidance[cell.seed]).sha256
            assert m.details["guidance"]["sha256"] == own
            assert [e.parent_sha256 for e in hub.lineage(diff["ref"], max_depth=1)
                    if e.relation == "guided_by"] == [own]
        assert seeds == [0, 1]
    again = sw.run_sweep(p, home=_isolated_home)
    assert again.skipped == again.planned


def test_a_longer_budget_continues_the_kept_runs(_isolated_home: Path) -> None:
    """Train steps 4 -> 6: the guidance is reused and the diffusion task starts from its 4-step run.

    A longer guidance budget continues the guidance and retrains the diffusion model on it from step 0.
    """
    _gym()
    short = sw.plan(sw.parse_config(_config(algos={"dql": ["gfdt"]})))
    assert sw.run_sweep(short, home=_isolated_home).ok
    (d_key,) = [k for k, t in short.tasks.items() if t.kind == "diffusion"]
    first = sw.read_record(_isolated_home, d_key)
    assert first is not None and Path(first["result"]["run_folder"]).is_dir()
    longer = sw.plan(sw.parse_config(_config(algos={"dql": ["gfdt"]}, train={**TINY_TRAIN, "steps": 6})))
    (d_task,) = [t for t in longer.tasks.values() if t.kind == "diffusion"]
    assert d_task.key != d_key and d_task.family() == short.tasks[d_key].family()
    rep = sw.run_sweep(longer, home=_isolated_home)
    assert rep.ok and rep.ran == {"dataset": 0, "guidance": 0, "diffusion": 1, "eval": 1}
    with Hub(home=_isolated_home) as hub:
        rec = sw.read_record(_isolated_home, d_task.key)
        assert rec is not None and [pt["step"] for pt in rec["result"]["evals"]] == [2, 4, 6]
        m = hub.show(rec["result"]["ref"]).version.manifest
        assert m.details["continued_from"] == {"run": Path(first["result"]["run_folder"]).name, "steps": 4,
                                               "checkpoint": "step-000000004"}
        assert m.metrics["steps"] == 6
    more_guidance = sw.plan(sw.parse_config(_config(algos={"dql": ["gfdt"]}, train={**TINY_TRAIN, "steps": 6},
                                                    guidance={"steps": 7, "hidden": 8, "batch_size": 16})))
    rep = sw.run_sweep(more_guidance, home=_isolated_home)
    assert rep.ok and rep.ran == {"dataset": 0, "guidance": 1, "diffusion": 1, "eval": 1}
    with Hub(home=_isolated_home) as hub:
        for t in more_guidance.tasks.values():
            if t.kind in ("guidance", "diffusion"):
                rec = sw.read_record(_isolated_home, t.key)
                assert rec is not None
                details = hub.show(rec["result"]["ref"]).version.manifest.details
                # the guidance continues its 4-step run; the diffusion model trains on a new critic from step 0
                assert (details.get("continued_from") or {}).get("steps") == (4 if t.kind == "guidance" else None)


def test_a_budget_raised_while_its_run_is_under_way_continues_that_run(
        _isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Guidance 4 -> 7 steps while the TD members run is stopped short of its record: the 7-step task takes it on.

    The run stops after its last checkpoint and before its task finished, as a campaign stopped to raise a budget.
    """
    import modhub.training.loop as loop

    _gym()
    cfg = {"seeds": [0, 1], "algos": {"dql": ["gfdt"]}, "members": True}
    real = loop.save_checkpoint

    def save(ckpt_dir: Any, step: int, **kw: Any) -> Any:  # the TD run stops after its step-4 checkpoint
        path = real(ckpt_dir, step, **kw)
        if step == 4 and "guidance-" in str(ckpt_dir):
            raise RuntimeError("stopped to raise the budget")
        return path

    monkeypatch.setattr(loop, "save_checkpoint", save)
    short = sw.plan(sw.parse_config(_config(**cfg)))
    assert not sw.run_sweep(short, home=_isolated_home).ok
    monkeypatch.undo()
    (old,) = list((_isolated_home / "runs").glob("guidance-*"))
    assert sorted(p.name for p in (old / "checkpoints").glob("step-*")) == ["step-000000004"]
    longer = sw.plan(sw.parse_config(_config(**cfg, guidance={"steps": 7, "hidden": 8, "batch_size": 16})))
    (g_members,) = [t for t in longer.tasks.values() if t.kind == "members" and t.spec["of"] == "guidance"]
    assert sw.shorter_run(_isolated_home, g_members) is None  # no finished run to continue
    assert sw.abandoned_run(_isolated_home, g_members, "hopper-medium-n400") == old
    other = sw.plan(sw.parse_config(_config(**{**cfg, "seeds": [0, 2]}, guidance={"steps": 7, "hidden": 8,
                                                                                    "batch_size": 16})))
    (not_it,) = [t for t in other.tasks.values() if t.kind == "members" and t.spec["of"] == "guidance"]
    assert sw.abandoned_run(_isolated_home, not_it, "hopper-medium-n400") is None  # other seeds: another run
    rep = sw.run_sweep(longer, home=_isolated_home)
    assert rep.ok, rep.failed
    rec = sw.read_record(_isolated_home, g_members.key)
    assert rec is not None
    with Hub(home=_isolated_home) as hub:
        for ref in rec["result"]["refs"]:
            m = hub.show(ref).version.manifest
            assert m.details["continued_from"] == {"run": old.name, "steps": 4, "checkpoint": "step-000000004"}
            assert m.metrics["steps"] == 7
    assert not old.exists()  # its state lives on in the run that continued it


def test_a_failure_blocks_every_task_that_needs_it_whatever_the_task_order(
        _isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A failed dataset blocks all its dependants, even those listed before the tasks they need."""
    p = sw.plan(sw.parse_config(_config(seeds=[0, 1], algos={"dql": ["joint", "gfdt"]}, members=True)))
    kinds = [t.kind for t in p.tasks.values()]
    assert all(list(p.tasks).index(d) < i for i, t in enumerate(p.tasks.values()) for d in t.deps.values())
    assert kinds.index("guidance") < max(i for i, t in enumerate(p.tasks.values())  # a members task after them
                                         if t.kind == "members" and t.spec.get("mode") == "gfdt")

    def fail(*_a: Any) -> dict[str, Any]:
        raise RuntimeError("no data today")

    monkeypatch.setitem(sw.RUNNERS, "dataset", fail)
    backwards = sw.Plan(config=p.config, tasks=dict(reversed(list(p.tasks.items()))), cells=p.cells)
    rep = sw.run_sweep(backwards, home=_isolated_home, workers=1)
    assert list(rep.failed) == ["hopper-medium"] and "no data today" in rep.failed["hopper-medium"]
    assert len(rep.blocked) == len(p.tasks) - 1 and sum(rep.ran.values()) == 0


def test_a_dataset_made_before_the_sweep_is_taken_not_remade(_isolated_home: Path) -> None:
    _gym()
    with Hub(home=_isolated_home) as hub:
        made = hub.make_dataset("hopper-medium", size=400)
    (task,) = [t for t in sw.plan(sw.parse_config(_config())).tasks.values() if t.kind == "dataset"]
    result = sw.execute_task(str(_isolated_home), None, task.to_json(), {})
    assert result == {"ref": made.pinned_ref, "name": "hopper-medium-n400", "reused": True}


def test_interrupted_sweep_resumes(_isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _gym()
    p = sw.plan(sw.parse_config(_config(algos={"dql": ["bc", "gfdt"]})))
    real = sw.RUNNERS["diffusion"]

    def crash_on_gfdt(hub: Any, task: sw.Task, deps: Any) -> dict[str, Any]:
        if task.spec["mode"] == "gfdt":
            raise RuntimeError("killed")
        return real(hub, task, deps)

    monkeypatch.setitem(sw.RUNNERS, "diffusion", crash_on_gfdt)
    cut = sw.run_sweep(p, home=_isolated_home)
    assert not cut.ok
    assert list(cut.failed) == ["hopper-medium dql gfdt s0"] and "killed" in cut.failed["hopper-medium dql gfdt s0"]
    assert cut.blocked == ["hopper-medium dql gfdt s0"]  # its eval never started
    assert cut.ran == {"dataset": 1, "guidance": 1, "diffusion": 1, "eval": 1}
    monkeypatch.setitem(sw.RUNNERS, "diffusion", real)
    resumed = sw.run_sweep(p, home=_isolated_home)
    assert resumed.ok and resumed.skipped == 4
    assert resumed.ran == {"dataset": 0, "guidance": 0, "diffusion": 1, "eval": 1}


def test_process_pool_two_workers(_isolated_home: Path) -> None:
    _gym()
    p = sw.plan(sw.parse_config(_config(algos={"dql": ["bc", "gfdt"]})))
    rep = sw.run_sweep(p, home=_isolated_home, workers=2)
    assert rep.ok, rep.failed
    assert rep.ran == {"dataset": 1, "guidance": 1, "diffusion": 2, "eval": 2}


def test_ray_backend_local_instance(_isolated_home: Path) -> None:
    _gym()
    pytest.importorskip("ray", reason="the Ray backend needs Ray: pip install 'modhub[ray]' (make test installs it)")
    p = sw.plan(sw.parse_config(_config(algos={"dql": ["bc", "gfdt"]})))
    rep = sw.run_sweep(p, home=_isolated_home, workers=2, backend="ray")
    assert rep.ok, rep.failed
    assert rep.ran == {"dataset": 1, "guidance": 1, "diffusion": 2, "eval": 2}
    again = sw.run_sweep(p, home=_isolated_home, workers=2, backend="ray")
    assert again.skipped == again.planned


def test_cli_sweep(_isolated_home: Path, tmp_path: Path) -> None:
    _gym()
    from modhub.cli import app

    cfg = tmp_path / "s.json"
    cfg.write_text(json.dumps(_config(algos={"dql": ["bc"]})), encoding="utf-8")
    runner = CliRunner()
    table = tmp_path / "out" / "cells.md"
    res = runner.invoke(app, ["sweep", str(cfg), "--home", str(_isolated_home), "--json", "--table", str(table)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["ok"] and out["ran"]["eval"] == 1
    rows = [line for line in table.read_text(encoding="utf-8").splitlines() if line.startswith("| grid")]
    assert len(rows) == 1 and "| hopper-medium | dql bc |" in rows[0] and "s0: " in rows[0]  # one cell, its score
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_config(algos={"dql": ["nope"]})), encoding="utf-8")
    res = runner.invoke(app, ["sweep", str(bad), "--home", str(_isolated_home)])
    assert res.exit_code != 0 and "error: invalid" in res.output


def test_example_config_parses() -> None:
    cfg = sw.load_config(Path(__file__).resolve().parents[1] / "examples" / "sweep-hopper.toml")
    p = sw.plan(cfg)
    assert p.count("guidance") == 6  # td per dataset and seed; IDQL joint trains its own critic
    assert {c.kind for c in p.cells} == {"grid", "swap", "cross"}


def test_bf16_check_shares_the_paper_presets_data_and_guidance() -> None:
    """bench/configs/bf16-check.toml differs from the small preset's DQL cells only in precision."""
    from modhub.bench.paper import get_preset, sweep_config

    check = sw.plan(sw.load_config(Path(__file__).resolve().parents[1] / "bench" / "configs" / "bf16-check.toml"))
    paper = sw.plan(sweep_config(get_preset("small")))
    for kind in ("dataset", "guidance"):
        mine = {k for k, t in check.tasks.items() if t.kind == kind}
        assert mine and mine <= {k for k, t in paper.tasks.items() if t.kind == kind}, kind
    first = next(t for t in check.tasks.values() if t.kind == "diffusion")
    twin = next(t for t in paper.tasks.values() if t.kind == "diffusion" and t.deps == first.deps
                and (t.spec["algo"], t.spec["mode"], t.spec["seed"]) == ("dql", first.spec["mode"], first.spec["seed"]))
    assert {k: v for k, v in first.spec.items() if k != "precision"} == twin.spec
    assert first.spec["precision"] == "bf16"
