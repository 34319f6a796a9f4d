"""Inference-guidance configs and what each asks of its critics, without torch.

The strategies that run them are in :mod:`modhub.guidance.inference`; the configs live here so that
the composer (``requirements`` of a composition, :mod:`modhub.compose.settings`) and the registry
commands that show a stored report can read and validate them without importing torch.
:func:`requires_of` is the one place that says which capabilities each strategy needs per critic slot.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter, model_validator

from modhub.config import FrozenConfig, parse_config
from modhub.errors import ConfigError
from modhub.guidance.capabilities import Q_GRAD, Q, V

#: How a twin-Q ensemble is reduced to one value per sample.
QReduce = Literal["min", "mean"]


class SelectionConfig(FrozenConfig):
    """Pick one of ``n_candidates`` samples per state by the critic's value."""

    name: Literal["select"] = "select"
    n_candidates: int = Field(50, ge=1)
    mode: Literal["argmax", "softmax"] = "argmax"
    temperature: float = Field(1.0, gt=0)
    value: Literal["q", "advantage"] = "q"
    q_reduce: QReduce = "min"

    @classmethod
    def idql(cls, n_candidates: int = 64) -> SelectionConfig:
        """IDQL's original: greedy argmax of min Q over N candidates."""
        return cls(n_candidates=n_candidates)

    @classmethod
    def dql(cls) -> SelectionConfig:
        """DQL's original: 50 candidates, a draw from softmax(min Q)."""
        return cls(n_candidates=50, mode="softmax", temperature=1.0)

    @classmethod
    def cleandiffuser(cls, w: float, n_candidates: int = 50, value: Literal["q", "advantage"] = "q") -> SelectionConfig:
        """CleanDiffuser's multinomial over ``softmax(value·w)`` (per-task ``w``)."""
        return cls(n_candidates=n_candidates, mode="softmax", temperature=1.0 / w, value=value)


class GradientShiftConfig(FrozenConfig):
    """``a ← a + λ·∇ₐQ/(‖∇ₐQ‖ + ε)`` at each reverse step (``scale`` is λ)."""

    name: Literal["gradient_shift"] = "gradient_shift"
    scale: float = Field(0.05, ge=0)
    eps: float = Field(1e-6, gt=0)
    at: Literal["x_t", "mean", "x0"] = "x_t"
    q_reduce: QReduce = "min"
    last_steps: int | None = Field(None, ge=1)
    select: SelectionConfig | None = None


class DoubleGuidanceConfig(FrozenConfig):
    """Two critics at inference: shift by one (or both, averaged), select by the other."""

    name: Literal["double"] = "double"
    mode: Literal["shift_select", "average_shift"] = "shift_select"
    shift: GradientShiftConfig = Field(default_factory=GradientShiftConfig)
    select: SelectionConfig | None = Field(default_factory=SelectionConfig)

    @model_validator(mode="after")
    def _one_selection(self) -> DoubleGuidanceConfig:
        if self.shift.select is not None:
            raise ConfigError("double guidance: put the selection in 'select' (critic 1), not in 'shift.select'")
        if self.mode == "shift_select" and self.select is None:
            raise ConfigError("double guidance mode 'shift_select' needs a 'select' config for the second critic")
        return self


class NoGuidanceConfig(FrozenConfig):
    """Plain sampling, one action per state."""

    name: Literal["none"] = "none"


AnyInferenceConfig = NoGuidanceConfig | SelectionConfig | GradientShiftConfig | DoubleGuidanceConfig
InferenceConfig = Annotated[AnyInferenceConfig, Field(discriminator="name")]
_ADAPTER: TypeAdapter[AnyInferenceConfig] = TypeAdapter(InferenceConfig)


def parse_inference_config(config: Any) -> AnyInferenceConfig:
    """A typed inference-guidance config from a dict (e.g. an eval manifest) or a config."""
    return parse_config(_ADAPTER, config, "inference guidance")


def _selection_requires(config: SelectionConfig | None) -> frozenset[str]:
    if config is None:
        return frozenset()
    return frozenset({Q, V}) if config.value == "advantage" else frozenset({Q})


def requires_of(config: AnyInferenceConfig) -> tuple[frozenset[str], ...]:
    """Per critic slot, the capabilities the strategy of ``config`` needs (``()`` for no guidance)."""
    if isinstance(config, NoGuidanceConfig):
        return ()
    if isinstance(config, SelectionConfig):
        return (_selection_requires(config),)
    if isinstance(config, GradientShiftConfig):
        return (frozenset({Q_GRAD}) | _selection_requires(config.select),)
    sel = _selection_requires(config.select)
    if config.mode == "shift_select":
        return (frozenset({Q_GRAD}), sel)
    return (frozenset({Q_GRAD}), frozenset({Q_GRAD}) | sel)
