"""Datasets through the hub: register, load, make (D4RL recipes), import files, summarise.

Why in the hub: :mod:`modhub.data` knows datasets and files, :mod:`modhub.behaviour.collect` knows
how to roll out behaviour policies, the registry knows versions; none knows the others. This
mixin joins them with one rule for every way a dataset arrives (made, imported, handed in):

- everything is built and validated in memory first (arrays, digest, sketch, normalisation),
  and only then pushed, so a bad file or a failed rollout registers nothing;
- each dataset gets a ``normstats/<name>-zscore`` artifact (z-scored observations, raw rewards,
  the dataset's action box: :meth:`NormStats.compute`'s defaults) with a ``computed_from`` edge to
  it. It is content-addressed, so two datasets holding the same data share one normstats sha256,
  and a critic trained with those conventions on that data records the same digest;
- a dataset made by rolling out a policy has a ``generated_by`` edge to that policy, itself a
  ``policy`` artifact (see :meth:`DataHubMixin.make_dataset`).

Names: a bare name in a ref given here means the ``dataset`` kind (a dataset ``hopper-medium``
and its policy ``hopper-medium-behaviour`` never clash, and the normstats has its own suffix).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict

from modhub.artifacts import Architecture, Artifact, ArtifactHeader, Manifest, read_safetensors
from modhub.data.dataset import OfflineDataset
from modhub.data.scores import normalized_score
from modhub.errors import ConfigError, InvalidRef, ManifestError, NotFound
from modhub.registry import ArtifactDetails, ArtifactVersion, Earlier, LineageSpec, NewVersion, Ref
from modhub.registry.refs import NAME_RE, parse_ref, validate_name

if TYPE_CHECKING:
    from modhub.data.sketch import DatasetSketch
    from modhub.registry import LineageEntry

#: suffix of the default normalisation artifact of dataset NAME: ``normstats/NAME-zscore``
NORMSTATS_SUFFIX = "-zscore"
#: ``details.role`` of a policy artifact that is a dataset's behaviour policy (not a composed policy)
BEHAVIOUR_ROLE = "behaviour"
#: architecture name of a uniform-random behaviour policy (its only tensors are the action box)
UNIFORM_ARCHITECTURE = "modhub.uniform-random/1"
_MAX_BASE = 100 - len(NORMSTATS_SUFFIX)
#: collect's metadata keys that measure the run, not the data
_VOLATILE_METADATA = ("rollout_wall_s",)


class _HubCore(Protocol):
    """The part of :class:`modhub.hub.Hub` this mixin builds on."""

    def resolve(self, ref: str | Ref) -> ArtifactVersion: ...

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact: ...

    def load_header(self, ref: str | Ref) -> ArtifactHeader: ...

    def show(self, ref: str | Ref) -> ArtifactDetails: ...

    def ls(self, kind: str | None = None, **filters: Any) -> list[ArtifactVersion]: ...

    def push(self, kind: str, name: str, source: Any, *, manifest: Any = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None) -> ArtifactVersion: ...

    def push_many(self, items: Sequence[NewVersion]) -> list[ArtifactVersion]: ...


if TYPE_CHECKING:
    _Base = _HubCore
else:
    _Base = object


class DatasetInfo(BaseModel):
    """What ``modhub data show`` / ``data ls`` report about one dataset version.

    Read from the artifact's header (the return summary is computed from the arrays when the
    artifact is written, and the file is re-hashed on :meth:`DataHubMixin.dataset_info`), so no
    arrays are loaded. ``normalized_score`` is D4RL's ``100 * (R - random) / (expert - random)``
    of the behaviour data's episode returns (mean, min, max), ``None`` for an env without D4RL
    reference scores.
    """

    model_config = ConfigDict(frozen=True)

    ref: str
    sha256: str
    digest: str
    env_id: str
    obs_dim: int
    act_dim: int
    size: int
    episodes: int
    tail_length: int
    terminals: int
    timeouts: int
    return_mean: float | None
    return_std: float | None
    return_min: float | None
    return_max: float | None
    length_mean: float | None
    normalized_score: dict[str, float] | None
    action_low: tuple[float, ...] | None
    action_high: tuple[float, ...] | None
    recipe: str | None = None
    seed: int | None = None
    behaviour_policy: dict[str, Any] | None = None
    source: dict[str, Any] | None = None
    generated_by: tuple[str, ...] = ()
    normstats: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def dataset_ref(ref: str | Ref) -> Ref:
    """``ref`` as a dataset ref: a bare name means the dataset kind; another kind is refused."""
    r = parse_ref(ref) if isinstance(ref, str) else ref
    if r.kind is None:
        return dataclasses.replace(r, kind="dataset")
    if r.kind != "dataset":
        raise InvalidRef(f"expected a dataset ref, got {r.kind}/{r.name}")
    return r


def default_import_name(path: str | os.PathLike[str]) -> str:
    """A valid artifact name from a file or folder name: ``Hopper_Medium-v2.hdf5`` -> ``hopper_medium-v2``."""
    stem = Path(path).name
    for suffix in (".hdf5", ".h5", ".npz"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
    name = re.sub(r"[^a-z0-9._-]+", "-", stem.lower()).strip("-._")[:_MAX_BASE]
    if not name or not NAME_RE.fullmatch(name):
        raise InvalidRef(f"cannot derive an artifact name from {Path(path).name!r}; pass name=")
    return name


def _recipe_version(name: str) -> int:
    """The version of the recipe that makes ``name`` now (data made by an older one is made again)."""
    from modhub.behaviour import data_recipe

    return int(data_recipe(name).RECIPE_VERSION)


def _policy_files(identity: Any) -> list[tuple[str, str]]:
    """Every (file, sha256) a dataset's ``behaviour_policy`` record names, nested parts included."""
    found: list[tuple[str, str]] = []
    if isinstance(identity, Mapping):
        for file_key, sha_key in (("file", "sha256"), ("actions_file", "actions_sha256")):
            if isinstance(identity.get(file_key), str) and isinstance(identity.get(sha_key), str):
                found.append((identity[file_key], identity[sha_key]))
        for value in identity.values():
            found += _policy_files(value)
    elif isinstance(identity, list):
        for value in identity:
            found += _policy_files(value)
    return found


def made_dataset_name(name: str, size: int | None, seed: int) -> str:
    """The artifact name of ``data make NAME``: the D4RL name, plus ``-nSIZE`` / ``-seedS`` when not default.

    A 2000-transition quick set is not a revision of the 1M one, so it must not become
    ``hopper-medium:latest``; the defaults (D4RL size, seed 0) keep the plain name.
    """
    from modhub.behaviour.collect import DEFAULT_SIZE

    out = name
    if size is not None and size != DEFAULT_SIZE:
        out += f"-n{size}"
    if seed != 0:
        out += f"-seed{seed}"
    return out


def _env_box(dataset: OfflineDataset) -> OfflineDataset:
    """Record the environment's action box at the top of the metadata when it is only in the EnvSpec.

    ``dataset_to_artifact`` and training both read ``metadata.action_low/high`` (else the data's
    range): a collected dataset records its box under ``metadata.env``, and its actions rarely
    touch the bounds, so without this the artifact would claim a box narrower than the env's.
    """
    md = dict(dataset.metadata)
    env = md.get("env")
    if "action_low" in md or not isinstance(env, Mapping):
        return dataset
    low, high = env.get("action_low"), env.get("action_high")
    if not (isinstance(low, list) and isinstance(high, list) and len(low) == len(high) == dataset.act_dim):
        return dataset
    box = {"action_low": [float(x) for x in low], "action_high": [float(x) for x in high]}
    return dataset.replace(metadata=md | box)


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


class DataHubMixin(_Base):
    """Datasets on :class:`modhub.hub.Hub`.

    ``add_dataset``, ``load_dataset``, ``load_sketch``, ``make_dataset``, ``import_dataset`` and
    ``dataset_info``.
    """

    # ------------------------------------------------------------------ registering
    def add_dataset(self, dataset: OfflineDataset, name: str, *, lineage: Iterable[LineageSpec] = (),
                    alias: str | None = None, behaviour: bool = True,
                    assets_dir: str | os.PathLike[str] | None = None) -> ArtifactVersion:
        """Push ``dataset`` as ``dataset/NAME`` and its default normalisation as ``normstats/NAME-zscore``.

        Both artifacts are built (digest, sketch, statistics) before either is pushed, and both
        rows (with the ``computed_from`` edge between them) are written in one transaction, so a
        failure never leaves a dataset without its normstats. With
        ``behaviour`` (default), a behaviour policy recorded in the metadata by
        :mod:`modhub.behaviour.collect` is registered as a ``policy`` artifact and linked with
        ``generated_by``; its file is looked up in ``assets_dir`` (default: the shipped assets).
        Identical content returns the existing versions (``existed``), missing edges added.
        """
        if not isinstance(dataset, OfflineDataset):
            raise ConfigError(f"add_dataset takes an OfflineDataset, got {type(dataset).__name__}")
        # torch (codecs, normstats): imported by the commands that build or read arrays, not by `ls`
        from modhub.artifacts.codecs import dataset_to_artifact, normstats_to_artifact
        from modhub.data.normstats import NormStats

        validate_name(name)
        if len(name) > _MAX_BASE:
            raise InvalidRef(f"dataset name {name!r} is too long: at most {_MAX_BASE} characters, so that its "
                             f"normstats can be named {name[:8]}...{NORMSTATS_SUFFIX}")
        dataset = _env_box(dataset)
        tensors, manifest = dataset_to_artifact(dataset)
        stats = NormStats.compute(dataset, action_low=manifest.action_low, action_high=manifest.action_high)
        n_source = normstats_to_artifact(stats, env_id=dataset.env_id, dataset_digest=dataset.digest())
        edges = list(lineage)
        if behaviour:
            edges += self._behaviour_edges(dataset, assets_dir)
        n_tensors, n_manifest = n_source
        version, _ = self.push_many([
            NewVersion(kind="dataset", name=name, tensors=tensors, manifest=manifest, lineage=tuple(edges),
                       alias=alias),
            NewVersion(kind="normstats", name=name + NORMSTATS_SUFFIX, tensors=n_tensors, manifest=n_manifest,
                       lineage=(("computed_from", Earlier(0)),)),
        ])
        return version

    def import_dataset(self, path: str | os.PathLike[str], name: str | None = None, env_id: str | None = None, *,
                       alias: str | None = None) -> ArtifactVersion:
        """Import a D4RL HDF5 file, a Minari dataset folder or an ``.npz`` and register it.

        The file is read and validated completely (keys, dtypes, lengths, NaNs; D4RL's
        ``qlearning_dataset`` reconstruction) before anything is pushed: a bad file raises a
        :class:`~modhub.errors.DatasetFormatError` naming the key and registers nothing. ``name``
        defaults to the file (or folder) name without its extension.
        """
        from modhub.data.importers import load_dataset_file

        target = name if name is not None else default_import_name(path)
        validate_name(target)
        dataset = load_dataset_file(Path(path), env_id=env_id)  # every loader starts with Path(path)
        return self.add_dataset(dataset, target, alias=alias, behaviour=False)

    def make_dataset(self, name: str, size: int | None = None, seed: int = 0, *, progress: bool = False,
                     num_envs: int = 8, assets_dir: str | os.PathLike[str] | None = None,
                     alias: str | None = None) -> ArtifactVersion:
        """Make one of the 15 D4RL-style datasets by rolling out the shipped behaviour policies; register it.

        Stored as ``dataset/<name>`` (with ``-nSIZE`` / ``-seedS`` for a non-default size or seed,
        :func:`made_dataset_name`). Its behaviour policy becomes ``policy/<family>-<level>-behaviour``
        (``algo`` ``sac``, or ``uniform-random`` for the random level; ``details.role`` is
        ``behaviour``, the tensors rebuild the actor) with a ``generated_by`` edge from the
        dataset; medium-replay links the medium policy (``via: sac-replay-buffer``),
        medium-expert both of its parts. A missing shipped policy is refused before any rollout.
        """
        from modhub.behaviour import collect
        from modhub.data.domains import ANTMAZE_TASKS, adroit_task

        assets = Path(assets_dir) if assets_dir is not None else None
        if name in ANTMAZE_TASKS:
            return self._make_antmaze(name, size, seed, progress=progress, assets=assets, alias=alias)
        if adroit_task(name) is not None:
            raise NotFound(adroit_make_message(name))
        collect.parse_name(name)
        target = made_dataset_name(name, size, seed)
        validate_name(target)
        _require_shipped(name, assets)
        dataset = collect.make_dataset(name, size, seed, num_envs=num_envs, progress=progress, assets_dir=assets)
        # Wall times would make the same data hash differently on every run (no dedup, a new version each time).
        dataset = dataset.replace(metadata={k: v for k, v in dataset.metadata.items() if k not in _VOLATILE_METADATA})
        return self.add_dataset(dataset, target, alias=alias, assets_dir=assets)

    def made_dataset(self, name: str, size: int | None = None, seed: int = 0, *,
                     assets_dir: str | os.PathLike[str] | None = None) -> ArtifactVersion | None:
        """The registered result of ``make_dataset(name, size, seed)``, if its behaviour policies are still shipped.

        Why: a dataset is reproducible from (name, size, seed), its recipe's version and the shipped
        policy files, and remaking one costs minutes (locomotion) to an hour (AntMaze's 1M
        transitions); a sweep takes the registered one instead. Its recorded ``recipe_version`` must
        be the current one, and every policy file its metadata names (SAC actors, the replay
        buffer's actions) must exist in the assets with the recorded sha256; otherwise (data of an
        older recipe, a policy re-shipped since, or data from elsewhere under that name) the answer
        is None and the caller makes the data again.
        """
        from modhub.behaviour.collect import ASSETS_DIR
        from modhub.config import file_sha256

        try:
            version = self.resolve(dataset_ref(made_dataset_name(name, size, seed)))
        except NotFound:
            return None
        meta = (version.manifest.details.get("dataset") or {}).get("metadata") or {}
        if meta.get("name") != name or meta.get("seed") != seed or "behaviour_policy" not in meta \
                or meta.get("recipe_version", 1) != _recipe_version(name):
            return None
        root = Path(assets_dir) if assets_dir is not None else ASSETS_DIR
        for file, sha in _policy_files(meta["behaviour_policy"]):
            path = root / file
            if not path.is_file() or file_sha256(path) != sha:
                return None
        return version

    def imported_dataset(self, name: str) -> ArtifactVersion:
        """The imported dataset a task name (``pen-expert``) stands for, where ``data make`` cannot make it (Adroit).

        A sweep names datasets by task, as ``data make`` does; Adroit's exist here only as imports,
        registered under the file's name (``modhub data import pen-expert-v1.hdf5`` gives
        ``dataset/pen-expert-v1``) or under the task name itself (``--name pen-expert``). The
        latest version of the first of those that exists is taken, and refused if it was imported
        for another environment than the task's (a file renamed by mistake). None registered: the
        one-line error of ``data make``, which names the file to import.
        """
        from modhub.data.domains import ADROIT_ENVS, adroit_task

        task = adroit_task(name)
        if task is None:
            raise ConfigError(f"{name!r} is no Adroit task name (pen, door, hammer or relocate, then human, cloned "
                              "or expert: pen-expert); locomotion and AntMaze data are made with `data make`")
        family, level = task
        expected = ADROIT_ENVS[family]
        for candidate in (f"{family}-{level}", f"{family}-{level}-v1"):
            try:
                version = self.resolve(f"dataset/{candidate}")
            except NotFound:
                continue
            if version.manifest.env_id != expected:
                raise ConfigError(f"dataset/{candidate} was imported for {version.manifest.env_id}, but "
                                  f"{family}-{level} is {expected}'s task; re-import the right file")
            return version
        raise NotFound(adroit_make_message(name))

    def _make_antmaze(self, name: str, size: int | None, seed: int, *, progress: bool, assets: Path | None,
                      alias: str | None) -> ArtifactVersion:
        """``antmaze-*``: the shipped goal-reaching ant driven by the maze planner (modhub.behaviour.antmaze)."""
        from modhub.behaviour import antmaze
        from modhub.behaviour.collect import ASSETS_DIR

        target = made_dataset_name(name, size, seed)
        validate_name(target)
        if not ((assets or ASSETS_DIR) / f"{antmaze.FAMILY}.json").exists():
            raise NotFound(antmaze.missing_policy_message(name))
        dataset = antmaze.make_dataset(name, size, seed, assets_dir=assets, progress=progress)
        return self.add_dataset(dataset, target, alias=alias, assets_dir=assets)

    # ------------------------------------------------------------------ reading
    def load_dataset(self, ref: str | Ref) -> OfflineDataset:
        """The dataset a ref names: sha256-verified, its content digest re-checked."""
        from modhub.artifacts.codecs import dataset_from_artifact

        return dataset_from_artifact(self.load(dataset_ref(ref)))

    def load_sketch(self, ref: str | Ref) -> DatasetSketch:
        """The state-action sketch of a dataset (a bare name), or of a guidance/diffusion ref that carries one."""
        r = parse_ref(ref) if isinstance(ref, str) else ref
        from modhub.artifacts.codecs import sketch_from_artifact

        return sketch_from_artifact(self.load(r if r.kind is not None else dataset_ref(r)))

    def normstats_of(self, ref: str | Ref) -> ArtifactVersion:
        """The ``normstats`` version computed from dataset ``ref`` (the newest, if several)."""
        d = self.show(dataset_ref(ref))
        kids = [e for e in d.children if e.relation == "computed_from" and e.child_ref.startswith("normstats/")]
        if not kids:
            raise NotFound(f"{d.version.ref} has no normstats computed from it (it was not registered with "
                           "add_dataset)")
        return self.resolve(kids[-1].child_ref)

    def dataset_info(self, ref: str | Ref) -> DatasetInfo:
        """Size, episodes, return statistics, D4RL-normalised score, digest and lineage of a dataset.

        The blob is re-hashed (like every load) but its arrays are not read.
        """
        r = dataset_ref(ref)
        head = self.load_header(r)
        d = self.show(r)
        return dataset_summary(d.version, head.manifest, d.parents, d.children)

    def list_datasets(self, **filters: Any) -> list[DatasetInfo]:
        """:class:`DatasetInfo` of dataset versions (``Hub.ls`` filters), from the registry rows alone."""
        return [dataset_summary(v) for v in self.ls("dataset", **filters)]

    # ------------------------------------------------------------------ behaviour policies
    def _behaviour_edges(self, dataset: OfflineDataset, assets_dir: str | os.PathLike[str] | None) -> list[LineageSpec]:
        """Register the behaviour policy(ies) recorded in a collected dataset's metadata; their edges."""
        ident = dataset.metadata.get("behaviour_policy")
        if not isinstance(ident, Mapping):
            return []
        assets = Path(assets_dir) if assets_dir is not None else None
        kind = ident.get("kind")
        if kind == "mixture":
            edges: list[LineageSpec] = []
            for i, part in enumerate(ident.get("parts") or []):
                v = self._push_behaviour(part, dataset, assets)
                edges.append(("generated_by", v.pinned_ref, {"part": i}))
            return edges
        if kind == "sac-replay-buffer":
            v = self._push_behaviour(ident.get("medium_policy") or {}, dataset, assets)
            return [("generated_by", v.pinned_ref, {"via": "sac-replay-buffer", "up_to_step": ident.get("up_to_step"),
                                                    "train_seed": ident.get("train_seed")})]
        v = self._push_behaviour(ident, dataset, assets)
        return [("generated_by", v.pinned_ref)]

    def _push_behaviour(self, ident: Mapping[str, Any], dataset: OfflineDataset,
                        assets: Path | None) -> ArtifactVersion:
        kind = ident.get("kind")
        family = _family(dataset)
        if kind == "uniform-random":
            md = dataset.metadata
            if "action_low" not in md:
                raise ManifestError("a uniform-random dataset must record its action box (metadata.env)")
            low = np.asarray(md["action_low"], dtype=np.float32)
            high = np.asarray(md["action_high"], dtype=np.float32)
            manifest = Manifest(
                kind="policy", algo="uniform-random", env_id=dataset.env_id, obs_dim=dataset.obs_dim,
                act_dim=dataset.act_dim, action_low=tuple(float(x) for x in low),
                action_high=tuple(float(x) for x in high),
                architecture=Architecture(name=UNIFORM_ARCHITECTURE, config={}),
                details={"role": BEHAVIOUR_ROLE, "level": "random", "family": family,
                         "actions": str(ident.get("actions", "uniform in the action bounds"))})
            return self.push("policy", f"{family}-random-behaviour",
                             ({"action_low": low, "action_high": high}, manifest))
        if kind == "sac-actor":
            return self.push("policy", str(ident["name"]), _sac_behaviour_source(ident, family, assets))
        raise ManifestError(f"dataset metadata names a behaviour policy of unknown kind {kind!r}; pass "
                            "behaviour=False and give its lineage yourself")


def adroit_make_message(name: str) -> str:
    """Why ``data make`` cannot make an Adroit dataset, and the file to import instead (one line)."""
    from modhub.data.domains import ADROIT_ENVS, adroit_task

    task = adroit_task(name)
    assert task is not None
    family, level = task
    how = {"human": "human teleoperation demonstrations", "cloned": "a policy cloned from the human demonstrations",
           "expert": "D4RL's expert policy, trained with the demonstrations (DAPG)"}[level]
    return (f"{name} cannot be made here: D4RL's {family}-{level} data come from {how}, which modhub does not have; "
            f"download D4RL's {family}-{level}-v1.hdf5 (or Minari's D4RL/{family}/{level}-v2 folder) and run "
            f"`modhub data import {family}-{level}-v1.hdf5` (environment {ADROIT_ENVS[family]})")


def _family(dataset: OfflineDataset) -> str:
    from modhub.behaviour.collect import parse_name

    family = dataset.metadata.get("behaviour_family")
    if isinstance(family, str):
        return family  # a recipe outside the 15 locomotion names (antmaze-*: the goal-reaching ant)
    name = dataset.metadata.get("name")
    if not isinstance(name, str):
        raise ManifestError("a collected dataset's metadata must record its recipe name (metadata.name)")
    return parse_name(name)[0]


def _sac_behaviour_source(ident: Mapping[str, Any], family: str,
                          assets: Path | None) -> tuple[dict[str, Any], Manifest]:
    """Tensors and manifest of a shipped SAC actor as a ``policy`` artifact (its file re-hashed first)."""
    from modhub.behaviour.collect import ASSETS_DIR, load_recipe
    from modhub.behaviour.sac import ACTOR_FORMAT, actor_config_of

    root = assets or ASSETS_DIR
    path = root / str(ident.get("file"))
    if not path.is_file():
        raise NotFound(f"behaviour policy file {path} is missing; ship it with `python -m modhub.behaviour.collect "
                       f"ship {family} RUN_DIR`")
    tensors, meta, _ = read_safetensors(path, expected_sha256=str(ident.get("sha256")),
                                        source=f"behaviour policy {path}")
    config = actor_config_of(meta, path)
    recipe = load_recipe(family, assets)
    returns = ident.get("measured_returns") or {}
    metrics = {f"{how}_return_{stat}": float(returns[how][stat]) for how in ("sampled", "deterministic")
               for stat in ("mean", "std") if isinstance(returns.get(how), Mapping) and _finite(returns[how].get(stat))
               is not None}
    level = str(meta.get("level") or str(ident.get("name", "")).removeprefix(f"{family}-").removesuffix("-behaviour"))
    manifest = Manifest(
        kind="policy", algo="sac", env_id=str(ident.get("train_env_id") or recipe.get("env_id")),
        obs_dim=config.obs_dim, act_dim=config.act_dim, action_low=config.action_low,
        action_high=config.action_high,
        architecture=Architecture(name=ACTOR_FORMAT, config=config.model_dump(mode="json")),
        training={"train": recipe.get("train", {}), "sac": recipe.get("sac", {})},
        seed=int(ident["train_seed"]) if isinstance(ident.get("train_seed"), int) else None, metrics=metrics,
        details={"role": BEHAVIOUR_ROLE, "level": level, "family": family, "actions": str(ident.get("actions")),
                 "train_step": ident.get("train_step"), "shipped_file": path.name,
                 "shipped_sha256": ident.get("sha256"),
                 "command": recipe.get("command"), "versions": recipe.get("versions"),
                 "measured_returns": returns},
    )
    return dict(tensors), manifest


def _require_shipped(name: str, assets: Path | None) -> None:
    """Refuse, before any rollout, a name whose shipped behaviour policy (or replay actions) is missing."""
    from modhub.behaviour.collect import ASSETS_DIR, FAMILIES, load_recipe, parse_name

    family, level = parse_name(name)
    needs = {"random": [], "medium": ["medium"], "expert": ["expert"], "medium-expert": ["medium", "expert"],
             "medium-replay": ["medium", "medium-replay"]}[level]
    if not needs:
        return
    root = assets or ASSETS_DIR
    how = (f"train {family}'s behaviour policies with `python -m modhub.behaviour.trainer train --env "
           f"{FAMILIES[family]}` (or `... suite` for all three) and ship them with `python -m modhub.behaviour.collect "
           f"ship {family} RUN_DIR`; {family}-random needs no policy")
    try:
        recipe = load_recipe(family, assets)
    except NotFound:
        raise NotFound(f"{name} needs the {family} behaviour policies, but none are shipped yet "
                       f"({root / (family + '.json')} is missing); {how}") from None
    for need in needs:
        entry = recipe.get("medium_replay") if need == "medium-replay" else recipe.get("policies", {}).get(need)
        what = "medium-replay actions" if need == "medium-replay" else f"{family}-{need} behaviour policy"
        if entry is None:
            raise NotFound(f"{name} needs the {what}, which is not shipped yet ({root / (family + '.json')} has no "
                           f"entry for it); {how}")
        if not (root / entry["file"]).is_file():
            raise NotFound(f"{name} needs the {what}, whose file {root / entry['file']} is missing; {how}")


def _score(env_id: str, value: float | None) -> float | None:
    if value is None:
        return None
    try:
        return float(normalized_score(env_id, value))
    except ConfigError:
        return None


def dataset_summary(v: ArtifactVersion, manifest: Manifest | None = None, parents: Iterable[LineageEntry] = (),
                    children: Iterable[LineageEntry] = ()) -> DatasetInfo:
    """:class:`DatasetInfo` of a dataset version from its manifest; reads no file.

    The manifest is the row's unless ``manifest`` is given; the direct lineage is included when given.
    """
    m = manifest or v.manifest
    details = m.details.get("dataset")
    if m.kind != "dataset" or not isinstance(details, Mapping):
        raise ManifestError(f"{v.ref} is not a dataset artifact written by modhub (no details.dataset)")
    summary = details.get("summary") or {}
    md = details.get("metadata") or {}
    env_id = str(details.get("env_id") or m.env_id or "")
    stats = {k: _finite(summary.get(k)) for k in ("return_mean", "return_std", "return_min", "return_max",
                                                  "length_mean")}
    scores = {k: _score(env_id, stats[f"return_{k}"]) for k in ("mean", "min", "max")}
    return DatasetInfo(
        ref=v.ref, sha256=v.sha256, digest=str(details.get("digest") or m.dataset_digest), env_id=env_id,
        obs_dim=int(details.get("obs_dim") or m.obs_dim or 0), act_dim=int(details.get("act_dim") or m.act_dim or 0),
        size=int(summary.get("size", 0)), episodes=int(summary.get("episodes", 0)),
        tail_length=int(summary.get("tail_length", 0)), terminals=int(summary.get("terminals", 0)),
        timeouts=int(summary.get("timeouts", 0)), **stats,
        normalized_score=None if scores["mean"] is None else {k: s for k, s in scores.items() if s is not None},
        action_low=m.action_low, action_high=m.action_high,
        recipe=md.get("name") if isinstance(md.get("name"), str) else None,
        seed=md.get("seed") if isinstance(md.get("seed"), int) else None,
        behaviour_policy=dict(md["behaviour_policy"]) if isinstance(md.get("behaviour_policy"), Mapping) else None,
        source=dict(md["source"]) if isinstance(md.get("source"), Mapping) else None,
        generated_by=tuple(e.parent_ref for e in parents if e.relation == "generated_by"),
        normstats=tuple(e.child_ref for e in children if e.relation == "computed_from"),
    )
