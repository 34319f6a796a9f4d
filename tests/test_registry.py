"""The registry on SQLite and PostgreSQL: versions, dedup, aliases, lineage, deletion, integrity, gc, bundles."""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import os
import sqlite3
import stat
from pathlib import Path

import pytest
import torch
from hubfixtures import db_url, hub, pg_db_url, toy  # noqa: F401  (fixtures)
from safetensors.torch import save_file

from modhub.artifacts import Manifest, write_artifact
from modhub.errors import (
    AliasConflict,
    AmbiguousRef,
    ArtifactCorrupt,
    ConfigError,
    InvalidRef,
    ManifestError,
    NotFound,
    SchemaOutdated,
    UnsafeFormat,
)
from modhub.hub import Hub
from modhub.registry import Earlier, NewVersion
from modhub.registry.db import SCHEMA_HEAD, head_revision


def _writable(p: Path) -> None:
    p.chmod(p.stat().st_mode | stat.S_IWUSR)


def test_versions_count_up_and_identical_content_returns_existing(hub: Hub) -> None:
    v1 = hub.push("guidance", "iql", toy(seed=1))
    v2 = hub.push("guidance", "iql", toy(seed=2))
    again = hub.push("guidance", "iql", toy(seed=1))
    assert (v1.version, v2.version) == (1, 2) and not v1.existed
    assert again.existed and again.version == 1 and again.sha256 == v1.sha256
    assert v2.ref == "guidance/iql:v2"
    assert [v.version for v in hub.ls("guidance")] == [1, 2]
    blob = hub.registry.blobs.path_for(v1.sha256)
    assert blob.is_file() and not blob.stat().st_mode & 0o222  # read-only


def test_resolution_forms(hub: Hub) -> None:
    v1 = hub.push("guidance", "iql", toy(seed=1))
    v2 = hub.push("guidance", "iql", toy(seed=2), alias="best")
    assert hub.resolve("iql").version == 2
    assert hub.resolve("guidance/iql:latest").version == 2
    assert hub.resolve("iql:v1").sha256 == v1.sha256
    assert hub.resolve("iql@best") == hub.resolve("iql:best")
    assert hub.resolve("iql@best").aliases == ("best",)
    assert hub.resolve(f"iql@sha256:{v1.sha256[:8]}").version == 1
    assert hub.resolve(v2.pinned_ref).version == 2
    with pytest.raises(NotFound, match="does not start with"):
        hub.resolve(f"iql:v1@sha256:{v2.sha256[:12]}")
    with pytest.raises(NotFound, match="no v9"):
        hub.resolve("iql:v9")
    with pytest.raises(NotFound, match="no alias 'paper'"):
        hub.resolve("iql@paper")
    with pytest.raises(NotFound, match="no artifact named"):
        hub.resolve("dql")
    with pytest.raises(InvalidRef):
        hub.resolve("IQL")
    hub.push("diffusion", "iql", toy("diffusion"))
    with pytest.raises(AmbiguousRef, match="diffusion/iql, guidance/iql"):
        hub.resolve("iql")
    assert hub.resolve("diffusion/iql").kind == "diffusion"


def test_manifest_columns_and_filters(hub: Hub) -> None:
    d = hub.push("dataset", "hopper-medium", toy("dataset", env_id="Hopper-v5", obs_dim=11, act_dim=3))
    hub.push("guidance", "iql", toy(seed=1, dataset_digest=d.sha256))
    hub.push("guidance", "iql-walker", toy(seed=2, env_id="Walker2d-v5", obs_dim=17, act_dim=6))
    assert [v.name for v in hub.ls("guidance", obs_dim=11)] == ["iql"]
    assert [v.name for v in hub.ls(dataset_digest=d.sha256[:10])] == ["iql"]
    assert [v.name for v in hub.ls(env_id="Walker2d-v5")] == ["iql-walker"]
    assert len(hub.ls()) == 3 and hub.ls("policy") == []
    assert hub.resolve("iql").manifest.dataset_digest == d.sha256


def test_alias_compare_and_swap(hub: Hub) -> None:
    for s in (1, 2, 3):
        hub.push("guidance", "iql", toy(seed=s))
    hub.alias_set("iql:v1", "best", expect="none")
    with pytest.raises(AliasConflict, match="points to v1, but --expect said v2"):
        hub.alias_set("iql:v3", "best", expect="v2")
    assert hub.resolve("iql@best").version == 1  # nothing changed
    assert hub.alias_set("iql:v3", "best", expect="v1").version == 3
    with pytest.raises(AliasConflict, match="is not set"):
        hub.alias_set("iql:v2", "paper", expect="v1")
    with pytest.raises(InvalidRef, match="reserved"):
        hub.alias_set("iql:v2", "latest")
    with pytest.raises(InvalidRef, match="looks like a version"):
        hub.alias_set("iql:v2", "v2")
    assert hub.alias_rm("iql", "best", expect="v3").version == 3
    with pytest.raises(NotFound, match="no alias 'best'"):
        hub.resolve("iql@best")
    history = hub.show("iql:v1").alias_history
    assert [(a.old_version, a.new_version) for a in history] == [(None, 1), (1, 3), (3, None)]


def test_soft_delete_never_reuses_numbers(hub: Hub) -> None:
    hub.push("guidance", "iql", toy(seed=1))
    v2 = hub.push("guidance", "iql", toy(seed=2), alias="best")
    with pytest.raises(ConfigError, match="explicit version"):
        hub.rm("iql")
    hub.rm("iql:v2")
    with pytest.raises(NotFound, match="was deleted"):
        hub.resolve("iql:v2")
    assert hub.resolve("iql").version == 1  # latest skips deleted versions
    assert hub.show("iql:v2").version.status == "deleted"
    with pytest.raises(NotFound, match="no alias"):  # aliases of a deleted version go with it
        hub.resolve("iql@best")
    v3 = hub.push("guidance", "iql", toy(seed=2))  # the same bytes again: a new number
    assert v3.version == 3 and not v3.existed and v3.sha256 == v2.sha256
    assert [v.version for v in hub.ls(include_deleted=True)] == [1, 2, 3]


def test_lineage_written_with_the_version(hub: Hub) -> None:
    d = hub.push("dataset", "hopper", toy("dataset"))
    g = hub.push("guidance", "iql", toy(seed=1), lineage=[("trained_on", "dataset/hopper")])
    p = hub.push("diffusion", "dql", toy("diffusion"),
                 lineage=[("trained_on", d), ("guided_by", "guidance/iql:v1", {"frozen": True})])
    up = hub.lineage("dql")
    assert {(e.depth, e.relation, e.parent_ref) for e in up} == {
        (1, "trained_on", "dataset/hopper:v1"), (1, "guided_by", "guidance/iql:v1"),
        (2, "trained_on", "dataset/hopper:v1")}
    assert next(e for e in up if e.relation == "guided_by").attrs == {"frozen": True}
    assert all(e.parent_sha256 in (d.sha256, g.sha256) for e in up)
    down = hub.lineage("dataset/hopper", direction="down")
    assert {e.child_ref for e in down} == {g.ref, p.ref}
    details = hub.show("dataset/hopper")
    assert {e.child_ref for e in details.children} == {g.ref, p.ref}
    with pytest.raises(ConfigError, match="must point at a dataset"):
        hub.push("guidance", "iql", toy(seed=5), lineage=[("trained_on", "guidance/iql:v1")])
    with pytest.raises(ConfigError, match="unknown lineage relation"):
        hub.push("guidance", "iql", toy(seed=5), lineage=[("made_by", "dataset/hopper")])
    with pytest.raises(NotFound):
        hub.push("guidance", "iql", toy(seed=5), lineage=[("trained_on", "dataset/nope")])
    assert [v.version for v in hub.ls("guidance")] == [1]  # failed pushes left no versions


def test_push_many_writes_rows_and_edges_between_them_together(hub: Hub) -> None:
    d_src, n_src = toy("dataset", seed=1), toy("normstats", seed=1)
    items = [NewVersion(kind="dataset", name="hopper", tensors=d_src[0], manifest=d_src[1], alias="main"),
             NewVersion(kind="normstats", name="hopper-zscore", tensors=n_src[0], manifest=n_src[1],
                        lineage=(("computed_from", Earlier(0), {"how": "zscore"}),))]
    d, n = hub.push_many(items)
    assert (d.ref, n.ref, d.existed, n.existed, d.aliases) == ("dataset/hopper:v1", "normstats/hopper-zscore:v1",
                                                                False, False, ("main",))
    (edge,) = hub.lineage(n.ref)
    assert (edge.relation, edge.parent_ref, edge.parent_sha256, edge.attrs) == (
        "computed_from", d.ref, d.sha256, {"how": "zscore"})
    # identical content again: both existing versions come back, no new numbers, no duplicated edge
    d2, n2 = hub.push_many(items)
    assert (d2.ref, n2.ref, d2.existed, n2.existed) == (d.ref, n.ref, True, True)
    assert len(hub.lineage(n.ref)) == 1
    # new dataset content, same normstats content: the normstats' existing version gains the new edge
    d3_src = toy("dataset", seed=2)
    d3, n3 = hub.push_many([NewVersion(kind="dataset", name="hopper", tensors=d3_src[0], manifest=d3_src[1]),
                            items[1]])
    assert (d3.version, n3.version, n3.existed) == (2, 1, True)
    assert {e.parent_ref for e in hub.lineage(n.ref)} == {"dataset/hopper:v1", "dataset/hopper:v2"}


def test_push_many_refuses_a_forward_edge_before_writing_anything(hub: Hub) -> None:
    src = toy("dataset", seed=1)
    with pytest.raises(ConfigError, match="must be an earlier one"):
        hub.push_many([NewVersion(kind="dataset", name="a", tensors=src[0], manifest=src[1],
                                  lineage=(("composed_of", Earlier(0)),))])
    with pytest.raises(ConfigError, match="at least one"):
        hub.push_many([])
    # a failure inside the transaction (a bad parent of the second item) rolls back the first row too
    with pytest.raises(NotFound):
        hub.push_many([NewVersion(kind="dataset", name="a", tensors=src[0], manifest=src[1]),
                       NewVersion(kind="guidance", name="g", tensors=toy()[0], manifest=toy()[1],
                                  lineage=(("trained_on", "dataset/nope"),))])
    assert hub.ls() == []
    assert list(hub.registry.blobs.iter_blobs()) != []  # blobs first: unreferenced ones are gc's job


def test_push_from_files(hub: Hub, tmp_path: Path) -> None:
    tensors, manifest = toy(seed=3)
    art = tmp_path / "a.safetensors"
    sha = write_artifact(art, tensors, manifest)
    v = hub.push("guidance", "iql", art)
    assert v.sha256 == sha  # a modhub file is stored byte for byte
    with pytest.raises(ManifestError, match="pushed as 'diffusion'"):
        hub.push("diffusion", "x", art)
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(3)}, plain)
    with pytest.raises(ManifestError, match="--manifest"):
        hub.push("guidance", "plain", plain)
    w = hub.push("guidance", "plain", plain, manifest=Manifest(kind="guidance", algo="bc"))
    assert hub.load(w.ref).manifest.algo == "bc"
    assert torch.equal(hub.load(w.ref).tensors["w"], torch.zeros(3))
    (tmp_path / "out").mkdir()
    out = hub.pull("iql", tmp_path / "out")  # a folder: the file is named name-vN
    assert out == tmp_path / "out" / "iql-v1.safetensors" and out.read_bytes() == art.read_bytes()
    named = hub.pull("iql", tmp_path / "copy.safetensors")  # a file path is used as given
    assert named == tmp_path / "copy.safetensors" and named.read_bytes() == art.read_bytes()


def test_pickle_push_is_refused_without_running_it(hub: Hub, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(b"\x80\x04" + b"c__builtin__\nopen\n(V" + str(marker).encode() + b"\nVw\ntR.")
    with pytest.raises(UnsafeFormat, match="is a Python pickle stream, not safetensors"):
        hub.push("guidance", "evil", evil, manifest=Manifest(kind="guidance"))
    assert not marker.exists() and hub.ls() == []


def test_load_detects_tampering_truncation_and_header_mismatch(hub: Hub) -> None:
    v = hub.push("guidance", "iql", toy(seed=1))
    blob = hub.registry.blobs.path_for(v.sha256)
    good = blob.read_bytes()
    _writable(blob)
    blob.write_bytes(good[:-4] + b"\x00\x00\x00\x01")
    with pytest.raises(ArtifactCorrupt, match=str(blob)):
        hub.load("iql")
    with pytest.raises(ArtifactCorrupt, match="guidance/iql:v1"):
        hub.load_header("iql")
    assert not hub.verify("iql").ok
    report = hub.verify()
    assert [p.ref for p in report.problems] == ["guidance/iql:v1"]
    blob.write_bytes(good[: len(good) // 2])
    with pytest.raises(ArtifactCorrupt):
        hub.load("iql")
    blob.write_bytes(good)
    assert hub.load("iql").sha256 == v.sha256
    # A registry row that disagrees with the file header is caught by the cross-check.
    with hub.registry.db.engine.begin() as c:
        c.exec_driver_sql("UPDATE versions SET manifest_json = REPLACE(manifest_json, '\"iql\"', '\"dql\"')")
    with pytest.raises(ArtifactCorrupt, match="disagrees with the registry row on algo"):
        hub.load("iql")


def test_verify_and_gc(hub: Hub) -> None:
    d = hub.push("dataset", "hopper", toy("dataset"))
    hub.push("guidance", "iql", toy(seed=1), lineage=[("trained_on", d.ref)])
    doomed = hub.push("guidance", "iql", toy(seed=2))
    hub.rm("dataset/hopper:v1")  # deleted, but a live version's lineage still needs its blob
    hub.rm(doomed.ref)
    orphan = hub.registry.blobs.put(lambda f: write_artifact_stream_helper(f))
    stale = hub.registry.blobs.tmp / "123-dead.partial"
    stale.write_bytes(b"partial")
    report = hub.verify()
    assert report.ok and orphan.path.as_posix() in report.orphans and str(stale) in report.stale_tmp
    young = hub.gc(dry_run=False)  # default grace: everything is too young to go
    assert young.removed_blobs == () and set(young.kept_young) == {doomed.sha256, orphan.sha256}
    dry = hub.gc(dry_run=True, grace_s=0)
    assert set(dry.removed_blobs) == {doomed.sha256, orphan.sha256} and orphan.path.exists()
    done = hub.gc(grace_s=0)
    assert set(done.removed_blobs) == {doomed.sha256, orphan.sha256} and not stale.exists()
    assert hub.registry.blobs.exists(d.sha256)  # pinned by lineage
    assert hub.verify().ok and hub.verify().orphans == ()
    assert hub.load("iql:v1").manifest.algo == "iql"


def write_artifact_stream_helper(f: object) -> tuple[str, int]:
    from modhub.artifacts import write_artifact_stream

    t, m = toy(seed=99)
    return write_artifact_stream(f, t, m)  # type: ignore[arg-type]


def test_verify_reports_dangling_rows(hub: Hub) -> None:
    v = hub.push("guidance", "iql", toy(seed=1))
    hub.registry.blobs.path_for(v.sha256).unlink()
    report = hub.verify()
    assert report.dangling == (v.ref,) and not report.ok
    with pytest.raises(ArtifactCorrupt, match="missing"):
        hub.load("iql")


def test_export_import_round_trip(hub: Hub, tmp_path: Path) -> None:
    d = hub.push("dataset", "hopper", toy("dataset"))
    g = hub.push("guidance", "iql", toy(seed=1), lineage=[("trained_on", d.ref)], alias="best")
    bundle = tmp_path / "b.tar"
    report = hub.export(["iql@best"], bundle, with_ancestors=True)
    assert {v.ref for v in report.versions} == {d.ref, g.ref}
    other = Hub(home=tmp_path / "other")
    try:
        other.push("guidance", "iql", toy(seed=7))  # the target already has an iql:v1
        got = other.import_bundle(bundle)
        assert [v.ref for v in got] == ["dataset/hopper:v1", "guidance/iql:v2"]
        assert other.load("iql:v2").sha256 == g.sha256
        assert [e.parent_ref for e in other.lineage("iql:v2")] == ["dataset/hopper:v1"]
        assert all(v.existed for v in other.import_bundle(bundle))  # idempotent
    finally:
        other.close()
    # A damaged bundle is refused and imports nothing.
    raw = bytearray(bundle.read_bytes())
    blob = hub.registry.blobs.path_for(g.sha256).read_bytes()
    raw[raw.find(blob) + len(blob) - 2] ^= 0xFF  # one byte of iql's tensor data
    broken = tmp_path / "broken.tar"
    broken.write_bytes(bytes(raw))
    third = Hub(home=tmp_path / "third")
    try:
        with pytest.raises((ArtifactCorrupt, UnsafeFormat)):
            third.import_bundle(broken)
        assert all(v.sha256 != g.sha256 for v in third.ls())  # the damaged one never got a row
        with pytest.raises(UnsafeFormat, match="not a modhub bundle"):
            third.import_bundle(hub.registry.blobs.path_for(g.sha256))
    finally:
        third.close()


def test_schema_head_constant_is_alembics_head() -> None:
    # check_schema's fast path compares with SCHEMA_HEAD; a new migration must move it too
    assert head_revision() == SCHEMA_HEAD


def test_old_schema_says_run_db_upgrade(tmp_path: Path) -> None:
    home = tmp_path / "old"
    h = Hub(home=home)
    h.push("guidance", "iql", toy(seed=1))
    h.close()
    con = sqlite3.connect(home / "registry.db")
    for table in ("alias_events", "compat_reports", "eval_results", "api_tokens"):  # tables after 0001
        con.execute(f"DROP TABLE {table}")
    con.execute("ALTER TABLE versions DROP COLUMN created_by")  # revision 0004's column
    con.execute("UPDATE modhub_alembic_version SET version_num = '0001'")
    con.commit()
    con.close()
    h = Hub(home=home)
    with pytest.raises(SchemaOutdated, match="run `modhub db upgrade`"):
        h.resolve("iql")
    assert h.db_upgrade() == ("0001", head_revision())
    assert h.resolve("iql").version == 1
    h.close()
    con = sqlite3.connect(home / "registry.db")
    con.execute("UPDATE modhub_alembic_version SET version_num = '9999'")
    con.commit()
    con.close()
    with Hub(home=home) as h2, pytest.raises(SchemaOutdated, match="newer modhub"):
        h2.ls()
    con = sqlite3.connect(home / "registry.db")
    con.execute("INSERT INTO modhub_alembic_version (version_num) VALUES ('0003')")
    con.commit()
    con.close()
    with Hub(home=home) as h3, pytest.raises(SchemaOutdated, match=r"several schema heads \['0003', '9999'\]"):
        h3.ls()


def test_revision_0004_upgrades_a_0003_hub_in_place(tmp_path: Path) -> None:
    """A hub made before the server (revision 0003) upgrades to 0004 with nothing lost.

    The 0003 hub has versions and alias history; after the upgrade its rows say they were written
    locally (created_by / actor None).
    """
    home = tmp_path / "pre-server"
    h = Hub(home=home)
    g = h.push("guidance", "iql", toy(seed=1), alias="best")
    h.close()
    con = sqlite3.connect(home / "registry.db")
    con.execute("DROP TABLE api_tokens")
    con.execute("ALTER TABLE versions DROP COLUMN created_by")
    con.execute("ALTER TABLE alias_events DROP COLUMN actor")
    con.execute("UPDATE modhub_alembic_version SET version_num = '0003'")
    con.commit()
    con.close()
    h = Hub(home=home)
    with pytest.raises(SchemaOutdated, match="revision 0003, this modhub needs 0004"):
        h.ls()
    assert h.db_upgrade() == ("0003", "0004")
    d = h.show("iql@best")
    assert (d.version.sha256, d.version.created_by) == (g.sha256, None)
    assert [(a.alias, a.new_version, a.actor) for a in d.alias_history] == [("best", 1, None)]
    assert h.push("guidance", "iql", toy(seed=2)).version == 2
    h.close()


def test_hub_uses_modhub_home_lazily(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MODHUB_HOME", str(tmp_path / "lazy"))
    h = Hub()
    assert not (tmp_path / "lazy").exists()  # nothing opened yet
    h.push("normstats", "hopper", toy("normstats"))
    assert (tmp_path / "lazy" / "registry.db").exists() and os.listdir(tmp_path / "lazy" / "blobs")
    h.close()


MOUNTS = """\
/dev/sda1 / ext4 rw,relatime 0 0
server:/export /mnt/shared nfs4 rw,relatime 0 0
server:/export/a\\040b /mnt/sp\\040ace cifs rw 0 0
tmpfs /mnt/shared/scratch tmpfs rw 0 0
"""


def test_filesystem_type_takes_the_longest_mount_prefix() -> None:
    from modhub.registry.db import filesystem_type

    assert filesystem_type("/mnt/shared/team/hub/registry.db", MOUNTS) == "nfs4"
    assert filesystem_type("/mnt/shared/scratch/registry.db", MOUNTS) == "tmpfs"
    assert filesystem_type("/mnt/sp ace/registry.db", MOUNTS) == "cifs"
    assert filesystem_type("/mnt/sharedx/registry.db", MOUNTS) == "ext4"  # a prefix of the name is not a parent
    assert filesystem_type("/home/u/.modhub/registry.db", MOUNTS) == "ext4"


def test_sqlite_on_a_network_filesystem_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import modhub.registry.db as db
    from modhub.errors import RegistryUnavailable

    monkeypatch.setattr(db, "filesystem_type", lambda path, mounts=None: "nfs4")
    url = f"sqlite:///{tmp_path / 'registry.db'}"
    with pytest.raises(RegistryUnavailable, match=r"nfs4 filesystem.*PostgreSQL"):
        db.make_engine(url)
    monkeypatch.setenv(db.ALLOW_NETWORK_SQLITE_ENV, "1")  # a single writer may insist
    db.make_engine(url).dispose()
    monkeypatch.setattr(db, "filesystem_type", lambda path, mounts=None: "ext4")
    monkeypatch.delenv(db.ALLOW_NETWORK_SQLITE_ENV)
    db.make_engine(url).dispose()
