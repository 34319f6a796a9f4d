"""Carry a sweep's state from one machine to the next: ``modhub bench pack`` / ``modhub bench unpack``.

Why: a campaign of many sessions outlives the machine it started on. Its checkpoints resume across
sessions only while the hub's folder survives; when the machine is replaced, every finished cell and
every run under way is lost (the fourteenth session lost about 13 core-hours that way). A pack is a
plain folder that git can carry, and it holds the three kinds of state a sweep resumes from, each in
the form that costs least to carry:

- **task records** (``sweeps/tasks/<key>.json``): small JSON, copied as they are; the paper's tables
  are read from them alone (:func:`modhub.bench.sweep.cell_results`).
- **the artifacts finished tasks name** (trained guidance, diffusion models, the critics they kept):
  one bundle per task (``modhub export``'s format: every blob is re-hashed on import), written once,
  since a finished task never changes, so a pack kept in git adds each bundle to its history once.
- **the newest checkpoint of each run under way**, with the run's own file (``run.json``),
  so a stopped run resumes on the next machine from that step instead of step 0.

Datasets are not carried: ``data make`` remakes them from the shipped behaviour policies and a seed,
and the sweep's dataset tasks make them again on the next machine. What guards that shortcut is the
data's content digest (``dataset_digest``: the artifact file's own sha256 differs between two makes,
since its manifest records when and by which code it was made): the pack keeps each dataset's digest,
``unpack`` refuses a hub whose registered dataset for that task has other content, and ``pack``
refuses to take in a remade dataset of other content (the carried artifacts were trained on the
carried data). The fourteenth session's remake of hopper-medium had the digest of the data the
thirteenth session's zoo was trained on (``c1a2c46b…``). Kept run folders
of finished tasks are not carried either (a checkpoint with optimiser state is several times its
artifact): a longer budget on the next machine trains that family from step 0.

Layout (``registry/FORMAT.md``, "Sweep packs")::

    PACK/pack.json              format, version, where and when it was packed, an index of what is in it
    PACK/tasks/<key>.json       the task records, verbatim
    PACK/bundles/<key>.tar      one bundle per finished training task (its members' and critics' versions)
    PACK/runs/<folder>/...      a run under way: its top-level files (run.json) and its newest checkpoint
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from modhub.bench.sweep import refs_of
from modhub.config import code_version, file_sha256, latest_checkpoint
from modhub.errors import ArtifactCorrupt, ConfigError, ModhubError
from modhub.training.checkpoint import CHECKPOINTS as CHECKPOINT_LAYOUT
from modhub.training.checkpoint import write_json_atomic

PACK_FORMAT = "modhub-sweep-pack"
PACK_VERSION = 1
PACK_INDEX = "pack.json"
TASKS = "tasks"
BUNDLES = "bundles"
RUNS = "runs"
#: the checkpoint folder a run keeps under its run folder (:mod:`modhub.training.loop`)
CHECKPOINTS = "checkpoints"
#: what a carried record's ``run_folder`` starts with in place of the hub folder it was packed from
HOME_TOKEN = "{home}"


@dataclass
class PackReport:
    """What one ``pack`` or ``unpack`` did, for the CLI to render."""

    path: Path
    records: int = 0  # task records carried (pack) or restored (unpack)
    bundles_written: int = 0
    bundles_kept: int = 0  # already in the pack from an earlier pack (finished tasks never change)
    versions: int = 0  # artifact versions imported (unpack)
    runs: list[str] = field(default_factory=list)  # run folders carried / restored, with their step
    datasets_to_make: list[str] = field(default_factory=list)  # unpack: datasets the sweep must remake
    skipped: list[str] = field(default_factory=list)  # what was left out, each with its reason

    def to_json(self) -> dict[str, Any]:
        return {"path": str(self.path), "records": self.records, "bundles_written": self.bundles_written,
                "bundles_kept": self.bundles_kept, "versions": self.versions, "runs": self.runs,
                "datasets_to_make": self.datasets_to_make, "skipped": self.skipped}


# ---------------------------------------------------------------------------------------------- small helpers
def _records(folder: Path) -> dict[str, dict[str, Any]]:
    """Every readable record under ``folder`` by key (a damaged one counts as unfinished, as in the sweep)."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        rec = _read_json(path)
        if isinstance(rec, dict) and rec.get("key") == path.stem and "result" in rec:
            out[path.stem] = rec
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _rebase(value: Any, old: str, new: str) -> Any:
    """``value`` with every ``run_folder`` under hub ``old`` moved under hub ``new`` (records name absolute paths)."""
    if isinstance(value, dict):
        return {k: (new + v[len(old):] if k == "run_folder" and isinstance(v, str) and v.startswith(old + "/")
                    else _rebase(v, old, new)) for k, v in value.items()}
    if isinstance(value, list):
        return [_rebase(v, old, new) for v in value]
    return value


def _newest_step(run: Path) -> Path | None:
    """The run's newest complete checkpoint (a ``step-*`` folder with its index is complete by construction)."""
    return latest_checkpoint(run / CHECKPOINTS, CHECKPOINT_LAYOUT)


def _run_files(run: Path) -> list[Path]:
    """What carries a run under way, relative to its folder: its own files (run.json) and its newest step.

    Not ``checkpoints/metrics.json``: the loop writes it from the checkpoint's own state (history,
    evaluations) and never reads it, so the resumed run writes it again at its next checkpoint; it
    is also the largest file that changes at every pack (hundreds of kB of JSON at 50k steps).
    """
    newest = _newest_step(run)
    if newest is None:
        return []
    files = [p for p in run.iterdir() if p.is_file() and not p.name.startswith(".")]
    files += sorted(p for p in newest.iterdir() if p.is_file())
    return [p.relative_to(run) for p in files]


def _snapshot_run(run: Path, target: Path, carried: Mapping[str, str] | None) -> dict[str, Any] | None:
    """Copy a run under way into ``target`` as one consistent step; its index entry, or None (no checkpoint yet).

    The run may be training while it is packed: a new checkpoint can appear (and the oldest be removed)
    mid-copy. So the copy is staged, re-hashed, and kept only if the run's newest step is still the one
    copied; otherwise it is taken again.
    """
    for _attempt in range(5):
        step = _newest_step(run)
        if step is None:
            return None
        staged = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.partial")
        try:
            files = _run_files(run)
            digests = {str(rel): file_sha256(run / rel) for rel in files}
            if carried == digests:
                return {"files": digests, "step": step.name}  # unchanged since the last pack
            for rel in files:
                (staged / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(run / rel, staged / rel)
            same = all(file_sha256(staged / rel) == sha for rel, sha in digests.items())
        except FileNotFoundError:  # the oldest checkpoint was rotated away mid-copy
            same = False
        if same and _newest_step(run) == step:
            shutil.rmtree(target, ignore_errors=True)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staged, target)
            return {"files": digests, "step": step.name}
        shutil.rmtree(staged, ignore_errors=True)
    raise ArtifactCorrupt(f"run {run.name}: it kept writing checkpoints while it was packed (5 tries); pack again")


def _check_index(pack: Path) -> dict[str, Any]:
    index = _read_json(pack / PACK_INDEX)
    if not isinstance(index, dict) or index.get("format") != PACK_FORMAT:
        raise ConfigError(f"{pack} is not a sweep pack (no readable {PACK_INDEX} of format {PACK_FORMAT!r}); "
                          "make one with `modhub bench pack`")
    if index.get("format_version") != PACK_VERSION:
        raise ConfigError(f"{pack}: pack format version {index.get('format_version')!r}, this modhub reads "
                          f"version {PACK_VERSION}")
    return index


# ---------------------------------------------------------------------------------------------- pack
def pack(hub: Any, dest: str | os.PathLike[str], *, log: Callable[[str], None] | None = None) -> PackReport:
    """Write (or bring up to date) the pack of ``hub``'s sweep state at ``dest``.

    Incremental and additive: bundles already in the pack are kept (a finished task's artifacts never
    change), a run under way replaces its previous step, records are rewritten only when they changed,
    so a pack kept in git grows by what finished or moved since the last pack. Nothing the pack holds
    is dropped because this hub lacks it (a new machine that forgot to unpack first must not erase
    the campaign); a carried run goes only when its task has finished, or when another run continued it.
    """
    say = log or (lambda _m: None)
    home = Path(hub.home)
    out = Path(dest)
    report = PackReport(path=out)
    old = _check_index(out) if (out / PACK_INDEX).exists() else {}
    carried = _records(out / TASKS)
    # records name their run folders by absolute path: carried with the home as a placeholder
    records = {k: _rebase(r, str(home), HOME_TOKEN) for k, r in _records(home / "sweeps" / TASKS).items()}
    datasets: dict[str, dict[str, Any]] = dict(old.get("datasets", {}))
    bundles = {k: b for k, b in old.get("bundles", {}).items()
               if (out / b["file"]).is_file() and file_sha256(out / b["file"]) == b["sha256"]}
    covered = {sha for b in bundles.values() for sha in b["sha256s"]}
    keep: dict[str, dict[str, Any]] = dict(carried)

    # the datasets first, before anything is written: other content under a carried task refuses the whole pack
    for key, rec in records.items():
        if rec.get("kind") == "dataset":
            label = rec.get("label", key)
            try:
                digest = hub.resolve(rec["result"]["ref"]).manifest.dataset_digest
            except ModhubError:  # carried in, not made again here yet: the pack's entry stands
                keep.setdefault(key, rec)
                continue
            before = datasets.get(key)
            if before is not None and before["digest"] != digest:
                raise ConfigError(
                    f"{label}: this hub's dataset ({rec['result']['ref']}, content digest {digest}) is not the one "
                    f"the pack's artifacts were trained on (digest {before['digest']}): remade with other content, "
                    "so packing it would pair carried models with other data; nothing was written. Find why the "
                    "remake differs (a changed data recipe or behaviour policy), or pack into a new folder")
            datasets[key] = {"name": rec["result"].get("name"), "ref": rec["result"]["ref"], "digest": digest,
                             "spec": rec.get("spec")}
            keep[key] = rec

    # members tasks first: their bundle covers the grouped guidance/diffusion tasks that name the same versions
    for key in sorted(records, key=lambda k: (records[k].get("kind") != "members", k)):
        rec = records[key]
        label = rec.get("label", key)
        if rec.get("kind") == "dataset":
            continue
        refs = refs_of(rec["result"])
        try:
            shas = {hub.resolve(r).sha256 for r in refs}
        except ModhubError as exc:
            report.skipped.append(f"{label}: not carried, an artifact it names does not resolve ({exc})")
            continue
        if shas - covered:
            file = f"{BUNDLES}/{key}.tar"
            hub.export(refs, out / file)
            bundles[key] = {"file": file, "sha256": file_sha256(out / file), "sha256s": sorted(shas), "refs": refs,
                            "label": label}
            covered |= shas
            report.bundles_written += 1
            say(f"bundle {label}: {len(refs)} versions")
        elif key in bundles:
            report.bundles_kept += 1
        keep[key] = rec

    for key, rec in keep.items():
        if carried.get(key) != rec:
            write_json_atomic(out / TASKS / f"{key}.json", rec)
    report.records = len(keep)

    # runs under way: a kept run folder that no finished record names (records name absolute paths; the
    # folder's own name is what two homes share)
    done = {Path(f).name for rec in keep.values() for f in _run_folders(rec["result"])}
    runs = {k: r for k, r in old.get("runs", {}).items() if k not in done}
    for run in sorted((home / "runs").iterdir()) if (home / "runs").is_dir() else []:
        if not run.is_dir() or run.name.startswith(".") or run.name in done:
            continue
        previous, newest = runs.get(run.name), _newest_step(run)
        if previous is not None and newest is not None and newest.name < previous["step"]:
            report.skipped.append(f"run {run.name}: the pack's copy ({previous['step']}) is further than this hub's")
            continue
        snap = _snapshot_run(run, out / RUNS / run.name, previous["files"] if previous else None)
        if snap is None:
            report.skipped.append(f"run {run.name}: no complete checkpoint yet, nothing to carry")
            continue
        runs[run.name] = snap
    # a run that another run continued (its budget raised while it was under way, `sweep.abandoned_run`) lives
    # on in that run's checkpoints: carried once, as the run that continued it (under way or finished)
    for run in sorted((home / "runs").glob("*/continued.json")):
        source = (_read_json(run) or {}).get("run")
        if isinstance(source, str) and source in runs and (run.parent.name in runs or run.parent.name in done):
            del runs[source]
            say(f"run {source}: continued by {run.parent.name}, not carried")
    for gone in sorted(set(old.get("runs", {})) - set(runs)):  # finished, or continued, since the last pack
        shutil.rmtree(out / RUNS / gone, ignore_errors=True)
    report.runs = [f"{k} at {r['step']}" for k, r in sorted(runs.items())]

    write_json_atomic(out / PACK_INDEX, {
        "format": PACK_FORMAT, "format_version": PACK_VERSION, "code_version": code_version(),
        "packed_at": datetime.now(UTC).isoformat(timespec="seconds"), "packed_from": str(home),
        "datasets": datasets, "bundles": bundles, "runs": runs})
    return report


def _held_dataset(hub: Any, spec: Mapping[str, Any]) -> tuple[Any, str]:
    """The dataset this hub already holds for a dataset task's spec (or None), and how it is had: make or import."""
    from modhub.data.domains import adroit_task

    name = spec.get("name")
    if not isinstance(name, str):
        return None, "make"
    if adroit_task(name) is not None:  # Adroit's exist here only as imports (the sweep's dataset task does the same)
        try:
            return hub.imported_dataset(name), "import"
        except ModhubError:
            return None, "import"
    return hub.made_dataset(name, size=spec.get("size"), seed=spec.get("seed", 0)), "make"


def _run_folders(result: Mapping[str, Any]) -> Iterable[str]:
    folder = result.get("run_folder")
    if isinstance(folder, str):
        yield folder


# ---------------------------------------------------------------------------------------------- unpack
def unpack(hub: Any, src: str | os.PathLike[str], *, log: Callable[[str], None] | None = None) -> PackReport:
    """Restore the pack at ``src`` into ``hub``: artifacts first, then runs under way, then the records.

    Run it before the sweep starts (it replaces run folders the sweep would be writing). Order
    matters for the sweep started after: a record names artifacts, so records go in last,
    once every bundle is imported (a record without its artifacts would read as finished and
    then fail its dependants). Datasets are not in the pack; those the hub already holds are checked
    against the carried content digest (refused on any difference, before anything is written), the others are
    listed in the report: the sweep's dataset tasks make them again. A run folder already in the hub
    is left alone when it is at least as far as the carried one.
    """
    from modhub.bench.sweep import read_record

    say = log or (lambda _m: None)
    pack_dir = Path(src)
    index = _check_index(pack_dir)
    home = Path(hub.home)
    report = PackReport(path=pack_dir)
    records = _records(pack_dir / TASKS)

    for ds in index.get("datasets", {}).values():
        held, how = _held_dataset(hub, ds.get("spec") or {})
        if held is None:
            report.datasets_to_make.append(str(ds.get("name")) + (" (import D4RL's file: `modhub data import`)"
                                                                  if how == "import" else ""))
        elif held.manifest.dataset_digest != ds["digest"]:
            raise ConfigError(
                f"dataset {ds.get('name')}: this hub holds {held.pinned_ref} (content digest "
                f"{held.manifest.dataset_digest}), the pack's artifacts were trained on data of digest {ds['digest']}: "
                "refusing to pair them; nothing was restored. Unpack into a hub without that dataset (the sweep "
                "remakes it) or find why the two differ")

    # every file is checked against the index before anything is written: a damaged pack restores nothing
    for key, b in sorted(index.get("bundles", {}).items()):
        path = pack_dir / b["file"]
        if not path.is_file() or file_sha256(path) != b["sha256"]:
            raise ArtifactCorrupt(f"{path}: bundle of {b.get('label', key)} missing or not the file the pack's index "
                                  "names (damaged or edited); nothing was restored")
    for name, run in sorted(index.get("runs", {}).items()):
        for rel, sha in run["files"].items():
            path = pack_dir / RUNS / name / rel
            if not path.is_file() or file_sha256(path) != sha:
                raise ArtifactCorrupt(f"{path}: missing or not the file the pack's index names (damaged or edited); "
                                      "nothing was restored")

    for key, b in sorted(index.get("bundles", {}).items()):
        report.versions += len(hub.import_bundle(pack_dir / b["file"]))  # re-hashes every blob again
        say(f"imported {b.get('label', key)}")

    for name, run in sorted(index.get("runs", {}).items()):
        target = home / "runs" / name
        here = _newest_step(target) if target.is_dir() else None
        if here is not None and here.name >= str(run["step"]):
            report.skipped.append(f"run {name}: the hub's own folder is at {here.name}, not older than the pack's")
            continue
        staged = target.with_name(f".{name}.{uuid.uuid4().hex[:8]}.partial")
        shutil.copytree(pack_dir / RUNS / name, staged)
        shutil.rmtree(target, ignore_errors=True)
        os.replace(staged, target)
        report.runs.append(f"{name} at {run['step']}")

    for key, rec in records.items():
        if read_record(home, key) is not None:
            continue  # this hub finished it itself
        write_json_atomic(home / "sweeps" / TASKS / f"{key}.json", _rebase(rec, HOME_TOKEN, str(home)))
        report.records += 1
    return report
