"""The store contract: the local registry and the hub server's client implement the same ``Store``.

:class:`modhub.Hub` only calls :class:`modhub.registry.Store` methods, and runs on either store; a
method one of them lacks, or takes under another parameter name, kind, default or type, breaks
``Hub(store=...)`` for that store only, and only when that command runs. These tests compare every
method of the protocol with both implementations, so such drift fails here instead.
"""

from __future__ import annotations

import inspect
import os
import typing
from pathlib import Path
from typing import Any

import pytest

from modhub.registry import ArtifactVersion, Ref, Registry, Store
from modhub.server.client import RemoteStore

#: The protocol's methods, pinned: dropping one from the protocol weakens the contract silently.
MEMBERS = ("alias_rm", "alias_set", "close", "db_revision", "db_upgrade", "export", "gc", "header", "import_bundle",
           "lineage", "load", "ls", "pull", "push", "push_many", "resolve", "rm", "show", "verify")


def protocol_members(proto: type) -> list[str]:
    """The public methods a protocol class declares (its own, not typing.Protocol's machinery)."""
    return sorted(n for n, v in vars(proto).items() if inspect.isfunction(v) and not n.startswith("_"))


def _hints(fn: Any) -> dict[str, Any]:
    return typing.get_type_hints(fn)


def drift(proto: type, impl: type) -> list[str]:
    """How ``impl`` fails ``proto``: one line per missing method or incompatible parameter or return type.

    Compatible means a call written against the protocol works on the implementation and means the
    same: every protocol parameter exists with the same name, kind, default and annotation, any extra
    parameter of the implementation has a default, and the return annotation is the same.
    """
    out: list[str] = []
    for name in protocol_members(proto):
        want_fn = vars(proto)[name]
        have_fn = getattr(impl, name, None)
        if have_fn is None or not callable(have_fn):
            out.append(f"{impl.__name__}.{name} is missing")
            continue
        want, have = inspect.signature(want_fn), inspect.signature(have_fn)
        want_t, have_t = _hints(want_fn), _hints(have_fn)
        where = f"{impl.__name__}.{name}"
        for p in want.parameters.values():
            q = have.parameters.get(p.name)
            if q is None:
                out.append(f"{where} has no parameter {p.name!r}")
                continue
            if q.kind != p.kind:
                out.append(f"{where}({p.name}) is {q.kind.description}, the protocol says {p.kind.description}")
            if p.default is not inspect.Parameter.empty and q.default != p.default:
                out.append(f"{where}({p.name}) defaults to {q.default!r}, the protocol says {p.default!r}")
            if p.name != "self" and have_t.get(p.name) != want_t.get(p.name):
                out.append(f"{where}({p.name}) is annotated {have_t.get(p.name)}, the protocol says "
                           f"{want_t.get(p.name)}")
        for q in have.parameters.values():
            if q.name not in want.parameters and q.default is inspect.Parameter.empty \
                    and q.kind not in (q.VAR_POSITIONAL, q.VAR_KEYWORD):
                out.append(f"{where} requires {q.name!r}, which the protocol does not pass")
        if have_t.get("return") != want_t.get("return"):
            out.append(f"{where} returns {have_t.get('return')}, the protocol says {want_t.get('return')}")
    return out


def test_the_protocol_declares_the_pinned_methods() -> None:
    assert tuple(protocol_members(Store)) == MEMBERS


@pytest.mark.parametrize("impl", [Registry, RemoteStore], ids=["Registry", "RemoteStore"])
def test_both_stores_implement_every_protocol_method_compatibly(impl: type) -> None:
    assert drift(Store, impl) == []


class _Drifted:
    """A store that drifted in each way the check must see."""

    def resolve(self, ref: str, *, include_deleted: bool = False) -> ArtifactVersion:  # narrower annotation
        raise NotImplementedError

    def rm(self, ref: str | Ref, *, who: str | None = None) -> ArtifactVersion:  # renamed keyword
        raise NotImplementedError

    def gc(self, dry_run: bool = False, grace_s: float = 60.0) -> Any:  # positional, other default, return
        raise NotImplementedError

    def pull(self, ref: str | Ref, out: str | os.PathLike[str] | None = None, *, mode: int) -> Path:  # new, required
        raise NotImplementedError


def test_the_check_sees_each_kind_of_drift() -> None:
    found = "\n".join(drift(Store, _Drifted))
    for expected in ("_Drifted.load is missing",
                     "_Drifted.resolve(ref) is annotated <class 'str'>",
                     "_Drifted.rm has no parameter 'actor'",
                     "_Drifted.gc(dry_run) is positional or keyword, the protocol says keyword-only",
                     "_Drifted.gc(grace_s) defaults to 60.0, the protocol says 3600.0",
                     "_Drifted.gc returns typing.Any",
                     "_Drifted.pull requires 'mode'"):
        assert expected in found, expected
    assert "_Drifted.pull(" not in found  # ``ref`` and ``out`` match the protocol


def test_a_hub_on_another_store_asks_for_its_result_store(tmp_path: Path) -> None:
    """``Hub(store=RemoteStore(...))`` without ``results=``: a clear error, not ``AttributeError: ... 'db'`` later.

    The default result store reads a local registry's database, which a server's client has not
    (``remote_hub`` passes ``RemoteResults``).
    """
    from modhub import Hub
    from modhub.errors import ConfigError
    from modhub.settings import get_settings

    store = RemoteStore("http://127.0.0.1:9", None, get_settings(home=tmp_path))
    hub = Hub(home=tmp_path, store=store)
    with pytest.raises(ConfigError, match="results="):
        _ = hub.results
    local = Hub(home=tmp_path / "local")
    assert local.results.registry is local.registry
    local.close()
