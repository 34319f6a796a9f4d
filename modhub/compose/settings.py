"""What a composition is asked to do (:class:`ComposeSettings`) and what it then needs of each critic.

Apart from :mod:`modhub.compose.policy` (which builds and runs the policy, with torch) so that
stored-report commands (``modhub compat show``, ``compat ls``) can key a report by the critic
capabilities a strategy requires without importing torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import Field

from modhub.config import FrozenConfig
from modhub.errors import ConfigError
from modhub.guidance.configs import (
    AnyInferenceConfig,
    DoubleGuidanceConfig,
    GradientShiftConfig,
    NoGuidanceConfig,
    SelectionConfig,
    parse_inference_config,
    requires_of,
)

Mode = Literal["gradient", "select", "both", "none"]


class ComposeSettings(FrozenConfig):
    """Inference settings of a composition (the CLI's ``--mode --lambda --candidates --selection --temperature``).

    Selection defaults to a softmax draw at temperature 1 over Q (DQL's and EDP's rule; IDQL's original is
    greedy). Why not greedy: the argmax over many candidates finds a critic's errors. On hopper-medium, a
    stage-1 TD critic that steers its GFDT model to 95.7 by a softmax draw over 16 candidates makes it fall
    within 26 steps when greedy (20.3); the IQL guidance greedy over the DQL joint model's 16 candidates
    scores 27.0 against 62.2 by softmax (``bench/results/swap-rollouts.md``; seed 0, 20 episodes each).
    """

    mode: Mode = "gradient"
    lam: float = Field(0.05, ge=0, description="λ of the gradient shift: the most one step moves an action")
    candidates: int = Field(16, ge=1, description="candidates per state for selection")
    selection: Literal["argmax", "softmax"] = Field("softmax", description="argmax: the top candidate by Q; "
                                                    "softmax: one drawn with probability ∝ exp(Q / temperature)")
    temperature: float = Field(1.0, gt=0)
    value: Literal["q", "advantage"] = "q"
    sampler: dict[str, Any] | None = Field(None, description="override of the diffusion model's stored sampler")

    def inference_config(self, n_guidance: int) -> AnyInferenceConfig:
        """The :mod:`modhub.guidance.inference` config these settings mean for 0, 1 or 2 critics."""
        select = SelectionConfig(n_candidates=self.candidates, mode=self.selection, temperature=self.temperature,
                                 value=self.value)
        shift = GradientShiftConfig(scale=self.lam)
        if n_guidance == 0 or self.mode == "none":
            return NoGuidanceConfig()
        if n_guidance == 1:
            one: dict[str, AnyInferenceConfig] = {"gradient": shift, "select": select,
                                                  "both": shift.model_copy(update={"select": select})}
            return one[self.mode]
        if n_guidance == 2:
            if self.mode == "gradient":
                return DoubleGuidanceConfig(mode="average_shift", shift=shift, select=None)
            if self.mode == "both":
                return DoubleGuidanceConfig(mode="shift_select", shift=shift, select=select)
            raise ConfigError("double guidance needs --mode gradient (averaged shifts) or both (shift by the first "
                              "guidance, select by the second); 'select' uses one critic")
        raise ConfigError(f"a composition takes one or two guidance modules, got {n_guidance}")


def requirements(settings: ComposeSettings, n_guidance: int) -> list[frozenset[str]]:
    """What each guidance slot must offer under these settings (for the composer's interface check)."""
    return list(requires_of(settings.inference_config(n_guidance)))


def native_settings(inference: AnyInferenceConfig | Mapping[str, Any] | None) -> dict[str, Any]:
    """A diffusion model's stored inference rule (``details.inference``) as :class:`ComposeSettings` fields.

    So a swapped-in critic is used the way the diffusion model's own critic was (its candidates,
    selection rule and temperature, or its gradient shift), not with the composer's defaults. The
    rule is read as its typed config (a stored dict is validated, never probed with defaults); no
    rule recorded (``None``, or the empty record of version-1 details) is plain gradient guidance.
    """
    rule = parse_inference_config(inference) if inference else None
    sel = rule.select if isinstance(rule, GradientShiftConfig) else rule
    out: dict[str, Any] = {}
    if isinstance(sel, SelectionConfig):
        out.update(candidates=sel.n_candidates, selection=sel.mode, temperature=sel.temperature)
    if isinstance(rule, GradientShiftConfig):
        out.update(mode="both" if "candidates" in out else "gradient", lam=rule.scale)
    elif "candidates" in out:
        out["mode"] = "select"
    else:
        out["mode"] = "gradient"
    return out
