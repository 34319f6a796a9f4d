"""The manifest: the typed, content-intrinsic description stored inside every artifact.

The composer queries these fields (kind, algo, env, dims, action bounds, dataset and
normalisation digests) without loading tensors, so they are typed here rather than buried in a
free dict. Everything kind-specific (Q statistics, dataset return statistics...) goes in
``details``; for diffusion and guidance artifacts those details follow a typed, versioned layout
(:mod:`modhub.artifacts.details`), validated here whenever a manifest is built or read and offered
to readers as :meth:`Manifest.diffusion_details` / :meth:`Manifest.guidance_details`.
Registry-assigned facts (version numbers, aliases, creation time) never appear here: they would
make identical weights hash differently and break dedup.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from modhub.artifacts.details import AnyDetails, DetailsError, DiffusionDetails, GuidanceDetails, parse_details
from modhub.config import FrozenConfig, canonical_json
from modhub.errors import ManifestError

#: Artifact kinds. ``policy`` is a composition (guidance + diffusion + normstats).
Kind = Literal["dataset", "guidance", "diffusion", "policy", "normstats"]
KINDS: tuple[str, ...] = get_args(Kind)

#: On-disk format version written as ``modhub.format``; readers refuse other values.
FORMAT_VERSION = 1

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_TOKEN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")


class Architecture(FrozenConfig):
    """Which builder makes the network and with what arguments: enough to rebuild it exactly."""

    name: str = Field(min_length=1, max_length=128)
    config: dict[str, Any] = Field(default_factory=dict)


class Manifest(FrozenConfig):
    """What an artifact is: validated on write, on read, and against the registry row on load."""

    kind: Kind
    algo: str | None = None
    env_id: str | None = Field(default=None, min_length=1, max_length=200)
    obs_dim: int | None = Field(default=None, ge=1)
    act_dim: int | None = Field(default=None, ge=1)
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    dataset_digest: str | None = None
    normstats_digest: str | None = None
    architecture: Architecture | None = None
    training: dict[str, Any] = Field(default_factory=dict)
    code_version: str | None = None
    seed: int | None = None
    metrics: dict[str, float] = Field(default_factory=dict)
    details: dict[str, Any] = Field(default_factory=dict)

    @field_validator("algo")
    @classmethod
    def _algo_token(cls, v: str | None) -> str | None:
        if v is not None and not _TOKEN.match(v):
            raise ValueError(f"algo must be a short token like 'iql' or 'dql' ([A-Za-z0-9_.+-], ≤64), got {v!r}")
        return v

    @field_validator("dataset_digest", "normstats_digest")
    @classmethod
    def _hex64(cls, v: str | None) -> str | None:
        if v is not None and not _HEX64.match(v):
            raise ValueError(f"a digest must be 64 lowercase hex characters (sha256), got {v!r}")
        return v

    @field_validator("details")
    @classmethod
    def _typed_details(cls, v: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        kind = info.data.get("kind")
        if kind is None:  # the kind itself failed: its error says so
            return v
        try:
            parse_details(kind, v, _modules(info.data.get("architecture")))
        except DetailsError as exc:
            # a custom error type: the summary then shows this message as it is (it names the field)
            raise PydanticCustomError("modhub_details", "{text}", {"text": f"{kind} artifact {exc}"}) from None
        return v

    @field_validator("metrics")
    @classmethod
    def _finite_metrics(cls, v: dict[str, float]) -> dict[str, float]:
        bad = sorted(k for k, x in v.items() if not math.isfinite(x))
        if bad:
            raise ValueError(f"metrics must be finite numbers; not finite: {bad}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Manifest:
        for side in ("action_low", "action_high"):
            bounds = getattr(self, side)
            if bounds is None:
                continue
            if not all(math.isfinite(b) for b in bounds):
                raise ValueError(f"{side} must be finite, got {list(bounds)}")
            if self.act_dim is None:
                raise ValueError(f"{side} is given but act_dim is not")
            if len(bounds) != self.act_dim:
                raise ValueError(f"{side} has {len(bounds)} entries but act_dim is {self.act_dim}")
        if self.action_low is not None and self.action_high is not None:
            bad = [i for i, (lo, hi) in enumerate(zip(self.action_low, self.action_high, strict=True)) if lo > hi]
            if bad:
                raise ValueError(f"action_low > action_high at dimensions {bad}")
        try:
            canonical_json(self.model_dump(mode="json"))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"manifest must be plain JSON (no NaN/inf, no objects): {exc}") from None
        return self

    def typed_details(self) -> AnyDetails | None:
        """The details in their typed layout (migrated from an older version); ``None`` for other kinds.

        The stored dict stays what the writer wrote (its bytes, its sha256); this is the reader's view.
        """
        return parse_details(self.kind, self.details, _modules(self.architecture))

    def diffusion_details(self, source: str) -> DiffusionDetails:
        """The typed details of a diffusion artifact; ``source`` names it in the error for any other kind."""
        details = self.typed_details()
        if not isinstance(details, DiffusionDetails):
            raise ManifestError(f"{source}: expected a diffusion artifact, got a {self.kind} artifact")
        return details

    def guidance_details(self, source: str) -> GuidanceDetails:
        """The typed details of a guidance artifact; ``source`` names it in the error for any other kind."""
        details = self.typed_details()
        if not isinstance(details, GuidanceDetails):
            raise ManifestError(f"{source}: expected a guidance artifact, got a {self.kind} artifact")
        return details

    def to_json(self) -> str:
        """The canonical JSON text stored as ``modhub.manifest``: equal manifests, equal bytes."""
        return canonical_json(self.model_dump(mode="json"))

    @classmethod
    def parse(cls, data: str | bytes | dict[str, Any], *, source: str = "manifest") -> Manifest:
        """Validate a manifest from JSON text or a dict; failures become one clear ManifestError."""
        try:
            obj = json.loads(data) if isinstance(data, str | bytes) else data
        except json.JSONDecodeError as exc:
            where = f"line {exc.lineno} column {exc.colno}"
            raise ManifestError(f"{source}: not valid JSON ({exc.msg} at {where})") from None
        if not isinstance(obj, dict):
            raise ManifestError(f"{source}: a manifest must be a JSON object, got {type(obj).__name__}")
        try:
            return cls.model_validate(obj)
        except ValidationError as exc:
            raise ManifestError(f"{source}: invalid manifest: {_summarise(exc)}") from None


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest JSON file (the CLI's ``--manifest``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(f"manifest file {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"cannot read manifest file {p}: {exc}") from None
    return Manifest.parse(text, source=str(p))


def _modules(architecture: Architecture | None) -> tuple[str, ...]:
    """Names of the network modules a module-bundle architecture holds (none for any other)."""
    modules = architecture.config.get("modules") if architecture is not None else None
    return tuple(modules) if isinstance(modules, dict) else ()


def _summarise(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        if err["type"] == "modhub_details":  # already names the field (details.schedule.steps: ...)
            parts.append(err["msg"])
            continue
        loc = ".".join(str(x) for x in err["loc"]) or "manifest"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)
