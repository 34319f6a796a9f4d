"""The hub server on loopback with real clients.

Auth and scopes, refusals (bad refs, oversized and unsafe uploads, tampered blobs), streamed
blobs (ETag, Range), the client's cache, attribution.
"""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import contextlib
import http.client
import json
import os
import pickle
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hubfixtures import db_url, hub, pg_db_url, toy  # noqa: F401
from serverfixtures import served

from modhub.artifacts import write_artifact
from modhub.errors import (
    ArtifactCorrupt,
    AuthRequired,
    InvalidRef,
    NotFound,
    PermissionDenied,
    UnsafeFormat,
)
from modhub.hub import Hub
from modhub.server.api import ServeConfig
from modhub.server.client import RemoteStore, remote_hub

CAP = 64 * 1024


def raw(url: str, method: str, path: str, *, params: dict[str, str] | None = None, body: Any = None,
        headers: dict[str, str] | None = None, token: str | None = None) -> tuple[int, dict[str, str], bytes]:
    """One plain HTTP request: (status, headers, body)."""
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=60)
    hdrs = dict(headers or {})
    if token:
        hdrs["authorization"] = f"Bearer {token}"
    target = "/api/v1" + path + ("?" + urllib.parse.urlencode(params) if params else "")
    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
        conn.request(method, target, body=body, headers=hdrs)
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    return resp.status, {k.lower(): v for k, v in resp.getheaders()}, data


def error_of(body: bytes) -> dict[str, Any]:
    err: dict[str, Any] = json.loads(body)["error"]
    return err


@pytest.fixture
def server(hub: Hub) -> Iterator[tuple[Hub, str, dict[str, str]]]:
    """The hub served with tokens (one of each scope) and a small upload cap."""
    tokens = {scope: hub.token_create(f"{scope}-bot", scope)[1] for scope in ("read", "write", "admin")}
    with served(hub, ServeConfig(max_upload=CAP)) as url:
        yield hub, url, tokens


def client(url: str, home: Path, token: str | None) -> Hub:
    return remote_hub(url, home, token=token)


def test_no_token_401_read_token_403_and_revoke(server: tuple[Hub, str, dict[str, str]], tmp_path: Path) -> None:
    hub, url, tokens = server
    hub.push("guidance", "iql", toy(seed=1))
    status, _, body = raw(url, "GET", "/ls")
    assert status == 401 and error_of(body)["class"] == "AuthRequired"
    with pytest.raises(AuthRequired, match="needs a token"):
        client(url, tmp_path / "anon", None).ls()
    reader = client(url, tmp_path / "r", tokens["read"])
    assert [v.ref for v in reader.ls()] == ["guidance/iql:v1"]
    assert reader.load("iql").manifest.kind == "guidance"
    for attempt in (lambda: reader.push("guidance", "iql", toy(seed=2)),
                    lambda: reader.alias_set("iql:v1", "best"),
                    lambda: reader.rm("iql:v1")):
        with pytest.raises(PermissionDenied, match="token 'read-bot' has scope read; this needs scope write"):
            attempt()
    status, _, body = raw(url, "POST", "/rm", body=json.dumps({"ref": "iql:v1"}), token=tokens["read"])
    assert status == 403 and error_of(body) == {
        "class": "PermissionDenied", "exit_code": 11,
        "message": "token 'read-bot' has scope read; this needs scope write"}
    assert hub.resolve("iql").version == 1  # nothing moved
    writer = client(url, tmp_path / "w", tokens["write"])
    assert writer.push("guidance", "iql", toy(seed=2)).version == 2
    with pytest.raises(PermissionDenied, match="needs scope admin"):
        RemoteStore(url, tokens["write"], writer.settings).verify()
    hub.token_revoke("write-bot")
    with pytest.raises(AuthRequired, match="unknown or has been revoked"):
        writer.ls()
    status, _, body = raw(url, "GET", "/ls", token="mh_" + "x" * 43)
    assert status == 401 and "unknown or has been revoked" in error_of(body)["message"]


def test_the_web_cookie_admits_reads_only(server: tuple[Hub, str, dict[str, str]]) -> None:
    hub, url, tokens = server
    hub.push("guidance", "iql", toy(seed=1))
    cookie = {"cookie": f"modhub_token={tokens['admin']}"}
    status, _, _ = raw(url, "GET", "/resolve", params={"ref": "iql"}, headers=cookie)
    assert status == 200
    status, _, body = raw(url, "POST", "/rm", body=json.dumps({"ref": "iql:v1"}), headers=cookie)
    assert status == 401 and error_of(body)["class"] == "AuthRequired"
    assert hub.resolve("iql").version == 1


def test_writes_record_the_token_name(server: tuple[Hub, str, dict[str, str]], tmp_path: Path) -> None:
    hub, url, tokens = server
    w = client(url, tmp_path / "w", tokens["write"])
    v = w.push("guidance", "iql", toy(seed=1), alias="best")
    assert v.created_by == "write-bot"
    w.push("guidance", "iql", toy(seed=2))
    w.alias_set("iql:v2", "best", expect="v1")
    a = client(url, tmp_path / "a", tokens["admin"])
    a.alias_rm("iql", "best")
    hist = hub.show("iql:v1").alias_history
    assert [(e.old_version, e.new_version, e.actor) for e in hist] == [
        (None, 1, "write-bot"), (1, 2, "write-bot"), (2, None, "admin-bot")]
    assert hub.resolve("iql:v2").created_by == "write-bot"
    assert hub.push("guidance", "local", toy(seed=3)).created_by is None  # a local push names nobody


@pytest.mark.parametrize("bad", ["../../etc/passwd", "/etc/passwd", "guidance/../x", "iql\x00:v1", "a" * 101,
                                 "x" * 5000, "guidance/iql:v1/../../x"])
def test_bad_refs_are_400_before_any_lookup(server: tuple[Hub, str, dict[str, str]], bad: str) -> None:
    _, url, tokens = server
    for path in ("/resolve", "/show", "/blob", "/lineage"):
        status, _, body = raw(url, "GET", path, params={"ref": bad}, token=tokens["read"])
        assert status == 400 and error_of(body)["class"] == "InvalidRef", (path, body[:200])
        assert len(body) < 1200  # an oversized ref is never echoed back whole
    status, _, body = raw(url, "POST", "/alias/set", body=json.dumps({"ref": bad, "alias": "best"}),
                          token=tokens["write"])
    assert status == 400 and error_of(body)["class"] == "InvalidRef"
    status, _, body = raw(url, "GET", "/ls", params={"name": bad}, token=tokens["read"])
    assert status == 400 and error_of(body)["class"] == "InvalidRef"


def test_bad_ref_through_the_client_is_the_local_error(server: tuple[Hub, str, dict[str, str]], tmp_path: Path
                                                       ) -> None:
    hub, url, tokens = server
    with pytest.raises(InvalidRef) as local:
        hub.resolve("guidance/../x")
    with pytest.raises(InvalidRef) as remote:
        client(url, tmp_path / "r", tokens["read"]).resolve("guidance/../x")
    assert str(remote.value) == str(local.value)
    with pytest.raises(NotFound) as local_nf:
        hub.resolve("nothing")
    with pytest.raises(NotFound) as remote_nf:
        client(url, tmp_path / "r", tokens["read"]).resolve("nothing")
    assert str(remote_nf.value) == str(local_nf.value)


def _blob_files(hub: Hub) -> list[Path]:
    root = hub.settings.blob_root
    return [p for p in root.rglob("*") if p.is_file()] if root.exists() else []


def _tmp_files(hub: Hub) -> list[Path]:
    return list(hub.registry.blobs.iter_tmp())


def test_upload_over_the_cap_is_413_without_filling_the_disk(server: tuple[Hub, str, dict[str, str]]) -> None:
    hub, url, tokens = server
    # declared too large: refused before a byte is read
    status, _, body = raw(url, "PUT", "/blobs", body=b"x" * 16, token=tokens["write"],
                          headers={"content-length": str(10 * 1024**4)})
    assert status == 413 and error_of(body)["class"] == "PayloadTooLarge"
    assert f"cap of {CAP} bytes" in error_of(body)["message"]

    # no length declared (chunked): counted while streaming, stopped at the cap
    def chunks() -> Iterator[bytes]:
        for _ in range(4096):  # 256 MiB if the server read it all
            yield b"\0" * 65536

    status, _, body = raw(url, "PUT", "/blobs", body=chunks(), token=tokens["write"])  # http.client: chunked
    assert status == 413 and "nothing was stored" in error_of(body)["message"]
    assert _blob_files(hub) == [] and _tmp_files(hub) == []
    assert hub.ls() == []


def test_pickle_posing_as_safetensors_is_refused_and_never_parsed(server: tuple[Hub, str, dict[str, str]],
                                                                   tmp_path: Path) -> None:
    hub, url, tokens = server
    canary = tmp_path / "unpickled"

    class Boom:
        def __reduce__(self) -> tuple[Any, tuple[str]]:
            return (os.system, (f"touch {canary}",))

    evil = tmp_path / "model.safetensors"
    evil.write_bytes(pickle.dumps(Boom(), protocol=4))
    status, _, body = raw(url, "PUT", "/blobs", body=evil.read_bytes(), token=tokens["write"],
                          headers={"x-modhub-source": str(evil)})
    err = error_of(body)
    assert status == 422 and err["class"] == "UnsafeFormat"
    assert err["message"].startswith(f"{evil} is a Python pickle stream, not safetensors")
    with pytest.raises(UnsafeFormat) as local:
        hub.push("guidance", "evil", evil)
    with pytest.raises(UnsafeFormat) as remote:
        client(url, tmp_path / "w", tokens["write"]).push("guidance", "evil", evil)
    assert str(remote.value) == str(local.value) == err["message"]
    zipped = tmp_path / "ckpt.pt"
    zipped.write_bytes(b"PK\x03\x04" + b"\0" * 200)
    status, _, body = raw(url, "PUT", "/blobs", body=zipped.read_bytes(), token=tokens["write"])
    assert status == 422 and "is a zip archive" in error_of(body)["message"]
    good = tmp_path / "good.safetensors"
    write_artifact(good, *toy(seed=1))
    truncated = good.read_bytes()[:-5]
    status, _, body = raw(url, "PUT", "/blobs", body=truncated, token=tokens["write"])
    assert status == 422 and error_of(body)["class"] == "ArtifactCorrupt" and "truncated" in error_of(body)["message"]
    assert not canary.exists()  # never unpickled
    assert _blob_files(hub) == [] and _tmp_files(hub) == [] and hub.ls() == []


def test_compat_matrix_endpoint_serves_stored_reports_only(server: tuple[Hub, str, dict[str, str]]) -> None:
    from composefixtures import diffusion_source, guidance_source
    from composefixtures import toy as toy_data

    hub, url, tokens = server
    status, _, body = raw(url, "GET", "/compat/matrix", token=tokens["read"])
    assert status == 200 and json.loads(body) == {"guidance": [], "diffusion": [], "verdicts": {}, "computed": 0}
    data = toy_data(seed=0)
    hub.push("diffusion", "dql", diffusion_source(data))
    hub.push("guidance", "iql", guidance_source(data))
    hub.push("guidance", "other", guidance_source(data, seed=1))
    hub.compat("iql", "dql")
    status, _, body = raw(url, "GET", "/compat/matrix", token=tokens["read"])
    assert json.loads(body) == {"guidance": ["guidance/iql:v1"], "diffusion": ["diffusion/dql:v1"],
                                "verdicts": {"guidance/iql:v1": {"diffusion/dql:v1": "PASS"}}, "computed": 0}


def test_blob_download_has_etag_and_ranges(server: tuple[Hub, str, dict[str, str]]) -> None:
    hub, url, tokens = server
    v = hub.push("guidance", "iql", toy(seed=1))
    data = hub.registry.blob_path(v).read_bytes()
    status, headers, body = raw(url, "GET", "/blob", params={"ref": "iql:v1"}, token=tokens["read"])
    assert status == 200 and body == data and headers["etag"] == f'"{v.sha256}"'
    status, headers, body = raw(url, "GET", "/blob", params={"ref": "iql"}, token=tokens["read"],
                                headers={"range": "bytes=8-15"})
    assert status == 206 and body == data[8:16] and headers["content-range"] == f"bytes 8-15/{len(data)}"
    status, _, body = raw(url, "GET", "/blob", params={"ref": "iql"}, token=tokens["read"],
                          headers={"if-none-match": f'"{v.sha256}"'})
    assert status == 304 and body == b""


def test_cache_second_pull_does_not_download_and_loads_reverify(server: tuple[Hub, str, dict[str, str]],
                                                               tmp_path: Path) -> None:
    hub, url, tokens = server
    v = hub.push("guidance", "iql", toy(seed=1))
    r = client(url, tmp_path / "c", tokens["read"])
    store = r.registry
    assert isinstance(store, RemoteStore)
    first = r.pull("iql", tmp_path / "a.safetensors")
    r.pull("iql:v1", tmp_path / "b.safetensors")
    r.load("iql")
    assert store.downloads == 1 and first.read_bytes() == (tmp_path / "b.safetensors").read_bytes()
    cached = store.cache.path_for(v.sha256)
    os.chmod(cached, 0o644)
    cached.write_bytes(cached.read_bytes()[:-1] + b"\x01")  # damage the cached copy
    assert r.load("iql").sha256 == v.sha256  # re-hashed on load: refetched, not trusted
    assert store.downloads == 2


def test_tampered_blob_on_the_server_is_refused_by_the_client(server: tuple[Hub, str, dict[str, str]],
                                                             tmp_path: Path) -> None:
    hub, url, tokens = server
    v = hub.push("guidance", "iql", toy(seed=1))
    path = hub.registry.blob_path(v)
    os.chmod(path, 0o644)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    r = client(url, tmp_path / "c", tokens["read"])
    with pytest.raises(ArtifactCorrupt, match="fail the hash check"):
        r.pull("iql", tmp_path / "out.safetensors")
    with pytest.raises(ArtifactCorrupt, match="tampered"):
        r.load("iql")
    assert not (tmp_path / "out.safetensors").exists()
    assert not r.registry.cache.exists(v.sha256)  # type: ignore[attr-defined]


def test_push_many_through_the_server_is_all_or_nothing(server: tuple[Hub, str, dict[str, str]],
                                                       tmp_path: Path) -> None:
    from modhub.data.synthetic import toy_dataset

    hub, url, tokens = server
    w = client(url, tmp_path / "w", tokens["write"])
    d = w.add_dataset(toy_dataset(5, seed=4), "toy")
    assert [v.ref for v in hub.ls()] == ["dataset/toy:v1", "normstats/toy-zscore:v1"]
    assert d.ref == "dataset/toy:v1"
    edges = hub.lineage("normstats/toy-zscore:v1")
    assert [(e.relation, e.parent_ref) for e in edges] == [("computed_from", "dataset/toy:v1")]
    again = w.add_dataset(toy_dataset(5, seed=4), "toy")
    assert again.ref == "dataset/toy:v1" and len(hub.ls()) == 2  # identical content: the existing version


def test_anonymous_read_and_no_auth(hub: Hub, tmp_path: Path) -> None:
    hub.push("guidance", "iql", toy(seed=1))
    with served(hub, ServeConfig(anonymous_read=True)) as url:
        anon = client(url, tmp_path / "a", None)
        assert anon.resolve("iql").version == 1
        with pytest.raises(AuthRequired):
            anon.push("guidance", "iql", toy(seed=2))
    with served(hub, ServeConfig(auth=False)) as url:
        anyone = client(url, tmp_path / "n", None)
        assert anyone.push("guidance", "iql", toy(seed=2)).created_by == "no-auth"
