"""Training through the hub: resolve refs, load verified artifacts, train, push the results with lineage.

Why in the hub: :mod:`modhub.training.run` writes artifact files and says what their lineage is,
but knows no database; the registry knows refs and versions, but nothing of training. This mixin
joins the two, and runs the one check that needs the composer before a run that starts from a
given guidance (:func:`modhub.compose.policy.check_pair` of the guidance against the training
dataset, the check GFDT makes before its first step): a FAIL is refused unless ``force=True``,
and the verdict, forced or not, is stored in the trained artifact's manifest. The report itself is
stored with the composer's (``compat_reports``, keyed by guidance and dataset sha256, checker
version and requirements), so ``modhub compat ls`` lists it and a rerun does not recompute it.

A run is one :class:`~modhub.training.request.TrainRequest` (:meth:`TrainingHubMixin.train_request`;
``train_guidance``, ``train_diffusion`` and ``train`` build one from keywords). It works in
``$MODHUB_HOME/runs/<kind>-<name>-<digest>``, the digest taken over the request's canonical JSON
with its guidance and policy pinned to sha256 and its dataset to its content digest
(:meth:`TrainRequest.identity`, ``_run_dir``): everything that decides the result. An interrupted
run continues from its last checkpoint when the same request is made again, and a finished run's
folder is removed once its artifacts are in the hub (``keep_run=True`` keeps it).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from modhub.algos.recipes import get_recipe
from modhub.artifacts import Artifact
from modhub.config import canonical_digest, resolve_device
from modhub.errors import ConfigError, InvalidRef
from modhub.registry import ArtifactVersion, LineageSpec, Ref
from modhub.registry.refs import parse_ref, validate_name
from modhub.training.request import TrainRequest

if TYPE_CHECKING:
    from modhub.compose.checks import CompatReport
    from modhub.compose.policy import ComposeSettings
    from modhub.hub.compose import CompatRecord
    from modhub.training.run import TrainedArtifact

RUNS_DIR = "runs"


def kept_runs(home: str | os.PathLike[str], kind: str, name: str) -> list[Path]:
    """The run folders kept under hub ``home`` for artifact ``name`` of ``kind`` (files only: no database opened).

    Each is ``runs/<kind>-<name>-<request digest>`` (:meth:`TrainingHubMixin.run_folder`).
    """
    return sorted((Path(home) / RUNS_DIR).glob(f"{kind}-{name}-*"))


def resolved(request: TrainRequest) -> TrainRequest:
    """``request`` with its device named as resolved (``auto`` on a CPU machine is the CPU, the default).

    So a CPU run's folder is the one it had before ``--device`` existed: the identity leaves defaults out.
    """
    return request.model_copy(update={"options": request.options.model_copy(
        update={"device": resolve_device(request.options.device)})})


class _HubCore(Protocol):
    """The part of :class:`modhub.hub.Hub` this mixin builds on."""

    @property
    def home(self) -> Path: ...

    def resolve(self, ref: str | Ref) -> ArtifactVersion: ...

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact: ...

    def ls(self, kind: str | None = None, **filters: Any) -> list[ArtifactVersion]: ...

    def push(self, kind: str, name: str, source: Any, *, manifest: Any = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None) -> ArtifactVersion: ...

    def _compat_stored(self, g: ArtifactVersion, d: ArtifactVersion, settings: ComposeSettings, slot: int,
                       n_guidance: int, arts: dict[str, Artifact] | None = None) -> CompatRecord: ...


def _typed(ref: str | Ref, kind: str, what: str) -> Ref:
    """``ref`` as a ref of ``kind``: a bare name means that kind; another kind is refused."""
    r = parse_ref(ref) if isinstance(ref, str) else ref
    if r.kind is None:
        return dataclasses.replace(r, kind=kind)
    if r.kind != kind:
        raise InvalidRef(f"{what} must be a {kind} ref, got {r.kind}/{r.name}")
    return r


def _train_name(request: TrainRequest, dataset: ArtifactVersion, name: str | None, default_name: str | None) -> str:
    """The artifact name a training request pushes under: ``name``, else the template filled in."""
    mode = request.recipe.mode
    template = default_name or ("{dataset}-{algo}-{mode}" if mode else "{dataset}-{algo}")
    return validate_name(name or template.format(dataset=dataset.name, algo=get_recipe(request.recipe.algo).name,
                                                 mode=mode))


if TYPE_CHECKING:
    _Base = _HubCore
else:
    _Base = object


class TrainingHubMixin(_Base):
    """``train_guidance``, ``train_diffusion`` and ``train`` (joint) on :class:`modhub.hub.Hub`."""

    # ------------------------------------------------------------------ helpers
    def _load_kind(self, ref: str | Ref, kind: str, what: str) -> tuple[ArtifactVersion, Artifact]:
        version = self.resolve(_typed(ref, kind, what))
        return version, self.load(version.pinned_ref)

    def _run_dir(self, kind: str, name: str, request: TrainRequest, dataset: ArtifactVersion, *,
                 migrate: bool = False) -> Path:
        """The folder a request trains in: named by the digest of its canonical JSON, refs pinned.

        The dataset is pinned by its content (``dataset_digest``), not by its artifact's sha256:
        two makes of the same data under other code versions differ in their files (the metadata
        records which modhub made them) but are the same training input, and the run's own
        ``run.json``, which every resume checks, pins the data by content too. So a run carried to
        another machine (``modhub bench pack``), where the sweep remade the data, resumes there.
        A folder named the older way (by the dataset artifact's pinned ref) is still used when it
        exists, so runs started by an older modhub resume under this one; ``migrate`` (a run about
        to train there) renames it to the current name first, so that from then on it is found
        wherever the data is remade.
        """
        runs = self.home / RUNS_DIR
        digest = dataset.manifest.dataset_digest
        by_content = request.pinned({"dataset": f"dataset-content:{digest}"}) if digest else request
        folder = runs / f"{kind}-{name}-{canonical_digest(by_content.identity())[:16]}"
        legacy = runs / f"{kind}-{name}-{canonical_digest(request.identity())[:16]}"
        if legacy == folder or not legacy.is_dir() or folder.exists():
            return folder
        if not migrate:
            return legacy
        os.replace(legacy, folder)
        return folder

    def _publish(self, outputs: list[TrainedArtifact], names: Mapping[str, str],
                 parents: Mapping[str, ArtifactVersion], alias: str | None,
                 member_guidance: Sequence[ArtifactVersion] = ()) -> list[ArtifactVersion]:
        """Push outputs parents-first (a joint critic before the diffusion model it guided); keep the given order.

        ``member_guidance``: a members run given one guidance per seed; each output's guidance edge
        names its own member's (found by the sha256 the output records).
        """
        pushed: dict[str, ArtifactVersion] = {}
        order = sorted(outputs, key=lambda o: any(p.source == "output" for p in o.lineage))
        for out in order:
            lineage: list[LineageSpec] = []
            for p in out.lineage:
                if p.source == "output":
                    parent = pushed.get(p.sha256 or "")
                    if parent is None:
                        raise ConfigError(f"lineage of {out.role} names an output {p.sha256} that this run did not "
                                          "produce; this is a modhub bug")
                elif p.source == "guidance" and member_guidance:
                    found = [g for g in member_guidance if g.sha256 == p.sha256]
                    if not found:
                        raise ConfigError(f"{out.role} names guidance {str(p.sha256)[:12]}, which is none of this "
                                          "members run's; this is a modhub bug")
                    parent = found[0]
                else:
                    parent = parents[p.source]
                    if p.sha256 is not None and p.sha256 != parent.sha256:
                        raise ConfigError(f"{out.role} was trained with {p.source} {p.sha256[:12]}, but the hub "
                                          f"resolved {parent.ref} ({parent.sha256[:12]}); this is a modhub bug")
                lineage.append((p.relation, parent.pinned_ref, p.attrs))
            lineage += self._normalized_with(out.manifest.normstats_digest)
            pushed[out.sha256] = self.push(out.kind, names[out.role], out.path, lineage=lineage,
                                           alias=alias if out.role != "critic" else None)
        return [pushed[o.sha256] for o in outputs]

    def _normalized_with(self, digest: str | None) -> list[LineageSpec]:
        """A ``normalized_with`` edge when the hub holds a normstats artifact with exactly this digest.

        Nothing is pushed here: a normstats artifact is the data layer's (one per dataset and
        convention); when the run's conventions match one, "same normalisation" becomes an edge.
        """
        if digest is None:
            return []
        found = [v for v in self.ls("normstats", normstats_digest=digest, latest_only=True)
                 if v.manifest.normstats_digest == digest]
        return [("normalized_with", found[0].pinned_ref)] if found else []

    def _placed(self, request: TrainRequest, name: str | None, default_name: str | None, *,
                migrate: bool = False) -> tuple[dict[str, ArtifactVersion], list[ArtifactVersion], TrainRequest, str,
                                                Path]:
        """The request's parents resolved (nothing loaded), the request pinned to them, its name and run folder.

        Guidance named once per member seed is not a parent of the whole run: it comes back as its
        own list (empty otherwise), each member's artifacts linked to their own.
        """
        recipe = get_recipe(request.recipe.algo)
        if request.dataset is None:
            raise ConfigError("a training request through the hub names its dataset (--dataset REF)")
        parents = {"dataset": self.resolve(_typed(request.dataset, "dataset", "the dataset"))}
        members: list[ArtifactVersion] = []
        if request.guidance is not None:
            if recipe.writes != "diffusion":
                raise ConfigError(f"{recipe.name} trains a guidance and takes no --guidance")
            if isinstance(request.guidance, tuple):
                members = [self.resolve(_typed(r, "guidance", "--guidance")) for r in request.guidance]
            else:
                parents["guidance"] = self.resolve(_typed(request.guidance, "guidance", "--guidance"))
        if request.policy is not None:
            parents["policy"] = self.resolve(_typed(request.policy, "diffusion", "the policy"))
        refs: dict[str, str | tuple[str, ...]] = {k: v.pinned_ref for k, v in parents.items()}
        if members:
            refs["guidance"] = tuple(g.pinned_ref for g in members)
        pinned = resolved(request.pinned(refs))
        name = _train_name(request, parents["dataset"], name, default_name)
        return parents, members, pinned, name, self._run_dir(recipe.writes, name, pinned, parents["dataset"],
                                                             migrate=migrate)

    def run_folder(self, request: TrainRequest, *, name: str | None = None,
                   default_name: str | None = None) -> Path:
        """The folder :meth:`train_request` trains ``request`` in (kept with ``keep_run``; ``continue_from`` takes it).

        Resolves the request's refs as training does (nothing is loaded), so the same request
        names the same folder before, during and after its run.
        """
        return self._placed(request, name, default_name)[4]

    def kept_runs(self, kind: str, name: str) -> list[Path]:
        """The run folders kept for artifact ``name`` of ``kind`` (one per distinct request under that name)."""
        return kept_runs(self.home, kind, name)

    @staticmethod
    def _finish(run_dir: Path, keep_run: bool) -> None:
        if not keep_run:
            shutil.rmtree(run_dir, ignore_errors=True)

    # ------------------------------------------------------------------ one request
    def train_request(self, request: TrainRequest, *, name: str | None = None, alias: str | None = None,
                      keep_run: bool = False, progress: bool | None = False,
                      default_name: str | None = None,
                      continue_from: str | os.PathLike[str] | None = None) -> list[ArtifactVersion]:
        """Train what ``request`` asks for and push every artifact it wrote, with lineage; the pushed versions.

        A guidance recipe's run returns its one version (one per member with ``seeds``); a diffusion
        recipe's returns the diffusion version first, then (``joint``, ``unfreeze``) the critic it
        trained, pushed as ``guidance/<name>-critic``, member by member in seed order. ``name``
        defaults to ``default_name`` filled in (``{dataset}``, ``{algo}``, ``{mode}``), else
        ``<dataset name>-<algo>`` (diffusion: ``-<mode>`` too). With a guidance
        (``gfdt``, ``unfreeze``, ``gai``) the pairing is checked first and a FAIL raises
        :class:`~modhub.errors.IncompatibleComposition` unless ``request.force``; the diffusion
        model's ``guided_by`` edge names that exact guidance version with ``frozen``.
        ``continue_from``: a run folder kept (``keep_run``) by this same request at another budget whose newest
        checkpoint is short of this budget; this run starts from it, so a budget that was too short costs only the
        extra steps, and a longer run stopped early gives any budget past its last checkpoint
        (:func:`modhub.training.run.continue_run` says when that is the same run, and refuses otherwise).
        """
        from modhub.training.run import TrainingData, run_request

        parents, members, pinned, name, run_dir = self._placed(request, name, default_name, migrate=True)
        dv = parents["dataset"]
        dart = self.load(dv.pinned_ref)
        guidance: Artifact | list[Artifact] | None = None
        policy: Artifact | None = None
        report: CompatReport | list[CompatReport] | None = None
        if "guidance" in parents:
            guidance = self.load(parents["guidance"].pinned_ref)
            report = self._alignment(parents["guidance"], guidance, dv, dart)
        elif members:  # one guidance per member seed, each checked against the data on its own
            guidance = [self.load(g.pinned_ref) for g in members]
            report = [self._alignment(g, art, dv, dart) for g, art in zip(members, guidance, strict=True)]
        if "policy" in parents:
            policy = self.load(parents["policy"].pinned_ref)
        data = TrainingData.take(dart)
        del dart  # the run holds the only reference now, and lets go once its sampler has copied the arrays
        outs = run_request(pinned, data, out_dir=run_dir, guidance=guidance, policy=policy, alignment=report,
                           progress=progress, continue_from=continue_from)
        flat = [o for member in outs for o in member]
        names = {"guidance": name, "diffusion": name, "critic": validate_name(f"{name}-critic")}
        versions = self._publish(flat, names, parents, alias, members)
        self._finish(run_dir, keep_run)
        return versions

    # ------------------------------------------------------------------ guidance
    def train_guidance_members(self, dataset_ref: str | Ref, *, algo: str, steps: int, seeds: Sequence[int],
                               name: str | None = None, alias: str | None = None, keep_run: bool = False,
                               progress: bool | None = False, continue_from: str | os.PathLike[str] | None = None,
                               **options: Any) -> list[ArtifactVersion]:
        """S seeds of :meth:`train_guidance` trained as one stacked model; one pushed version per member, in seed order.

        Each member is an ordinary ``guidance/NAME`` version (its own seed, lineage and manifest,
        ``details.members`` naming the members run); ``alias`` ends on the last member pushed.
        """
        options.pop("seed", None)
        request = TrainRequest.of(dataset=str(dataset_ref), algo=algo, steps=steps, seeds=seeds, **options)
        get_recipe(algo, "guidance")
        return self.train_request(request, name=name, alias=alias, keep_run=keep_run, progress=progress,
                                  continue_from=continue_from)

    def train_guidance(self, dataset_ref: str | Ref, *, algo: str, steps: int, seed: int = 0,
                       name: str | None = None, policy_ref: str | Ref | None = None, alias: str | None = None,
                       keep_run: bool = False, progress: bool | None = False,
                       continue_from: str | os.PathLike[str] | None = None, **options: Any) -> ArtifactVersion:
        """Train a guidance module (``iql`` or ``td``) on a hub dataset and push it as ``guidance/NAME``.

        ``name`` defaults to ``<dataset name>-<algo>``; ``policy_ref`` (a diffusion ref) makes a TD
        critic of that policy instead of the behaviour policy. ``options`` are the request's fields
        (:meth:`TrainRequest.of`: ``batch_size``, ``hidden``, ``conventions``, ``backup``, ``overrides``, ...).
        Returns the pushed version.
        """
        get_recipe(algo, "guidance")
        request = TrainRequest.of(dataset=str(dataset_ref), algo=algo, steps=steps, seed=seed,
                                  policy=str(policy_ref) if policy_ref is not None else None, **options)
        (version,) = self.train_request(request, name=name, alias=alias, keep_run=keep_run, progress=progress,
                                        continue_from=continue_from)
        return version

    # ------------------------------------------------------------------ diffusion
    def check_training_alignment(self, guidance_ref: str | Ref, dataset_ref: str | Ref) -> CompatReport:
        """The compatibility report of a guidance against a dataset it would guide training on.

        The dataset's side is put in the guidance's normalisation conventions (its statistics on
        this dataset), so that the same data gives the same normstats digest and a PASS. Computed
        once and stored, like every compatibility report.
        """
        gv, gart = self._load_kind(guidance_ref, "guidance", "--guidance")
        dv, dart = self._load_kind(dataset_ref, "dataset", "the dataset")
        return self._alignment(gv, gart, dv, dart)

    def _alignment(self, gv: ArtifactVersion, gart: Artifact, dv: ArtifactVersion, dart: Artifact) -> CompatReport:
        """The stored report of (guidance, dataset) under the default (gradient) settings, or computed and stored.

        The composer's store answers it (the dataset put in the guidance's frame there, see
        :func:`modhub.hub.compose.dataset_in_guidance_frame`); the loaded artifacts are handed over so
        a new question loads nothing twice.
        """
        from modhub.compose.policy import ComposeSettings

        return self._compat_stored(gv, dv, ComposeSettings(), 0, 1, {gv.sha256: gart, dv.sha256: dart}).report

    def train_diffusion(self, dataset_ref: str | Ref, *, algo: str, mode: str, steps: int, seed: int = 0,
                        guidance_ref: str | Ref | Sequence[str | Ref] | None = None, name: str | None = None,
                        force: bool = False,
                        alias: str | None = None, keep_run: bool = False, seeds: Sequence[int] | None = None,
                        progress: bool | None = False, continue_from: str | os.PathLike[str] | None = None,
                        **options: Any) -> list[ArtifactVersion]:
        """Train a diffusion policy on a hub dataset; push it (and a critic it trained) with lineage.

        The keyword form of :meth:`train_request`: ``options`` are the request's fields
        (:meth:`TrainRequest.of`: ``hidden``, ``diffusion_steps``, ``eta``, ``warmup_steps``,
        ``batch_size``, ``eval_every``, ``overrides``, ...). ``name`` defaults to
        ``<dataset name>-<algo>-<mode>``. ``seeds`` trains those seeds as one stacked model and
        returns every member's versions, member by member in seed order (diffusion, then its critic);
        with ``seeds``, ``guidance_ref`` may be a list of refs, one per seed in seed order, each
        member then guided by its own (the paper's cells: seed s's diffusion on seed s's guidance).
        """
        get_recipe(algo, "diffusion")
        refs: str | tuple[str, ...] | None = None
        if isinstance(guidance_ref, str | Ref):
            refs = str(guidance_ref)
        elif guidance_ref is not None:
            refs = tuple(str(r) for r in guidance_ref)
        request = TrainRequest.of(dataset=str(dataset_ref), algo=algo, mode=mode, steps=steps,
                                  **({"seeds": seeds} if seeds is not None else {"seed": seed}),
                                  guidance=refs, force=force, **options)
        return self.train_request(request, name=name, alias=alias, keep_run=keep_run, progress=progress,
                                  continue_from=continue_from)

    def train(self, dataset_ref: str | Ref, *, algo: str, steps: int, seed: int = 0, name: str | None = None,
              alias: str | None = None, keep_run: bool = False, **options: Any) -> list[ArtifactVersion]:
        """The published baseline: critic and diffusion trained together (``mode="joint"``), both pushed.

        Returns ``[diffusion, critic]``; the critic is ``guidance/<name>-critic`` so it can be
        swapped into other policies later. ``name`` defaults to ``<dataset name>-<algo>``.
        """
        if "mode" in options or "guidance_ref" in options:
            raise ConfigError("train() is the joint mode and takes no mode or guidance; use train_diffusion()")
        dv = self.resolve(_typed(dataset_ref, "dataset", "the dataset"))
        return self.train_diffusion(dv.pinned_ref, algo=algo, mode="joint", steps=steps, seed=seed,
                                    name=name or f"{dv.name}-{algo}", alias=alias, keep_run=keep_run, **options)
