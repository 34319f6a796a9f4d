"""Alignment checks: whether this guidance can steer this diffusion model.

The paper's central caveat (section 5): a frozen critic helps a diffusion policy when both were
trained on the same data distribution, and usually hurts otherwise (28 of 36 cross-dataset
pairs degraded). No registry checks this; modhub does, from stored facts only:

1. **Hard checks** (FAIL on mismatch): observation and action dimensions, action bounds, the
   environment family, the critic interface the strategy needs (a differentiable Q(s, a) for
   gradient guidance, Q or V for selection), and the noise-schedule facts the strategy assumes.
2. **Normalisation**: the same normstats digest passes at once. Different normalisations are
   *not* an error: the composed policy maps raw observations into each module's own frame. The
   check reports how far apart the two frames are (mean shift in units of the guidance's std,
   std ratio), because far-apart frames are themselves a sign of different data.
3. **Distribution alignment** between the two training datasets, from their sketches, in the
   guidance data's z-scored frame: Fréchet distance of the Gaussian fits (per dimension),
   unbiased RBF-MMD² on the subsamples, and coverage (the share of the diffusion model's data
   inside the guidance data's nearest-neighbour support). Coverage carries the verdict: it is
   the quantity the paper's argument is about (a critic is only reliable on its data's support).
4. **Q-scale**: the guidance's Q on the diffusion model's data against its Q on its own data.

Everything here is pure: facts and arrays in, a :class:`CompatReport` out. The module never
opens the database; the hub gathers the facts and stores the report.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from modhub.compose.distances import coverage, frechet_from_moments, mmd_rbf
from modhub.config import FrozenConfig
from modhub.data.domains import domain_of
from modhub.diffusion.configs import ScheduleConfig
from modhub.errors import ShapeMismatch
from modhub.guidance.capabilities import CAPABILITIES

# declared beside q_statistics, which computes it (a guidance manifest records it); re-exported
from modhub.guidance.capabilities import QStats as QStats

if TYPE_CHECKING:  # annotations only: checks read their attributes, so torch stays unimported
    from modhub.data.normstats import NormStats
    from modhub.data.sketch import DatasetSketch

#: Bumped whenever a check, a metric or a default threshold changes: stored reports are keyed
#: by (guidance sha256, diffusion sha256, checker version), so a new version recomputes.
CHECKER_VERSION = "modhub.compat/1"


class Status(StrEnum):
    """A check's outcome; a report's verdict is its worst check (SKIP counts as PASS)."""

    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"


_ORDER = {Status.SKIP: 0, Status.PASS: 1, Status.WARN: 2, Status.FAIL: 3}


class Check(FrozenConfig):
    """One check: its measured value, the threshold it was held to, and a one-line reason."""

    name: str
    status: Status
    value: float | str | None = None
    threshold: str | None = None
    reason: str


class ComponentFacts(FrozenConfig):
    """What the composer needs to know about one side of a pairing, read from its manifest."""

    ref: str
    sha256: str
    kind: str
    env_id: str
    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    dataset_digest: str | None = None
    normstats_digest: str | None = None
    #: guidance only: subset of CAPABILITIES
    capabilities: frozenset[str] = frozenset()
    #: diffusion only: the stored noise-schedule config (a checkpoint means nothing without it)
    schedule: ScheduleConfig | None = None
    #: guidance only: Q statistics on its own training data
    q_stats: QStats | None = None


class Thresholds(FrozenConfig):
    """Limits for the soft checks. ``pass`` bounds give PASS, ``warn`` bounds WARN, beyond: FAIL.

    The defaults are read off real cross-dataset pairs: ``modhub bench calibrate`` measures every
    ordered pair of D4RL-style datasets and records the table and the rule in
    ``bench/results/calibration.md``. Pass your own to tighten or relax them.
    """

    coverage_pass: float = 0.80
    coverage_warn: float = 0.50
    coverage_quantile: float = 0.95
    frechet_per_dim_warn: float = 0.10
    mmd_warn: float = 0.02
    norm_mean_shift_warn: float = 1.0
    norm_std_ratio_warn: float = 2.0
    q_shift_warn: float = 1.0
    q_outside_warn: float = 0.25
    action_bound_tol: float = 1e-4
    max_points: int = 2000
    calibration: str = "bench/results/calibration.md (modhub bench calibrate: hopper D4RL-style pairs)"


class CompatReport(FrozenConfig):
    """The composer's answer for one (guidance, diffusion, strategy) question."""

    checker_version: str = CHECKER_VERSION
    guidance_ref: str
    guidance_sha256: str
    diffusion_ref: str
    diffusion_sha256: str
    strategy_requires: tuple[str, ...]
    verdict: Status
    checks: tuple[Check, ...]
    notes: tuple[str, ...] = ()
    calibration: str

    def check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if c.status is Status.FAIL]

    def summary(self) -> str:
        bad = [c for c in self.checks if c.status in (Status.FAIL, Status.WARN)]
        head = f"{self.verdict.value}: {self.guidance_ref} guiding {self.diffusion_ref}"
        return head if not bad else head + " — " + "; ".join(f"{c.name}: {c.reason}" for c in bad)


#: What a domain's observations and rewards are, for the cross-domain refusal's reason.
DOMAIN_CONVENTIONS: dict[str, str] = {
    "locomotion": "MuJoCo body coordinates without x position, dense per-step reward",
    "antmaze": "29-dim maze frame with torso x, y first, sparse goal reward (IQL-style r - 1 in training)",
    "adroit": "hand, object and target coordinates, shaped reward normalised per dataset",
}

_ENV_RE = re.compile(r"^(?P<family>.+?)(?:-v(?P<version>\d+))?$")


def parse_env_id(env_id: str) -> tuple[str, str | None]:
    """``Hopper-v5`` -> (``hopper``, ``5``); ``halfcheetah`` -> (``halfcheetah``, None)."""
    m = _ENV_RE.match(env_id.strip())
    family = (m.group("family") if m else env_id).lower().replace("_", "").replace("-", "")
    return family, (m.group("version") if m else None)


def env_check(guidance_env: str, diffusion_env: str) -> Check:
    """Same domain, then same environment family (an AntMaze maze is its own family), then same version.

    Why a hard refusal across families: the distribution metrics cannot see it where the frames share
    a layout (every AntMaze maze is the same 29-dim ant frame; ``bench/results/calibration-antmaze.md``).
    """
    (gf, gver), (df, dver) = parse_env_id(guidance_env), parse_env_id(diffusion_env)
    gdom, ddom = domain_of(guidance_env), domain_of(diffusion_env)
    if gdom != ddom:
        return Check(name="env", status=Status.FAIL, value=f"{guidance_env} ({gdom}) vs {diffusion_env} ({ddom})",
                     threshold="same domain",
                     reason=f"guidance comes from the {gdom} domain ({DOMAIN_CONVENTIONS[gdom]}), the diffusion "
                            f"model from {ddom} ({DOMAIN_CONVENTIONS[ddom]}): observation layouts and reward "
                            "conventions differ, so its Q-values mean nothing there")
    if gf != df:
        return Check(name="env", status=Status.FAIL, value=f"{guidance_env} vs {diffusion_env}",
                     threshold="same family",
                     reason=f"guidance was trained in {guidance_env}, diffusion model in {diffusion_env}")
    if gver != dver:
        return Check(name="env", status=Status.WARN, value=f"{guidance_env} vs {diffusion_env}",
                     threshold="same version", reason="same environment, different versions: dynamics or "
                     "rewards may differ")
    return Check(name="env", status=Status.PASS, value=guidance_env, threshold="same id", reason="same environment")


def _hard_checks(g: ComponentFacts, d: ComponentFacts, requires: frozenset[str], tol: float) -> list[Check]:
    out: list[Check] = []
    for name, gv, dv in (("obs_dim", g.obs_dim, d.obs_dim), ("act_dim", g.act_dim, d.act_dim)):
        ok = gv == dv
        out.append(Check(name=name, status=Status.PASS if ok else Status.FAIL, value=f"{gv} vs {dv}",
                         threshold="equal", reason="same dimension" if ok else
                         f"guidance expects {name} {gv}, diffusion model has {dv}"))
    if g.act_dim == d.act_dim and len(g.action_low) == len(d.action_low) == g.act_dim:
        gap = float(np.max(np.abs(np.r_[np.subtract(g.action_low, d.action_low),
                                        np.subtract(g.action_high, d.action_high)])))
        ok = gap <= tol
        out.append(Check(name="action_bounds", status=Status.PASS if ok else Status.FAIL, value=gap,
                         threshold=f"<= {tol:g}", reason="same action box" if ok else
                         f"action bounds differ by up to {gap:.4g}: the critic was trained on another action box"))
    else:
        out.append(Check(name="action_bounds", status=Status.FAIL, value=None, threshold="equal",
                         reason="action bounds cannot be compared: dimensions differ or bounds are missing"))
    out.append(env_check(g.env_id, d.env_id))
    unknown = requires - CAPABILITIES
    missing = requires - g.capabilities
    if unknown:
        out.append(Check(name="critic_interface", status=Status.FAIL, value=",".join(sorted(unknown)),
                         threshold=f"subset of {sorted(CAPABILITIES)}",
                         reason=f"strategy requires unknown critic capabilities {sorted(unknown)}"))
    else:
        out.append(Check(name="critic_interface", status=Status.FAIL if missing else Status.PASS,
                         value=",".join(sorted(g.capabilities)) or "none", threshold="⊇ " + ",".join(sorted(requires)),
                         reason=f"strategy needs {sorted(missing)}, which this critic does not provide" if missing
                         else "critic offers what the strategy needs"))
    out.append(_schedule_check(d))
    return out


def _schedule_check(d: ComponentFacts) -> Check:
    """The diffusion side's noise schedule is recorded (its typed config guarantees a step count >= 1)."""
    if d.kind == "dataset":
        # a dataset stands in for the diffusion side before a GFDT run: the check is about data, so there
        # is no schedule to require (the value reads as stored reports have always recorded it)
        return Check(name="schedule", status=Status.PASS, value="n/a (dataset) T=1", threshold="recorded",
                     reason="noise schedule recorded")
    if d.schedule is None:
        return Check(name="schedule", status=Status.FAIL, value=None, threshold="recorded",
                     reason="diffusion artifact records no noise schedule; its denoising steps are undefined")
    return Check(name="schedule", status=Status.PASS, value=f"{d.schedule.name} T={d.schedule.steps}",
                 threshold="recorded", reason="noise schedule recorded")


def _normalisation_check(g: ComponentFacts, d: ComponentFacts, gn: NormStats | None, dn: NormStats | None,
                         th: Thresholds) -> tuple[Check, list[str]]:
    notes: list[str] = []
    if g.normstats_digest is not None and g.normstats_digest == d.normstats_digest:
        return Check(name="normalisation", status=Status.PASS, value="same digest", threshold="same digest",
                     reason="both modules use the same normalisation"), notes
    if gn is None or dn is None:
        return Check(name="normalisation", status=Status.WARN, value=None, threshold="comparable",
                     reason="normalisation statistics missing for one side: frames cannot be compared"), notes
    if gn.obs_dim != dn.obs_dim:
        return Check(name="normalisation", status=Status.SKIP, value=None, threshold="same dims",
                     reason="observation dimensions differ (see obs_dim)"), notes
    notes.append("different normalisations: the composed policy maps raw observations into each module's own frame")
    shift = float(np.max(np.abs(gn.obs_mean.astype(np.float64) - dn.obs_mean) / gn.obs_std))
    ratio_arr = dn.obs_std.astype(np.float64) / gn.obs_std
    ratio = float(np.max(np.maximum(ratio_arr, 1.0 / ratio_arr)))
    if gn.reward_convention != dn.reward_convention:
        notes.append(f"reward conventions differ ({gn.reward_convention} vs {dn.reward_convention}): Q-values live "
                     "on the guidance's reward scale; scale-free strategies (normalised gradient, argmax) are "
                     "unaffected")
    far = shift > th.norm_mean_shift_warn or ratio > th.norm_std_ratio_warn
    return Check(name="normalisation", status=Status.WARN if far else Status.PASS,
                 value=f"mean shift {shift:.3g} std, std ratio {ratio:.3g}",
                 threshold=f"shift <= {th.norm_mean_shift_warn:g}, ratio <= {th.norm_std_ratio_warn:g}",
                 reason="frames far apart: the datasets' state statistics differ" if far else
                 "different but close normalisations; adapted per module"), notes


def guidance_frame(g_sketch: DatasetSketch) -> tuple[np.ndarray, np.ndarray]:
    """Shift and scale that z-score joint (s, a) vectors with the guidance data's full-data moments."""
    mean = g_sketch.mean
    std = np.sqrt(np.clip(np.diag(g_sketch.cov), 0.0, None))
    return mean, np.maximum(std, 1e-6)


def _subsample(x: np.ndarray, n: int) -> np.ndarray:
    if len(x) <= n:
        return x
    idx = np.linspace(0, len(x) - 1, n).round().astype(int)
    out: np.ndarray = x[idx]
    return out


def distribution_metrics(g_sketch: DatasetSketch, d_sketch: DatasetSketch, *, max_points: int = 2000,
                         coverage_quantile: float = 0.95) -> dict[str, float]:
    """Fréchet per dimension, MMD² and coverage of ``d_sketch`` by ``g_sketch``, in the guidance frame.

    The Fréchet distance uses the sketches' *full-data* moments (exact); MMD and coverage use the
    subsamples (at most ``max_points`` each, taken evenly so the result is deterministic).
    """
    if (g_sketch.obs_dim, g_sketch.act_dim) != (d_sketch.obs_dim, d_sketch.act_dim):
        raise ShapeMismatch(f"sketches have different dims: ({g_sketch.obs_dim}, {g_sketch.act_dim}) vs "
                            f"({d_sketch.obs_dim}, {d_sketch.act_dim})")
    shift, scale = guidance_frame(g_sketch)
    gx = (_subsample(g_sketch.pairs(), max_points) - shift) / scale
    dx = (_subsample(d_sketch.pairs(), max_points) - shift) / scale
    g_mu, d_mu = (g_sketch.mean - shift) / scale, (d_sketch.mean - shift) / scale
    g_cov, d_cov = g_sketch.cov / np.outer(scale, scale), d_sketch.cov / np.outer(scale, scale)
    share, radius = coverage(dx, gx, quantile=coverage_quantile)
    return {"frechet_per_dim": frechet_from_moments(g_mu, g_cov, d_mu, d_cov) / gx.shape[1], "mmd": mmd_rbf(gx, dx),
            "coverage": share, "coverage_radius": radius}


def _distribution_checks(g: ComponentFacts, d: ComponentFacts, gs: DatasetSketch | None, ds: DatasetSketch | None,
                         th: Thresholds) -> list[Check]:
    if g.dataset_digest is not None and g.dataset_digest == d.dataset_digest:
        return [Check(name="coverage", status=Status.PASS, value=1.0, threshold="same dataset",
                      reason="both modules were trained on the same dataset")]
    if gs is None or ds is None:
        return [Check(name="coverage", status=Status.WARN, value=None, threshold="sketches available",
                      reason="a dataset sketch is missing: distribution alignment cannot be measured")]
    if (gs.obs_dim, gs.act_dim) != (ds.obs_dim, ds.act_dim):
        return [Check(name="coverage", status=Status.SKIP, value=None, threshold="same dims",
                      reason="dimensions differ (see obs_dim/act_dim)")]
    m = distribution_metrics(gs, ds, max_points=th.max_points, coverage_quantile=th.coverage_quantile)
    fd, mmd, cov_share, radius = m["frechet_per_dim"], m["mmd"], m["coverage"], m["coverage_radius"]
    out = [
        Check(name="frechet_per_dim", status=Status.WARN if fd > th.frechet_per_dim_warn else Status.PASS, value=fd,
              threshold=f"<= {th.frechet_per_dim_warn:g}",
              reason="Gaussian fits of the two datasets differ" if fd > th.frechet_per_dim_warn
              else "Gaussian fits close"),
        Check(name="mmd", status=Status.WARN if mmd > th.mmd_warn else Status.PASS, value=mmd,
              threshold=f"<= {th.mmd_warn:g}",
              reason="two-sample test sees different distributions" if mmd > th.mmd_warn
              else "two-sample distance small"),
    ]
    if cov_share >= th.coverage_pass:
        status, reason = Status.PASS, f"{cov_share:.0%} of the diffusion model's data lies in the guidance's support"
    elif cov_share >= th.coverage_warn:
        status, reason = Status.WARN, (f"only {cov_share:.0%} of the diffusion model's data lies in the guidance's "
                                       "support: guidance may be unreliable there")
    else:
        status, reason = Status.FAIL, (f"only {cov_share:.0%} of the diffusion model's data lies in the guidance's "
                                       "support: guidance trained on another distribution usually hurts")
    out.append(Check(name="coverage", status=status, value=cov_share,
                     threshold=f"PASS >= {th.coverage_pass:g}, WARN >= {th.coverage_warn:g} "
                     f"(NN radius {radius:.3g}, q={th.coverage_quantile:g})", reason=reason))
    return out


def _q_scale_check(g: ComponentFacts, q_on_diffusion_data: np.ndarray | None, th: Thresholds) -> Check:
    if g.q_stats is None or q_on_diffusion_data is None:
        return Check(name="q_scale", status=Status.SKIP, value=None, threshold=None,
                     reason="no Q statistics recorded or critic not evaluated on the diffusion model's data")
    q = np.asarray(q_on_diffusion_data, dtype=np.float64).reshape(-1)
    own = g.q_stats
    z = abs(float(q.mean()) - own.mean) / max(own.std, 1e-8)
    lo, hi = own.quantiles.get("0.01"), own.quantiles.get("0.99")
    outside = float(((q < lo) | (q > hi)).mean()) if lo is not None and hi is not None else 0.0
    bad = z > th.q_shift_warn or outside > th.q_outside_warn
    return Check(name="q_scale", status=Status.WARN if bad else Status.PASS,
                 value=f"shift {z:.3g} std, {outside:.0%} outside own 1-99%",
                 threshold=f"shift <= {th.q_shift_warn:g}, outside <= {th.q_outside_warn:.0%}",
                 reason="the critic's values on this data are off its own scale" if bad
                 else "Q-values on this data look like those on its own data")


def verdict_of(checks: Iterable[Check]) -> Status:
    worst = max((c.status for c in checks), key=_ORDER.__getitem__, default=Status.PASS)
    return Status.PASS if worst is Status.SKIP else worst


def check_alignment(
    guidance: ComponentFacts,
    diffusion: ComponentFacts,
    *,
    requires: Sequence[str] | frozenset[str] = ("q_grad",),
    guidance_normstats: NormStats | None = None,
    diffusion_normstats: NormStats | None = None,
    guidance_sketch: DatasetSketch | None = None,
    diffusion_sketch: DatasetSketch | None = None,
    q_on_diffusion_data: np.ndarray | None = None,
    thresholds: Thresholds | None = None,
) -> CompatReport:
    """Run every check and return the report; never raises on a bad pairing (FAIL says it).

    ``requires`` is what the inference strategy needs from the critic (``q_grad`` for gradient
    shift, ``q`` for selection by Q, ``v`` for selection by advantage). Sketches are raw (not
    normalised); ``q_on_diffusion_data`` is the guidance's min-Q on the diffusion sketch's pairs.
    """
    th = thresholds or Thresholds()
    req = frozenset(requires)
    checks = _hard_checks(guidance, diffusion, req, th.action_bound_tol)
    norm_check, notes = _normalisation_check(guidance, diffusion, guidance_normstats, diffusion_normstats, th)
    checks.append(norm_check)
    dims_ok = guidance.obs_dim == diffusion.obs_dim and guidance.act_dim == diffusion.act_dim
    if dims_ok:
        checks += _distribution_checks(guidance, diffusion, guidance_sketch, diffusion_sketch, th)
        checks.append(_q_scale_check(guidance, q_on_diffusion_data, th))
    return CompatReport(guidance_ref=guidance.ref, guidance_sha256=guidance.sha256, diffusion_ref=diffusion.ref,
                        diffusion_sha256=diffusion.sha256, strategy_requires=tuple(sorted(req)),
                        verdict=verdict_of(checks), checks=tuple(checks), notes=tuple(notes),
                        calibration=th.calibration)
