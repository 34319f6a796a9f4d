"""The hub server's client: the registry's store protocol and the result store over HTTP.

:class:`RemoteStore` implements the registry's store protocol (:class:`modhub.registry.Store`)
over HTTP, and :class:`RemoteResults` the result store's six primitives, so
``Hub(store=RemoteStore(...))`` runs every hub command against a server: the same entities come
back, the same errors (class and message) are raised, and ``--json`` output is the same as for a
local home.

Bytes: a pulled or loaded blob is kept in a local cache keyed by its sha256
(``<MODHUB_HOME>/cache/blobs/sha256/ab/cdef...``, the registry's own blob store layout and write
protocol). A second pull or load of the same version downloads nothing; every load still
re-hashes the cached file, and a cached file that no longer matches is dropped and fetched
again. A download whose bytes do not hash to the row's sha256 (a tampered blob on the server) is
refused and never cached.

Pushes check the file exactly as a local push does (:func:`modhub.registry.files.file_source`)
before a byte is uploaded; the server checks what it receives again.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import stat
import urllib.parse
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from modhub.artifacts import Artifact, ArtifactHeader, Manifest, write_artifact_stream
from modhub.errors import ArtifactCorrupt, ConfigError, ManifestError, NotFound, ServerError
from modhub.eval.evaluate import EvalResult
from modhub.hub import Hub
from modhub.registry import (
    ArtifactDetails,
    ArtifactVersion,
    CompatQuestion,
    EvalQuestion,
    ExportReport,
    GcReport,
    LineageEntry,
    LineageSpec,
    NewVersion,
    Ref,
    ResultStore,
    StoredCompat,
    StoredEval,
    VerifyReport,
)
from modhub.registry.blobs import BlobStore, copy_out
from modhub.registry.files import check_kind, file_source, header_checked, load_checked
from modhub.registry.refs import validate_alias, validate_kind, validate_name
from modhub.server import API_PREFIX
from modhub.server.wire import encode_item, error_from
from modhub.settings import Settings, get_settings

_T = TypeVar("_T")

URL_ENV = "MODHUB_URL"
TOKEN_ENV = "MODHUB_TOKEN"
CREDENTIALS = "credentials.json"
CHUNK = 1024 * 1024


def check_url(url: str) -> str:
    """A hub server URL, normalised (no trailing slash)."""
    parts = urllib.parse.urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ConfigError(f"hub server URL {url!r} must look like http://host:8765 (or https://...)")
    if parts.query or parts.fragment:
        raise ConfigError(f"hub server URL {url!r} must not carry a query or fragment")
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", ""))


# ---------------------------------------------------------------------------------------------- credentials


def credentials_path(home: Path) -> Path:
    return home / CREDENTIALS


def saved_tokens(home: Path) -> dict[str, str]:
    p = credentials_path(home)
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except ValueError:
        raise ConfigError(f"{p} is not valid JSON; delete it and run `modhub login` again") from None
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def save_token(home: Path, url: str, token: str) -> Path:
    """Remember ``token`` for ``url`` (file mode 0600, written atomically)."""
    tokens = saved_tokens(home)
    tokens[check_url(url)] = token
    home.mkdir(parents=True, exist_ok=True)
    p = credentials_path(home)
    tmp = p.with_name(f".{p.name}.partial")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(tokens, f, indent=1, sort_keys=True)
    os.replace(tmp, p)
    return p


def token_for(home: Path, url: str) -> str | None:
    """``MODHUB_TOKEN``, else the token `modhub login` saved for this URL, else None."""
    return os.environ.get(TOKEN_ENV) or saved_tokens(home).get(check_url(url))


# ---------------------------------------------------------------------------------------------- HTTP


class Http:
    """Plain ``http.client`` requests to one server (no extra dependency), errors as ModhubErrors."""

    def __init__(self, url: str, token: str | None, timeout: float = 600.0) -> None:
        self.url = check_url(url)
        parts = urllib.parse.urlsplit(self.url)
        self.https = parts.scheme == "https"
        self.host = parts.hostname or ""
        self.port = parts.port
        self.base = parts.path
        self.token = token
        self.timeout = timeout

    def _conn(self) -> http.client.HTTPConnection:
        cls = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
        return cls(self.host, self.port, timeout=self.timeout, blocksize=CHUNK)

    def _target(self, path: str, params: Mapping[str, Any] | None) -> str:
        query = {k: _param(v) for k, v in (params or {}).items() if v is not None and v is not False}
        return self.base + API_PREFIX + path + (("?" + urllib.parse.urlencode(query)) if query else "")

    def open(self, method: str, path: str, *, params: Mapping[str, Any] | None = None, body: Any = None,
             headers: Mapping[str, str] | None = None) -> tuple[http.client.HTTPConnection, http.client.HTTPResponse]:
        """Send a request; return the open connection and its response (status < 400), or raise."""
        hdrs = {"accept": "application/json", **(headers or {})}
        if self.token:
            hdrs["authorization"] = f"Bearer {self.token}"
        conn = self._conn()
        try:
            # the server may refuse early (401, 413...) and close while we send: its answer is still readable
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                conn.request(method, self._target(path, params), body=body, headers=hdrs)
            resp = conn.getresponse()
        except (OSError, http.client.HTTPException) as exc:
            conn.close()
            raise ServerError(f"cannot reach the hub server at {self.url}: {exc}") from None
        if resp.status >= 400:
            raw = resp.read()
            conn.close()
            try:
                payload = json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, ValueError):
                payload = None
            raise error_from(resp.status, payload, self.url)
        return conn, resp

    def json(self, method: str, path: str, *, params: Mapping[str, Any] | None = None, body: Any = None) -> Any:
        data = None if body is None else json.dumps(body).encode("utf-8")
        headers = {"content-type": "application/json"} if data is not None else {}
        conn, resp = self.open(method, path, params=params, body=data, headers=headers)
        try:
            raw = resp.read()
        except (OSError, http.client.HTTPException) as exc:
            raise ServerError(f"the hub server at {self.url} broke off its answer: {exc}") from None
        finally:
            conn.close()
        try:
            return json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise ServerError(f"{self.url}{path} did not answer JSON (is it a modhub server?)") from None


def _param(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    return str(v)


# ---------------------------------------------------------------------------------------------- the store


class RemoteStore:
    """The store protocol over a hub server (see the module docstring)."""

    def __init__(self, url: str, token: str | None, settings: Settings) -> None:
        self.http = Http(url, token)
        self.url = self.http.url
        self.settings = settings
        self.cache = BlobStore(settings.home / "cache" / "blobs", settings.home / "cache" / "tmp")
        #: blobs downloaded by this store (tests and `--verbose` callers can see the cache work)
        self.downloads = 0

    def close(self) -> None:
        """Nothing to release: every request opens and closes its own connection."""

    # ---------------------------------------------------------------- reading rows

    def resolve(self, ref: str | Ref, *, include_deleted: bool = False) -> ArtifactVersion:
        return ArtifactVersion.model_validate(self.http.json("GET", "/resolve", params={
            "ref": str(ref), "include_deleted": include_deleted}))

    def ls(self, kind: str | None = None, *, name: str | None = None, algo: str | None = None,
           env_id: str | None = None, obs_dim: int | None = None, act_dim: int | None = None,
           dataset_digest: str | None = None, normstats_digest: str | None = None,
           include_deleted: bool = False, latest_only: bool = False) -> list[ArtifactVersion]:
        rows = self.http.json("GET", "/ls", params={
            "kind": kind, "name": name, "algo": algo, "env_id": env_id, "obs_dim": obs_dim, "act_dim": act_dim,
            "dataset_digest": dataset_digest, "normstats_digest": normstats_digest,
            "include_deleted": include_deleted, "latest_only": latest_only})
        return [ArtifactVersion.model_validate(r) for r in rows]

    def show(self, ref: str | Ref) -> ArtifactDetails:
        return ArtifactDetails.model_validate(_details(self.http.json("GET", "/show", params={"ref": str(ref)})))

    def lineage(self, ref: str | Ref, *, direction: str = "up", max_depth: int | None = None) -> list[LineageEntry]:
        rows = self.http.json("GET", "/lineage", params={"ref": str(ref), "direction": direction,
                                                         "max_depth": max_depth})
        return [LineageEntry.model_validate(r) for r in rows]

    def verify(self, ref: str | Ref | None = None) -> VerifyReport:
        out = self.http.json("GET", "/verify", params={"ref": str(ref) if ref is not None else None})
        out.pop("ok", None)
        return VerifyReport.model_validate(out)

    # ---------------------------------------------------------------- bytes

    def _download(self, v: ArtifactVersion) -> Path:
        conn, resp = self.http.open("GET", "/blob", params={"ref": v.pinned_ref},
                                    headers={"accept": "application/octet-stream"})
        try:
            self.cache.put_stream(resp, expected_sha256=v.sha256)
        except ArtifactCorrupt as exc:
            raise ArtifactCorrupt(f"the hub server at {self.url} sent bytes for {v.ref} that fail the hash check "
                                  f"({exc}); the blob on the server is damaged or was tampered with, nothing was "
                                  "cached") from None
        except (OSError, http.client.HTTPException) as exc:
            raise ServerError(f"download of {v.ref} from {self.url} broke off: {exc}; nothing was cached") from None
        finally:
            conn.close()
        self.downloads += 1
        return self.cache.path_for(v.sha256)

    def cached(self, v: ArtifactVersion) -> Path:
        """The cached file of ``v``, downloaded (and hash-checked) if it is not cached yet."""
        path = self.cache.path_for(v.sha256)
        return path if path.is_file() else self._download(v)

    def _checked(self, v: ArtifactVersion, read: Callable[[Path, str], _T]) -> _T:
        """``read(path, source)`` on the cached file; a cached copy that fails is fetched once more."""
        path = self.cached(v)
        source = f"cached blob of {v.ref} from {self.url} ({path})"
        try:
            return read(path, source)
        except ArtifactCorrupt:
            self.cache.remove(v.sha256)  # damaged in the cache: drop it, fetch again, check again
            return read(self._download(v), source)

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact:
        v = self.resolve(ref)
        return self._checked(v, lambda p, s: load_checked(v, p, s, verify=verify, framework=framework))

    def header(self, ref: str | Ref) -> ArtifactHeader:
        v = self.resolve(ref)
        return self._checked(v, lambda p, s: header_checked(v, p, s))

    def pull(self, ref: str | Ref, out: str | os.PathLike[str] | None = None) -> Path:
        v = self.resolve(ref)
        filename = f"{v.name}-v{v.version}.safetensors"
        dest = Path(out) if out is not None else Path.cwd() / filename
        if dest.is_dir():
            dest = dest / filename
        self._checked(v, lambda p, s: copy_out(p, dest, v.sha256))
        return dest

    # ---------------------------------------------------------------- writing

    def _upload(self, path: Path, source: str, endpoint: str = "/blobs") -> Any:
        size = path.stat().st_size
        with open(path, "rb") as f:
            conn, resp = self.http.open("PUT", endpoint, body=f, headers={
                "content-type": "application/octet-stream", "content-length": str(size),
                "x-modhub-source": "".join(c for c in source if c.isprintable() and c.isascii())[:200]})
        try:
            return json.loads(resp.read().decode("utf-8"))
        finally:
            conn.close()

    def _upload_item(self, item: NewVersion) -> str:
        """Check one item as a local push would, upload its bytes; the sha256 the server stored."""
        validate_kind(item.kind)
        validate_name(item.name)
        if item.alias is not None:
            validate_alias(item.alias)
        if item.blob is not None:
            raise ConfigError("a push to a hub server sends a file or tensors, not a stored blob")
        if (item.file is None) == (item.tensors is None):
            raise ConfigError("push needs exactly one source: a file, or tensors with a manifest")
        tensors: Mapping[str, Any] | None
        if item.tensors is not None:
            if item.manifest is None:
                raise ManifestError(f"pushing tensors as {item.kind}/{item.name} needs a manifest")
            check_kind(item.manifest, item.kind, f"{item.kind}/{item.name}")
            manifest, tensors, expect, source = item.manifest, item.tensors, None, f"{item.kind}/{item.name}"
        else:
            assert item.file is not None
            path = Path(item.file)
            manifest, tensors, expect = file_source(path, item.kind, item.name, item.manifest)
            source = str(path)
            if tensors is None:
                answer = self._upload(path, source)
                return _same(answer, expect, source)
        tmp = self.cache.new_tmp()
        try:
            with open(tmp, "xb") as f:
                sha, _ = write_artifact_stream(f, tensors, manifest)
            answer = self._upload(tmp, source)
        finally:
            tmp.unlink(missing_ok=True)
        return _same(answer, sha, source)

    def push_many(self, items: Sequence[NewVersion], *, actor: str | None = None) -> list[ArtifactVersion]:
        """Upload every item's bytes, then write every row in one request (one server transaction).

        ``actor`` is ignored: the server records the token's name.
        """
        items = list(items)
        if not items:
            raise ConfigError("push_many needs at least one version to write")
        shas = [self._upload_item(item) for item in items]
        body = {"items": [encode_item(it.kind, it.name, sha, it.lineage, it.alias)
                          for it, sha in zip(items, shas, strict=True)]}
        return [ArtifactVersion.model_validate(r) for r in self.http.json("POST", "/versions", body=body)]

    def push(self, kind: str, name: str, *, file: str | os.PathLike[str] | None = None,
             tensors: Mapping[str, Any] | None = None, manifest: Manifest | None = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None, actor: str | None = None
             ) -> ArtifactVersion:
        (v,) = self.push_many([NewVersion(kind=kind, name=name, tensors=tensors, manifest=manifest, file=file,
                                          lineage=tuple(lineage), alias=alias)])
        return v

    def alias_set(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                  ) -> ArtifactVersion:
        return ArtifactVersion.model_validate(self.http.json("POST", "/alias/set", body={
            "ref": str(ref), "alias": alias, "expect": expect}))

    def alias_rm(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                 ) -> ArtifactVersion:
        return ArtifactVersion.model_validate(self.http.json("POST", "/alias/rm", body={
            "ref": str(ref), "alias": alias, "expect": expect}))

    def rm(self, ref: str | Ref, *, actor: str | None = None) -> ArtifactVersion:
        return ArtifactVersion.model_validate(self.http.json("POST", "/rm", body={"ref": str(ref)}))

    # ---------------------------------------------------------------- server-side maintenance

    def _on_server(self, what: str) -> ConfigError:
        return ConfigError(f"{what} works on a hub's own files: run it on the hub server's machine "
                           f"(against its --home), not through {self.url}")

    def gc(self, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport:
        raise self._on_server("gc")

    def export(self, refs: Sequence[str | Ref], out: str | os.PathLike[str], *, with_ancestors: bool = False
               ) -> ExportReport:
        raise self._on_server("export")

    def import_bundle(self, path: str | os.PathLike[str]) -> list[ArtifactVersion]:
        """Upload a ``modhub export`` bundle; the server imports it all or nothing, re-hashing every blob."""
        p = Path(path)
        if not p.is_file():
            raise NotFound(f"bundle {p} does not exist")
        return [ArtifactVersion.model_validate(r) for r in self._upload(p, str(p), "/bundles")]

    def db_upgrade(self) -> tuple[str | None, str | None]:
        raise self._on_server("db upgrade")

    def db_revision(self) -> tuple[str | None, str]:
        raise self._on_server("db status")


def _same(answer: Any, expect: str | None, source: str) -> str:
    sha = answer.get("sha256") if isinstance(answer, dict) else None
    if not isinstance(sha, str):
        raise ServerError(f"the hub server did not say what it stored for {source}")
    if expect is not None and sha != expect:
        raise ArtifactCorrupt(f"the hub server stored {source} as sha256 {sha}, but its bytes hash to {expect} "
                              "here: the upload was damaged on the way")
    return sha


def _details(obj: dict[str, Any]) -> dict[str, Any]:
    """``show``'s JSON (a version with parents, children, history) back into ArtifactDetails' shape."""
    rest = dict(obj)
    parents, children, history = rest.pop("parents"), rest.pop("children"), rest.pop("alias_history")
    rest.pop("ref", None)
    return {"version": rest, "parents": parents, "children": children, "alias_history": history}


class RemoteResults(ResultStore):
    """Stored reports and evaluations on a hub server.

    The get-or-compute rule of :class:`ResultStore` over HTTP (a missing answer is computed here
    and stored there).
    """

    def __init__(self, http: Http) -> None:
        super().__init__(None)
        self.http = http

    def get_compat(self, q: CompatQuestion) -> StoredCompat | None:
        found = self.http.json("POST", "/compat/get", body=q.model_dump(mode="json"))["stored"]
        return StoredCompat.model_validate(found) if found is not None else None

    def put_compat(self, q: CompatQuestion, answer: Mapping[str, Any]) -> StoredCompat:
        return StoredCompat.model_validate(self.http.json("POST", "/compat/put", body={
            "question": q.model_dump(mode="json"), "report": dict(answer)}))

    def list_compat(self, *, verdict: str | None = None, guidance_sha256: str | None = None,
                    diffusion_sha256: str | None = None, checker_version: str | None = None) -> list[StoredCompat]:
        rows = self.http.json("GET", "/compat", params={"verdict": verdict, "guidance_sha256": guidance_sha256,
                                                        "diffusion_sha256": diffusion_sha256,
                                                        "checker_version": checker_version})
        return [StoredCompat.model_validate(r) for r in rows]

    def get_eval(self, q: EvalQuestion) -> StoredEval | None:
        found = self.http.json("POST", "/evals/get", body=q.model_dump(mode="json"))["stored"]
        return StoredEval.model_validate(found) if found is not None else None

    def put_eval(self, q: EvalQuestion, result: EvalResult, *, rerun: bool = False) -> StoredEval:
        return StoredEval.model_validate(self.http.json("POST", "/evals/put", body={
            "question": q.model_dump(mode="json"), "result": result.model_dump(mode="json"), "rerun": rerun}))

    def list_eval(self, *, composition_key: str | None = None, diffusion_sha256: str | None = None,
                  guidance_sha256: str | None = None, env_id: str | None = None) -> list[StoredEval]:
        rows = self.http.json("GET", "/evals", params={"composition_key": composition_key,
                                                       "diffusion_sha256": diffusion_sha256,
                                                       "guidance_sha256": guidance_sha256, "env_id": env_id})
        return [StoredEval.model_validate(r) for r in rows]


def remote_hub(url: str, home: str | os.PathLike[str] | None = None, token: str | None = None) -> Hub:
    """A :class:`Hub` on a hub server; ``home`` holds the local blob cache and saved tokens."""
    settings = get_settings(home=home)
    store = RemoteStore(url, token if token is not None else token_for(settings.home, url), settings)
    return Hub(home=home, store=store, results=RemoteResults(store.http))


def probe(url: str, token: str | None) -> dict[str, Any]:
    """Who the server says ``token`` is (``/whoami``): checks URL and token together."""
    out: dict[str, Any] = Http(url, token, timeout=30).json("GET", "/whoami")
    return out


__all__ = ["Http", "RemoteResults", "RemoteStore", "check_url", "probe", "remote_hub", "save_token", "token_for"]
