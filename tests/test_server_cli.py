"""Every hub command against a real server exactly as against a local home (same --json).

Also the token and login commands, training and evaluation through a server, and real processes:
a server killed mid-upload, and 8 client processes pushing to one name at once.
"""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import tarfile
import time
import urllib.parse
from pathlib import Path
from typing import Any

import pytest
from composefixtures import diffusion_source, guidance_source, hopper_random
from composefixtures import toy as toy_data
from hubfixtures import db_url, hub, pg_db_url, toy  # noqa: F401
from serverfixtures import REPO, cli_env, serve_process, served
from typer.testing import CliRunner

from modhub.artifacts import write_artifact
from modhub.artifacts.codecs import dataset_to_artifact
from modhub.cli import app
from modhub.data.synthetic import toy_dataset
from modhub.hub import Hub
from modhub.hub.zoo import require_zoo
from modhub.server.api import ServeConfig

runner = CliRunner()


def _run(*args: str, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args), prog_name="modhub", env=env)
    return res.exit_code, res.stdout, res.stderr


def _json(*args: str, env: dict[str, str] | None = None) -> Any:
    code, out, err = _run(*args, "--json", env=env)
    assert code == 0, err
    return json.loads(out)


@pytest.fixture
def seeded(tmp_path: Path) -> Hub:
    """A hub with a dataset, a diffusion model trained on it (lineage), a matching guidance and a far one."""
    h = Hub(home=tmp_path / "served")
    same = toy_data(seed=0)
    d = h.push("dataset", "toy", dataset_to_artifact(same))
    h.push("diffusion", "dql", diffusion_source(same), lineage=[("trained_on", d)], alias="best")
    h.push("guidance", "iql", guidance_source(same), lineage=[("trained_on", d)])
    h.push("guidance", "far", guidance_source(toy_data(seed=3, shift=6.0), seed=1))
    return h


def test_every_read_command_prints_the_same_json_locally_and_through_a_server(seeded: Hub, tmp_path: Path) -> None:
    home = str(seeded.home)
    _, secret = seeded.token_create("ci", "write")
    seeded.compat_matrix()  # stored once, so both sides answer from the store ("computed": false)
    with served(seeded) as url:
        remote = ("--home", str(tmp_path / "client"))
        env = {"MODHUB_TOKEN": secret}
        for args in (("ls",), ("ls", "guidance", "--latest"), ("ls", "--algo", "iql"), ("show", "dql@best"),
                     ("show", "dataset/toy"), ("lineage", "toy", "--down"), ("lineage", "dql"),
                     ("compat", "show", "iql", "dql"), ("compat", "matrix"),
                     ("compat", "ls")):
            here = _json(*args, "--home", home)
            there = _json("--hub", url, *args, *remote, env=env)
            assert there == here, args
        # errors: the same line and exit code
        code_l, _, err_l = _run("show", "nothing", "--home", home)
        code_r, _, err_r = _run("--hub", url, "show", "nothing", *remote, env=env)
        assert (code_r, err_r) == (code_l, err_l) and err_l.startswith("error: no artifact named 'nothing'")
        # MODHUB_URL works like --hub
        assert _json("ls", *remote, env={**env, "MODHUB_URL": url}) == _json("ls", "--home", home)


def test_push_pull_alias_rm_compose_through_a_server(seeded: Hub, tmp_path: Path) -> None:
    _, secret = seeded.token_create("ci", "write")
    f = tmp_path / "g.safetensors"
    write_artifact(f, *toy(seed=9))
    local_home = str(tmp_path / "local")
    with served(seeded) as url:
        env = {"MODHUB_TOKEN": secret, "MODHUB_URL": url}
        remote = ("--home", str(tmp_path / "client"))
        there = _json("push", "guidance", "new", str(f), "--alias", "best", *remote, env=env)
        here = _json("push", "guidance", "new", str(f), "--alias", "best", "--home", local_home)
        assert there.pop("created_by") == "ci" and here.pop("created_by") is None
        there.pop("created_at"), here.pop("created_at")
        assert there == here
        code, out, err = _run("pull", "new@best", "--out", str(tmp_path / "pulled.safetensors"), *remote, env=env)
        assert code == 0, err and out.strip() == str(tmp_path / "pulled.safetensors")
        assert (tmp_path / "pulled.safetensors").read_bytes() == f.read_bytes()
        code, out, err = _run("alias", "set", "new:v1", "paper", "--expect", "none", *remote, env=env)
        assert code == 0 and out.strip() == "guidance/new@paper -> guidance/new:v1", err
        code, _, err = _run("alias", "set", "new:v1", "paper", "--expect", "v7", *remote, env=env)
        assert code == 5 and "points to v1, but --expect said v7" in err
        code, out, err = _run("compose", "-g", "iql", "-d", "dql", *remote, env=env)
        assert code == 0, err
        assert out.strip().splitlines()[-1] == "policy/dql-with-iql:v1"
        code, _, err = _run("compose", "-g", "far", "-d", "dql", *remote, env=env)
        assert code == 7 and err.startswith("error: refusing to compose: FAIL")
        code, out, err = _run("show", "new", *remote, env=env)
        assert code == 0 and "  created by       ci" in out and "alias paper: - -> v1" in out and ", by ci)" in out
        code, out, err = _run("rm", "new:v1", *remote, env=env)
        assert code == 0 and out.strip() == "deleted guidance/new:v1", err
        code, _, err = _run("gc", *remote, env=env)
        assert code == 2 and "run it on the hub server's machine" in err
    p = seeded.resolve("policy/dql-with-iql")
    assert p.created_by == "ci" and [r.verdict for r in seeded.results.list_compat()] == ["PASS", "FAIL"]
    assert seeded.show("guidance/new:v1").version.status == "deleted"


def test_import_and_zoo_pull_through_a_server(seeded: Hub, tmp_path: Path) -> None:
    """A team's hub takes bundles through the server: all or nothing, re-hashed there, written by the token."""
    _, writer = seeded.token_create("ci", "write")
    _, reader = seeded.token_create("viewer", "read")
    with Hub(home=tmp_path / "elsewhere") as other:
        data = other.push("dataset", "toy2", dataset_to_artifact(toy_data(seed=5)))
        other.push("guidance", "iql2", guidance_source(toy_data(seed=5)), lineage=[("trained_on", data)])
        other.export(["guidance/iql2:v1"], tmp_path / "b.tar", with_ancestors=True)
    with tarfile.open(tmp_path / "b.tar") as tar:
        blob = next(m for m in tar.getmembers() if m.name.startswith("blobs/"))
    raw = bytearray((tmp_path / "b.tar").read_bytes())
    raw[blob.offset_data + blob.size // 2] ^= 0xFF  # inside a blob's tensor bytes
    bad = tmp_path / "bad.tar"
    bad.write_bytes(bytes(raw))
    with served(seeded) as url:
        remote = ("--home", str(tmp_path / "client"))
        env = {"MODHUB_TOKEN": writer, "MODHUB_URL": url}
        code, _, err = _run("import", str(bad), *remote, env=env)
        assert code == 4 and "nothing was imported" in err, err
        assert [v.name for v in seeded.ls("dataset")] == ["toy"]  # the damaged bundle left nothing
        code, _, err = _run("import", str(tmp_path / "b.tar"), *remote, env={**env, "MODHUB_TOKEN": reader})
        assert code == 11 and "token 'viewer' has scope read; this needs scope write" in err
        got = _json("import", str(tmp_path / "b.tar"), *remote, env=env)["imported"]
        assert [v["ref"] for v in got] == ["dataset/toy2:v1", "guidance/iql2:v1"]
        assert {v["created_by"] for v in got} == {"ci"}
        assert [e.parent_ref for e in seeded.show("guidance/iql2:v1").parents] == ["dataset/toy2:v1"]
        part = require_zoo().entry("hopper-medium-dql-joint").part  # the shipped entry, whichever run it is
        code, out, err = _run("zoo", "pull", "hopper-medium-dql-joint", *remote, env=env)
        assert code == 0 and out.strip().splitlines()[-1] == f"{part.kind}/{part.name}:v1", err  # new on the server
    joint = seeded.resolve(part.pinned)
    assert joint.created_by == "ci" and seeded.verify().ok


def test_training_reads_its_dataset_and_guidance_from_a_server_and_publishes_there(hub: Hub, tmp_path: Path
                                                                                   ) -> None:
    from modhub.server.client import remote_hub

    ds = toy_dataset(8, obs_dim=3, act_dim=2, max_len=20)
    hub.push("dataset", "toy", dataset_to_artifact(ds))
    _, secret = hub.token_create("trainer", "write")
    tiny = ("--hidden", "8", "--batch-size", "16", "--steps", "3")
    with served(hub) as url:
        env = {"MODHUB_TOKEN": secret, "MODHUB_URL": url}
        remote = ("--home", str(tmp_path / "client"))
        code, out, err = _run("train-guidance", "--dataset", "toy", "--algo", "iql", *tiny, *remote, env=env)
        assert code == 0, err
        assert out.strip().splitlines()[-1] == "guidance/toy-iql:v1"
        code, out, err = _run("train-diffusion", "--algo", "dql", "--mode", "gfdt", "--dataset", "toy",
                              "--guidance", "guidance/toy-iql:v1", "--diffusion-steps", "3", *tiny, *remote, env=env)
        assert code == 0, err
        client = remote_hub(url, tmp_path / "client", token=secret)
        assert client.registry.downloads == 0  # type: ignore[attr-defined]  # a fresh store: the cache is warm
        client.load("dataset/toy")
        assert client.registry.downloads == 0  # type: ignore[attr-defined]
    made = hub.resolve("diffusion/toy-dql-gfdt")
    assert made.created_by == "trainer"
    edges = {(e.relation, e.parent_ref) for e in hub.lineage(made.ref, max_depth=1)}
    assert {("trained_on", "dataset/toy:v1"), ("guided_by", "guidance/toy-iql:v1")} <= edges


@pytest.mark.gym
def test_eval_json_through_a_server_is_stored_there(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium")
    h = Hub(home=tmp_path / "served")
    data = hopper_random(300)
    h.push("diffusion", "dql", diffusion_source(data))
    h.push("guidance", "idql", guidance_source(data))
    _, secret = h.token_create("ci", "write")
    args = ("eval", "--guidance", "idql", "--diffusion", "dql", "--episodes", "2", "--envs", "2", "--seed", "3")
    with served(h) as url:
        env = {"MODHUB_TOKEN": secret, "MODHUB_URL": url}
        there = _json(*args, "--home", str(tmp_path / "client"), env=env)
        assert there["reused"] is False
    stored = h.eval_ls()
    assert len(stored) == 1 and list(stored[0].returns) == there["returns"]
    here = _json(*args, "--home", str(h.home))
    assert here["reused"] is True
    for key in ("reused", "computed", "created_at"):
        here.pop(key), there.pop(key)
    assert here == there


def test_token_commands_and_login(tmp_path: Path) -> None:
    home = str(tmp_path / "srv")
    code, out, err = _run("token", "create", "--name", "ci", "--scope", "write", "--home", home)
    assert code == 0 and "shown once" in err
    secret = out.strip()
    assert secret.startswith("mh_") and len(secret) == 46
    listed = _json("token", "ls", "--home", home)
    assert [(t["name"], t["scope"], t["revoked_at"]) for t in listed] == [("ci", "write", None)]
    assert secret not in json.dumps(listed)
    code, _, err = _run("token", "create", "--name", "ci", "--home", home)
    assert code == 2 and "exists already" in err
    code, _, err = _run("token", "create", "--name", "x", "--scope", "root", "--home", home)
    assert code == 2 and "unknown token scope 'root'" in err
    client_home = tmp_path / "client"
    with Hub(home=home) as h, served(h) as url:
        code, out, err = _run("login", url, "--token", secret, "--home", str(client_home))
        assert code == 0 and f"logged in to {url} as ci (scope write)" in out, err
        assert (client_home / "credentials.json").stat().st_mode & 0o077 == 0
        code, out, err = _run("--hub", url, "ls", "--home", str(client_home))  # the saved token, no MODHUB_TOKEN
        assert code == 0 and "no artifacts match" in out, err
        code, _, err = _run("login", url, "--token", "mh_" + "y" * 43, "--home", str(tmp_path / "other"))
        assert code == 11 and "unknown or has been revoked" in err
        code, out, _ = _run("token", "revoke", "ci", "--home", home)
        assert code == 0 and out.strip() == "revoked token ci"
        code, _, err = _run("--hub", url, "ls", "--home", str(client_home))
        assert code == 11 and "unknown or has been revoked" in err
    code, _, err = _run("--hub", "http://127.0.0.1:1", "token", "ls", "--home", home)
    assert code == 2 and "works on a local home" in err


def test_no_auth_only_on_loopback_and_it_warns(tmp_path: Path) -> None:
    code, _, err = _run("serve", "--no-auth", "--host", "0.0.0.0", "--home", str(tmp_path / "h"))
    assert code == 2 and "--no-auth is only allowed on a loopback address" in err
    with serve_process(tmp_path / "h", None, "--no-auth") as (url, proc):
        code, out, err = _run("--hub", url, "ls", "--home", str(tmp_path / "c"))
        assert code == 0 and "no artifacts match" in out, err
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "WARNING: --no-auth" in err


def _partial_upload(url: str, token: str, declared: int, sent: bytes) -> socket.socket:
    """Start a PUT /blobs that declares ``declared`` bytes and sends only ``sent``; leave it open."""
    parts = urllib.parse.urlsplit(url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=30)
    head = (f"PUT /api/v1/blobs HTTP/1.1\r\nHost: {parts.netloc}\r\nAuthorization: Bearer {token}\r\n"
            f"Content-Type: application/octet-stream\r\nContent-Length: {declared}\r\n\r\n").encode()
    sock.sendall(head + sent)
    return sock


def test_server_killed_mid_upload_leaves_no_row_and_gc_cleans_the_partial(hub: Hub, db_url: str | None,
                                                                          tmp_path: Path) -> None:
    hub.push("guidance", "keep", toy(seed=1))
    _, secret = hub.token_create("ci", "write")
    good = tmp_path / "g.safetensors"
    write_artifact(good, *toy(seed=2, n=20000))
    data = good.read_bytes()
    with serve_process(hub.home, db_url) as (url, proc):
        sock = _partial_upload(url, secret, len(data), data[: len(data) // 2])
        deadline = time.monotonic() + 30
        while not list(hub.registry.blobs.iter_tmp()):  # the server has begun writing the partial
            assert time.monotonic() < deadline, "the upload never reached tmp/"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        sock.close()
    assert [v.name for v in hub.ls()] == ["keep"]  # no row for the killed upload
    report = hub.verify()
    assert report.ok and report.dangling == () and report.orphans == () and len(report.stale_tmp) == 1
    blobs = [p for p in hub.settings.blob_root.rglob("*") if p.is_file()]
    assert len(blobs) == 1  # only keep's: the partial never left tmp/
    cleaned = hub.gc(grace_s=0)
    assert len(cleaned.removed_tmp) == 1 and cleaned.removed_blobs == ()
    assert hub.verify().stale_tmp == ()


PUSHER = r"""
import sys
import numpy as np
from modhub.artifacts import Manifest
from modhub.server.client import remote_hub
url, token, worker, n, home = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
h = remote_hub(url, home, token=token)
for i in range(n):
    t = {"w": np.full(4, worker * 1000 + i, np.float32)}
    v = h.push("guidance", "shared", (t, Manifest(kind="guidance", seed=worker * 1000 + i)))
    print(v.version, flush=True)
"""


def _concurrent_pushes(hub: Hub, db_url: str | None, tmp_path: Path, workers: int, pushes: int) -> None:
    """``workers`` client processes push ``pushes`` distinct artifacts each to one name at once.

    On PostgreSQL the server itself runs two worker processes (`--workers 2`).
    """
    _, secret = hub.token_create("ci", "write")
    serve_args = ("--workers", "2") if db_url else ()
    with serve_process(hub.home, db_url, *serve_args) as (url, _):
        procs = [subprocess.Popen([sys.executable, "-c", PUSHER, url, secret, str(w), str(pushes),
                                   str(tmp_path / f"client-{w}")], env=cli_env(tmp_path / f"client-{w}"), cwd=REPO,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for w in range(workers)]
        outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err
    claimed = sorted(int(x) for out, _ in outputs for x in out.split())
    total = workers * pushes
    assert claimed == list(range(1, total + 1))
    stored = hub.ls("guidance", name="shared")
    assert [v.version for v in stored] == list(range(1, total + 1)) and len({v.sha256 for v in stored}) == total
    assert {v.created_by for v in stored} == {"ci"}
    report = hub.verify()
    assert report.ok and report.dangling == () and report.orphans == () and report.stale_tmp == ()


def test_eight_clients_push_to_one_name_through_the_server(hub: Hub, db_url: str | None, tmp_path: Path) -> None:
    _concurrent_pushes(hub, db_url, tmp_path, workers=8, pushes=3)


@pytest.mark.slow
def test_eight_clients_times_25_pushes_through_the_server(hub: Hub, db_url: str | None, tmp_path: Path) -> None:
    _concurrent_pushes(hub, db_url, tmp_path, workers=8, pushes=25)


def test_serve_rejects_a_remote_home_and_bad_sizes(tmp_path: Path) -> None:
    code, _, err = _run("serve", "--max-upload", "lots", "--home", str(tmp_path / "h"))
    assert code == 2 and "invalid size 'lots'" in err
    with pytest.raises(Exception, match="serves a local home"):
        from modhub.server.api import Server
        from modhub.server.client import remote_hub

        Server(remote_hub("http://127.0.0.1:1", tmp_path / "c"), ServeConfig())
