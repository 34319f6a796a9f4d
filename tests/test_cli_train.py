"""``modhub train-guidance`` / ``train-diffusion`` / ``train``: artifacts land in the hub with lineage.

Each command is driven through the real CLI on a hub holding a toy dataset, with tiny networks
and a few steps; lineage is read back from the registry, not from the command's output.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from modhub.artifacts.codecs import dataset_to_artifact, decode_modules
from modhub.cli import app
from modhub.data.synthetic import toy_dataset
from modhub.hub import Hub
from modhub.training.loop import module_digest

runner = CliRunner()
TINY = ("--hidden", "8", "--batch-size", "16", "--steps", "3")


def _run(home: Path, *args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, [*args, "--home", str(home)], prog_name="modhub")
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def hub_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A hub with the toy dataset, a far-away one, and an IQL guidance trained on the toy data by the CLI."""
    home = tmp_path_factory.mktemp("train-hub")
    ds = toy_dataset(8, obs_dim=3, act_dim=2, max_len=20)
    far = toy_dataset(8, obs_dim=3, act_dim=2, max_len=20, seed=7)
    far = far.replace(observations=far.observations * 4 + 15, next_observations=far.next_observations * 4 + 15)
    with Hub(home=home) as h:
        h.push("dataset", "toy", dataset_to_artifact(ds))
        h.push("dataset", "far", dataset_to_artifact(far))
    code, out, err = _run(home, "train-guidance", "--dataset", "toy", "--algo", "iql", "--seed", "1",
                          "--set", "expectile=0.8", *TINY)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == "guidance/toy-iql:v1"
    return home


def _edges(home: Path, ref: str) -> dict[tuple[str, str], dict[str, object]]:
    with Hub(home=home) as h:
        return {(e.relation, e.parent_ref): dict(e.attrs) for e in h.lineage(ref, max_depth=1)}


def test_train_guidance_records_dataset_lineage_and_overrides(hub_home: Path) -> None:
    assert _edges(hub_home, "guidance/toy-iql:v1") == {("trained_on", "dataset/toy:v1"): {}}
    with Hub(home=hub_home) as h:
        m = h.load("guidance/toy-iql:v1").manifest
    assert m.training["recipe"]["expectile"] == 0.8 and m.algo == "iql"
    assert m.training["loop"]["precision"] == "fp32"
    code, out, _ = _run(hub_home, "train-guidance", "--dataset", "dataset/toy", "--algo", "td", "--name", "toy-td",
                        "--precision", "bf16", "--json", *TINY)
    assert code == 0
    doc = json.loads(out)
    assert doc["ref"] == "guidance/toy-td:v1" and doc["refs"] == ["guidance/toy-td:v1"]
    assert doc["versions"][0]["manifest"]["training"]["next_actions"] == "stage1_bc_actor"
    assert doc["versions"][0]["manifest"]["training"]["loop"]["precision"] == "bf16"  # recorded with the artifact


@pytest.mark.parametrize("algo", ["dql", "edp", "idql"])
@pytest.mark.parametrize("mode", ["joint", "gfdt", "unfreeze", "bc", "gai"])
def test_train_diffusion_every_algo_and_mode(algo: str, mode: str, hub_home: Path) -> None:
    guided = mode in ("gfdt", "unfreeze", "gai")
    args = ["train-diffusion", "--algo", algo, "--mode", mode, "--dataset", "toy", "--diffusion-steps", "3", *TINY]
    if guided:
        args += ["--guidance", "toy-iql@sha256:" + _sha(hub_home, "guidance/toy-iql:v1")[:12]]
    code, out, err = _run(hub_home, *args)
    assert code == 0, err
    refs = out.strip().splitlines()[-1].split()
    name = f"toy-{algo}-{mode}"
    assert refs[0] == f"diffusion/{name}:v1"
    edges = _edges(hub_home, refs[0])
    assert edges[("trained_on", "dataset/toy:v1")] == {}
    if guided:
        want = {"frozen": mode != "unfreeze", **({"inference_only": True} if mode == "gai" else {})}
        assert edges[("guided_by", "guidance/toy-iql:v1")] == want
    if mode in ("joint", "unfreeze"):
        assert refs[1] == f"guidance/{name}-critic:v1"
        assert edges[("guided_by", refs[1])] == {"frozen": False, "trained_jointly": True}
        critic_edges = _edges(hub_home, refs[1])
        assert ("trained_on", "dataset/toy:v1") in critic_edges
        assert (("init_from", "guidance/toy-iql:v1") in critic_edges) == (mode == "unfreeze")
    else:
        assert len(refs) == 1
    with Hub(home=hub_home) as h:
        art = h.load(refs[0])
    assert art.manifest.training["mode"] == mode and "denoiser" in decode_modules(art)


def _sha(home: Path, ref: str) -> str:
    with Hub(home=home) as h:
        return h.resolve(ref).sha256


def test_gfdt_keeps_the_guidance_bit_identical(hub_home: Path) -> None:
    with Hub(home=hub_home) as h:
        before = module_digest(decode_modules(h.load("guidance/toy-iql:v1"))["q"])
    code, out, err = _run(hub_home, "train-diffusion", "--algo", "edp", "--mode", "gfdt", "--dataset", "toy",
                          "--guidance", "toy-iql", "--name", "frozen-check", "--diffusion-steps", "3", *TINY)
    assert code == 0, err
    with Hub(home=hub_home) as h:
        assert h.verify("guidance/toy-iql:v1").ok
        guidance = h.load("guidance/toy-iql:v1")
        made = h.load(out.strip().splitlines()[-1])
    assert module_digest(decode_modules(guidance)["q"]) == before
    assert made.manifest.details["guidance"]["module_digest"] == before


def test_misaligned_guidance_is_refused_then_forced(hub_home: Path) -> None:
    args = ("train-diffusion", "--algo", "dql", "--mode", "gfdt", "--dataset", "far", "--guidance", "toy-iql",
            "--diffusion-steps", "3", *TINY)
    code, out, err = _run(hub_home, *args)
    assert code == 7 and err.startswith("error: refusing to train with this guidance: FAIL") and "--force" in err
    code, out, err = _run(hub_home, *args, "--force")
    assert code == 0, err
    ref = out.strip().splitlines()[-1]
    with Hub(home=hub_home) as h:
        m = h.load(ref).manifest
    assert m.training["alignment"]["verdict"] == "FAIL" and m.training["alignment"]["forced"] is True
    assert _edges(hub_home, ref)[("guided_by", "guidance/toy-iql:v1")] == {"frozen": True}


def test_train_joint_prints_both_refs_and_errors_are_one_line(hub_home: Path) -> None:
    code, out, err = _run(hub_home, "train", "--algo", "dql", "--dataset", "toy", "--warmup", "2",
                          "--diffusion-steps", "3", *TINY)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == "diffusion/toy-dql:v1 guidance/toy-dql-critic:v1"
    code, _, err = _run(hub_home, "train-diffusion", "--algo", "dql", "--mode", "gfdt", "--dataset", "toy", *TINY)
    assert code == 2 and err.strip() == "error: mode 'gfdt' needs a pretrained guidance (--guidance REF)"
    code, _, err = _run(hub_home, "train-guidance", "--dataset", "toy-iql", "--algo", "iql", *TINY)
    assert code == 3 and err.startswith("error:")  # not a dataset: no dataset/toy-iql
    code, _, err = _run(hub_home, "train-guidance", "--dataset", "toy", "--algo", "iql", "--set", "nope", *TINY)
    assert code == 2 and "KEY=VALUE" in err
    assert list((hub_home / "runs").glob("*")) == []  # finished runs leave no folder behind


def test_hub_api_links_a_stored_normstats_and_keeps_runs_on_request(tmp_path: Path) -> None:
    from modhub.algos.common import DataConventions
    from modhub.artifacts.codecs import normstats_to_artifact
    from modhub.training.run import TrainingData

    ds = toy_dataset(6, obs_dim=3, act_dim=2, max_len=15)
    with Hub(home=tmp_path) as h:
        dv = h.push("dataset", "mini", dataset_to_artifact(ds))
        stats = TrainingData.of(h.load(dv.ref)).normstats(DataConventions())  # IQL's original frame: raw
        nv = h.push("normstats", "mini-raw", normstats_to_artifact(stats, env_id=ds.env_id,
                                                                    dataset_digest=ds.digest()))
        g = h.train_guidance("mini", algo="iql", steps=2, hidden=8, batch_size=8, keep_run=True)
        edges = {(e.relation, e.parent_ref) for e in h.lineage(g.ref, max_depth=1)}
        assert edges == {("trained_on", dv.ref), ("normalized_with", nv.ref)}
        (run_dir,) = (tmp_path / "runs").iterdir()
        assert (run_dir / "guidance.safetensors").exists() and (run_dir / "checkpoints").is_dir()


def test_seeds_train_one_stacked_run_and_store_one_version_per_seed(hub_home: Path) -> None:
    code, out, err = _run(hub_home, "train", "--dataset", "toy", "--algo", "dql", "--name", "toy-m",
                          "--seeds", "4,6", *TINY)
    assert code == 0, err
    refs = out.strip().splitlines()[-1].split()
    assert refs == ["diffusion/toy-m:v1", "guidance/toy-m-critic:v1", "diffusion/toy-m:v2", "guidance/toy-m-critic:v2"]
    with Hub(home=hub_home) as h:
        for diffusion, critic, seed in (("diffusion/toy-m:v1", "guidance/toy-m-critic:v1", 4),
                                        ("diffusion/toy-m:v2", "guidance/toy-m-critic:v2", 6)):
            m = h.load(diffusion).manifest
            assert m.seed == seed and m.details["members"]["seeds"] == [4, 6]
            assert h.load(critic).manifest.seed == seed
    assert ("guided_by", "guidance/toy-m-critic:v2") in _edges(hub_home, "diffusion/toy-m:v2")
    code, out, err = _run(hub_home, "train-guidance", "--dataset", "toy", "--algo", "iql", "--name", "toy-iql-m",
                          "--seeds", "0,1", *TINY)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == "guidance/toy-iql-m:v1 guidance/toy-iql-m:v2"
    # GFDT members, each seed on its own seed's guidance (one ref per seed, in seed order)
    code, out, err = _run(hub_home, "train-diffusion", "--dataset", "toy", "--algo", "dql", "--mode", "gfdt",
                          "--name", "toy-gfdt-m", "--seeds", "0,1",
                          "--guidance", "guidance/toy-iql-m:v1,guidance/toy-iql-m:v2", *TINY)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == "diffusion/toy-gfdt-m:v1 diffusion/toy-gfdt-m:v2"
    for diffusion, guidance in (("diffusion/toy-gfdt-m:v1", "guidance/toy-iql-m:v1"),
                                ("diffusion/toy-gfdt-m:v2", "guidance/toy-iql-m:v2")):
        edges = _edges(hub_home, diffusion)
        assert [k for k in edges if k[0] == "guided_by"] == [("guided_by", guidance)]
        with Hub(home=hub_home) as h:
            m = h.load(diffusion).manifest
            assert m.details["guidance"]["sha256"] == h.resolve(guidance).sha256
            assert m.training["alignment"]["verdict"] in ("PASS", "WARN")
    code, _, err = _run(hub_home, "train-diffusion", "--dataset", "toy", "--algo", "dql", "--mode", "gfdt",
                        "--guidance", "guidance/toy-iql-m:v1,guidance/toy-iql-m:v2", *TINY)
    assert code != 0 and "2 guidance refs name one per member seed; give the members' seeds" in err
    code, _, err = _run(hub_home, "train", "--dataset", "toy", "--algo", "dql", "--seeds", "1,1", *TINY)
    assert code != 0 and "distinct" in err


def test_td_backup_preset_and_idql_batch_through_the_cli(hub_home: Path) -> None:
    """``train-guidance --algo td --backup max-q`` records the max-Q target; IDQL's default batch is its 512."""
    code, _, err = _run(hub_home, "train-guidance", "--dataset", "toy", "--algo", "td", "--backup", "max-q",
                        "--name", "toy-td-maxq", *TINY)
    assert code == 0, err
    with Hub(home=hub_home) as h:
        rec = h.load("guidance/toy-td-maxq:v1").manifest.training["recipe"]["training"]
    assert rec["max_q_backup"] is True
    code, _, err = _run(hub_home, "train-guidance", "--dataset", "toy", "--algo", "iql", "--backup", "max-q", *TINY)
    assert code != 0 and "--backup max-q is a TD target" in err
    code, _, err = _run(hub_home, "train", "--algo", "idql", "--dataset", "toy", "--name", "toy-idql-b",
                        "--hidden", "8", "--steps", "2", "--diffusion-steps", "2")
    assert code == 0, err
    with Hub(home=hub_home) as h:
        assert h.load("diffusion/toy-idql-b:v1").manifest.training["loop"]["batch_size"] == 512


def test_eta_is_a_first_class_option_and_set_eta_still_works(hub_home: Path) -> None:
    """``--eta`` reaches the recipe config's one ``eta`` (recorded twice: the recipe and ``training.eta``)."""
    code, out, err = _run(hub_home, "train", "--algo", "edp", "--dataset", "toy", "--name", "toy-eta", "--eta", "0.25",
                          "--diffusion-steps", "3", *TINY)
    assert code == 0, err
    code, out2, err = _run(hub_home, "train", "--algo", "edp", "--dataset", "toy", "--name", "toy-set-eta",
                           "--set", "eta=0.4", "--diffusion-steps", "3", *TINY)
    assert code == 0, err
    with Hub(home=hub_home) as h:
        for ref, eta in ((out.strip().split()[-2], 0.25), (out2.strip().split()[-2], 0.4)):
            training = h.load(ref).manifest.training
            assert training["recipe"]["eta"] == eta and training["eta"] == eta
    code, _, err = _run(hub_home, "train", "--algo", "idql", "--dataset", "toy", "--eta", "1", *TINY)
    assert code == 2 and "no η to set" in err


def test_a_hub_run_lets_go_of_the_dataset_arrays_before_its_networks_exist(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 12, memory: once the sampler has its copy, no reference keeps the decoded dataset file alive."""
    import gc
    import weakref

    from modhub.errors import ConfigError
    from modhub.training import run as run_module
    from modhub.training.run import TrainingData

    seen: dict[str, object] = {}
    real_of, real_build = run_module.dataset_from_artifact, run_module.Members

    def spy_dataset(artifact):  # type: ignore[no-untyped-def]
        ds = real_of(artifact)
        seen["arrays"] = weakref.ref(next(iter(artifact.tensors.values())))
        return ds

    def spy_members(*args, **kwargs):  # type: ignore[no-untyped-def]
        gc.collect()
        seen["alive_at_build"] = seen["arrays"]() is not None  # type: ignore[operator]
        return real_build(*args, **kwargs)

    monkeypatch.setattr(run_module, "dataset_from_artifact", spy_dataset)
    monkeypatch.setattr(run_module, "Members", spy_members)
    ds = toy_dataset(6, obs_dim=3, act_dim=2, max_len=15)
    with Hub(home=tmp_path) as h:
        dv = h.push("dataset", "mini", dataset_to_artifact(ds))
        from modhub.training.request import TrainRequest

        h.train_request(TrainRequest.of(dataset="mini", algo="dql", mode="bc", steps=2, seeds=[0, 1], hidden=8,
                                        batch_size=8))
        assert seen["alive_at_build"] is False
        # a TrainingData the caller built (of) keeps its arrays: it may train again
        data = TrainingData.of(h.load(dv.ref))
        data.release()
        assert data.dataset.obs_dim == 3
        taken = TrainingData.take(h.load(dv.ref))
        taken.release()
        assert (taken.obs_dim, taken.act_dim, taken.digest) == (3, 2, ds.digest())
        with pytest.raises(ConfigError, match=r"the arrays of dataset [0-9a-f]{12} were released once the run's "
                                              "sampler had copied them"):
            _ = taken.dataset


def test_keep_run_prints_its_folder_and_a_longer_run_continues_it(hub_home: Path) -> None:
    """--keep-run names the folder; --continue-from it with more --steps gives the one-go run's weights."""
    args = ("train", "--dataset", "toy", "--algo", "dql", "--hidden", "8", "--batch-size", "16", "--seed", "3")
    code, out, err = _run(hub_home, *args, "--steps", "2", "--name", "toy-c2", "--keep-run")
    assert code == 0, err
    kept = Path(out.split("run folder kept: ")[1].splitlines()[0])
    assert kept.name.startswith("diffusion-toy-c2-") and (kept / "run.json").exists()
    code, out, err = _run(hub_home, *args, "--steps", "5", "--name", "toy-c2", "--continue-from", str(kept), "--json")
    assert code == 0, err
    assert json.loads(out)["run_folder"] is None  # not kept this time
    code, out, err = _run(hub_home, *args, "--steps", "5", "--name", "toy-c5")
    assert code == 0, err
    with Hub(home=hub_home) as h:
        cont, whole = h.load("diffusion/toy-c2:v2"), h.load("diffusion/toy-c5:v1")
    assert cont.manifest.details["continued_from"] == {"run": kept.name, "steps": 2, "checkpoint": "step-000000002"}
    assert sorted(cont.tensors) == sorted(whole.tensors)
    assert all(torch.equal(cont.tensors[k], whole.tensors[k]) for k in whole.tensors)
    code, _, err = _run(hub_home, *args, "--steps", "5", "--name", "toy-c2", "--seed", "4",
                        "--continue-from", str(kept))
    assert code != 0 and "another run, not this one at another budget (options.seed: 3 -> 4" in err
