"""The hub's composer side: stored compatibility reports, ``policy`` artifacts, stored evaluations.

The pure parts live below: :mod:`modhub.compose` answers "can this guidance steer this diffusion
model?" and builds the policy, :mod:`modhub.eval` rolls it out, :mod:`modhub.registry.results`
stores the answers. This mixin joins them with refs:

* :meth:`compat` resolves both refs to their bytes and asks the store first; a report is computed
  once per (guidance sha256, diffusion sha256, checker version, critic capabilities required).
  A dataset on the diffusion side is the check frozen-guidance training makes, and is always
  answered as training asks it (:func:`dataset_in_guidance_frame`), so the composer and
  ``train_diffusion`` share one stored answer per key.
* :meth:`compose` refuses a FAIL unless ``force`` and registers a ``policy`` artifact: no tensors,
  a manifest whose ``details.composition`` holds the resolved parts, the settings, the reports,
  the verdict and ``forced``; ``composed_of`` lineage to each part. Identical compositions are
  identical bytes, so composing twice returns the same version.
* :meth:`evaluate` keys a stored result by what actually runs (each part's sha256 and the inference
  config of the built policy), the environment record and the seeds; asking again returns it.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import computed_field

from modhub.artifacts import Artifact, Manifest
from modhub.compose.checks import CHECKER_VERSION, CompatReport, Status, verdict_of
from modhub.compose.settings import ComposeSettings, native_settings, requirements
from modhub.config import FrozenConfig, canonical_digest, resolve_device
from modhub.errors import ConfigError, IncompatibleComposition, ManifestError, ModhubError
from modhub.eval.envs import EnvSpec, env_spec
from modhub.eval.video import VideoResult
from modhub.hub import plots
from modhub.hub.plots import ScorePoint
from modhub.registry import (
    ArtifactVersion,
    CompatQuestion,
    EvalQuestion,
    Registry,
    ResultStore,
    Store,
    StoredCompat,
    StoredEval,
)

if TYPE_CHECKING:
    from modhub.compose.policy import ComposedPolicy
    from modhub.data.normstats import NormStats

#: ``details`` key of a ``policy`` artifact's manifest holding its composition record.
COMPOSITION_KEY = "composition"
COMPOSITION_FORMAT = 1
#: ``details`` key where training records its learning curve (``modhub.training.run``).
CURVE_KEY = plots.CURVE_KEY


class PartRef(FrozenConfig):
    """One part of a composition in resolved form."""

    kind: str
    name: str
    version: int
    sha256: str

    @classmethod
    def of(cls, v: ArtifactVersion) -> PartRef:
        return cls(kind=v.kind, name=v.name, version=v.version, sha256=v.sha256)

    @property
    def ref(self) -> str:
        return f"{self.kind}/{self.name}:v{self.version}"

    @property
    def pinned(self) -> str:
        return f"{self.ref}@sha256:{self.sha256}"


class CompatRecord(FrozenConfig):
    """A stored report with its storage facts (``computed``: this call computed it)."""

    report: CompatReport
    requires: tuple[str, ...]
    created_at: datetime
    computed: bool = False

    def to_json(self) -> dict[str, Any]:
        return {**self.report.model_dump(mode="json"), "requires": list(self.requires),
                "created_at": self.created_at.isoformat(), "computed": self.computed}


class CompatMatrix(FrozenConfig):
    """Verdicts of every guidance (rows) against every diffusion model (columns)."""

    guidance: tuple[str, ...]
    diffusion: tuple[str, ...]
    verdicts: dict[str, dict[str, str]]
    computed: int = 0

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class EvalRecord(StoredEval):
    """A stored evaluation of one composition, as the hub hands it out.

    It *is* the registry's :class:`StoredEval` (one field list, not a copy of it), plus what the
    caller asked about: ``target`` as written, ``reused`` (answered from the store, not rolled out)
    and the ``video`` made this time.
    """

    target: str
    reused: bool
    video: VideoResult | None = None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def normalized_score(self) -> float | None:
        """The mean D4RL-normalised score (the store's ``normalized_mean``), under the name eval results use."""
        return self.normalized_mean

    @classmethod
    def of(cls, s: StoredEval, target: str, video: VideoResult | None = None) -> EvalRecord:
        return cls(**dict(s), target=target, reused=not s.computed, video=video)

    @property
    def parts(self) -> str:
        """``guidance + diffusion`` (or the diffusion alone) for tables."""
        gs = [g for g in (self.guidance_ref, self.guidance2_ref) if g]
        return " + ".join([*gs, self.diffusion_ref])

    def summary(self) -> str:
        return f"{self.target}: {self.result.summary()}" + ("  (stored result)" if self.reused else "")

    def to_json(self) -> dict[str, Any]:
        out = self.model_dump(mode="json", exclude={"result"})
        out["return_ci95"] = list(self.result.return_ci95)
        out["lengths"] = self.result.lengths
        out["env"] = self.result.env.model_dump(mode="json")
        out["ci_method"] = self.result.ci_method
        return out


class ReportFiles(FrozenConfig):
    """What :meth:`ComposeHubMixin.report` wrote."""

    out: str
    files: tuple[str, ...]
    curves: int
    scores: int

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


@dataclass
class _Plan:
    """A resolved composition before it is built: which bytes, which settings."""

    diffusion: ArtifactVersion
    guidance: list[ArtifactVersion]
    settings: ComposeSettings
    native: bool
    policy: ArtifactVersion | None
    target: str


def _progress(enabled: bool, total: int, what: str) -> Any:
    """A rich progress bar on stderr (stdout stays clean for refs and JSON), or None."""
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                   console=Console(stderr=True), transient=True)
    bar.start()
    bar.add_task(what, total=total)
    return bar


def dataset_in_guidance_frame(guidance: Artifact, dataset: Artifact) -> NormStats:
    """The dataset's statistics in the guidance's normalisation conventions (its obs and reward conventions).

    A dataset artifact carries no normstats of its own; computing them in the guidance's
    conventions makes the same data give the same digest (a PASS), as GFDT assumes. The frame is a
    function of the guidance's bytes and the dataset's bytes alone, so the stored report's key
    (both sha256s) already names it: there is only one dataset-side question per key.
    """
    from modhub.algos.common import DataConventions
    from modhub.artifacts.codecs import normstats_from_artifact
    from modhub.training.run import TrainingData

    frame = normstats_from_artifact(guidance)
    return TrainingData.of(dataset).normstats(DataConventions(obs=frame.obs_convention,
                                                              reward=frame.reward_convention))


def _match(pattern: str | None, v: ArtifactVersion) -> bool:
    """A glob against the name, or against ``name:vN`` / ``kind/name:vN`` when it says so."""
    if pattern is None:
        return True
    subject = v.ref if "/" in pattern else (f"{v.name}:v{v.version}" if ":" in pattern else v.name)
    return fnmatch.fnmatchcase(subject, pattern)


class ComposeHubMixin:
    """Compatibility reports, compositions and evaluations on a :class:`modhub.Hub`."""

    registry: Store

    # ------------------------------------------------------------------ plumbing

    @property
    def results(self) -> ResultStore:
        store = self.__dict__.get("_results")
        if store is None:
            # the default result store keeps its reports in a local registry's database; any other store
            # (a hub server's client) comes with its own, else the first stored report fails obscurely
            if not isinstance(self.registry, Registry):
                raise ConfigError(f"a hub on a {type(self.registry).__name__} has no result store: pass results= "
                                  "with store= (modhub.server.client.remote_hub passes RemoteResults)")
            store = self.__dict__["_results"] = ResultStore(self.registry)
        return store

    def _version(self, ref: str, kinds: Sequence[str], role: str) -> ArtifactVersion:
        v = self.registry.resolve(ref)
        if v.kind not in kinds:
            raise ConfigError(f"{role} must be a {' or '.join(kinds)} artifact; {ref!r} is {v.ref}")
        return v

    def _load(self, v: ArtifactVersion) -> Artifact:
        return self.registry.load(v.pinned_ref)

    def native_settings(self, diffusion_ref: str) -> ComposeSettings:
        """The diffusion model's own inference rule as compose settings (its candidates, selection, temperature).

        Why: a guidance swapped in for a model's own critic is compared fairly only when it is used
        the way that critic was (DQL's softmax draw over 50 candidates, IDQL's argmax over 64), not
        with the composer's gradient default. The demo and ``--mode native`` read it here; the sweep's
        cross cells read the same rule from their task records through
        :func:`modhub.compose.settings.native_settings`.

        A ``bc`` model's own rule draws one sample and asks no critic. Composed with a guidance it is the
        paper's GAI (BC training, guidance at inference only), so its rule is the one its recipe's ``gai``
        run records (:meth:`modhub.algos.base.DiffusionRecipeConfig.gai_rule`: DQL's softmax draw over 50
        candidates, IDQL's argmax over 64), read off the recipe config the model records.
        """
        d = self._version(diffusion_ref, ("diffusion",), "the diffusion model")
        m = d.manifest
        if m.training.get("mode") == "bc":
            from modhub.algos.base import DiffusionRecipeConfig
            from modhub.algos.recipes import get_recipe

            if not m.algo or not isinstance(m.training.get("recipe"), dict):
                raise ManifestError(f"{d.ref}: a bc model whose manifest records no recipe config: its recipe's "
                                    "guided rule (GAI) cannot be read; give the rule (--mode select ...)")
            config = get_recipe(m.algo, "diffusion").config.model_validate(m.training["recipe"])
            assert isinstance(config, DiffusionRecipeConfig)  # every diffusion recipe's config is one
            return ComposeSettings.model_validate(native_settings(config.gai_rule().guidance()))
        return ComposeSettings.model_validate(native_settings(m.diffusion_details(d.ref).inference))

    # ------------------------------------------------------------------ compatibility

    def _compat_stored(self, g: ArtifactVersion, d: ArtifactVersion, settings: ComposeSettings, slot: int,
                       n_guidance: int, arts: dict[str, Artifact] | None = None) -> CompatRecord:
        req = requirements(settings, n_guidance)
        need = req[slot] if slot < len(req) else frozenset()
        q = CompatQuestion(guidance_sha256=g.sha256, diffusion_sha256=d.sha256, checker_version=CHECKER_VERSION,
                           requires=tuple(sorted(need)), guidance_ref=g.ref, diffusion_ref=d.ref)
        cache = arts if arts is not None else {}

        def compute() -> dict[str, Any]:
            from modhub.compose.policy import check_pair  # torch: only when a report is computed

            for v in (g, d):
                if v.sha256 not in cache:
                    cache[v.sha256] = self._load(v)
            frame = dataset_in_guidance_frame(cache[g.sha256], cache[d.sha256]) if d.kind == "dataset" else None
            report = check_pair(cache[g.sha256], cache[d.sha256], guidance_ref=g.ref, diffusion_ref=d.ref,
                                settings=settings, slot=slot, n_guidance=n_guidance, diffusion_normstats=frame)
            return report.model_dump(mode="json")

        return self._record(self.results.compat(q, compute), g, d)

    @staticmethod
    def _record(s: StoredCompat, g: ArtifactVersion, d: ArtifactVersion) -> CompatRecord:
        report = CompatReport.model_validate(s.report)
        if (report.guidance_ref, report.diffusion_ref) != (g.ref, d.ref):
            # the same bytes asked about under other refs: show the refs asked about
            report = report.model_copy(update={"guidance_ref": g.ref, "diffusion_ref": d.ref})
        return CompatRecord(report=report, requires=s.requires, created_at=s.created_at, computed=s.computed)

    def compat_record(self, guidance_ref: str, diffusion_ref: str, *, settings: ComposeSettings | None = None,
                      slot: int = 0, n_guidance: int = 1) -> CompatRecord:
        """:meth:`compat` plus when the report was stored and whether this call computed it."""
        g = self._version(guidance_ref, ("guidance",), "the guidance")
        d = self._version(diffusion_ref, ("diffusion", "dataset"), "the diffusion side")
        return self._compat_stored(g, d, settings or ComposeSettings(), slot, n_guidance)

    def compat(self, guidance_ref: str, diffusion_ref: str, *, settings: ComposeSettings | None = None,
               slot: int = 0, n_guidance: int = 1) -> CompatReport:
        """The compatibility report of a guidance with a diffusion model, computed once and stored.

        The diffusion side may also be a dataset: the check frozen-guidance training makes.

        ``settings`` matter only through what the strategy needs from the critic (gradient guidance
        needs a differentiable Q, advantage selection a V); ``slot``/``n_guidance`` say which critic
        of a double guidance this is.
        """
        return self.compat_record(guidance_ref, diffusion_ref, settings=settings, slot=slot,
                                  n_guidance=n_guidance).report

    def compat_matrix(self, guidance_pattern: str | None = None, diffusion_pattern: str | None = None, *,
                      all_versions: bool = False, progress: bool = False) -> CompatMatrix:
        """Verdicts of every matching guidance against every matching diffusion model (gradient guidance).

        Missing reports are computed and stored. Patterns are globs on the name (``hopper-*``), or on
        ``name:vN`` / ``kind/name:vN`` when they contain ``:`` / ``/``; only the newest version of each name
        takes part unless ``all_versions``.
        """
        latest = not all_versions
        gs = [v for v in self.registry.ls("guidance", latest_only=latest) if _match(guidance_pattern, v)]
        ds = [v for v in self.registry.ls("diffusion", latest_only=latest) if _match(diffusion_pattern, v)]
        cells: dict[str, dict[str, str]] = {g.ref: {} for g in gs}
        computed = 0
        arts: dict[str, Artifact] = {}
        settings = ComposeSettings()
        bar = _progress(progress and bool(gs and ds), len(gs) * len(ds), "compatibility reports")
        try:
            for g in gs:
                for d in ds:
                    rec = self._compat_stored(g, d, settings, 0, 1, arts)
                    cells[g.ref][d.ref] = rec.report.verdict.value
                    computed += int(rec.computed)
                    if bar is not None:
                        bar.advance(bar.task_ids[0])
        finally:
            if bar is not None:
                bar.stop()
        return CompatMatrix(guidance=tuple(g.ref for g in gs), diffusion=tuple(d.ref for d in ds), verdicts=cells,
                            computed=computed)

    def compat_ls(self, verdict: str | None = None) -> list[CompatRecord]:
        """Stored reports (of this checker version), optionally only PASS, WARN or FAIL."""
        return [CompatRecord(report=CompatReport.model_validate(s.report), requires=s.requires,
                             created_at=s.created_at)
                for s in self.results.list_compat(verdict=verdict, checker_version=CHECKER_VERSION)]

    # ------------------------------------------------------------------ composition

    def _check_parts(self, d: ArtifactVersion, gs: Sequence[ArtifactVersion], settings: ComposeSettings,
                     force: bool) -> tuple[list[CompatRecord], Status, bool]:
        """Reports for each guidance slot; refuse a FAIL unless ``force``: (reports, verdict, forced)."""
        arts: dict[str, Artifact] = {}
        recs = [self._compat_stored(g, d, settings, slot, len(gs), arts) for slot, g in enumerate(gs)]
        verdict = verdict_of(c for r in recs for c in r.report.checks) if recs else Status.PASS
        bad = "; ".join(r.report.summary() for r in recs if r.report.verdict is Status.FAIL)
        forced = IncompatibleComposition.refuse_fail(verdict, force, f"refusing to compose: {bad} (pass --force to "
                                                     "compose anyway; the policy then records forced: true)")
        return recs, verdict, forced

    def compose(self, guidance_ref: str, diffusion_ref: str, *, mode: str = "gradient", lam: float = 0.05,
                candidates: int = 16, guidance2: str | None = None, force: bool = False, name: str | None = None,
                settings: ComposeSettings | None = None, alias: str | None = None) -> ArtifactVersion:
        """Check, then register a ``policy`` artifact composing the diffusion model with the guidance.

        A FAIL verdict raises :class:`IncompatibleComposition` unless ``force``; ``forced`` in the
        record is true exactly when a FAIL was overridden. ``settings`` (a full
        :class:`ComposeSettings`) replaces ``mode``/``lam``/``candidates``. The default name is
        ``<diffusion>-with-<guidance>``.
        """
        if settings is None:
            settings = ComposeSettings(mode=mode, lam=lam, candidates=candidates)
        d = self._version(diffusion_ref, ("diffusion",), "the diffusion model")
        gs = [self._version(r, ("guidance",), "a guidance") for r in (guidance_ref, guidance2) if r is not None]
        recs, verdict, forced = self._check_parts(d, gs, settings, force)
        from modhub.compose.policy import compose  # torch: only when a policy is built

        # building it once proves it runs (capabilities, shapes) before anything is registered
        compose(self._load(d), [self._load(g) for g in gs], settings)
        record = {
            "format": COMPOSITION_FORMAT,
            "diffusion": PartRef.of(d).model_dump(),
            "guidance": [PartRef.of(g).model_dump() for g in gs],
            "settings": settings.model_dump(mode="json"),
            "verdict": verdict.value,
            "forced": forced,
            "checker_version": CHECKER_VERSION,
            "reports": [r.report.model_dump(mode="json") for r in recs],
        }
        m = d.manifest
        # no code_version: the record is refs and settings, so identical compositions stay identical bytes
        manifest = Manifest(kind="policy", algo="compose", env_id=m.env_id, obs_dim=m.obs_dim, act_dim=m.act_dim,
                            action_low=m.action_low, action_high=m.action_high, dataset_digest=m.dataset_digest,
                            normstats_digest=m.normstats_digest, details={COMPOSITION_KEY: record})
        lineage: list[Any] = [("composed_of", d, {"role": "diffusion"})]
        lineage += [("composed_of", g, {"role": "guidance", "slot": i}) for i, g in enumerate(gs)]
        policy_name = name or "-and-".join([f"{d.name}-with-{gs[0].name}", *(g.name for g in gs[1:])])[:100]
        return self.registry.push("policy", policy_name, tensors={}, manifest=manifest, lineage=lineage, alias=alias)

    @staticmethod
    def composition_of(v: ArtifactVersion) -> dict[str, Any]:
        """The composition record of a ``policy`` version (parts, settings, verdict, forced, reports)."""
        if v.kind != "policy":
            raise ConfigError(f"{v.ref} is a {v.kind} artifact, not a policy")
        rec = v.manifest.details.get(COMPOSITION_KEY)
        if not isinstance(rec, dict) or rec.get("format") != COMPOSITION_FORMAT:
            raise ManifestError(f"{v.ref} has no details.{COMPOSITION_KEY} record of format {COMPOSITION_FORMAT}; "
                                "it was not made by `modhub compose`")
        return rec

    def _plan(self, target: str | tuple[str, str], *, guidance2: str | None = None,
              settings: ComposeSettings | None = None, force: bool = False) -> _Plan:
        if isinstance(target, tuple):
            if len(target) != 2:
                raise ConfigError("a composition to evaluate is (guidance_ref, diffusion_ref)")
            d = self._version(target[1], ("diffusion",), "the diffusion model")
            gs = [self._version(r, ("guidance",), "a guidance") for r in (target[0], guidance2) if r is not None]
            s = settings or ComposeSettings()
            self._check_parts(d, gs, s, force)
            return _Plan(d, gs, s, False, None, " + ".join([*(g.ref for g in gs), d.ref]))
        if guidance2 is not None or settings is not None:
            raise ConfigError("guidance2 and settings apply to a (guidance, diffusion) pair, not to a stored ref")
        v = self.registry.resolve(target)
        if v.kind == "policy":
            rec = self.composition_of(v)
            d = self.registry.resolve(PartRef.model_validate(rec["diffusion"]).pinned)
            gs = [self.registry.resolve(PartRef.model_validate(p).pinned) for p in rec["guidance"]]
            return _Plan(d, gs, ComposeSettings.model_validate(rec["settings"]), False, v, v.ref)
        if v.kind == "diffusion":
            # its own guidance: the live guidance modules it was trained with, then its native inference rule
            edges = [e for e in self.registry.lineage(v.ref, direction="up", max_depth=1)
                     if e.relation == "guided_by" and e.parent_in_hub and e.parent_status == "ready"]
            # unfreeze records the pretrained guidance *and* the critic it went on training; the
            # policy acts with the critic as it was at the end of training
            trained = [e for e in edges if e.attrs.get("trained_jointly")]
            gs = [self.registry.resolve(f"{e.parent_ref}@sha256:{e.parent_sha256}") for e in (trained or edges)]
            return _Plan(v, gs[:2], ComposeSettings() if gs else ComposeSettings(mode="none"), True, None, v.ref)
        raise ConfigError(f"{v.ref} is a {v.kind} artifact: evaluate a policy or a diffusion model, or a pair "
                          "(--guidance G --diffusion D)")

    def _build(self, plan: _Plan, seed: int, device: str | None = None) -> ComposedPolicy:
        from modhub.compose.policy import compose  # torch: only when a policy is built

        d_art = self._load(plan.diffusion)
        try:
            return compose(d_art, [self._load(g) for g in plan.guidance], plan.settings, seed=seed,
                           native=plan.native, device=resolve_device(device) if device is not None else None)
        except IncompatibleComposition as exc:
            if plan.native and not plan.guidance:
                raise ConfigError(f"{plan.diffusion.ref} records an inference rule that needs a critic, and no "
                                  f"guidance it was trained with (guided_by) is in this hub: evaluate it with one, "
                                  f"e.g. --guidance G --diffusion {plan.diffusion.ref} ({exc})") from None
            raise

    def load_policy(self, ref: str, seed: int = 0) -> ComposedPolicy:
        """A runnable policy: a ``policy`` artifact, or a diffusion model alone.

        A diffusion model alone is guided by the guidance its ``guided_by`` lineage names, with its own stored
        inference rule; without one, it samples plainly.
        """
        return self._build(self._plan(ref), seed)

    # ------------------------------------------------------------------ evaluation

    @staticmethod
    def _env_of(d: ArtifactVersion) -> EnvSpec:
        """The environment a diffusion model is evaluated in: its manifest's ``env_id``.

        An id says everything: a locomotion model's is its gymnasium id, an AntMaze model's the
        evaluation id modhub registers with D4RL's fixed start, goal and observation frame
        (``modhub.data.domains.EVAL_ENV``), which its dataset records as its ``env_id``.
        """
        m = d.manifest
        if not m.env_id:
            raise ManifestError(f"{d.ref} records no env_id: there is no environment to evaluate it in")
        return env_spec(m.env_id)

    @staticmethod
    def _identity(plan: _Plan, policy: ComposedPolicy) -> tuple[str, dict[str, Any], dict[str, Any]]:
        """(composition key, composition record, inference config) of a built policy.

        They describe what actually runs (each part's bytes in slot order, the strategy and sampler configs),
        whatever ref or settings form it was asked for in.
        """
        inference = {"strategy": policy.strategy.config.model_dump(mode="json"),
                     "sampler": policy.sampler.model_dump(mode="json")}
        composition = {"diffusion": PartRef.of(plan.diffusion).model_dump(),
                       "guidance": [PartRef.of(g).model_dump() for g in plan.guidance], "inference": inference}
        key = canonical_digest({"diffusion": plan.diffusion.sha256, "guidance": [g.sha256 for g in plan.guidance],
                                "inference": inference})
        return key, composition, inference

    def _question(self, plan: _Plan, policy: ComposedPolicy, env: EnvSpec, episodes: int, seed: int,
                  num_envs: int) -> EvalQuestion:
        key, composition, inference = self._identity(plan, policy)
        g1 = plan.guidance[0] if plan.guidance else None
        g2 = plan.guidance[1] if len(plan.guidance) > 1 else None
        return EvalQuestion(
            composition_key=key, composition=composition, settings_digest=canonical_digest(inference),
            diffusion_sha256=plan.diffusion.sha256, diffusion_ref=plan.diffusion.ref,
            guidance_sha256=g1.sha256 if g1 else None, guidance_ref=g1.ref if g1 else None,
            guidance2_sha256=g2.sha256 if g2 else None, guidance2_ref=g2.ref if g2 else None,
            policy_sha256=plan.policy.sha256 if plan.policy else None,
            policy_ref=plan.policy.ref if plan.policy else None,
            env_id=env.env_id, env_version=env.version, env_digest=env.digest(), seed=seed,
            episodes=episodes, num_envs=min(num_envs, episodes))

    def evaluate(self, target: str | tuple[str, str], *, episodes: int = 10, seed: int = 0, num_envs: int = 8,
                 video: str | Path | None = None, rerun: bool = False, guidance2: str | None = None,
                 settings: ComposeSettings | None = None, force: bool = False, progress: bool = False,
                 device: str | None = None) -> EvalRecord:
        """Roll a composition out in its real environment and store the scores.

        ``target`` is a ref (a ``policy``, or a ``diffusion`` model with its own guidance) or a
        ``(guidance_ref, diffusion_ref)`` pair composed on the fly (checked like :meth:`compose`).
        Episode i starts from seed ``seed + i``; the policy's noise is seeded with ``seed``. The
        identical evaluation (same bytes, inference config, environment record, seeds, episodes,
        vector width) is answered from the store unless ``rerun``. ``video`` writes one episode
        (from ``seed``) as a GIF. ``device`` (``auto``/``cpu``/``cuda``) is where the networks run; the
        policy's noise is drawn on the CPU either way, so a device changes only float rounding.
        """
        from modhub.eval import evaluate as run_evaluation
        from modhub.eval import record_video

        if episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {episodes}")
        plan = self._plan(target, guidance2=guidance2, settings=settings, force=force)
        policy = self._build(plan, seed, device)
        env = self._env_of(plan.diffusion)
        q = self._question(plan, policy, env, episodes, seed, num_envs)
        stored = self.results.evaluation(
            q, lambda: run_evaluation(policy, env, episodes, seed, num_envs, progress=progress), rerun=rerun)
        clip = None
        if video is not None:
            clip = record_video(self._build(plan, seed), env, video, seed=seed)
        return EvalRecord.of(stored, plan.target, clip)

    def eval_ls(self, ref: str | None = None, *, guidance: str | None = None, diffusion: str | None = None,
                env_id: str | None = None) -> list[EvalRecord]:
        """Stored evaluations, of one composition or filtered.

        ``ref`` is a policy or diffusion model, resolved to what it runs; or filter by a guidance (either
        slot), a diffusion model, an environment.
        """
        comp_key = None
        target = "-"
        if ref is not None:
            plan = self._plan(ref)
            comp_key = self._identity(plan, self._build(plan, 0))[0]
            target = plan.target
        g_sha = self.registry.resolve(guidance).sha256 if guidance else None
        d_sha = self.registry.resolve(diffusion).sha256 if diffusion else None
        rows = self.results.list_eval(composition_key=comp_key, guidance_sha256=g_sha, diffusion_sha256=d_sha,
                                      env_id=env_id)
        return [EvalRecord.of(s, target if ref else (s.policy_ref or _parts(s))) for s in rows]

    # ------------------------------------------------------------------ report

    def compat_stored_matrix(self) -> tuple[CompatMatrix, dict[tuple[str, str], CompatRecord]]:
        """The matrix of the reports already stored (nothing computed), with each cell's record.

        Rows are guidance refs, columns the diffusion (or dataset) refs they were checked against.
        """
        cells: dict[tuple[str, str], CompatRecord] = {}
        for rec in self.compat_ls():
            cells[(rec.report.guidance_ref, rec.report.diffusion_ref)] = rec  # the newest answer per pair
        gs = tuple(sorted({g for g, _ in cells}))
        ds = tuple(sorted({d for _, d in cells}, key=lambda r: (not r.startswith("diffusion/"), r)))
        verdicts = {g: {d: cells[(g, d)].report.verdict.value for d in ds if (g, d) in cells} for g in gs}
        return CompatMatrix(guidance=gs, diffusion=ds, verdicts=verdicts), cells

    def score_points(self, records: Sequence[EvalRecord]) -> list[ScorePoint]:
        """Evaluations with a normalised score, as points grouped by training dataset and mode.

        The group is what a reader compares: GFDT vs joint on the same data.
        """
        names: dict[str, str] = {}
        out: list[ScorePoint] = []
        for r in records:
            if r.normalized_score is None or r.normalized_ci95 is None:
                continue
            try:
                m = self.registry.resolve(f"{r.diffusion_ref}@sha256:{r.diffusion_sha256}",
                                          include_deleted=True).manifest
            except ModhubError:
                m = None
            digest = m.dataset_digest if m is not None else None
            if digest and digest not in names:
                found = self.registry.ls("dataset", dataset_digest=digest, latest_only=True)
                names[digest] = found[0].name if found else digest[:12]
            dataset = names.get(digest or "", r.env_id)
            mode = str(m.training.get("mode")) if m is not None and m.training.get("mode") else "composed"
            low, high = r.normalized_ci95
            out.append(ScorePoint(label=r.policy_ref or r.parts, group=f"{dataset} / {mode}",
                                  mean=float(r.normalized_score), low=float(low), high=float(high)))
        return out

    def report(self, out: str | Path) -> ReportFiles:
        """PNG figures under ``out``: learning curves, scores and the stored compatibility matrix.

        The learning curve of every live guidance and diffusion version that recorded one (one panel per
        quantity, :mod:`modhub.hub.plots`), every stored evaluation as scores with 95 % intervals grouped by
        dataset and mode (also written as the table ``scores.md``), and the matrix of stored reports.
        """
        dest = Path(out)
        dest.mkdir(parents=True, exist_ok=True)
        files: list[str] = []
        curves = 0
        for v in [*self.registry.ls("guidance"), *self.registry.ls("diffusion")]:
            fig = plots.curve_figure(v.manifest, v.ref)
            if fig is None:
                continue
            path = dest / f"curve-{v.kind}-{v.name}-v{v.version}.png"
            plots.save_png(fig, path)
            files.append(str(path))
            curves += 1
        records = self.eval_ls()
        if records:
            header = ["policy", "parts", "env", "seeds", "score", "± std", "95% CI", "return"]
            rows = [_score_row(r) for r in records]
            points = self.score_points(records)
            if points:
                path = dest / "scores.png"
                plots.save_png(plots.scores_figure(points), path, dpi=120)
                files.append(str(path))
            md = dest / "scores.md"
            md.write_text("| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n"
                          + "".join("| " + " | ".join(r) + " |\n" for r in rows), encoding="utf-8")
            files.append(str(md))
        matrix, _ = self.compat_stored_matrix()
        if matrix.guidance:
            path = dest / "compat-matrix.png"
            plots.save_png(plots.matrix_figure(matrix.guidance, matrix.diffusion, matrix.verdicts), path)
            files.append(str(path))
        return ReportFiles(out=str(dest), files=tuple(files), curves=curves, scores=len(records))


def _parts(s: StoredEval) -> str:
    return " + ".join([g for g in (s.guidance_ref, s.guidance2_ref) if g] + [s.diffusion_ref])


def _score_row(r: EvalRecord) -> list[str]:
    seeds = f"{r.seeds[0]}..{r.seeds[-1]}" if len(r.seeds) > 1 else str(r.seeds[0])
    if r.normalized_score is not None and r.normalized_ci95 is not None:
        score, std = f"{r.normalized_score:.1f}", f"{r.normalized_std:.1f}"
        ci = f"[{r.normalized_ci95[0]:.1f}, {r.normalized_ci95[1]:.1f}]"
    else:
        score = std = ci = "-"
    return [r.policy_ref or "-", r.parts, f"{r.env_id}", f"{seeds} ({r.episodes} ep)", score, std, ci,
            f"{r.return_mean:.1f}"]
