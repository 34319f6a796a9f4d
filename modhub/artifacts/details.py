"""The typed ``details`` of diffusion and guidance artifacts: what training records, what the composer reads.

A diffusion checkpoint means nothing without its noise schedule, sampler and inference rule, and a
critic is only usable through the capabilities it declares; those facts travel in the manifest's
``details``. They used to be a free dict that every reader probed with its own fallbacks (a step
count under ``num_steps``, ``steps`` or ``T``; a missing sampler read as DDPM by one reader and as
an error by another; missing capabilities read as ``q, q_grad`` by the loader and as none by the
checks). Here they are models, validated whenever a manifest is built or read, so each reader gets
one typed field and one answer.

**Versions.** ``details.version`` says which layout a manifest's details follow:

- absent (``1``): written before the layout was typed. :func:`parse_details` migrates it to the
  current model: a schedule's step count under ``num_steps`` or ``T`` becomes ``steps`` (the
  fallback order the checks used: ``num_steps``, ``steps``, ``T``); a missing or empty sampler is
  DDPM's default (what the composer sampled with); an empty inference rule is none; missing
  capabilities are those of the modules the artifact holds (``q`` and ``q_grad`` for a ``q``
  network, ``v`` for a ``v`` network: what the writer has always derived); an empty ``q_stats`` is
  none. Keys this layout does not know are left out of the typed view (the version had no schema),
  and stay in the stored manifest untouched.
- :data:`DETAILS_VERSION` (``2``): the current layout, validated strictly (unknown keys refused).

Every field may be absent (an artifact pushed with a hand-written manifest records only what its
author gave): absent means *not recorded*, and the job that needs a field says so
(:meth:`DiffusionDetails.sampling`), rather than a reader guessing a value. The stored JSON is what
the writer wrote; the models are the reader's view of it, so old artifacts keep their bytes and
their sha256.

Plain records that no code decides on (the training curve, periodic evaluations, the normalisation
and sketch metadata, which their own codecs validate with the tensors) are typed as JSON objects.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any, Final, Literal

from pydantic import Field, ValidationError, ValidatorFunctionWrapHandler, field_validator

from modhub.config import FrozenConfig
from modhub.diffusion.configs import (
    AnySamplerConfig,
    AnyScheduleConfig,
    DDPMConfig,
    SamplerConfig,
    ScheduleConfig,
)
from modhub.errors import ConfigError, ManifestError
from modhub.guidance.capabilities import CAPABILITIES, Q_GRAD, Q, QStats, V
from modhub.guidance.configs import InferenceConfig

#: The layout new artifacts write as ``details.version``; an absent version is layout 1.
DETAILS_VERSION: Final = 2
#: The details key holding the layout version.
VERSION_KEY: Final = "version"
#: where a version-1 schedule's step count was read, in that order (the checks' old fallbacks)
_V1_STEP_KEYS: Final = ("num_steps", "steps", "T")

_HEX64 = r"^[0-9a-f]{64}$"


class DetailsError(ValueError):
    """Invalid details: the message names the field; the manifest's reader adds the artifact."""


class SelectionCritic(FrozenConfig):
    """Which network of its own critic artifact a diffusion recipe's ``act()`` ranked candidates with."""

    sha256: str = Field(pattern=_HEX64)
    network: Literal["q", "q_target"]


class GuidanceLink(FrozenConfig):
    """The guidance a diffusion run trained against (its registry edge ``guided_by`` says the same)."""

    sha256: str = Field(pattern=_HEX64)
    frozen: bool
    #: ``gai`` runs: BC training, the guidance used only at inference
    inference_only: bool = False
    #: digest of the frozen critic's weights, checked before and after the run
    module_digest: str | None = None


class MembersRecord(FrozenConfig):
    """The members run (S seeds trained as one stacked model) an artifact is one member of."""

    run: str
    seeds: tuple[int, ...]
    seed: int
    stacked: bool


class ContinuedRecord(FrozenConfig):
    """The kept run of the same request at another budget whose newest checkpoint this run started from.

    The weights are those of one run trained to this budget, bit for bit (the loop resumes exactly,
    and only budget-free recipes may be continued: :func:`modhub.training.run.continue_run`); this
    says where its first ``steps`` (the checkpoint's step) were trained.
    """

    run: str
    steps: int = Field(ge=1)
    checkpoint: str


class _Details(FrozenConfig):
    """What diffusion and guidance details share: the version, the data's frame and the run's records."""

    version: Literal[2] = DETAILS_VERSION
    #: the training data's normalisation metadata (its tensors are under ``normstats/``)
    normstats: dict[str, Any] | None = None
    #: the training data's state-action sketch metadata (its tensors are under ``sketch/``)
    sketch: dict[str, Any] | None = None
    members: MembersRecord | None = None
    continued_from: ContinuedRecord | None = None
    #: evenly spaced training-log windows (``{"windows": n, "points": [...]}``), drawn by ``modhub plot``
    curve: dict[str, Any] | None = None


class DiffusionDetails(_Details):
    """``details`` of a ``diffusion`` artifact."""

    role: Literal["diffusion"] | None = None
    #: the noise schedule the denoiser was trained under
    schedule: ScheduleConfig | None = None
    #: the default sampler (DDPM, DDIM, DPM-Solver)
    sampler: SamplerConfig | None = None
    #: the recipe's own inference rule, in the composer's vocabulary (:mod:`modhub.guidance.configs`)
    inference: InferenceConfig | None = None
    #: which denoiser weights the artifact holds: the online network or its EMA
    denoiser_weights: Literal["online", "ema"] | None = None
    selection_critic: SelectionCritic | None = None
    guidance: GuidanceLink | None = None
    #: periodic evaluations of the policy during training (the learning curve's points)
    evals: dict[str, Any] | None = None

    @field_validator("schedule", "sampler", "inference", mode="wrap")
    @classmethod
    def _config_rules(cls, v: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        # a config's own cross-field rule raises ConfigError (e.g. a vp schedule's beta order); as a
        # ValueError it is reported under this field's name like any other invalid value
        try:
            return handler(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    def sampling(self, source: str) -> tuple[AnyScheduleConfig, AnySamplerConfig]:
        """The schedule and sampler that sampling from this denoiser needs, or an error naming the missing one."""
        for name in ("schedule", "sampler"):
            if getattr(self, name) is None:
                raise ManifestError(f"{source}: details.{name} is not recorded; this diffusion artifact cannot be "
                                    "sampled from (it was not written by modhub's training)")
        assert self.schedule is not None and self.sampler is not None  # checked above, for the type checker
        return self.schedule, self.sampler


class GuidanceDetails(_Details):
    """``details`` of a ``guidance`` artifact (a trained critic)."""

    #: ``guidance`` (trained as guidance) or ``critic`` (the critic a joint/unfreeze diffusion run trained)
    role: Literal["guidance", "critic"] | None = None
    #: what the critic offers (:data:`modhub.guidance.capabilities.CAPABILITIES`); absent: nothing
    capabilities: frozenset[str] = frozenset()
    #: Q statistics on its own training data (the composer's Q-scale check)
    q_stats: QStats | None = None
    #: the critic under ``q/``: the online network
    q_network: Literal["online"] | None = None
    #: the module holding the target network, when the run that trained it kept one
    target_network: Literal["q_target"] | None = None
    #: the diffusion run that trained this critic (``"<algo> <mode>"``)
    trained_with: str | None = None

    @field_validator("capabilities")
    @classmethod
    def _known(cls, v: frozenset[str]) -> frozenset[str]:
        unknown = sorted(v - CAPABILITIES)
        if unknown:
            raise ValueError(f"unknown capabilities {unknown} (known: {sorted(CAPABILITIES)})")
        return v


AnyDetails = DiffusionDetails | GuidanceDetails
_MODELS: dict[str, type[DiffusionDetails] | type[GuidanceDetails]] = {
    "diffusion": DiffusionDetails, "guidance": GuidanceDetails}


def _known_keys(details: Mapping[str, Any], model: type[FrozenConfig]) -> dict[str, Any]:
    return {k: v for k, v in details.items() if k in model.model_fields}


def _diffusion_v1(details: Mapping[str, Any]) -> dict[str, Any]:
    out = _known_keys(details, DiffusionDetails)
    schedule = details.get("schedule")
    if isinstance(schedule, Mapping):
        steps = next((schedule[k] for k in _V1_STEP_KEYS if schedule.get(k)), None)
        rest = {k: v for k, v in schedule.items() if k not in _V1_STEP_KEYS}
        out["schedule"] = rest if steps is None else {**rest, "steps": steps}
    if not details.get("sampler"):
        out["sampler"] = DDPMConfig().model_dump(mode="json")
    if not details.get("inference"):
        out.pop("inference", None)
    return out


def _guidance_v1(details: Mapping[str, Any], modules: Collection[str]) -> dict[str, Any]:
    out = _known_keys(details, GuidanceDetails)
    if details.get("capabilities") is None:
        out["capabilities"] = sorted({*((Q, Q_GRAD) if "q" in modules else ()), *((V,) if "v" in modules else ())})
    if not details.get("q_stats"):
        out.pop("q_stats", None)
    return out


def migrate_v1(kind: str, details: Mapping[str, Any], modules: Collection[str] = ()) -> dict[str, Any]:
    """Version-1 (unversioned) details of a ``kind`` artifact in the current layout (see the module docstring).

    ``modules`` are the network modules the artifact holds (``architecture.config["modules"]``),
    from which a version-1 guidance without recorded capabilities gets the ones its writer derived.
    """
    out = _diffusion_v1(details) if kind == "diffusion" else _guidance_v1(details, modules)
    return {**out, VERSION_KEY: DETAILS_VERSION}


def _where(exc: ValidationError, data: Mapping[str, Any]) -> str:
    """Each error as ``details.<field path>: <message>``, the path as the stored JSON spells it.

    pydantic puts a tagged union's tag into the path (``schedule.vp.steps``); it is dropped where
    it is the value's ``name`` rather than a key of it, so the path is one a reader can look up.
    """
    parts = []
    for err in exc.errors():
        path: list[str] = []
        node: Any = data
        for x in err["loc"]:
            if isinstance(node, Mapping) and x not in node and node.get("name") == x:
                continue  # the discriminator tag, not a key
            path.append(str(x))
            node = node.get(x) if isinstance(node, Mapping) else (
                node[x] if isinstance(node, list) and isinstance(x, int) and x < len(node) else None)
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"details.{'.'.join(path)}: {msg}" if path else f"details: {msg}")
    return "; ".join(parts)


def parse_details(kind: str, details: Mapping[str, Any], modules: Collection[str] = ()) -> AnyDetails | None:
    """The typed details of a ``kind`` artifact, migrated to the current version (``None``: a kind without a layout).

    Raises :class:`DetailsError` naming the field when the details do not fit their layout.
    """
    model = _MODELS.get(kind)
    if model is None:
        return None
    version = details.get(VERSION_KEY, 1)
    if type(version) is not int or version not in (1, DETAILS_VERSION):
        raise DetailsError(f"details.{VERSION_KEY}: {version!r} is not a details layout this modhub reads "
                           f"(1, written without a version, or {DETAILS_VERSION})")
    data = migrate_v1(kind, details, modules) if version == 1 else details
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        migrated = " (after migrating version-1 details)" if version == 1 else ""
        raise DetailsError(_where(exc, data) + migrated) from None
