"""The pretrained zoo: built from evaluated artifacts, listed, pulled (verified, no datasets), composed by the demo."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from typer.testing import CliRunner
from zoofixtures import DATASET, ENTRIES, TINY, TinyZoo

from modhub.cli import app
from modhub.config import file_sha256
from modhub.errors import AmbiguousRef, ArtifactCorrupt, ConfigError, InvalidRef, ManifestError, NotFound
from modhub.hub import Hub
from modhub.hub.zoo import EntrySpec, read_zoo, require_zoo

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), prog_name="modhub")
    return res.exit_code, res.stdout, res.stderr


def test_build_writes_one_bundle_and_an_index_of_scored_entries(tiny_zoo: TinyZoo) -> None:
    index = require_zoo(tiny_zoo.zoo)
    assert [e.name for e in index.entries] == ["tiny-iql", "tiny-gfdt", "tiny-joint"]
    assert [b.file for b in index.bundles] == [f"{DATASET}.tar"]
    iql, gfdt, joint = index.entries
    assert (iql.kind, iql.algo, iql.mode) == ("guidance", "iql", None)
    assert (gfdt.kind, gfdt.algo, gfdt.mode, gfdt.guidance) == ("diffusion", "dql", "gfdt", ("iql",))
    assert (joint.kind, joint.mode, joint.guidance) == ("diffusion", "joint", ())
    r = tiny_zoo.refs
    assert [p.source_ref for p in joint.needs] == [r["critic"], r["joint"]]  # the joint critic comes with it
    assert [p.source_ref for p in gfdt.needs] == [r["iql"], r["gfdt"]]
    with Hub(home=tiny_zoo.source) as src:
        (stored,) = src.eval_ls(r["gfdt"])
        info = src.dataset_info(r["dataset"])
        data_sha = src.resolve(r["dataset"]).sha256
    # each score is the stored evaluation; the guidance is scored by the GFDT model it guided
    assert gfdt.score.normalized_mean == stored.normalized_mean and gfdt.score.episodes == 2
    assert gfdt.score.scored_by == "itself" and iql.score.scored_by == "zoo entry tiny-gfdt"
    assert iql.score.eval_key == stored.eval_key
    ds = index.datasets[DATASET]
    assert (ds.dataset_digest, ds.sha256, ds.size) == (info.digest, data_sha, 600)
    assert all(e.dataset_digest == info.digest for e in index.entries)
    assert ds.command == "modhub data make hopper-medium --size 600" and ds.normalized_score == pytest.approx(
        info.normalized_score["mean"])  # type: ignore[index]
    # the bundle is `modhub export`'s tar: no dataset inside, every needed artifact once
    with tarfile.open(tiny_zoo.zoo / f"{DATASET}.tar") as tar:
        inner = json.loads(tar.extractfile("modhub-bundle.json").read())  # type: ignore[union-attr]
    kinds = sorted((a["kind"], a["name"]) for a in inner["artifacts"])
    assert kinds == sorted({(p.kind, p.name) for e in index.entries for p in e.needs})
    assert all(k != "dataset" for k, _ in kinds)
    assert gfdt.command.startswith("modhub train-diffusion --algo dql --mode gfdt --dataset hopper-medium-n600 ")
    assert "--eval-every 10 --eval-episodes 1" in gfdt.command and "--eval-every" not in joint.command


def test_a_rebuild_keeps_a_bundle_that_carries_the_same_artifacts(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """Re-exporting gives new bytes (the export's time), so an unchanged bundle is kept as it was, never re-added."""
    zoo = tiny_zoo.copy(tmp_path / "zoo").zoo
    bundle = zoo / f"{DATASET}.tar"
    before = bundle.read_bytes()
    old_index = require_zoo(zoo)
    with Hub(home=tiny_zoo.source) as src:
        again = src.build_zoo(list(ENTRIES), zoo, dataset=DATASET, command="rebuilt")
        assert again.kept == [bundle] and again.files == [zoo / "index.json"]
        assert bundle.read_bytes() == before
        assert require_zoo(zoo).bundles == old_index.bundles and require_zoo(zoo).command == "rebuilt"
        fewer = src.build_zoo(list(ENTRIES[1:]), zoo, dataset=DATASET)  # tiny-gfdt still needs the IQL guidance
        assert fewer.kept == [bundle]
        joint_only = src.build_zoo([ENTRIES[2]], zoo, dataset=DATASET)  # other artifacts: a new export
        assert joint_only.kept == [] and bundle.read_bytes() != before
        assert require_zoo(zoo).bundles[0].sha256 == file_sha256(bundle)
        src.build_zoo(list(ENTRIES), zoo, dataset=DATASET)
        exported = bundle.read_bytes()
        bundle.write_bytes(exported[:-1] + bytes([exported[-1] ^ 1]))  # the file no longer is the one indexed
        assert src.build_zoo(list(ENTRIES), zoo, dataset=DATASET).kept == []
    require_zoo(zoo).bundle(bundle.name)
    assert file_sha256(bundle) == require_zoo(zoo).bundles[0].sha256


def test_retrain_commands_remake_the_recipes(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """Each entry's command, run on its dataset, trains the same recipe (architecture and training record)."""
    index = require_zoo(tiny_zoo.zoo)
    home = tmp_path / "again"
    with Hub(home=tiny_zoo.source) as src:
        data = src.dataset_info(tiny_zoo.refs["dataset"])
        originals = {e.name: src.resolve(e.part.pinned).manifest for e in index.entries}
        (src_iql,) = [e for e in index.entries if e.kind == "guidance"]
        iql_file = src.pull(src_iql.part.pinned, tmp_path / "iql.safetensors")
        data_file = src.pull(tiny_zoo.refs["dataset"], tmp_path / "data.safetensors")
    with Hub(home=home) as h:  # a fresh hub with the same dataset and guidance bytes
        h.push("dataset", DATASET, data_file)
        h.push("guidance", src_iql.part.name, iql_file)
    assert data.digest == index.datasets[DATASET].dataset_digest
    for e in index.entries:
        args = [*shlex.split(e.command)[1:], "--name", f"re-{e.name}", "--home", str(home), "--json"]
        code, out, err = _run(*args)
        assert code == 0, (e.command, err)
        with Hub(home=home) as h:
            again = h.resolve(json.loads(out)["ref"]).manifest
        want = originals[e.name]
        assert again.architecture == want.architecture, e.name
        assert again.training == want.training, e.name
        assert (again.seed, again.dataset_digest) == (want.seed, want.dataset_digest)


def test_build_refuses_what_has_no_stored_evaluation_and_names_ambiguity(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    r = tiny_zoo.refs
    with Hub(home=tiny_zoo.source) as src:
        with pytest.raises(NotFound, match=rf"zoo entry bc \(diffusion:dql:bc\): diffusion/{DATASET}-dql-bc:v1 has no "
                                           "stored evaluation with its own guidance; the zoo ships only"):
            src.build_zoo(["bc=diffusion:dql:bc"], tmp_path / "z1", dataset=DATASET)
        with pytest.raises(NotFound, match=r"has no stored evaluation with its own guidance"):
            src.build_zoo([f"bc={r['bc']}"], tmp_path / "z1", dataset=DATASET)
        with pytest.raises(NotFound, match=r"zoo entry x: nothing in the hub matches diffusion:edp:joint"):
            src.build_zoo(["x=diffusion:edp:joint"], tmp_path / "z1", dataset=DATASET)
        with pytest.raises(NotFound, match=r"nothing in the hub matches guidance:iql"):
            src.build_zoo(["x=guidance:iql"], tmp_path / "z1", dataset=DATASET, seed=1)
        # two IQL critics, each in a stored evaluation: a query alone cannot choose
        with pytest.raises(AmbiguousRef, match=rf"matches 2 evaluated artifacts: guidance/{DATASET}-iql:v1, "
                                               rf"guidance/{DATASET}-iql-b:v1; narrow it with --match GLOB"):
            src.build_zoo(["x=guidance:iql"], tmp_path / "z1", dataset=DATASET)
        only_b = src.build_zoo(["x=guidance:iql"], tmp_path / "z2", dataset=DATASET, match="*-iql-b")
        (entry,) = only_b.index.entries
        assert entry.part.source_ref == r["other"] and entry.score.scored_by.startswith("stored evaluation ")
        with pytest.raises(ConfigError, match=r"zoo entry x is a query \(guidance:iql\): say whose data"):
            src.build_zoo(["x=guidance:iql"], tmp_path / "z1")
        with pytest.raises(ConfigError, match=r"dataset/.* is a dataset; a zoo entry is a guidance or a diffusion"):
            src.build_zoo([f"x={r['dataset']}"], tmp_path / "z1")
    assert not (tmp_path / "z1").exists()  # a refused build writes nothing
    for bad, why in (("noequals", "a zoo entry is NAME=REF or NAME=QUERY"),
                     ("x=iql:v1", "neither a query .* nor a ref with its kind"),
                     ("x=diffusion:dql", "bad query 'diffusion:dql'")):
        with pytest.raises(ConfigError, match=why):
            EntrySpec.parse(bad)
    with pytest.raises(InvalidRef):
        EntrySpec.parse("Bad=guidance:iql")
    assert EntrySpec.parse("a=diffusion:dql:gfdt:td@walker2d-medium").dataset == "walker2d-medium"


def test_pull_imports_the_entry_and_its_lineage_but_no_dataset(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    with Hub(home=tmp_path / "a") as h:
        res = h.pull_zoo("tiny-joint", zoo=tiny_zoo.zoo)
        assert [v.name for v in res.imported] == [f"{DATASET}-dql-critic", f"{DATASET}-dql"]
        assert res.version.ref == f"diffusion/{DATASET}-dql:v1" and res.version.sha256 == res.entry.part.sha256
        assert h.ls("dataset") == [] and res.dataset_status == "missing"
        assert "remake it with `modhub data make hopper-medium --size 600`" in res.dataset_line()
        assert h.verify().ok
        again = h.pull_zoo("tiny-joint", zoo=tiny_zoo.zoo)
        assert all(v.existed for v in again.imported)
        # the data, remade with data make's defaults, has the zoo's digest
        made = h.pull_zoo("tiny-gfdt", zoo=tiny_zoo.zoo, make_data=True)
        assert made.dataset_status == "made" and made.dataset_ref == f"dataset/{DATASET}:v1"
        assert [v.name for v in made.imported] == [f"{DATASET}-iql", f"{DATASET}-dql-gfdt"]
        (edge,) = [e for e in h.show(made.version.ref).parents if e.relation == "trained_on"]
        assert edge.parent_in_hub  # data made first: the imported lineage links to it
        assert h.pull_zoo("tiny-iql", zoo=tiny_zoo.zoo).dataset_status == "in hub"



def test_a_build_takes_the_data_by_content_digest_when_its_artifact_differs(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """Pulled entries and the same data under another sha256 (remade by other code): the zoo still builds."""
    with Hub(home=tiny_zoo.source) as src:
        data = src.load(tiny_zoo.refs["dataset"])
    details = {**data.manifest.details, "remade_by": "another code version"}  # same content, another sha256
    with Hub(home=tmp_path / "b") as h:
        other = h.push("dataset", DATASET, (data.tensors, data.manifest.model_copy(update={"details": details})))
        assert other.sha256 != data.sha256 and other.manifest.dataset_digest == data.manifest.dataset_digest
        joint = h.pull_zoo("tiny-joint", zoo=tiny_zoo.zoo).version
        (edge,) = [e for e in h.show(joint.ref).parents if e.relation == "trained_on"]
        assert not edge.parent_in_hub  # the lineage names the zoo's own data artifact
        h.evaluate(joint.ref, episodes=1, seed=0, num_envs=1)
        built = h.build_zoo([f"tiny-joint={joint.ref}"], tmp_path / "zoo")
        ds = built.index.datasets[DATASET]
        assert (ds.sha256, ds.dataset_digest) == (other.sha256, data.manifest.dataset_digest)
    with Hub(home=tmp_path / "c") as h, pytest.raises(NotFound) as err:  # no data of that content at all
        joint = h.pull_zoo("tiny-joint", zoo=tiny_zoo.zoo).version
        h.evaluate(joint.ref, episodes=1, seed=0, num_envs=1)
        h.build_zoo([f"tiny-joint={joint.ref}"], tmp_path / "zoo-c")
    assert str(err.value) == (f"{joint.ref}: the dataset it was trained on ({edge.parent_ref}) is not in this hub, "
                              f"nor any dataset of its content digest {data.manifest.dataset_digest[:12]}, so its "
                              "remake command cannot be recorded")


def test_pull_refuses_unknown_names_and_tampered_bundles(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    with Hub(home=tmp_path / "h") as h:
        with pytest.raises(NotFound, match=r"no zoo entry named 'nope'; the zoo has tiny-iql, tiny-gfdt, tiny-joint"):
            h.pull_zoo("nope", zoo=tiny_zoo.zoo)
        with pytest.raises(NotFound, match=r"no modhub zoo at .*empty \(.*index.json is missing\)"):
            h.pull_zoo("tiny-iql", zoo=tmp_path / "empty")
        bad = tiny_zoo.copy(tmp_path / "tampered")
        tar = bad.zoo / f"{DATASET}.tar"
        with tarfile.open(tar) as t:  # flip one byte inside the first blob's bytes (not the tar's padding)
            member = next(m for m in t.getmembers() if m.name.startswith("blobs/"))
        data = bytearray(tar.read_bytes())
        data[member.offset_data + member.size // 2] ^= 0xFF
        tar.write_bytes(bytes(data))
        with pytest.raises(ArtifactCorrupt, match=rf"zoo bundle {re.escape(str(tar))} is damaged or tampered with: "
                                                  r"it hashes to [0-9a-f]{64}, the zoo index .* records"):
            h.pull_zoo("tiny-iql", zoo=bad.zoo)
        # the index re-signed to the damaged tar: the import's own blob hashes still refuse it
        index = json.loads((bad.zoo / "index.json").read_text())
        index["bundles"][0]["sha256"] = file_sha256(tar)
        (bad.zoo / "index.json").write_text(json.dumps(index))
        with pytest.raises(ArtifactCorrupt, match=rf"{re.escape(str(tar))}:{member.name} is corrupt: it hashes to"):
            h.pull_zoo("tiny-joint", zoo=bad.zoo)
        assert h.ls() == []  # nothing was imported
        (bad.zoo / "index.json").write_text("{\"format\": \"modhub-zoo\", \"entries\": 3}")
        with pytest.raises(ManifestError, match=r"index.json: invalid zoo index at "):
            read_zoo(bad.zoo)
    code, _, err = _run("zoo", "pull", "nope", "--zoo", str(tiny_zoo.zoo), "--home", str(tmp_path / "h"))
    assert code == 3 and err.startswith("error: no zoo entry named 'nope'") and len(err.strip().splitlines()) == 1


def test_zoo_ls_and_pull_commands(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    code, out, err = _run("zoo", "ls", "--zoo", str(tiny_zoo.zoo))
    assert code == 0, err
    assert "tiny-gfdt" in out and "diffusion dql gfdt (iql guidance)" in out and "(2 ep, Hopper-v5)" in out
    assert "not shipped: remade by `modhub data make hopper-medium --size 600`" in out
    assert re.search(r"tiny-iql: the score of guidance/\S+ \+ diffusion/\S+ \(zoo entry tiny-gfdt\)", out), out
    assert "tiny-gfdt: the score of" not in out  # a diffusion entry is scored by itself
    code, out, _ = _run("zoo", "ls", "--zoo", str(tiny_zoo.zoo), "--json")
    listed = json.loads(out)
    assert [e["name"] for e in listed["entries"]] == ["tiny-iql", "tiny-gfdt", "tiny-joint"]
    assert listed["entries"][1]["score"]["episodes"] == 2 and listed["datasets"][DATASET]["size"] == 600
    code, out, _ = _run("zoo", "ls", "--zoo", str(tmp_path / "none"))
    assert code == 0 and out.strip() == f"no modhub zoo at {tmp_path / 'none'} ({tmp_path / 'none' / 'index.json'} " \
                                        "is missing)"
    code, out, _ = _run("zoo", "ls", "--zoo", str(tmp_path / "none"), "--json")
    assert json.loads(out) == {"zoo": None, "entries": [], "datasets": {}, "bundles": []}
    home = str(tmp_path / "h")
    code, out, err = _run("zoo", "pull", "tiny-gfdt", "--zoo", str(tiny_zoo.zoo), "--home", home)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert lines[-1] == f"diffusion/{DATASET}-dql-gfdt:v1" and "is not in this hub" in lines[-2]
    code, out, _ = _run("zoo", "pull", "tiny-gfdt", "--zoo", str(tiny_zoo.zoo), "--home", home, "--json")
    pulled = json.loads(out)
    assert pulled["ref"] == f"diffusion/{DATASET}-dql-gfdt:v1" and pulled["dataset_status"] == "missing"
    code, out, _ = _run("zoo", "ls", "--zoo", str(tiny_zoo.zoo), "--home", home, "--json")
    assert [e["in_hub"] for e in json.loads(out)["entries"]] == [True, True, False]  # its guidance came with it
    code, out, _ = _run("zoo", "ls", "--zoo", str(tiny_zoo.zoo), "--home", home)
    assert "in hub" in out


def test_zoo_build_command(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    out_dir = tmp_path / "zoo"
    args = ["zoo", "build", "--from-home", str(tiny_zoo.source), "--dataset", DATASET, "--out", str(out_dir)]
    for e in ENTRIES[1:]:
        args += ["--entry", e]
    code, out, err = _run(*args)
    assert code == 0, err
    assert out.strip().splitlines()[-1] == str(out_dir / "index.json")
    index = require_zoo(out_dir)
    assert [e.name for e in index.entries] == ["tiny-gfdt", "tiny-joint"]
    assert index.command.startswith(f"modhub zoo build --from-home {tiny_zoo.source} --entry ")
    code, out, err = _run(*args)  # the same again: the bundle is kept, the index rewritten
    assert code == 0, err
    assert f"kept {out_dir / (DATASET + '.tar')}: it carries the same artifacts" in out
    assert "wrote" not in out.replace(f"wrote {out_dir / 'index.json'}", "")
    code, _, err = _run("zoo", "build", "--from-home", str(tmp_path / "nohub"), "--entry", "x=guidance:iql")
    assert code == 3 and "is not a modhub hub" in err


def test_quickstart_composes_the_zoo_first(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """The zoo part alone (--no-short-run); tests/test_cli.py runs the short run."""
    base = ("quickstart", "--home", str(tmp_path / "qs"), "--zoo", str(tiny_zoo.zoo), "--episodes", "1",
            "--no-short-run")
    recorded = require_zoo(tiny_zoo.zoo).datasets[DATASET].normalized_score
    # by default the training data are not remade (the policies do not need them): the zoo's record is shown
    code, out, err = _run(*base[:2], str(tmp_path / "qs0"), *base[3:], "--json")
    assert code == 0, err
    plain = json.loads(out)["zoo"]
    assert (plain["dataset_status"], plain["dataset_ref"], plain["dataset_matches"]) == ("missing", None, None)
    assert plain["dataset_score"] == recorded and len(plain["scores"]) == 3
    assert plain["notes"][0].startswith(f"{DATASET} is not in this hub and was not remade (the policies do not need")
    with Hub(home=tmp_path / "qs0") as h:
        assert h.ls("dataset") == []
    code, out, err = _run(*base, "--zoo-make-data", "--json")
    assert code == 0, err
    res = json.loads(out)
    zoo = res["zoo"]
    assert zoo["dataset_matches"] is True and zoo["dataset_ref"] == f"dataset/{DATASET}:v1"
    assert zoo["dataset_status"] == "made"
    assert [s["policy"] for s in zoo["scores"]] == ["DQL GFDT (IQL guidance)", "DQL joint",
                                                    "IQL + DQL-joint diffusion"]
    assert all(s["normalized_score"] is not None and s["episodes"] == 1 for s in zoo["scores"])
    assert zoo["scores"][0]["recorded"]["episodes"] == 2 and zoo["scores"][2]["recorded"] is None
    assert res["ref"] == zoo["refs"]["swapped"] and res["ref"].startswith(f"policy/{DATASET}-dql-with-{DATASET}-iql:v")
    assert zoo["dataset_score"] == pytest.approx(recorded)  # measured here on the remade data: the same data
    assert res["zoo_note"] is None and res["scores"] == []
    with Hub(home=tmp_path / "qs") as h:  # the pulled parts and the composition are ordinary hub versions
        assert h.verify().ok and len(h.ls("diffusion")) == 2 and len(h.ls("policy", name=res["ref"][7:-3])) == 1
    code, out, err = _run(*base[:2], str(tmp_path / "qs1"), *base[3:])  # text: the scores beside the data's own
    assert code == 0, err
    assert "Pretrained zoo on hopper-medium-n600: Hopper-v5, 1 episodes each now" in out
    assert f"dataset {DATASET}" in out and "Short run" not in out
    assert "the behaviour data itself (the zoo's record, not remade here)" in out
    assert out.strip().splitlines()[-1].startswith(f"policy/{DATASET}-dql-with-{DATASET}-iql:v")
    # no zoo: it says so in one line (then the short run, skipped here)
    code, out, err = _run("quickstart", "--home", str(tmp_path / "qs2"), "--zoo", str(tmp_path / "none"),
                          "--no-short-run")
    assert code == 0, err
    assert out.splitlines()[0] == f"no modhub zoo at {tmp_path / 'none'} ({tmp_path / 'none' / 'index.json'} is " \
                                  "missing): running the short run only"
    assert "Pretrained zoo" not in out


def test_the_swap_row_shows_the_record_of_the_very_same_rollout(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """A guidance scored by the swap the demo composes (same parts, same native rule) shows that record there."""
    home = tmp_path / "src"
    shutil.copytree(tiny_zoo.source, home)
    r = tiny_zoo.refs
    with Hub(home=home) as h:  # "other" also has a 1-episode gradient-mode swap stored: another rollout
        h.evaluate((r["other"], r["joint"]), episodes=2, seed=0, num_envs=2, settings=h.native_settings(r["joint"]))
        h.build_zoo([f"tiny-iqlb={r['other']}", "tiny-joint=diffusion:dql:joint"], tmp_path / "zoo", dataset=DATASET)
    iqlb = require_zoo(tmp_path / "zoo").entry("tiny-iqlb")
    assert iqlb.score.episodes == 2 and iqlb.score.composition_key is not None
    code, out, err = _run("quickstart", "--home", str(tmp_path / "qs"), "--zoo", str(tmp_path / "zoo"), "--episodes",
                          "1", "--no-short-run", "--json")
    assert code == 0, err
    rows = json.loads(out)["zoo"]["scores"]
    assert [s["policy"] for s in rows] == ["DQL joint", "IQL + DQL-joint diffusion"]
    assert rows[1]["recorded"]["eval_key"] == iqlb.score.eval_key



def test_a_bc_entry_is_shown_alone_and_as_gai(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """A zoo with a DQL BC model: the demo rolls it out alone, then with a frozen guidance at inference only."""
    home = tmp_path / "src"
    shutil.copytree(tiny_zoo.source, home)
    r = tiny_zoo.refs
    with Hub(home=home) as h:
        h.evaluate(r["bc"], episodes=2, seed=0, num_envs=2)
        h.build_zoo([f"tiny-iql={r['iql']}", "tiny-joint=diffusion:dql:joint", "tiny-bc=diffusion:dql:bc"],
                    tmp_path / "zoo", dataset=DATASET)
    code, out, err = _run("quickstart", "--home", str(tmp_path / "qs"), "--zoo", str(tmp_path / "zoo"), "--episodes",
                          "1", "--no-short-run", "--json")
    assert code == 0, err
    zoo = json.loads(out)["zoo"]
    assert [s["policy"] for s in zoo["scores"]] == ["DQL joint", "IQL + DQL-joint diffusion", "DQL BC",
                                                    "DQL BC + IQL guidance (GAI)"]
    bc_row, gai_row = zoo["scores"][2], zoo["scores"][3]
    assert bc_row["recorded"]["episodes"] == 2 and gai_row["recorded"] is None  # the BC entry's own record
    with Hub(home=tmp_path / "qs") as h:
        record = h.composition_of(h.resolve(zoo["refs"]["gai"]))
        assert record["diffusion"]["name"] == f"{DATASET}-dql-bc" and [g["name"] for g in record["guidance"]] == [
            f"{DATASET}-iql"]
        # DQL's own rule, which a gai run of DQL records: a softmax draw over 50 candidates by min Q
        assert {k: record["settings"][k] for k in ("mode", "candidates", "selection")} == {
            "mode": "select", "candidates": 50, "selection": "softmax"}


def test_build_script_entries_resolve_on_a_campaign_like_hub(tiny_zoo: TinyZoo, tmp_path: Path) -> None:
    """bench/zoo/build.sh's entries (issue 16's list) build from a hub holding every cell they name."""
    script = (ROOT / "bench" / "zoo" / "build.sh").read_text()
    entries = [f"{DATASET}-{n}={sel.replace('$D', DATASET)}" for n, sel in re.findall(r'^ +entry (\S+) "([^"]+)"',
                                                                                        script, re.M)]
    names = [e.split("=", 1)[0] for e in entries]
    assert names == [f"{DATASET}-{n}" for n in ("iql", "td", "dql-gfdt", "dql-gfdt-iql", "dql-joint", "dql-bc",
                                                 "edp-gfdt", "idql")]
    home = tmp_path / "campaign"
    shutil.copytree(tiny_zoo.source, home)
    with Hub(home=home) as h:
        d = tiny_zoo.refs["dataset"]
        td = h.train_guidance(d, algo="td", steps=5, seed=0, **TINY)
        (dql_td, *_) = h.train_diffusion(d, algo="dql", mode="gfdt", guidance_ref=td.ref, steps=5, seed=0,
                                         name=f"{DATASET}-dql-gfdt-td", **TINY)
        (edp, *_) = h.train_diffusion(d, algo="edp", mode="gfdt", guidance_ref=td.ref, steps=5, seed=0, **TINY)
        (idql, *_) = h.train_diffusion(d, algo="idql", mode="joint", steps=5, seed=0, **TINY)
        for ref in (dql_td.ref, edp.ref, idql.ref, tiny_zoo.refs["bc"]):
            h.evaluate(ref, episodes=1, seed=0, num_envs=1)
        built = h.build_zoo(entries, tmp_path / "zoo", dataset=DATASET, match="hopper-medium-*")
    by = {e.name: e for e in built.index.entries}
    assert by[f"{DATASET}-td"].part.sha256 == td.sha256
    assert by[f"{DATASET}-td"].score.scored_by == f"zoo entry {DATASET}-dql-gfdt"  # the first entry it guided
    assert by[f"{DATASET}-dql-gfdt"].part.sha256 == dql_td.sha256
    assert by[f"{DATASET}-dql-gfdt-iql"].part.source_ref == tiny_zoo.refs["gfdt"]
    assert by[f"{DATASET}-edp-gfdt"].guidance == ("td",) and by[f"{DATASET}-idql"].algo == "idql"
    assert by[f"{DATASET}-dql-bc"].part.source_ref == tiny_zoo.refs["bc"] and by[f"{DATASET}-dql-bc"].mode == "bc"
    assert "--algo td" in by[f"{DATASET}-td"].command
    assert [p.kind for p in by[f"{DATASET}-idql"].needs] == ["guidance", "diffusion"]  # with its IQL critic
    # a partial zoo, as the campaign finishes cells: the script itself, with ONLY; the demo then swaps TD in
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "home").symlink_to(home)  # CAMPAIGN is the folder holding the hub as home/
    env = {**os.environ, "CAMPAIGN": str(tmp_path / "c"), "PY": sys.executable, "DATASETS": DATASET,
           "OUT": str(tmp_path / "part"), "ONLY": "td dql-gfdt dql-joint", "MATCH": "hopper-medium-*"}
    run = subprocess.run(["bash", str(ROOT / "bench" / "zoo" / "build.sh")], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    part = require_zoo(tmp_path / "part")
    assert [e.name for e in part.entries] == [f"{DATASET}-{n}" for n in ("td", "dql-gfdt", "dql-joint")]
    code, out, err = _run("quickstart", "--home", str(tmp_path / "qs"), "--zoo", str(tmp_path / "part"), "--episodes",
                          "1", "--no-short-run", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert [r["policy"] for r in res["zoo"]["scores"]] == ["DQL GFDT (TD guidance)", "DQL joint",
                                                           "TD + DQL-joint diffusion"]
    assert res["ref"].startswith(f"policy/{DATASET}-dql-with-{DATASET}-td")
    env["ONLY"] = "nothing"
    run = subprocess.run(["bash", str(ROOT / "bench" / "zoo" / "build.sh")], env=env, capture_output=True, text=True)
    assert run.returncode == 2 and 'ONLY="nothing" names no entry' in run.stderr


def test_the_shipped_zoo_is_whole_and_beats_its_data(tmp_path: Path) -> None:
    """The zoo in modhub/assets/zoo/: bundles match the index, entries pull verified, every score beats the data.

    Issue 16's promise for `make demo` (zoo policies above the dataset's own score) is checked on what ships,
    so a rebuild from weaker or broken artifacts fails here, not in a new user's first run.
    """
    from modhub.hub.zoo import SHIPPED_ZOO, checked_bundle, pull_entry

    assert (SHIPPED_ZOO / "index.json").is_file() and SHIPPED_ZOO.parts[-3:] == ("modhub", "assets", "zoo")
    index = require_zoo()
    assert {e.name for e in index.entries} >= {"hopper-medium-dql-joint", "hopper-medium-td"}
    for b in index.bundles:
        checked_bundle(index, None, b.file)  # sha256 against the index
    for e in index.entries:
        ds = index.datasets[e.dataset]
        assert ds.normalized_score is not None and e.score.episodes >= 20 and e.dataset_digest == ds.dataset_digest
        if e.mode == "bc":  # there to be lifted by a guidance at inference (the demo's GAI row): BC's own score
            continue
        assert e.score.normalized_mean > ds.normalized_score + 20, e.name
    with Hub(home=tmp_path / "hub") as h:
        pulled = pull_entry(h, "hopper-medium-dql-joint")
        assert pulled.dataset_status == "missing" and pulled.version.kind == "diffusion"
        report = h.verify()
        assert report.ok and report.checked == 2, report  # the joint model and its critic, re-hashed
        (parent,) = [p for p in h.show(pulled.version.pinned_ref).parents if p.relation == "guided_by"]
        assert parent.parent_in_hub  # the joint critic came with it
