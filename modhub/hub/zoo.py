"""The pretrained zoo: trained guidance and diffusion artifacts shipped with modhub, with the scores they reached.

Why: training a diffusion policy to a real score takes CPU-hours, so a new user would otherwise only
see short runs that score below the data they were trained on. The zoo ships the last checkpoints of
a long campaign so that ``modhub quickstart`` can compose and evaluate real artifacts in minutes.

Format (``modhub/assets/zoo/``; nothing here is ever unpickled):

- one bundle per training dataset (``<dataset>.tar``), written by the hub's own ``export``: every
  blob re-hashed on import, every header checked against its index entry;
- ``index.json`` (:class:`ZooIndex`): the sha256 of each bundle, the datasets (digest, the command
  that remakes them, their own D4RL-normalised score; datasets are never shipped) and one
  :class:`ZooEntry` per named artifact: kind, algo/mode, the artifacts its lineage needs (all in its
  bundle), the stored evaluation that scores it and the command that retrains it.

:func:`build_zoo` writes both from a hub that holds the artifacts and their stored evaluations, and
refuses an artifact that has none; :func:`pull_entry` imports one entry and what its lineage needs
(not its dataset) into a hub; :func:`run_zoo_demo` is the zoo half of ``modhub quickstart``.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shlex
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

from pydantic import Field, ValidationError, model_validator

from modhub.config import FrozenConfig, code_version, file_sha256
from modhub.errors import (
    AmbiguousRef,
    ArtifactCorrupt,
    ConfigError,
    IncompatibleComposition,
    ManifestError,
    ModhubError,
    NotFound,
)
from modhub.registry import ArtifactVersion
from modhub.registry.bundles import bundle_artifacts
from modhub.registry.refs import validate_name

if TYPE_CHECKING:
    from modhub.hub import Hub
    from modhub.hub.compose import EvalRecord

ZOO_FORMAT: Final = "modhub-zoo"
ZOO_VERSION = 1
INDEX_NAME = "index.json"
#: the zoo shipped inside the package (``modhub/assets/zoo/``)
SHIPPED_ZOO = Path(__file__).resolve().parent.parent / "assets" / "zoo"
#: the kinds a zoo entry may be (policies are compositions: the demo makes them from entries)
ENTRY_KINDS = ("guidance", "diffusion")
#: selectors name a query by these leading words (a ref given to ``--entry`` always carries its kind)
_QUERY_KINDS = tuple(f"{k}:" for k in ENTRY_KINDS)
_MAX_LISTED = 8


# ---------------------------------------------------------------------------------------------- the index
class ZooPart(FrozenConfig):
    """One artifact in a bundle, named by content: version numbers are hub-local and change on import."""

    kind: str
    name: str
    version: int = Field(ge=1, description="its version in the hub the zoo was built from")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size: int = Field(ge=0)

    @property
    def pinned(self) -> str:
        """``kind/name@sha256:HEX``: resolves in any hub that holds these bytes under this name."""
        return f"{self.kind}/{self.name}@sha256:{self.sha256}"

    @property
    def source_ref(self) -> str:
        return f"{self.kind}/{self.name}:v{self.version}"

    @classmethod
    def of(cls, v: ArtifactVersion) -> ZooPart:
        return cls(kind=v.kind, name=v.name, version=v.version, sha256=v.sha256, size=v.size)


class ZooScore(FrozenConfig):
    """The stored evaluation that scores an entry: a diffusion model with its guidance, or what a guidance guided."""

    normalized_mean: float | None
    normalized_std: float | None
    normalized_ci95: tuple[float, float] | None
    return_mean: float
    return_std: float
    episodes: int = Field(ge=1)
    seed: int
    env_id: str
    env_version: str | None
    evaluated: str = Field(description="what was rolled out: guidance + diffusion refs in the source hub")
    scored_by: str = Field(description="'itself', or the zoo entry (or stored evaluation) whose rollout scores it")
    eval_key: str
    ci_method: str
    composition_key: str | None = Field(None, description="what was rolled out, as the hub keys it: the parts' "
                                        "sha256s and the settings (None in indexes written before it was kept)")

    @classmethod
    def of(cls, rec: EvalRecord, scored_by: str) -> ZooScore:
        return cls(normalized_mean=rec.normalized_mean, normalized_std=rec.normalized_std,
                   normalized_ci95=rec.normalized_ci95, return_mean=rec.return_mean, return_std=rec.return_std,
                   episodes=rec.episodes, seed=rec.seed, env_id=rec.env_id, env_version=rec.env_version,
                   evaluated=rec.parts, scored_by=scored_by, eval_key=rec.eval_key, ci_method=rec.result.ci_method,
                   composition_key=rec.composition_key)

    def text(self) -> str:
        """``84.2 [78.9, 89.0] (20 ep, Hopper-v5)``, or the mean return when the env has no D4RL scores."""
        head = f"{self.episodes} ep, {self.env_id}"
        if self.normalized_mean is None:
            return f"return {self.return_mean:.1f} ({head})"
        ci = f" [{self.normalized_ci95[0]:.1f}, {self.normalized_ci95[1]:.1f}]" if self.normalized_ci95 else ""
        return f"{self.normalized_mean:.1f}{ci} ({head})"


class ZooDataset(FrozenConfig):
    """A dataset the entries were trained on: not shipped, remade by ``modhub data make`` and checked by digest."""

    name: str
    dataset_digest: str = Field(description="the content digest training recorded (manifests' dataset_digest)")
    sha256: str
    env_id: str
    size: int
    episodes: int
    normalized_score: float | None = Field(description="D4RL-normalised mean episode return of the data itself")
    recipe: str | None = Field(description="the data make NAME; None for imported data")
    make_size: int | None = Field(description="data make --size (None: the recipe's default size)")
    seed: int | None
    command: str | None = Field(description="the command that remakes it (None: imported, cannot be made here)")


class ZooEntry(FrozenConfig):
    """One named artifact of the zoo."""

    name: str
    kind: Literal["guidance", "diffusion"]
    algo: str | None
    mode: str | None = Field(description="diffusion training mode (joint, gfdt, ...); None for a pretrained guidance")
    guidance: tuple[str, ...] = Field((), description="algos of the guidance it was trained with (guided_by)")
    part: ZooPart
    needs: tuple[ZooPart, ...] = Field(description="itself and every ancestor except datasets, parents first")
    bundle: str
    dataset: str = Field(description="the dataset it was trained on (a key of ZooIndex.datasets)")
    dataset_digest: str = Field(description="that dataset's content digest (its manifest's dataset_digest)")
    datasets: tuple[str, ...] = Field(description="every dataset its lineage was trained on")
    score: ZooScore
    steps: int | None
    seed: int | None
    command: str = Field(description="the command that retrains it, at code_version")
    code_version: str | None

    @property
    def label(self) -> str:
        """``diffusion dql gfdt (iql guidance)``: what it is, for tables."""
        parts = [self.kind, self.algo or "?", *([self.mode] if self.mode else [])]
        return " ".join(parts) + (f" ({'+'.join(self.guidance)} guidance)" if self.guidance else "")


class ZooBundle(FrozenConfig):
    """One bundle file of the zoo (a ``modhub export`` tar) and its sha256."""

    file: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]*\.tar$")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size: int = Field(ge=0)
    dataset: str


class ZooIndex(FrozenConfig):
    """``index.json``: the bundles, the datasets and the entries of a zoo."""

    format: Literal["modhub-zoo"] = ZOO_FORMAT
    format_version: int = ZOO_VERSION
    created_at: str
    code_version: str
    command: str = Field(description="the build command that wrote this zoo")
    bundles: tuple[ZooBundle, ...]
    datasets: dict[str, ZooDataset]
    entries: tuple[ZooEntry, ...]

    @model_validator(mode="after")
    def _consistent(self) -> ZooIndex:
        if self.format_version != ZOO_VERSION:
            raise ValueError(f"zoo format {self.format_version}; this modhub reads {ZOO_VERSION}")
        files = {b.file for b in self.bundles}
        names = [e.name for e in self.entries]
        if len(set(names)) != len(names):
            raise ValueError(f"two entries share a name: {sorted(n for n in names if names.count(n) > 1)}")
        for e in self.entries:
            if e.bundle not in files:
                raise ValueError(f"entry {e.name} names bundle {e.bundle}, which the index does not list")
            missing = [d for d in (e.dataset, *e.datasets) if d not in self.datasets]
            if missing:
                raise ValueError(f"entry {e.name} names datasets {missing} the index does not list")
            if e.part not in e.needs:
                raise ValueError(f"entry {e.name}: its own artifact is not among what it needs")
            if self.datasets[e.dataset].dataset_digest != e.dataset_digest:
                raise ValueError(f"entry {e.name}: its dataset digest is not that of dataset {e.dataset}")
        return self

    def entry(self, name: str) -> ZooEntry:
        """The entry called ``name`` (NotFound lists the names there are)."""
        for e in self.entries:
            if e.name == name:
                return e
        raise NotFound(f"no zoo entry named {name!r}; the zoo has {', '.join(e.name for e in self.entries) or 'none'}")

    def bundle(self, file: str) -> ZooBundle:
        return next(b for b in self.bundles if b.file == file)


def index_path(zoo: str | os.PathLike[str] | None = None) -> Path:
    """The ``index.json`` of a zoo folder (default: the shipped one), or the file itself when given."""
    p = Path(zoo) if zoo is not None else SHIPPED_ZOO
    return p if p.suffix == ".json" else p / INDEX_NAME


def read_zoo(zoo: str | os.PathLike[str] | None = None) -> ZooIndex | None:
    """The zoo's index, or None when there is none (no bundle shipped yet). Reads JSON only: no torch."""
    path = index_path(zoo)
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ManifestError(f"{path} is not a modhub zoo index (not readable JSON: {exc})") from None
    if not isinstance(raw, dict) or raw.get("format") != ZOO_FORMAT:
        raise ManifestError(f"{path} is not a modhub zoo index (its format is not {ZOO_FORMAT!r})")
    try:
        return ZooIndex.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ManifestError(f"{path}: invalid zoo index at {where or 'top level'}: {first['msg']}") from None


def require_zoo(zoo: str | os.PathLike[str] | None = None) -> ZooIndex:
    """:func:`read_zoo`, refusing a missing zoo with what to do instead."""
    index = read_zoo(zoo)
    if index is None:
        raise NotFound(no_zoo_message(zoo))
    return index


def no_zoo_message(zoo: str | os.PathLike[str] | None = None) -> str:
    """The one line said when there is no zoo (the shipped one until the campaign's artifacts exist)."""
    where = index_path(zoo)
    if zoo is None:
        return (f"no pretrained zoo is shipped with this modhub yet ({where} is missing; bench/zoo/README.md has the "
                "command that builds it)")
    return f"no modhub zoo at {where.parent} ({where} is missing)"


def checked_bundle(index: ZooIndex, zoo: str | os.PathLike[str] | None, file: str) -> Path:
    """The path of one bundle of the zoo, after checking its sha256 against the index (before any import)."""
    idx = index_path(zoo)
    path = idx.parent / file
    want = index.bundle(file)
    if not path.is_file():
        raise NotFound(f"zoo bundle {path} is missing (the zoo index {idx} lists it)")
    got = file_sha256(path)
    if got != want.sha256:
        raise ArtifactCorrupt(f"zoo bundle {path} is damaged or tampered with: it hashes to {got}, the zoo index "
                              f"{idx} records {want.sha256}; nothing was imported")
    return path


# ---------------------------------------------------------------------------------------------- pulling
DatasetStatus = Literal["in hub", "made", "differs", "missing"]


@dataclass
class ZooPull:
    """What :func:`pull_entry` did: the entry's version in this hub, every version imported, the dataset's state."""

    entry: ZooEntry
    version: ArtifactVersion
    imported: list[ArtifactVersion]
    dataset: ZooDataset
    dataset_ref: str | None
    #: ``in hub`` (a dataset with the digest is here), ``made`` (remade now, same digest), ``differs`` (remade, another
    #: digest: this machine's rollouts differ), ``missing`` (not here: the line to say gives the command)
    dataset_status: DatasetStatus

    def dataset_line(self) -> str:
        ds = self.dataset
        if self.dataset_status in ("in hub", "made"):
            how = "remade now" if self.dataset_status == "made" else "in this hub"
            return f"dataset {ds.name}: {how} as {self.dataset_ref} (digest {ds.dataset_digest[:12]} matches)"
        if self.dataset_status == "differs":
            return (f"dataset {ds.name}: remade as {self.dataset_ref}, but its digest differs from the zoo's training "
                    f"data ({ds.dataset_digest[:12]}): this machine's rollouts are not bit-identical")
        how = f"remake it with `{ds.command}`" if ds.command else "it was imported, not made: import the same file"
        return f"dataset {ds.name} is not in this hub (the zoo ships no datasets): {how}; it is checked by digest"

    def to_json(self) -> dict[str, Any]:
        return {"ref": self.version.ref, "entry": self.entry.name, "imported": [v.to_json() for v in self.imported],
                "dataset": self.dataset.model_dump(mode="json"), "dataset_ref": self.dataset_ref,
                "dataset_status": self.dataset_status}


def _dataset_in(hub: Hub, ds: ZooDataset) -> ArtifactVersion | None:
    found = hub.ls("dataset", dataset_digest=ds.dataset_digest)
    exact = [v for v in found if v.manifest.dataset_digest == ds.dataset_digest]
    return exact[-1] if exact else None


def make_zoo_dataset(hub: Hub, ds: ZooDataset) -> tuple[ArtifactVersion, DatasetStatus]:
    """Remake a zoo dataset by its recipe (``data make``) unless one with its digest is here.

    Returns the version and ``in hub`` (already here), ``made`` (remade, same digest) or ``differs``
    (remade with another digest: this machine's rollouts are not bit-identical to the builder's).
    """
    have = _dataset_in(hub, ds)
    if have is not None:
        return have, "in hub"
    if ds.recipe is None or ds.command is None:
        raise NotFound(f"zoo dataset {ds.name} was imported, not made by `modhub data make`: import the same file "
                       f"(its digest is {ds.dataset_digest})")
    v = hub.make_dataset(ds.recipe, ds.make_size, ds.seed or 0)
    return v, "made" if v.manifest.dataset_digest == ds.dataset_digest else "differs"


def zoo_dataset(hub: Hub, ds: ZooDataset, *, make: bool) -> tuple[ArtifactVersion | None, DatasetStatus]:
    """The zoo's training data here: remade if ``make`` (:func:`make_zoo_dataset`), else found by digest or missing."""
    if make:
        return make_zoo_dataset(hub, ds)
    have = _dataset_in(hub, ds)
    return (have, "in hub") if have is not None else (None, "missing")


def pull_entry(hub: Hub, name: str, *, zoo: str | os.PathLike[str] | None = None,
               make_data: bool = False) -> ZooPull:
    """Import zoo entry ``name`` and every ancestor it needs except datasets into ``hub``, verified like any import.

    The bundle's sha256 is checked against the zoo index first; the entry's parts are then taken out of the
    bundle through a scratch hub (``import`` re-hashes every blob and checks every header, twice) and imported
    all or nothing. With ``make_data`` the dataset is remade first (``data make``) unless one with its digest is
    here, so the imported lineage links to it.
    """
    index = require_zoo(zoo)
    entry = index.entry(name)
    bundle = checked_bundle(index, zoo, entry.bundle)
    ds = index.datasets[entry.dataset]
    have, status = zoo_dataset(hub, ds, make=make_data)  # before the import, so its lineage links to the data
    imported = _import_parts(hub, bundle, entry.needs, f"zoo entry {entry.name}")
    version = hub.resolve(entry.part.pinned)
    return ZooPull(entry, version, imported, ds, have.ref if have else None, status)


def _import_parts(hub: Hub, bundle: Path, parts: Sequence[ZooPart], what: str) -> list[ArtifactVersion]:
    """Import exactly ``parts`` of ``bundle`` into ``hub`` (a scratch hub takes the whole bundle apart)."""
    from modhub.hub import Hub

    with tempfile.TemporaryDirectory(prefix="modhub-zoo-") as tmp:
        root = Path(tmp)
        with Hub(home=root / "hub", db_url=f"sqlite:///{(root / 'hub' / 'registry.db').as_posix()}") as scratch:
            scratch.import_bundle(bundle)
            for p in parts:
                try:
                    scratch.resolve(p.pinned)
                except NotFound:
                    raise ArtifactCorrupt(f"zoo bundle {bundle} has no {p.pinned}, which {what} needs (the bundle "
                                          "and the zoo index disagree); nothing was imported") from None
            sub = root / "parts.tar"
            scratch.export([p.pinned for p in parts], sub)
        return hub.import_bundle(sub)


# ---------------------------------------------------------------------------------------------- building
@dataclass(frozen=True)
class EntrySpec:
    """``NAME=SELECTOR`` of ``zoo build --entry``: a ref with its kind, or a query.

    Queries: ``guidance:ALGO`` (a pretrained guidance, not a diffusion run's critic) and
    ``diffusion:ALGO:MODE[:GUIDANCE_ALGO]`` (for guided modes, the recipe of its guidance, which must be
    trained on the same data), each optionally ``@DATASET`` (default: the build's ``dataset``), matched on
    that dataset, the build's ``seed`` and its name ``match``.
    """

    name: str
    selector: str

    @classmethod
    def parse(cls, text: str) -> EntrySpec:
        name, sep, selector = text.partition("=")
        if not sep or not name.strip() or not selector.strip():
            raise ConfigError(f"a zoo entry is NAME=REF or NAME=QUERY (e.g. hopper-medium-iql=guidance:iql), "
                              f"got {text!r}")
        spec = cls(validate_name(name.strip()), selector.strip())
        if not spec.selector.startswith(_QUERY_KINDS) and "/" not in spec.selector:
            raise ConfigError(f"zoo entry {spec.name}: {spec.selector!r} is neither a query (guidance:ALGO, "
                              "diffusion:ALGO:MODE[:GUIDANCE]) nor a ref with its kind (guidance/NAME:vN)")
        _ = spec.query  # a malformed query is refused here, before the hub is read
        return spec

    @property
    def query(self) -> tuple[str, ...] | None:
        """The query's fields (kind, algo[, mode[, guidance algo]]), or None for a ref."""
        if not self.selector.startswith(_QUERY_KINDS):
            return None
        parts = tuple(self.selector.split("@", 1)[0].split(":"))
        ok = (parts[0] == "guidance" and len(parts) == 2) or (parts[0] == "diffusion" and len(parts) in (3, 4))
        if not ok or not all(parts):
            raise ConfigError(f"zoo entry {self.name}: bad query {self.selector!r}; expected guidance:ALGO or "
                              "diffusion:ALGO:MODE[:GUIDANCE_ALGO], optionally @DATASET (e.g. "
                              "diffusion:dql:gfdt:iql@hopper-medium)")
        return parts

    @property
    def dataset(self) -> str | None:
        """The ``@DATASET`` of a query (None: the build's default)."""
        if self.query is None or "@" not in self.selector:
            return None
        return self.selector.split("@", 1)[1] or None

    @property
    def kind(self) -> str:
        q = self.query
        return q[0] if q is not None else self.selector.split("/", 1)[0]


@dataclass
class ZooBuild:
    """What :func:`build_zoo` wrote (``files``, the index last) and the bundles it kept byte for byte (``kept``)."""

    index: ZooIndex
    out: Path
    files: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "files": [str(f) for f in self.files], "kept": [str(f) for f in self.kept],
                **self.index.model_dump(mode="json")}


def _training_mode(v: ArtifactVersion) -> str | None:
    mode = v.manifest.training.get("mode")
    return str(mode) if isinstance(mode, str) else None


def _guided_by(hub: Hub, v: ArtifactVersion) -> list[ArtifactVersion]:
    """The live guidance versions ``v`` was trained with (its ``guided_by`` parents)."""
    out = []
    for e in hub.show(v.pinned_ref).parents:
        if e.relation == "guided_by" and e.parent_in_hub and e.parent_status == "ready":
            out.append(hub.resolve(f"{e.parent_ref}@sha256:{e.parent_sha256}"))
    return out


def _newest_per_name(found: Sequence[ArtifactVersion]) -> list[ArtifactVersion]:
    """Of several versions of one name (a rerun), the newest: what ``latest`` means."""
    last: dict[tuple[str, str], ArtifactVersion] = {}
    for v in sorted(found, key=lambda v: v.version):
        last[(v.kind, v.name)] = v
    return list(last.values())


def _candidates(hub: Hub, spec: EntrySpec, digest: str | None, seed: int, match: str | None) -> list[ArtifactVersion]:
    """The live versions a query matches (a ref: the version it names)."""
    q = spec.query
    if q is None:
        v = hub.resolve(spec.selector)
        if v.kind not in ENTRY_KINDS:
            raise ConfigError(f"zoo entry {spec.name}: {v.ref} is a {v.kind}; a zoo entry is a guidance or a "
                              "diffusion artifact (the demo composes policies from them)")
        return [v]
    if digest is None:
        raise ConfigError(f"zoo entry {spec.name} is a query ({spec.selector}): say whose data it was trained on with "
                          "--dataset NAME or QUERY@NAME")
    kind, algo = q[0], q[1]
    found = [v for v in hub.ls(kind, dataset_digest=digest)
             if v.manifest.dataset_digest == digest and v.manifest.seed == seed and (match is None or
                                                                                   fnmatch.fnmatchcase(v.name, match))]
    if kind == "guidance":
        # a pretrained guidance (its recipe's algo); a diffusion run's critic records the run's mode
        found = [v for v in found if v.manifest.algo == algo and _training_mode(v) is None]
    else:
        found = [v for v in found if v.manifest.algo == algo and _training_mode(v) == q[2]]
        # in distribution only: a model trained with guidance from other data is a cross-dataset cell
        pretrained = {v.sha256: [g for g in _guided_by(hub, v) if _training_mode(g) is None] for v in found}
        found = [v for v in found if all(g.manifest.dataset_digest == digest for g in pretrained[v.sha256])]
        if len(q) == 4:
            found = [v for v in found if any(g.manifest.algo == q[3] for g in pretrained[v.sha256])]
    return _newest_per_name(found)


def _listing(vs: Sequence[ArtifactVersion]) -> str:
    names = [v.ref for v in vs[:_MAX_LISTED]]
    return ", ".join(names) + (f" and {len(vs) - _MAX_LISTED} more" if len(vs) > _MAX_LISTED else "")


def _best(records: Sequence[EvalRecord]) -> EvalRecord | None:
    """The best-documented stored evaluation: most episodes, then the newest."""
    return max(records, key=lambda r: (r.episodes, r.created_at)) if records else None


def _one(spec: EntrySpec, found: list[ArtifactVersion], scored: list[ArtifactVersion], why: str) -> ArtifactVersion:
    """The single candidate left, or an error that says what matched and how to narrow it."""
    if len(scored) == 1:
        return scored[0]
    if len(scored) > 1:
        raise AmbiguousRef(f"zoo entry {spec.name} ({spec.selector}) matches {len(scored)} evaluated artifacts: "
                           f"{_listing(scored)}; narrow it with --match GLOB or give the ref")
    if not found:
        raise NotFound(f"zoo entry {spec.name}: nothing in the hub matches {spec.selector}")
    raise NotFound(f"zoo entry {spec.name} ({spec.selector}): {_listing(found)} {why}; the zoo ships only artifacts "
                   "with a stored score (evaluate it first: `modhub eval REF --episodes 20`)")


def _needs(hub: Hub, v: ArtifactVersion) -> tuple[list[ArtifactVersion], list[ArtifactVersion]]:
    """(every ancestor of ``v`` except datasets, parents first and ``v`` last; the datasets they were trained on).

    The walk stops at datasets (they are remade, not shipped, and their own lineage, the behaviour
    policy, comes back with them). Any other ancestor must be live in the hub: an entry whose
    lineage is incomplete is refused.
    """
    order: list[ArtifactVersion] = []
    datasets: dict[str, ArtifactVersion] = {}
    seen: set[str] = set()

    def visit(x: ArtifactVersion) -> None:
        if x.sha256 + x.kind + x.name in seen:
            return
        seen.add(x.sha256 + x.kind + x.name)
        for e in hub.show(x.pinned_ref).parents:
            if e.parent_ref.startswith("dataset/"):
                data = _dataset_parent(hub, x, e)
                datasets.setdefault(data.sha256, data)
                continue
            if not e.parent_in_hub or e.parent_status != "ready":
                raise NotFound(f"{x.ref}: its {e.relation} parent {e.parent_ref} is not live in this hub; the zoo "
                               "cannot ship an artifact whose lineage is incomplete")
            parent = hub.resolve(f"{e.parent_ref}@sha256:{e.parent_sha256}")
            if parent.kind == "dataset":
                datasets.setdefault(parent.sha256, parent)
                continue
            visit(parent)
        order.append(x)

    visit(v)
    return order, list(datasets.values())


def _trained_on(hub: Hub, v: ArtifactVersion) -> ArtifactVersion:
    edges = [e for e in hub.show(v.pinned_ref).parents if e.relation == "trained_on"]
    if not edges:
        raise ManifestError(f"{v.ref} records no trained_on dataset: a zoo entry must say which data it learned from")
    return _dataset_parent(hub, v, edges[0])


def _dataset_parent(hub: Hub, child: ArtifactVersion, edge: Any) -> ArtifactVersion:
    """The dataset ``child`` was trained on: its lineage parent, else this hub's dataset of the same content digest.

    Why the fallback: the zoo ships no data and records them by content digest (what ``data make`` reproduces);
    the artifact's sha256 also covers metadata such as the code version that made it, so a hub whose data were
    remade (or one that pulled zoo entries and then made the data) holds the same data under another sha256.
    """
    if edge.parent_in_hub and edge.parent_status == "ready":
        return hub.resolve(f"{edge.parent_ref}@sha256:{edge.parent_sha256}")
    digest = child.manifest.dataset_digest
    same = hub.ls("dataset", dataset_digest=digest, latest_only=False) if digest else []
    own = edge.parent_ref.split("/", 1)[-1].rsplit(":", 1)[0]
    same.sort(key=lambda d: (d.name != own, d.name, -d.version))  # the lineage's own name first, newest version
    if not same:
        raise NotFound(f"{child.ref}: the dataset it was trained on ({edge.parent_ref}) is not in this hub, nor any "
                       f"dataset of its content digest {(digest or '?')[:12]}, so its remake command cannot be "
                       "recorded")
    return same[0]


def _dataset_record(hub: Hub, v: ArtifactVersion) -> ZooDataset:
    from modhub.behaviour.collect import DEFAULT_SIZE
    from modhub.hub.data import made_dataset_name

    info = hub.dataset_info(v.pinned_ref)
    recipe = info.recipe if info.behaviour_policy is not None else None
    seed = info.seed if info.seed is not None else 0
    make_size: int | None = None
    command = None
    if recipe is not None:
        if made_dataset_name(recipe, None, seed) != v.name:
            make_size = info.size
        elif "replay" not in recipe and info.size != DEFAULT_SIZE:
            recipe = None  # renamed: ``data make`` of this name makes another size (medium-replay: its whole buffer)
        if recipe is not None and made_dataset_name(recipe, make_size, seed) == v.name:
            args = ["modhub", "data", "make", recipe, *(["--size", str(make_size)] if make_size else []),
                    *(["--seed", str(seed)] if seed else [])]
            command = shlex.join(args)
        else:  # stored under another name than data make gives: its recipe cannot remake this artifact name
            recipe = None
    score = info.normalized_score.get("mean") if info.normalized_score else None
    return ZooDataset(name=v.name, dataset_digest=info.digest, sha256=v.sha256, env_id=info.env_id, size=info.size,
                      episodes=info.episodes, normalized_score=score, recipe=recipe, make_size=make_size,
                      seed=info.seed, command=command)


def _width(hidden: Any) -> int | None:
    """The width of a recipe's hidden layers when they are all one width (what ``--hidden`` sets)."""
    if isinstance(hidden, list) and hidden and all(isinstance(h, int) and h == hidden[0] for h in hidden):
        return int(hidden[0])
    return None


def retrain_command(v: ArtifactVersion, dataset: str, guidance: Sequence[ArtifactVersion]) -> str:
    """The ``modhub train*`` command that retrains ``v`` from its dataset (and its pretrained guidance).

    Built from what the manifest records: algo, mode, steps, seed, batch, width, T, warm-up, conventions,
    precision, backup, learning curve. The full recipe is in the manifest; this is the command that gives it,
    at the artifact's ``code_version``. A member of a stacked run (``details.members``) is retrained as its
    single-seed run: the same recipe, seed and guidance, whose every step matches the member's within float
    reduction order (``tests/test_training_members.py``), so the same model up to that, not bit for bit.
    """
    m = v.manifest
    t = m.training
    loop = t.get("loop") or {}
    recipe = t.get("recipe") or {}
    common: list[str] = ["--dataset", dataset, "--steps", str(loop.get("steps")), "--seed", str(m.seed or 0)]
    if v.kind == "guidance":
        width = _width((recipe.get("critic") or {}).get("hidden"))
        args = ["modhub", "train-guidance", "--algo", str(m.algo), *common,
                "--batch-size", str(loop.get("batch_size"))]
        if (recipe.get("training") or {}).get("max_q_backup"):  # recorded only by critics that offer it
            args += ["--backup", "max-q"]
    else:
        mode = _training_mode(v) or "joint"
        width = _width(((recipe.get("actor") or {}).get("denoiser") or {}).get("hidden"))
        head = ["modhub", "train", "--algo", str(m.algo)] if mode == "joint" else \
            ["modhub", "train-diffusion", "--algo", str(m.algo), "--mode", mode]
        args = [*head, *common, "--batch-size", str(recipe.get("batch_size") or loop.get("batch_size"))]
        pretrained = [g for g in guidance if _training_mode(g) is None]
        if pretrained:
            g = pretrained[0]  # by name and bytes: its version number is local to each hub
            args += ["--guidance", f"{g.kind}/{g.name}@sha256:{g.sha256}"]
        schedule = t.get("schedule") or {}
        if isinstance(schedule.get("steps"), int):
            args += ["--diffusion-steps", str(schedule["steps"])]
        warmup = t.get("warmup_steps")
        if isinstance(warmup, int) and warmup:
            args += ["--warmup", str(warmup)]
        evals = m.details.get("evals")
        if loop.get("eval_every") and isinstance(evals, dict) and isinstance(evals.get("episodes"), int):
            args += ["--eval-every", str(loop["eval_every"]), "--eval-episodes", str(evals["episodes"])]
    if width is not None:
        args += ["--hidden", str(width)]
    if t.get("conventions") not in (None, "original"):
        args += ["--conventions", str(t["conventions"])]
    if loop.get("precision") not in (None, "fp32"):
        args += ["--precision", str(loop["precision"])]
    return shlex.join(args)


def build_zoo(source: Hub, entries: Sequence[str | EntrySpec], out: str | os.PathLike[str], *,
              dataset: str | None = None, seed: int = 0, match: str | None = None,
              command: str | None = None) -> ZooBuild:
    """Write a zoo (one bundle per training dataset, and ``index.json``) from the artifacts of ``source``.

    Each entry is ``NAME=SELECTOR`` (:class:`EntrySpec`). A diffusion entry is scored by its stored
    evaluation with its own guidance; a guidance entry by the evaluation of the first diffusion entry it
    guided (else the best-documented stored evaluation it took part in). An artifact without a stored
    evaluation is refused, as is one whose lineage (datasets aside) is not all in ``source``. Bundle
    files of a previous index in ``out`` that the new one does not list are removed.
    """
    from modhub.hub.data import dataset_ref

    specs = [e if isinstance(e, EntrySpec) else EntrySpec.parse(e) for e in entries]
    if not specs:
        raise ConfigError("a zoo needs at least one --entry NAME=SELECTOR")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"two zoo entries share a name: {sorted({n for n in names if names.count(n) > 1})}")
    digests: dict[str, str | None] = {}

    def digest_of(spec: EntrySpec) -> str | None:
        name = spec.dataset or dataset
        if name is None:
            return None
        if name not in digests:
            digests[name] = source.resolve(dataset_ref(name)).manifest.dataset_digest
        return digests[name]

    chosen: dict[str, tuple[ArtifactVersion, EvalRecord, str]] = {}
    for spec in [s for s in specs if s.kind == "diffusion"]:
        found = _candidates(source, spec, digest_of(spec), seed, match)
        evals = {v.sha256: _best(source.eval_ls(v.pinned_ref)) for v in found}
        scored = [v for v in found if evals[v.sha256] is not None]
        v = _one(spec, found, scored, "has no stored evaluation with its own guidance")
        rec = evals[v.sha256]
        assert rec is not None
        chosen[spec.name] = (v, rec, "itself")
    for spec in [s for s in specs if s.kind != "diffusion"]:
        found = _candidates(source, spec, digest_of(spec), seed, match)
        scorer: dict[str, tuple[EvalRecord, str]] = {}
        for v in found:
            for name, (d, rec, _) in chosen.items():
                if any(g.sha256 == v.sha256 for g in _guided_by(source, d)):
                    scorer[v.sha256] = (rec, f"zoo entry {name}")
                    break
        guiding = [v for v in found if v.sha256 in scorer]
        if not guiding:  # guides no entry: any stored evaluation it took part in
            for v in found:
                best = _best(source.eval_ls(guidance=v.pinned_ref))
                if best is not None:
                    scorer[v.sha256] = (best, f"stored evaluation {best.eval_key[:12]}")
            guiding = [v for v in found if v.sha256 in scorer]
        v = _one(spec, found, guiding, "has no stored evaluation of a policy it guided")
        rec, by = scorer[v.sha256]
        chosen[spec.name] = (v, rec, by)
    return _write_zoo(source, specs, chosen, Path(out), command)


def _write_zoo(source: Hub, specs: Sequence[EntrySpec], chosen: dict[str, tuple[ArtifactVersion, EvalRecord, str]],
               out: Path, command: str | None) -> ZooBuild:
    datasets: dict[str, ZooDataset] = {}
    groups: dict[str, list[ArtifactVersion]] = {}
    entries: list[dict[str, Any]] = []
    for spec in specs:  # the order given
        v, rec, by = chosen[spec.name]
        needs, trained = _needs(source, v)
        for d in trained:
            if d.name in datasets and datasets[d.name].sha256 != d.sha256:
                raise ConfigError(f"the zoo's entries were trained on two different datasets named {d.name} "
                                  f"({datasets[d.name].sha256[:12]} and {d.sha256[:12]}); build one zoo per dataset")
            datasets.setdefault(d.name, _dataset_record(source, d))
        own = _trained_on(source, v)
        group = groups.setdefault(own.name, [])
        group += [n for n in needs if n.pinned_ref not in {g.pinned_ref for g in group}]
        guidance = _guided_by(source, v) if v.kind == "diffusion" else []
        entries.append({
            "name": spec.name, "kind": v.kind, "algo": v.manifest.algo,
            "mode": _training_mode(v) if v.kind == "diffusion" else None,
            "guidance": tuple(str(g.manifest.algo) for g in guidance if _training_mode(g) is None),
            "part": ZooPart.of(v), "needs": tuple(ZooPart.of(n) for n in needs), "bundle": f"{own.name}.tar",
            "dataset": own.name, "dataset_digest": own.manifest.dataset_digest,
            "datasets": tuple(sorted({d.name for d in trained})),
            "score": ZooScore.of(rec, by), "steps": (v.manifest.training.get("loop") or {}).get("steps"),
            "seed": v.manifest.seed, "command": retrain_command(v, own.name, guidance),
            "code_version": v.manifest.code_version})
    out.mkdir(parents=True, exist_ok=True)
    try:
        previous = read_zoo(out)
    except ManifestError:
        previous = None  # a damaged index is replaced, not read
    files: list[Path] = []
    kept: list[Path] = []
    bundles: list[ZooBundle] = []
    with tempfile.TemporaryDirectory(prefix=".zoo-build-", dir=out) as stage:
        staged = []
        for name, versions in groups.items():  # every bundle written before any replaces the old ones
            path = Path(stage) / f"{name}.tar"
            source.export([v.pinned_ref for v in versions], path)
            same = _unchanged(previous, out, path)
            if same is not None:
                kept.append(out / path.name)
                bundles.append(same)
            else:
                staged.append(path)
                bundles.append(ZooBundle(file=path.name, sha256=file_sha256(path), size=path.stat().st_size,
                                         dataset=name))
        for path in staged:
            os.replace(path, out / path.name)
            files.append(out / path.name)
    index = ZooIndex(created_at=datetime.now(UTC).isoformat(timespec="seconds"), code_version=code_version(),
                     command=command or "modhub.hub.zoo.build_zoo", bundles=tuple(bundles), datasets=datasets,
                     entries=tuple(ZooEntry.model_validate(e) for e in entries))
    target = index_path(out)
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial")
    partial.write_text(json.dumps(index.model_dump(mode="json"), indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(partial, target)
    files.append(target)
    if previous is not None:
        for b in previous.bundles:
            if b.file not in {x.file for x in bundles}:
                (out / b.file).unlink(missing_ok=True)
    return ZooBuild(index=index, out=out, files=files, kept=kept)


def _unchanged(previous: ZooIndex | None, out: Path, staged: Path) -> ZooBundle | None:
    """The previous index's record of the bundle in ``out``, if that file carries exactly what ``staged`` does.

    Why keep it: an export records when and by which code it was made, so re-exporting the same
    artifacts gives new bytes, and every zoo rebuild (a score corrected, an entry added to another
    bundle) would add megabytes of identical weights to git history. The old file is kept only when
    its sha256 is the one the previous index recorded and its entries (rows, manifests, lineage) equal
    the new export's.
    """
    old = out / staged.name
    listed = [b for b in previous.bundles if b.file == staged.name] if previous is not None else []
    if not listed or not old.is_file() or file_sha256(old) != listed[0].sha256:
        return None
    try:
        before = bundle_artifacts(old)
    except ModhubError:
        return None

    def key(e: dict[str, Any]) -> str:
        return json.dumps(e, sort_keys=True)

    return listed[0] if sorted(map(key, before)) == sorted(map(key, bundle_artifacts(staged))) else None


# ---------------------------------------------------------------------------------------------- the demo
@dataclass
class ScoreRow:
    """One line of a demo's score table (``modhub quickstart``): a policy, how it was made, its score."""

    policy: str
    how: str
    ref: str
    normalized_score: float | None
    normalized_ci95: tuple[float, float] | None
    return_mean: float


@dataclass
class ZooRow(ScoreRow):
    """A policy made of zoo parts, scored now, beside the score the zoo records."""

    episodes: int = 0
    recorded: ZooScore | None = None


@dataclass
class ZooDemo:
    """The zoo half of ``modhub quickstart``."""

    zoo: str
    dataset: ZooDataset
    #: the training data in this hub (None: not here and not remade; ``dataset_score`` is then the zoo's record)
    dataset_ref: str | None
    dataset_score: float | None
    dataset_status: DatasetStatus = "missing"
    rows: list[ZooRow] = field(default_factory=list)
    refs: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def dataset_matches(self) -> bool | None:
        """Whether the data in this hub have the zoo's digest (None: no data here)."""
        return None if self.dataset_status == "missing" else self.dataset_status != "differs"

    def to_json(self) -> dict[str, Any]:
        return {"zoo": self.zoo, "dataset": self.dataset.model_dump(mode="json"), "dataset_ref": self.dataset_ref,
                "dataset_matches": self.dataset_matches, "dataset_score": self.dataset_score,
                "dataset_status": self.dataset_status, "refs": self.refs,
                "notes": self.notes, "seconds": self.seconds,
                "scores": [{**{k: v for k, v in r.__dict__.items() if k != "recorded"},
                            "recorded": r.recorded.model_dump(mode="json") if r.recorded else None}
                           for r in self.rows]}


def _pick(index: ZooIndex, dataset: str, kind: str, algo: str, mode: str | None = None) -> list[ZooEntry]:
    return [e for e in index.entries if e.dataset == dataset and e.kind == kind and e.algo == algo
            and (mode is None or e.mode == mode)]


def run_zoo_demo(hub: Hub, *, zoo: str | os.PathLike[str] | None = None, episodes: int = 5, seed: int = 0,
                 make_data: bool = False, say: Callable[[str], None] = lambda _msg: None) -> ZooDemo | None:
    """Pull the zoo's DQL parts, compose the swap, evaluate; None without a zoo.

    Rows: each DQL GFDT model with its frozen guidance, the DQL joint model with its own critic, the swap
    (a pretrained guidance steering the joint model's diffusion part by the joint model's own selection rule),
    and, when the zoo has a DQL BC model, that model alone and with a frozen guidance at inference only (GAI,
    the TD entry first: the guidance is reused by a model that never trained with it), each
    rolled out for ``episodes`` episodes now and shown beside the data's own score and the score the zoo records, when
    that score is the same rollout (parts and rule: its composition key; a guidance is scored by what it guided).
    The swapped guidance is the IQL entry (another recipe than the joint critic: the paper's cross-algorithm
    swap), else the stage-1 TD entry, so that a partial zoo, shipped while the campaign trains IQL, still swaps.

    The training data are used when this hub holds them (by digest); ``make_data`` remakes them otherwise.
    By default they are not remade: the policies do not need them (their normalisation is in their own
    manifests), and rolling out a D4RL-size dataset takes minutes, most of a new user's first run; the
    data's own score is then the one the zoo recorded when it was built.
    """
    index = read_zoo(zoo)
    if index is None:
        return None
    t0 = time.perf_counter()
    joints = [e for d in index.datasets for e in _pick(index, d, "diffusion", "dql", "joint")]
    if not joints:
        raise NotFound(f"the zoo at {index_path(zoo).parent} has no DQL joint entry for the demo to compose with")
    joint = joints[0]
    ds = index.datasets[joint.dataset]
    gfdts = _pick(index, ds.name, "diffusion", "dql", "gfdt")
    guide = next(iter(_pick(index, ds.name, "guidance", "iql") or _pick(index, ds.name, "guidance", "td")), None)
    bcs = _pick(index, ds.name, "diffusion", "dql", "bc")
    # GAI's guidance: the stage-1 TD critic first (the one GFDT trains on), else the IQL entry
    gai_guide = next(iter(_pick(index, ds.name, "guidance", "td") or _pick(index, ds.name, "guidance", "iql")),
                     None) if bcs else None
    say(f"   dataset {ds.name}: {ds.size} transitions (the zoo ships no data; `{ds.command}` remakes it)")
    have, status = zoo_dataset(hub, ds, make=make_data)
    demo = ZooDemo(zoo=str(index_path(zoo).parent), dataset=ds, dataset_ref=have.ref if have else None,
                   dataset_score=ds.normalized_score, dataset_status=status)
    note: str | None = None
    if have is None:
        how = f"`{ds.command}` or --zoo-make-data remakes it" if ds.command else "it was imported: import the same file"
        note = (f"{ds.name} is not in this hub and was not remade (the policies do not need it; {how}): the data "
                "score shown is the one the zoo recorded")
    else:
        info = hub.dataset_info(have.ref)
        demo.dataset_score = info.normalized_score.get("mean") if info.normalized_score else None
        if status == "differs":
            note = (f"the remade {have.ref} differs from the zoo's training data (digest "
                    f"{have.manifest.dataset_digest} vs {ds.dataset_digest}): this machine's rollouts are not "
                    f"bit-identical; the data score shown is the remade data's (the zoo records {ds.normalized_score})")
        else:
            say(f"   {have.ref}: digest {ds.dataset_digest[:12]} matches the zoo's training data")
    if note is not None:
        demo.notes.append(note)
        say(f"   note: {note}")
    pulls = {e.name: e for e in [*gfdts, joint, *([guide] if guide else []), *bcs, *([gai_guide] if gai_guide else [])]}
    for e in pulls.values():
        pulled = pull_entry(hub, e.name, zoo=zoo)
        demo.refs[e.name] = pulled.version.ref
        say(f"   pulled {e.name}: {pulled.version.ref}")
    plans: list[tuple[str, str, str, ZooScore | None]] = []
    for g in gfdts:
        recipe = "+".join(g.guidance).upper() or "?"
        plans.append((f"DQL GFDT ({recipe} guidance)", "frozen pretrained guidance, own rule", demo.refs[g.name],
                      g.score))
    plans.append(("DQL joint", "own critic (the published baseline)", demo.refs[joint.name], joint.score))
    if guide is not None:
        jv = hub.resolve(demo.refs[joint.name])
        settings = hub.native_settings(jv.ref)
        try:
            swapped = hub.compose(demo.refs[guide.name], jv.ref, settings=settings)
        except IncompatibleComposition as exc:
            demo.notes.append(f"the swap was refused: {exc}")
            say(f"   the swap was refused: {exc}")
        else:
            demo.refs["swapped"] = swapped.ref
            say(f"   composed {swapped.ref} ({settings.mode}, the joint model's own rule)")
            recipe = (guide.algo or "?").upper()
            plans.append((f"{recipe} + DQL-joint diffusion", "swapped guidance, the joint model's rule", swapped.ref,
                          guide.score))
    for b in bcs:  # GAI: a plain BC diffusion, then the same model steered at inference only by a frozen guidance
        plans.append(("DQL BC", "no guidance (one sample per state)", demo.refs[b.name], b.score))
        if gai_guide is None:
            continue
        settings = hub.native_settings(demo.refs[b.name])  # a bc model's own rule with a guidance: its recipe's
        try:
            gai = hub.compose(demo.refs[gai_guide.name], demo.refs[b.name], settings=settings)
        except IncompatibleComposition as exc:
            demo.notes.append(f"GAI was refused: {exc}")
            say(f"   GAI was refused: {exc}")
            continue
        demo.refs["gai"] = gai.ref
        say(f"   composed {gai.ref} ({settings.mode}, DQL's rule: guidance at inference only)")
        plans.append((f"DQL BC + {(gai_guide.algo or '?').upper()} guidance (GAI)",
                      "frozen guidance at inference only, DQL's rule", gai.ref, gai_guide.score))
    say(f"   evaluate in {ds.env_id}, {episodes} episodes each from fixed seeds")
    for label, how, ref, recorded in plans:
        rec = hub.evaluate(ref, episodes=episodes, seed=seed, num_envs=episodes)
        if recorded is not None and recorded.composition_key not in (None, rec.composition_key):
            recorded = None  # the zoo's score is another rollout's (a guidance scored by the model it guided)
        demo.rows.append(ZooRow(policy=label, how=how, ref=ref, normalized_score=rec.normalized_score,
                                normalized_ci95=rec.normalized_ci95, return_mean=rec.return_mean,
                                episodes=rec.episodes, recorded=recorded))
        score = f"{rec.normalized_score:.1f}" if rec.normalized_score is not None else f"return {rec.return_mean:.1f}"
        say(f"   {label}: {score}")
    demo.seconds = time.perf_counter() - t0
    return demo

