"""modhub.bench.pack: a sweep's state carried to a fresh hub (a new machine) and resumed there.

Tiny grids as in test_bench_sweep (400-transition hopper data, width-8 networks, a few steps): these
check what is carried and refused, not learning.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from modhub.bench import pack as pk
from modhub.bench import sweep as sw
from modhub.errors import ArtifactCorrupt, ConfigError
from modhub.hub import Hub

TINY_TRAIN: dict[str, Any] = {"steps": 4, "hidden": 8, "batch_size": 16, "eval_every": 2, "eval_episodes": 1,
                              "eval_envs": 1, "ckpt_every": 2}
DATASET = "hopper-medium-n400"


def _plan(**over: Any) -> sw.Plan:
    cfg: dict[str, Any] = {
        "name": "tiny", "envs": ["hopper"], "datasets": ["medium"], "dataset_size": 400, "seeds": [0, 1],
        "algos": {"dql": ["joint", "gfdt"]}, "members": True,
        "guidance": {"steps": 4, "hidden": 8, "batch_size": 16},
        "train": dict(TINY_TRAIN), "eval": {"episodes": 1, "num_envs": 1},
    }
    cfg.update(over)
    return sw.plan(sw.parse_config(cfg))


@pytest.fixture
def gym() -> None:
    pytest.importorskip("gymnasium", reason="sweeps make datasets and evaluate in MuJoCo: pip install 'modhub[gym]'")
    pytest.importorskip("mujoco")


def _interrupt_gfdt_after_step_2(monkeypatch: pytest.MonkeyPatch) -> None:
    """The GFDT diffusion runs stop right after their step-2 checkpoint, as a machine taken away would."""
    import modhub.training.loop as loop

    real = loop.save_checkpoint

    def save(ckpt_dir: Any, step: int, **kw: Any) -> Any:
        path = real(ckpt_dir, step, **kw)
        if step == 2 and "-gfdt-" in str(ckpt_dir):
            raise RuntimeError("machine taken away")
        return path

    monkeypatch.setattr(loop, "save_checkpoint", save)


def _scores(p: sw.Plan, home: Path) -> dict[str, float]:
    return {f"{c.algo} {c.mode} s{c.seed}": ev["score"] for c, ev, _ in sw.cell_results(p, home) if ev is not None}


def test_a_pack_resumes_the_sweep_on_a_fresh_hub(gym: None, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Machine A finishes the joint cells and is taken away mid-GFDT; machine B unpacks and finishes only the rest."""
    a, b, packed = tmp_path / "a", tmp_path / "b", tmp_path / "pack"
    p = _plan()
    _interrupt_gfdt_after_step_2(monkeypatch)
    cut = sw.run_sweep(p, home=a)
    assert sorted(cut.failed) == ["hopper-medium dql gfdt s0,1"]  # one members run, each seed on its own guidance
    monkeypatch.undo()
    with Hub(home=a) as hub:
        rep = pk.pack(hub, packed)
        digest = hub.made_dataset("hopper-medium", size=400).manifest.dataset_digest
    assert rep.bundles_written == 2  # the joint members (both seeds and their critics), the TD members
    assert [r.split(" at ")[1] for r in rep.runs] == ["step-000000002"]
    assert not list(packed.glob("**/.*.partial"))
    index = json.loads((packed / pk.PACK_INDEX).read_text())
    assert [d["digest"] for d in index["datasets"].values()] == [digest]
    assert all(r.startswith(pk.HOME_TOKEN + "/") for f in (packed / "tasks").glob("*.json")
               for r in [json.loads(f.read_text())["result"].get("run_folder") or pk.HOME_TOKEN + "/"])
    again = pk.pack(Hub(home=a), packed)  # nothing changed: nothing rewritten
    assert again.bundles_written == 0 and again.bundles_kept == 2

    with Hub(home=b) as hub:
        back = pk.unpack(hub, packed)
    assert back.datasets_to_make == [DATASET] and back.versions == 6  # 2 x (joint model + its critic) + 2 TD
    assert len(back.runs) == 1
    # machine B runs other code: its remade dataset is the same data in another file (the metadata names the code)
    import modhub.behaviour.trainer as behaviour_trainer

    monkeypatch.setattr(behaviour_trainer, "code_version", lambda: "0.0.0+gmachineb")
    resumed = sw.run_sweep(p, home=b)
    monkeypatch.undo()
    assert resumed.ok, resumed.failed
    # only the dataset is made again; the joint cells and the TD guidance are not retrained, GFDT resumes
    assert resumed.ran == {"dataset": 1, "guidance": 0, "diffusion": 2, "eval": 2, "members": 1}  # GFDT's
    with Hub(home=a) as hub_a, Hub(home=b) as hub_b:
        made_a, made_b = (h.made_dataset("hopper-medium", size=400) for h in (hub_a, hub_b))
        assert made_b.manifest.dataset_digest == made_a.manifest.dataset_digest == digest
        assert made_b.sha256 != made_a.sha256  # other bytes, same data: the runs are named by the data
    (gfdt,) = {p.tasks[c.diffusion_key].deps["members"] for c in p.cells if c.mode == "gfdt"}
    rec = sw.read_record(b, gfdt)
    assert rec is not None and rec["result"]["run_folder"].startswith(str(b) + "/")
    metrics = json.loads((Path(rec["result"]["run_folder"]) / "checkpoints" / "metrics.json").read_text())
    assert metrics["summary"]["resumed_from"] == 2 and metrics["steps"] == 4
    # machine A, left to finish by itself, gets the same scores: the carried resume is the run it would have been
    assert sw.run_sweep(p, home=a).ok
    assert _scores(p, b) == _scores(p, a) and len(_scores(p, a)) == 4


def test_a_damaged_or_foreign_pack_restores_nothing(gym: None, tmp_path: Path) -> None:
    a, packed = tmp_path / "a", tmp_path / "pack"
    p = _plan(algos={"dql": ["joint"]})
    assert sw.run_sweep(p, home=a).ok
    with Hub(home=a) as hub:
        pk.pack(hub, packed)
    with pytest.raises(ConfigError, match="is not a sweep pack"):
        pk.unpack(Hub(home=tmp_path / "b"), tmp_path)

    (bundle,) = (packed / "bundles").glob("*.tar")
    data = bytearray(bundle.read_bytes())
    data[-600] ^= 1
    bundle.write_bytes(bytes(data))
    c = tmp_path / "c"
    with pytest.raises(ArtifactCorrupt, match=r"not the file the pack's index names .*nothing was restored"):
        pk.unpack(Hub(home=c), packed)
    assert not list(c.glob("sweeps/tasks/*.json")) and Hub(home=c).ls() == []


def test_a_remade_dataset_of_other_content_is_refused(gym: None, tmp_path: Path) -> None:
    """The carried models were trained on the carried data: other content under the same task is refused both ways."""
    a, packed = tmp_path / "a", tmp_path / "pack"
    assert sw.run_sweep(_plan(algos={"dql": ["joint"]}), home=a).ok
    with Hub(home=a) as hub:
        pk.pack(hub, packed)
    index = json.loads((packed / pk.PACK_INDEX).read_text())
    (entry,) = index["datasets"].values()
    entry["digest"] = "0" * 64
    (packed / pk.PACK_INDEX).write_text(json.dumps(index))
    with pytest.raises(ConfigError, match=f"dataset {DATASET}: this hub holds .* trained on data of digest 0{{64}}"):
        pk.unpack(Hub(home=a), packed)
    before = {f: f.read_bytes() for f in packed.rglob("*") if f.is_file()}
    with pytest.raises(ConfigError, match=r"remade with other content.*nothing was written"):
        pk.pack(Hub(home=a), packed)
    assert {f: f.read_bytes() for f in packed.rglob("*") if f.is_file()} == before


def test_packing_a_hub_that_never_unpacked_keeps_the_pack(gym: None, tmp_path: Path) -> None:
    """A new machine that forgot to unpack first must not erase the campaign it would have carried."""
    a, packed = tmp_path / "a", tmp_path / "pack"
    assert sw.run_sweep(_plan(algos={"dql": ["joint"]}), home=a).ok
    with Hub(home=a) as hub:
        first = pk.pack(hub, packed)
    with Hub(home=tmp_path / "fresh") as hub:
        second = pk.pack(hub, packed)
    assert second.records == first.records and second.bundles_written == 0
    assert len(list((packed / "tasks").glob("*.json"))) == first.records
    assert len(json.loads((packed / pk.PACK_INDEX).read_text())["bundles"]) == 1


def test_cli_pack_and_unpack(gym: None, tmp_path: Path) -> None:
    from modhub.cli import app

    a, packed = tmp_path / "a", tmp_path / "pack"
    assert sw.run_sweep(_plan(algos={"dql": ["joint"]}, seeds=[0]), home=a).ok
    runner = CliRunner()
    out = runner.invoke(app, ["bench", "pack", str(packed), "--home", str(a)])
    assert out.exit_code == 0, out.output
    assert f"packed 3 task records into {packed}: 1 bundle(s) written, 0 kept, 0 run(s) under way" in out.output
    out = runner.invoke(app, ["bench", "unpack", str(packed), "--home", str(tmp_path / "b"), "--json"])
    assert out.exit_code == 0, out.output
    report = json.loads(out.output)
    assert report["records"] == 3 and report["versions"] == 2 and report["datasets_to_make"] == [DATASET]


def _fake_step(run: Path, step: int, payload: bytes) -> None:
    d = run / "checkpoints" / f"step-{step:09d}"
    d.mkdir(parents=True)
    (d / "tensors.safetensors").write_bytes(payload)
    (d / "index.json").write_text("{}")


def test_a_run_that_checkpoints_mid_copy_is_copied_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run still training writes step 4 while step 2 is being copied: the pack holds step 4, whole, not a mix."""
    run, target = tmp_path / "runs" / "r", tmp_path / "pack" / "runs" / "r"
    run.mkdir(parents=True)
    (run / "run.json").write_text('{"run": 1}')
    _fake_step(run, 2, b"two")
    real = pk.shutil.copyfile
    calls: list[str] = []

    def copy_while_training(src: Any, dst: Any) -> Any:
        calls.append(Path(src).parent.name)
        if len(calls) == 1:
            _fake_step(run, 4, b"four")
        return real(src, dst)

    monkeypatch.setattr(pk.shutil, "copyfile", copy_while_training)
    snap = pk._snapshot_run(run, target, None)
    assert snap is not None and snap["step"] == "step-000000004"
    assert (target / "checkpoints" / "step-000000004" / "tensors.safetensors").read_bytes() == b"four"
    assert not (target / "checkpoints" / "step-000000002").exists()
    assert sorted(snap["files"]) == ["checkpoints/step-000000004/index.json",
                                     "checkpoints/step-000000004/tensors.safetensors", "run.json"]
    assert not list(target.parent.glob(".*.partial"))
    # unchanged since: nothing is copied again
    calls.clear()
    assert pk._snapshot_run(run, target, snap["files"]) == snap and calls == []


def test_a_run_continued_by_another_is_carried_once_as_that_run(tmp_path: Path) -> None:
    """A budget raised mid-run: the new run continues the old one's checkpoint, and only the new run is carried."""
    home, packed = tmp_path / "home", tmp_path / "pack"
    old, new = home / "runs" / "guidance-x-td-m-aaaaaaaa-1", home / "runs" / "guidance-x-td-m-bbbbbbbb-2"
    old.mkdir(parents=True)
    (old / "run.json").write_text('{"run": {"options": {"steps": 100}}}')
    _fake_step(old, 78, b"seventy-eight")
    with Hub(home=home) as hub:
        assert [r.split(" at ")[0] for r in pk.pack(hub, packed).runs] == [old.name]
    new.mkdir()
    (new / "run.json").write_text('{"run": {"options": {"steps": 200}}}')
    _fake_step(new, 78, b"seventy-eight")
    (new / "continued.json").write_text(json.dumps({"run": old.name, "steps": 78, "checkpoint": "step-000000078"}))
    with Hub(home=home) as hub:
        rep = pk.pack(hub, packed)
    assert [r.split(" at ")[0] for r in rep.runs] == [new.name]
    assert list(json.loads((packed / pk.PACK_INDEX).read_text())["runs"]) == [new.name]
    assert not (packed / "runs" / old.name).exists() and (packed / "runs" / new.name / "continued.json").is_file()


def test_unpack_says_which_datasets_are_remade_and_which_imported(tmp_path: Path) -> None:
    """Adroit's data exist here only as imports: the report says to import them, not that the sweep remakes them."""
    packed = tmp_path / "pack"
    packed.mkdir()
    datasets = {f"k{i}": {"name": n, "ref": f"dataset/{n}:v1@sha256:{'a' * 64}", "digest": "b" * 64,
                          "spec": {"name": n, "size": None, "seed": 0}}
                for i, n in enumerate(["pen-expert", "hopper-medium"])}
    (packed / pk.PACK_INDEX).write_text(json.dumps({"format": pk.PACK_FORMAT, "format_version": pk.PACK_VERSION,
                                                    "datasets": datasets, "bundles": {}, "runs": {}}))
    with Hub(home=tmp_path / "hub") as hub:
        report = pk.unpack(hub, packed)
    assert report.datasets_to_make == ["pen-expert (import D4RL's file: `modhub data import`)", "hopper-medium"]
    assert report.records == 0 and report.versions == 0
    (packed / pk.PACK_INDEX).write_text(json.dumps({"format": pk.PACK_FORMAT, "format_version": 2}))
    with pytest.raises(ConfigError, match="pack format version 2, this modhub reads version 1"):
        pk.unpack(Hub(home=tmp_path / "hub"), packed)


def test_a_run_folder_named_the_older_way_is_still_used(gym: None, tmp_path: Path) -> None:
    """Runs started by a modhub that named folders by the dataset artifact's ref resume under this one."""
    from modhub.config import canonical_digest
    from modhub.training.request import TrainRequest

    with Hub(home=tmp_path / "hub") as hub:
        made = hub.make_dataset("hopper-medium", size=400)
        req = TrainRequest.of(algo="td", steps=2, hidden=8, batch_size=16, dataset=made.pinned_ref)
        folder = hub.run_folder(req, name="probe")
        by_content = f"dataset-content:{made.manifest.dataset_digest}"
        assert folder.name == f"guidance-probe-{canonical_digest(req.pinned({'dataset': by_content}).identity())[:16]}"
        legacy = folder.with_name(f"guidance-probe-{canonical_digest(req.identity())[:16]}")
        legacy.mkdir(parents=True)
        (legacy / "marker").write_text("started by an older modhub")
        assert hub.run_folder(req, name="probe") == legacy  # a query finds it and moves nothing
        # a run about to train there renames it to the current name, so a pack carries it under that one
        hub.train_request(req, name="probe", keep_run=True)
        assert not legacy.exists() and (folder / "marker").read_text() == "started by an older modhub"
        assert hub.run_folder(req, name="probe") == folder
