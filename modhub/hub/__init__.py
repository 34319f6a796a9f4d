"""``modhub.Hub``: the one Python API; the CLI only calls it.

The hub is the registry plus whatever later layers add on top (composition checks, training
and evaluation records). Storage itself lives in :mod:`modhub.registry`; this facade resolves
settings lazily (``home``/``db_url`` arguments, then ``MODHUB_HOME``/``MODHUB_DB_URL``) and
accepts the convenient source forms (a path, ``(tensors, manifest)`` or an :class:`Artifact`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from modhub.artifacts import Artifact, ArtifactHeader, Manifest
from modhub.errors import ConfigError
from modhub.hub.compose import ComposeHubMixin
from modhub.hub.data import DataHubMixin
from modhub.hub.training import TrainingHubMixin
from modhub.hub.zoo import EntrySpec, ZooBuild, ZooPull, build_zoo, pull_entry
from modhub.registry import (
    ArtifactDetails,
    ArtifactVersion,
    ExportReport,
    GcReport,
    LineageEntry,
    LineageSpec,
    NewVersion,
    Ref,
    Registry,
    ResultStore,
    Store,
    VerifyReport,
)
from modhub.registry.tokens import TokenInfo, TokenStore
from modhub.settings import Settings, get_settings

Source = str | os.PathLike[str] | tuple[Mapping[str, Any], Manifest] | Artifact

__all__ = ["Hub", "Source"]


class Hub(ComposeHubMixin, TrainingHubMixin, DataHubMixin):
    """A modhub hub: versioned, verified artifacts with aliases and lineage.

    ``Hub(home=None, db_url=None)``; nothing is opened until the first call, and a brand-new
    home gets its database created on first use. Use as a context manager, or call
    :meth:`close`, to release database connections.
    """

    def __init__(self, home: str | os.PathLike[str] | None = None, db_url: str | None = None, *,
                 store: Store | None = None, results: ResultStore | None = None) -> None:
        """A hub on the registry of ``home`` (or ``db_url``), or on the given ``store``/``results``.

        ``store``/``results``: run on another store than this home's registry (a hub server's
        client, :class:`modhub.server.client.RemoteStore`); ``home`` then holds only local things
        (the blob cache, training runs).
        """
        self.settings: Settings = get_settings(home=home, db_url=db_url)
        self.registry: Store = store if store is not None else Registry(self.settings)
        if results is not None:
            self.__dict__["_results"] = results

    @property
    def home(self) -> Path:
        return self.settings.home

    def close(self) -> None:
        self.registry.close()

    def __enter__(self) -> Hub:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Hub(home={str(self.settings.home)!r})"

    # ------------------------------------------------------------------ artifacts

    def push(self, kind: str, name: str, source: Source, *, manifest: Manifest | None = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None) -> ArtifactVersion:
        """Store an artifact as the next version of ``kind/name`` (or return the identical one).

        ``source`` is a safetensors path (its own modhub manifest is used unless ``manifest`` is
        given), ``(tensors, manifest)``, or an :class:`Artifact`. ``lineage`` entries are
        ``(relation, ref)`` or ``(relation, ref, attrs)``, relation one of trained_on, guided_by,
        init_from, composed_of, normalized_with, generated_by, computed_from; they are written in the
        same transaction as the version. ``alias`` is pointed at the result.
        """
        if isinstance(source, Artifact):
            return self.registry.push(kind, name, tensors=source.tensors, manifest=manifest or source.manifest,
                                      lineage=lineage, alias=alias)
        if isinstance(source, tuple):
            if len(source) != 2 or not isinstance(source[1], Manifest):
                raise ConfigError("a tensor source is (tensors, manifest) with a modhub Manifest")
            if manifest is not None:
                raise ConfigError("give the manifest either inside the (tensors, manifest) source or as manifest=")
            return self.registry.push(kind, name, tensors=source[0], manifest=source[1], lineage=lineage, alias=alias)
        if isinstance(source, str | os.PathLike):
            return self.registry.push(kind, name, file=source, manifest=manifest, lineage=lineage, alias=alias)
        kind_of = type(source).__name__
        raise ConfigError(f"push source must be a path, (tensors, manifest) or an Artifact, got {kind_of}")

    def push_many(self, items: Sequence[NewVersion]) -> list[ArtifactVersion]:
        """Store several versions all or nothing (one write transaction for every row and edge).

        For versions that only make sense together, such as a dataset and its normstats; a
        lineage target ``modhub.registry.Earlier(i)`` names item ``i`` of the same call.
        """
        return self.registry.push_many(items)

    def resolve(self, ref: str | Ref) -> ArtifactVersion:
        """The live version a ref names (raises NotFound / AmbiguousRef / InvalidRef)."""
        return self.registry.resolve(ref)

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact:
        """Tensors and manifest, sha256-verified and cross-checked against the registry row."""
        return self.registry.load(ref, verify=verify, framework=framework)

    def load_header(self, ref: str | Ref) -> ArtifactHeader:
        """Manifest and tensor table without loading tensors (the file is still re-hashed)."""
        return self.registry.header(ref)

    def pull(self, ref: str | Ref, out: str | os.PathLike[str] | None = None) -> Path:
        """Copy a version's file out (verified); returns the path written."""
        return self.registry.pull(ref, out)

    def ls(self, kind: str | None = None, **filters: Any) -> list[ArtifactVersion]:
        """Versions matching every given filter.

        Filters: name, algo, env_id, obs_dim, act_dim, dataset_digest, normstats_digest; ``include_deleted``
        and ``latest_only`` widen or narrow the list.
        """
        return self.registry.ls(kind, **filters)

    def show(self, ref: str | Ref) -> ArtifactDetails:
        """A version with its aliases, direct lineage both ways and alias history."""
        return self.registry.show(ref)

    def alias_set(self, ref: str | Ref, alias: str, *, expect: str | int | None = None) -> ArtifactVersion:
        """Point ``alias`` at ``ref``; ``expect`` (``"v5"``, or ``"none"`` for unset) makes it a compare-and-swap."""
        return self.registry.alias_set(ref, alias, expect=expect)

    def alias_rm(self, ref: str | Ref, alias: str, *, expect: str | int | None = None) -> ArtifactVersion:
        """Remove ``alias`` from artifact ``ref`` ([kind/]name); returns the version it pointed to."""
        return self.registry.alias_rm(ref, alias, expect=expect)

    def lineage(self, ref: str | Ref, *, direction: str = "up", max_depth: int | None = None) -> list[LineageEntry]:
        """Ancestors (``up``), descendants (``down``) or both, breadth first, in resolved form."""
        return self.registry.lineage(ref, direction=direction, max_depth=max_depth)

    def rm(self, ref: str | Ref) -> ArtifactVersion:
        """Soft-delete one explicit version; its number is never reused, its blob kept while pinned."""
        return self.registry.rm(ref)

    # ------------------------------------------------------------------ maintenance

    def verify(self, ref: str | Ref | None = None) -> VerifyReport:
        """Re-hash one version, or everything (plus orphans, dangling rows, stale temp files)."""
        return self.registry.verify(ref)

    def gc(self, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport:
        """Remove unreferenced blobs and stale temp files older than ``grace_s`` seconds."""
        return self.registry.gc(dry_run=dry_run, grace_s=grace_s)

    def export(self, refs: Sequence[str | Ref], out: str | os.PathLike[str], *,
               with_ancestors: bool = False) -> ExportReport:
        """Write a bundle of versions (blobs, rows, lineage) to ``out``."""
        return self.registry.export(refs, out, with_ancestors=with_ancestors)

    def import_bundle(self, path: str | os.PathLike[str]) -> list[ArtifactVersion]:
        """Import a bundle, re-hashing every blob first; returns the local versions."""
        return self.registry.import_bundle(path)

    def db_upgrade(self) -> tuple[str | None, str | None]:
        """Migrate the database schema to this code's version: (before, after) revisions."""
        return self.registry.db_upgrade()

    def db_revision(self) -> tuple[str | None, str]:
        """(the database's schema revision, the revision this code needs)."""
        return self.registry.db_revision()

    # ------------------------------------------------------------------ the pretrained zoo

    def pull_zoo(self, name: str, *, zoo: str | os.PathLike[str] | None = None, make_data: bool = False) -> ZooPull:
        """Import zoo entry ``name`` and every ancestor it needs except datasets (:mod:`modhub.hub.zoo`).

        ``zoo`` is a zoo folder (default: the one shipped in the package); ``make_data`` remakes the
        entry's dataset first (``data make``) unless one with its digest is here.
        """
        return pull_entry(self, name, zoo=zoo, make_data=make_data)

    def build_zoo(self, entries: Sequence[str | EntrySpec], out: str | os.PathLike[str], *,
                  dataset: str | None = None, seed: int = 0, match: str | None = None,
                  command: str | None = None) -> ZooBuild:
        """Write a zoo (bundles and ``index.json``) of this hub's evaluated artifacts (:mod:`modhub.hub.zoo`)."""
        return build_zoo(self, entries, out, dataset=dataset, seed=seed, match=match, command=command)

    # ------------------------------------------------------------------ server tokens

    def _tokens(self) -> TokenStore:
        if not isinstance(self.registry, Registry):
            raise ConfigError("tokens are managed on the hub server's own home (run `modhub token` there)")
        return TokenStore(self.registry)

    def token_create(self, name: str, scope: str) -> tuple[TokenInfo, str]:
        """A new hub server token: (its info, the secret, shown this once and stored only hashed)."""
        return self._tokens().create(name, scope)

    def token_ls(self) -> list[TokenInfo]:
        """Every token of this hub (revoked ones too), never their secrets."""
        return self._tokens().list()

    def token_revoke(self, name: str) -> TokenInfo:
        """Revoke a token now: the server refuses it from its next request on."""
        return self._tokens().revoke(name)
