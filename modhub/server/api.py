"""``modhub serve``: the JSON API (``/api/v1``) over one :class:`modhub.Hub`, plus the web pages.

Every endpoint authenticates first (``Authorization: Bearer mh_...``, or the web login cookie),
checks the scope it needs (read < write < admin), validates every name and ref by the registry's
grammar before anything else (no string from a request is ever made into a path: blobs are
found by the sha256 of a resolved row), then calls one Hub/registry method. A
:class:`ModhubError` becomes one JSON error object with the same class and message the CLI
prints, and the status of :data:`modhub.server.wire.STATUS`.

A push is two requests, the registry's own write protocol over HTTP:

1. ``PUT /api/v1/blobs``: the body streams into a unique file under ``<home>/tmp`` while it is
   hashed and counted (over the cap: 413, the partial file removed); then the file is re-hashed
   and its safetensors header parsed (pickle, zip, truncated: refused, never parsed further) and
   only then renamed into the blob store;
2. ``POST /api/v1/versions``: the rows (all items of one request in one transaction), each
   naming an uploaded blob by its sha256, re-hashed and re-read once more; identical content
   returns the existing version; the token name is recorded as ``created_by``.

A process killed during 1 leaves a partial file under ``tmp/`` only; between 1 and 2, an
unreferenced blob. gc removes both after its grace period; there is never a row without a blob.

An import is one request: ``PUT /api/v1/bundles`` streams a ``modhub export`` bundle into ``tmp/``
the same way, then the registry imports it all or nothing (every blob re-hashed, every header
checked against the bundle's index, every row in one transaction, ``created_by`` the token's
name), so a team's hub takes `modhub import` and `modhub zoo pull` through the server.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect, Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Route

from modhub.artifacts import read_header
from modhub.config import code_version
from modhub.errors import (
    AuthRequired,
    ConfigError,
    InvalidRef,
    ModhubError,
    NotFound,
    PayloadTooLarge,
    PermissionDenied,
)
from modhub.eval.evaluate import EvalResult
from modhub.hub import Hub
from modhub.registry import CompatQuestion, EvalQuestion, Registry, parse_ref
from modhub.registry.refs import validate_kind, validate_name
from modhub.registry.tokens import TokenInfo, TokenStore, check_scope
from modhub.server import API_PREFIX
from modhub.server.wire import decode_items, error_body, status_of

#: Longest ref or name accepted in a request (the grammar allows ~180 characters; anything
#: longer is refused before it is parsed, and never echoed back whole).
MAX_REF = 300
#: Largest JSON request body (version rows, a report, an evaluation): not an upload.
MAX_JSON = 16 * 1024 * 1024
#: The cookie the web login sets (the token itself, HttpOnly, SameSite=Strict).
COOKIE = "modhub_token"
log = logging.getLogger("modhub.server")


@dataclass(frozen=True)
class ServeConfig:
    """How a server admits requests. ``auth=False`` (``--no-auth``) is only allowed on loopback."""

    auth: bool = True
    anonymous_read: bool = False
    max_upload: int = 4 * 1024**3
    upload_idle_timeout: float = 60.0
    request_timeout: float = 600.0


@dataclass(frozen=True)
class Caller:
    """Who is asking: a token, anonymous reader, or anyone (``--no-auth``)."""

    token: TokenInfo | None
    label: str

    @property
    def actor(self) -> str:
        """What the registry records as the author of a write."""
        return self.token.name if self.token is not None else self.label


NO_AUTH = Caller(None, "no-auth")
ANONYMOUS = Caller(None, "anonymous")


class Server:
    """The state one server process shares between requests: its hub, tokens and limits."""

    def __init__(self, hub: Hub, config: ServeConfig) -> None:
        if not isinstance(hub.registry, Registry):
            raise ConfigError("modhub serve serves a local home (a hub cannot serve another server)")
        self.hub = hub
        self.registry: Registry = hub.registry
        self.tokens = TokenStore(self.registry)
        self.config = config

    def caller(self, request: Request, need: str) -> Caller:
        """Authenticate the request and check that it may do something that needs scope ``need``."""
        check_scope(need)
        if not self.config.auth:
            return NO_AUTH
        secret = None
        header = request.headers.get("authorization", "")
        if header:
            scheme, _, value = header.partition(" ")
            if scheme.lower() != "bearer" or not value.strip():
                raise AuthRequired("the Authorization header must be 'Bearer <token>'")
            secret = value.strip()
        elif request.cookies.get(COOKIE) and request.method in ("GET", "HEAD"):
            # the web login's cookie admits reads only: a write always carries its token explicitly,
            # so no other site can make a browser write with it (SameSite=Strict besides)
            secret = request.cookies[COOKIE]
        if secret is None:
            if need == "read" and self.config.anonymous_read:
                return ANONYMOUS
            raise AuthRequired("this hub server needs a token: set MODHUB_TOKEN or run `modhub login URL` "
                               "(an admin makes one with `modhub token create` on the server)")
        token = self.tokens.authenticate(secret)
        if token is None:
            raise AuthRequired("the token is unknown or has been revoked; ask the hub's admin for a new one")
        if not token.allows(need):
            raise PermissionDenied(f"token {token.name!r} has scope {token.scope}; this needs scope {need}")
        return Caller(token, token.name)


# ---------------------------------------------------------------------------------------------- params


def ref_param(request: Request, key: str = "ref", *, required: bool = True) -> str | None:
    """A ref from the query string, checked by the ref grammar before anything else sees it."""
    raw = request.query_params.get(key)
    if raw is None or raw == "":
        if required:
            raise ConfigError(f"missing query parameter {key!r} (a ref such as guidance/hopper-iql:v1)")
        return None
    return check_ref(raw)


def check_ref(raw: Any) -> str:
    if not isinstance(raw, str):
        raise InvalidRef(f"a ref must be a string, got {type(raw).__name__}")
    if len(raw) > MAX_REF:
        raise InvalidRef(f"ref of {len(raw)} characters starting {raw[:40]!r} is too long (at most {MAX_REF})")
    if "\x00" in raw:
        raise InvalidRef(f"ref {raw[:80]!r} contains a NUL byte")
    parse_ref(raw)
    return raw


def name_param(request: Request, key: str, validate: Callable[[str], str]) -> str | None:
    """A kind or name from the query string, checked by the grammar (InvalidRef, never echoed whole)."""
    raw = request.query_params.get(key)
    if raw is None or raw == "":
        return None
    if len(raw) > MAX_REF or "\x00" in raw:
        raise InvalidRef(f"{key} {raw[:40]!r}... is too long or contains a NUL byte")
    return validate(raw)


def str_param(request: Request, key: str, *, limit: int = MAX_REF) -> str | None:
    raw = request.query_params.get(key)
    if raw is None or raw == "":
        return None
    if len(raw) > limit or "\x00" in raw:
        raise ConfigError(f"query parameter {key!r} is too long or contains a NUL byte")
    return raw


def int_param(request: Request, key: str) -> int | None:
    raw = str_param(request, key)
    if raw is None:
        return None
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(f"query parameter {key!r} must be an integer, got {raw[:40]!r}") from None


def bool_param(request: Request, key: str) -> bool:
    raw = (str_param(request, key) or "0").lower()
    if raw not in ("0", "1", "true", "false"):
        raise ConfigError(f"query parameter {key!r} must be 0/1/true/false, got {raw[:40]!r}")
    return raw in ("1", "true")


async def json_body(request: Request) -> Any:
    n = request.headers.get("content-length")
    if n is not None and n.isdigit() and int(n) > MAX_JSON:
        raise PayloadTooLarge(f"a JSON request body is at most {MAX_JSON} bytes, this one is {n}")
    data = b""
    async for chunk in request.stream():
        data += chunk
        if len(data) > MAX_JSON:
            raise PayloadTooLarge(f"a JSON request body is at most {MAX_JSON} bytes")
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise ConfigError("the request body is not valid JSON") from None


def ok(obj: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(obj, status_code=status)


# ---------------------------------------------------------------------------------------------- endpoints


Endpoint = Callable[[Request], Awaitable[Response]]


def _sync(server: Server, need: str, fn: Callable[[Request, Caller], Any]) -> Endpoint:
    """An endpoint whose work (database, hashing) runs in the thread pool after authentication."""

    async def endpoint(request: Request) -> Response:
        def work() -> Any:
            return fn(request, server.caller(request, need))

        out = await asyncio.wait_for(run_in_threadpool(work), server.config.request_timeout)
        return out if isinstance(out, Response) else ok(out)

    return endpoint


def api_routes(server: Server) -> list[Route]:
    hub, reg = server.hub, server.registry

    def info(request: Request, who: Caller) -> Any:
        return {"api": 1, "code_version": code_version(), "auth": server.config.auth,
                "anonymous_read": server.config.anonymous_read, "max_upload": server.config.max_upload}

    def whoami(request: Request, who: Caller) -> Any:
        t = who.token
        return {"name": who.actor, "scope": t.scope if t else ("admin" if who is NO_AUTH else "read")}

    def ls(request: Request, who: Caller) -> Any:
        kind = name_param(request, "kind", validate_kind)
        name = name_param(request, "name", validate_name)
        versions = reg.ls(kind, name=name, algo=str_param(request, "algo"), env_id=str_param(request, "env_id"),
                          obs_dim=int_param(request, "obs_dim"), act_dim=int_param(request, "act_dim"),
                          dataset_digest=str_param(request, "dataset_digest"),
                          normstats_digest=str_param(request, "normstats_digest"),
                          include_deleted=bool_param(request, "include_deleted"),
                          latest_only=bool_param(request, "latest_only"))
        return [v.to_json() for v in versions]

    def resolve(request: Request, who: Caller) -> Any:
        ref = ref_param(request)
        assert ref is not None
        return reg.resolve(ref, include_deleted=bool_param(request, "include_deleted")).to_json()

    def show(request: Request, who: Caller) -> Any:
        ref = ref_param(request)
        assert ref is not None
        return reg.show(ref).to_json()

    def lineage(request: Request, who: Caller) -> Any:
        ref = ref_param(request)
        assert ref is not None
        edges = reg.lineage(ref, direction=str_param(request, "direction") or "up",
                            max_depth=int_param(request, "max_depth"))
        return [e.model_dump(mode="json") for e in edges]

    def blob(request: Request, who: Caller) -> Response:
        ref = ref_param(request)
        assert ref is not None
        v = reg.resolve(ref)
        path = reg.blob_path(v)
        etag = f'"{v.sha256}"'
        if request.headers.get("if-none-match") == etag:
            return Response(status_code=304, headers={"etag": etag})
        return FileResponse(path, media_type="application/octet-stream", headers={
            "etag": etag, "x-modhub-sha256": v.sha256, "x-modhub-ref": v.ref,
            "content-disposition": f'attachment; filename="{v.name}-v{v.version}.safetensors"'})

    def versions(request: Request, who: Caller) -> Any:
        body = request.state.body
        items = decode_items(body)
        return [v.to_json() for v in reg.push_many(items, actor=who.actor)]

    def alias_set(request: Request, who: Caller) -> Any:
        body = request.state.body
        if not isinstance(body, dict) or not isinstance(body.get("alias"), str):
            raise ConfigError("alias set needs a JSON object with ref, alias and optionally expect")
        ref = check_ref(body.get("ref"))
        return reg.alias_set(ref, body["alias"], expect=body.get("expect"), actor=who.actor).to_json()

    def alias_rm(request: Request, who: Caller) -> Any:
        body = request.state.body
        if not isinstance(body, dict) or not isinstance(body.get("alias"), str):
            raise ConfigError("alias rm needs a JSON object with ref, alias and optionally expect")
        ref = check_ref(body.get("ref"))
        return reg.alias_rm(ref, body["alias"], expect=body.get("expect"), actor=who.actor).to_json()

    def rm(request: Request, who: Caller) -> Any:
        body = request.state.body
        ref = check_ref(body.get("ref") if isinstance(body, dict) else None)
        return reg.rm(ref, actor=who.actor).to_json()

    def verify(request: Request, who: Caller) -> Any:
        ref = ref_param(request, required=False)
        if ref is None:
            server.caller(request, "admin")  # a full scan reads every blob: admins only
        return reg.verify(ref).to_json()

    def _same_bytes(ref: str | None, sha: str | None, what: str) -> None:
        if ref is None or sha is None:
            return
        v = reg.resolve(check_ref(ref), include_deleted=True)
        if v.sha256 != sha:
            raise ConfigError(f"{what} {ref} has sha256 {v.sha256} in this hub, not {sha}")

    def compat_get(request: Request, who: Caller) -> Any:
        q = CompatQuestion.model_validate(request.state.body)
        found = hub.results.get_compat(q)
        return {"stored": found.model_dump(mode="json") if found else None}

    def compat_put(request: Request, who: Caller) -> Any:
        body = request.state.body
        q = CompatQuestion.model_validate(body.get("question"))
        _same_bytes(q.guidance_ref, q.guidance_sha256, "guidance")
        _same_bytes(q.diffusion_ref, q.diffusion_sha256, "diffusion")
        return hub.results.put_compat(q, body.get("report") or {}).model_dump(mode="json")

    def compat_list(request: Request, who: Caller) -> Any:
        rows = hub.results.list_compat(verdict=str_param(request, "verdict"),
                                       guidance_sha256=str_param(request, "guidance_sha256"),
                                       diffusion_sha256=str_param(request, "diffusion_sha256"),
                                       checker_version=str_param(request, "checker_version"))
        return [r.model_dump(mode="json") for r in rows]

    def compat_matrix(request: Request, who: Caller) -> Any:
        return hub.compat_stored_matrix()[0].to_json()  # stored reports only: a GET never computes

    def eval_get(request: Request, who: Caller) -> Any:
        q = EvalQuestion.model_validate(request.state.body)
        found = hub.results.get_eval(q)
        return {"stored": found.model_dump(mode="json") if found else None}

    def eval_put(request: Request, who: Caller) -> Any:
        body = request.state.body
        q = EvalQuestion.model_validate(body.get("question"))
        _same_bytes(q.diffusion_ref, q.diffusion_sha256, "diffusion")
        _same_bytes(q.guidance_ref, q.guidance_sha256, "guidance")
        _same_bytes(q.guidance2_ref, q.guidance2_sha256, "guidance")
        _same_bytes(q.policy_ref, q.policy_sha256, "policy")
        result = EvalResult.model_validate(body.get("result"))
        return hub.results.put_eval(q, result, rerun=bool(body.get("rerun"))).model_dump(mode="json")

    def eval_list(request: Request, who: Caller) -> Any:
        rows = hub.results.list_eval(composition_key=str_param(request, "composition_key"),
                                     diffusion_sha256=str_param(request, "diffusion_sha256"),
                                     guidance_sha256=str_param(request, "guidance_sha256"),
                                     env_id=str_param(request, "env_id"))
        return [r.model_dump(mode="json") for r in rows]

    def tokens_ls(request: Request, who: Caller) -> Any:
        return [t.model_dump(mode="json") for t in server.tokens.list()]

    def tokens_create(request: Request, who: Caller) -> Any:
        body = request.state.body
        if not isinstance(body, dict):
            raise ConfigError("token create needs a JSON object with name and scope")
        info_, secret = server.tokens.create(str(body.get("name")), str(body.get("scope")))
        return {**info_.model_dump(mode="json"), "token": secret}

    def tokens_revoke(request: Request, who: Caller) -> Any:
        body = request.state.body
        return server.tokens.revoke(str(body.get("name") if isinstance(body, dict) else "")).model_dump(mode="json")

    def with_body(fn: Callable[[Request, Caller], Any], need: str) -> Endpoint:
        inner = _sync(server, need, fn)

        async def endpoint(request: Request) -> Response:
            await run_in_threadpool(server.caller, request, need)  # refuse before reading any body
            request.state.body = await json_body(request)
            return await inner(request)

        return endpoint

    p = API_PREFIX
    return [
        Route(f"{p}/info", _sync(server, "read", info)),
        Route(f"{p}/whoami", _sync(server, "read", whoami)),
        Route(f"{p}/ls", _sync(server, "read", ls)),
        Route(f"{p}/resolve", _sync(server, "read", resolve)),
        Route(f"{p}/show", _sync(server, "read", show)),
        Route(f"{p}/lineage", _sync(server, "read", lineage)),
        Route(f"{p}/blob", _sync(server, "read", blob), methods=["GET", "HEAD"]),
        Route(f"{p}/verify", _sync(server, "read", verify)),
        Route(f"{p}/blobs", upload_endpoint(server), methods=["PUT"]),
        Route(f"{p}/bundles", bundle_endpoint(server), methods=["PUT"]),
        Route(f"{p}/versions", with_body(versions, "write"), methods=["POST"]),
        Route(f"{p}/alias/set", with_body(alias_set, "write"), methods=["POST"]),
        Route(f"{p}/alias/rm", with_body(alias_rm, "write"), methods=["POST"]),
        Route(f"{p}/rm", with_body(rm, "write"), methods=["POST"]),
        Route(f"{p}/compat/get", with_body(compat_get, "read"), methods=["POST"]),
        Route(f"{p}/compat/put", with_body(compat_put, "write"), methods=["POST"]),
        Route(f"{p}/compat", _sync(server, "read", compat_list)),
        Route(f"{p}/compat/matrix", _sync(server, "read", compat_matrix)),
        Route(f"{p}/evals/get", with_body(eval_get, "read"), methods=["POST"]),
        Route(f"{p}/evals/put", with_body(eval_put, "write"), methods=["POST"]),
        Route(f"{p}/evals", _sync(server, "read", eval_list)),
        Route(f"{p}/tokens", _sync(server, "admin", tokens_ls)),
        Route(f"{p}/tokens/create", with_body(tokens_create, "admin"), methods=["POST"]),
        Route(f"{p}/tokens/revoke", with_body(tokens_revoke, "admin"), methods=["POST"]),
    ]


async def _receive(server: Server, request: Request, tmp: Path) -> tuple[str, int]:
    """Stream the body into ``tmp`` (a new file under ``tmp/``), hashed and counted; its sha256 and size.

    Over the cap (declared or counted) it stops with 413, a stall longer than the idle timeout with
    a clear error; the caller removes ``tmp`` whatever happens.
    """
    cap = server.config.max_upload
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise ConfigError(f"invalid Content-Length {declared[:40]!r}")
        if int(declared) > cap:
            raise PayloadTooLarge(f"upload of {int(declared)} bytes exceeds this hub's cap of {cap} bytes "
                                  "(modhub serve --max-upload); nothing was stored")
    h = hashlib.sha256()
    size = 0
    with open(tmp, "xb") as f:
        stream = request.stream().__aiter__()
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), server.config.upload_idle_timeout)
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise ConfigError(f"upload stalled: no data for {server.config.upload_idle_timeout:.0f} s; "
                                  "nothing was stored") from None
            size += len(chunk)
            if size > cap:
                raise PayloadTooLarge(f"upload exceeds this hub's cap of {cap} bytes (modhub serve "
                                      "--max-upload); nothing was stored")
            h.update(chunk)
            f.write(chunk)
        f.flush()
        os.fsync(f.fileno())
    return h.hexdigest(), size


def _receiving(server: Server, handle: Callable[[Request, Caller, Path, str, int], Any]) -> Endpoint:
    """A write endpoint whose body is a file: authenticate, receive it into ``tmp/``, ``handle`` it, 201.

    ``handle(request, caller, path, sha256, size)`` runs in a worker thread; the received file is
    removed whatever happens (a handler that keeps the bytes moves them away first).
    """

    async def endpoint(request: Request) -> Response:
        who = await run_in_threadpool(server.caller, request, "write")
        tmp = server.registry.blobs.new_tmp()
        try:
            sha, size = await _receive(server, request, tmp)
            return ok(await run_in_threadpool(handle, request, who, tmp, sha, size), 201)
        except ClientDisconnect:
            return Response(status_code=400)
        finally:
            tmp.unlink(missing_ok=True)

    return endpoint


def upload_endpoint(server: Server) -> Endpoint:
    """``PUT /api/v1/blobs``: stream, hash and count the body into ``tmp/``; check; commit."""
    blobs = server.registry.blobs

    def check_and_commit(request: Request, who: Caller, tmp: Path, sha: str, size: int) -> dict[str, Any]:
        # the header is parsed (pickle/zip/truncated refused) before the bytes become a blob
        head = read_header(tmp, expected_sha256=sha, source=_source_name(request.headers.get("x-modhub-source")))
        blobs.commit(tmp, sha)
        return {"sha256": sha, "size": size, "kind": head.manifest.kind}

    return _receiving(server, check_and_commit)


def bundle_endpoint(server: Server) -> Endpoint:
    """``PUT /api/v1/bundles``: receive a ``modhub export`` bundle into ``tmp/``, import it all or nothing."""

    def import_it(request: Request, who: Caller, tmp: Path, sha: str, size: int) -> list[dict[str, Any]]:
        return [v.to_json() for v in server.registry.import_bundle(tmp, actor=who.actor)]

    return _receiving(server, import_it)


def _source_name(raw: str | None) -> str:
    """How an upload is named in error messages.

    The client's file name (as a local push names its file), printable and short, used in
    messages only, never as a path.
    """
    if not raw:
        return "the uploaded file"
    clean = "".join(c for c in raw if c.isprintable())[:200]
    return clean or "the uploaded file"


# ---------------------------------------------------------------------------------------------- app


async def _modhub_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ModhubError)
    return JSONResponse(error_body(exc), status_code=status_of(exc))


async def _internal(request: Request, exc: Exception) -> Response:
    """A bug, not a user error: logged with its traceback, answered as one JSON error object."""
    log.exception("modhub serve: internal error on %s %s", request.method, request.url.path, exc_info=exc)
    first = str(exc).splitlines()[0] if str(exc) else ""
    message = (f"internal server error ({type(exc).__name__}: {first[:200]}); this is a modhub bug, the server's "
               "log has the traceback")
    body = {"error": {"class": "ServerError", "exit_code": 10, "message": message}}
    return JSONResponse(body, status_code=500)


async def _timeout(request: Request, exc: Exception) -> Response:
    return JSONResponse({"error": {"class": "ServerError", "message": "the request took longer than this server's "
                                   "time limit (modhub serve --request-timeout)", "exit_code": 10}}, status_code=504)


def create_app(hub: Hub, config: ServeConfig | None = None) -> Starlette:
    """The ASGI app: the API under /api/v1 and the web pages under /."""
    from modhub.server.web import web_routes

    server = Server(hub, config or ServeConfig())
    hub.ls()  # open and schema-check the database once, before requests race to do it
    routes = api_routes(server) + web_routes(server)

    async def not_found(request: Request, exc: Exception) -> Response:
        if request.url.path.startswith(API_PREFIX):
            return JSONResponse(error_body(NotFound(f"no API endpoint {request.url.path}")), status_code=404)
        return Response("not found", status_code=404, media_type="text/plain")

    app = Starlette(routes=routes, exception_handlers={ModhubError: _modhub_error, TimeoutError: _timeout,
                                                      404: not_found, Exception: _internal})
    app.state.server = server
    return app


__all__ = ["ServeConfig", "Server", "create_app"]
