"""Compose a diffusion model with one or two guidance modules into a policy, and ask first if it can work.

``compose(diffusion, guidance, settings)`` takes verified artifacts (never the database) and
returns a :class:`ComposedPolicy`: a numpy callable for the rollout engine that

1. maps raw observations into the diffusion model's normalisation frame,
2. samples actions with the diffusion model's own schedule and sampler,
3. steers them with the chosen strategy (``gradient``: the paper's a ← a + λ∇ₐQ/‖∇ₐQ‖ at every
   denoising step; ``select``: best of N candidates by Q; ``both``; with a second guidance,
   double guidance), where each critic sees the state in *its own* normalisation frame through
   a :class:`FramedCritic`, so modules normalised differently still compose correctly.

:func:`check_pair` builds the :class:`~modhub.compose.checks.CompatReport` for the same pairing
from the two artifacts alone: manifests, the embedded normstats and sketches, and the critic's
Q-values on the diffusion model's data sketch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from modhub.artifacts.codecs import TARGET_MODULE, decode_modules, normstats_from_artifact, sketch_from_artifact
from modhub.artifacts.details import DiffusionDetails, GuidanceDetails
from modhub.artifacts.io import Artifact
from modhub.compose.checks import CompatReport, ComponentFacts, Thresholds, check_alignment

# declared without torch in modhub.compose.settings (the registry commands read them); re-exported
from modhub.compose.settings import ComposeSettings as ComposeSettings
from modhub.compose.settings import Mode as Mode
from modhub.compose.settings import requirements as requirements
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.diffusion.samplers import parse_sampler_config
from modhub.diffusion.schedules import NoiseSchedule, make_schedule
from modhub.errors import ConfigError, ManifestError, ShapeMismatch
from modhub.guidance.configs import AnyInferenceConfig
from modhub.guidance.critic import Critic, CriticLike, q_on_sketch
from modhub.guidance.fast import Backend, PreparedPolicy
from modhub.guidance.inference import InferenceStrategy, build_inference


class FramedCritic(torch.nn.Module):
    """A critic that receives states in the diffusion model's frame and evaluates them in its own.

    ``s_critic = norm_g(denorm_d(s))``, an affine map folded into one scale and shift. Actions
    are shared raw (the hard checks require equal action bounds).
    """

    def __init__(self, critic: Critic, own: NormStats, outer: NormStats) -> None:
        super().__init__()
        self.critic = critic
        scale = outer.obs_std.astype(np.float64) / own.obs_std
        shift = (outer.obs_mean.astype(np.float64) - own.obs_mean) / own.obs_std
        self.identity = bool(np.allclose(scale, 1.0) and np.allclose(shift, 0.0))
        self.scale: Tensor
        self.shift: Tensor
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.register_buffer("shift", torch.as_tensor(shift, dtype=torch.float32))

    @property
    def capabilities(self) -> frozenset[str]:
        return self.critic.capabilities

    def _s(self, state: Tensor) -> Tensor:
        return state if self.identity else state * self.scale + self.shift

    def q(self, state: Tensor, action: Tensor) -> Tensor:
        return self.critic.q(self._s(state), action)

    def q_min(self, state: Tensor, action: Tensor) -> Tensor:
        return self.critic.q_min(self._s(state), action)

    def v(self, state: Tensor) -> Tensor:
        return self.critic.v(self._s(state))

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        return self.q(state, action)


@dataclass
class DiffusionParts:
    """A diffusion artifact decoded for sampling: denoiser, schedule, sampler, its own inference rule, frame."""

    denoiser: torch.nn.Module
    schedule: NoiseSchedule
    sampler: Any
    inference: AnyInferenceConfig | None
    normstats: NormStats
    act_dim: int


@dataclass
class GuidanceParts:
    """A guidance artifact decoded for steering: its critic and the normalisation frame it was trained in."""

    critic: Critic
    normstats: NormStats


def _source(art: Artifact) -> str:
    return f"{art.manifest.kind} artifact {art.sha256[:12]}"


def load_diffusion(art: Artifact) -> DiffusionParts:
    """Denoiser, schedule, sampler, native inference rule and normalisation of a diffusion artifact."""
    if art.manifest.kind != "diffusion":
        raise ConfigError(f"expected a diffusion artifact, got a {art.manifest.kind} artifact ({art.sha256[:12]})")
    details = art.manifest.diffusion_details(_source(art))
    schedule, sampler = details.sampling(_source(art))
    denoiser = decode_modules(art, ("denoiser",))["denoiser"]
    act_dim = art.manifest.act_dim
    if act_dim is None:
        raise ManifestError(f"diffusion artifact {art.sha256[:12]} records no act_dim")
    return DiffusionParts(denoiser=denoiser, schedule=make_schedule(schedule), sampler=sampler,
                          inference=details.inference, normstats=normstats_from_artifact(art), act_dim=act_dim)


def load_guidance(art: Artifact, network: Literal["q", "q_target"] = "q") -> GuidanceParts:
    """The critic (twin Q, plus V when present) and normalisation of a guidance artifact.

    ``network="q_target"`` takes the target network a joint/unfreeze run stored beside its online
    critic (``q_target/``), the one its recipe's ``act()`` ranked candidates with.
    """
    if art.manifest.kind != "guidance":
        raise ConfigError(f"expected a guidance artifact, got a {art.manifest.kind} artifact ({art.sha256[:12]})")
    arch = art.manifest.architecture
    names = tuple((arch.config.get("modules") or {}) if arch else ())
    if network != "q" and network not in names:
        raise ManifestError(f"guidance artifact {art.sha256[:12]} has no {network!r} module (it has "
                            f"{sorted(names)}); only a critic trained by a joint/unfreeze run stores its target")
    modules = decode_modules(art, tuple(n for n in (network, "v") if n in names))
    if network not in modules:
        raise ManifestError(f"guidance artifact {art.sha256[:12]} has no 'q' module")
    caps = art.manifest.guidance_details(_source(art)).capabilities
    critic = Critic(modules[network], modules.get("v"), differentiable="q_grad" in caps)
    for p in critic.parameters():
        p.requires_grad_(False)
    return GuidanceParts(critic=critic.eval(), normstats=normstats_from_artifact(art))


class ComposedPolicy:
    """A diffusion model plus inference guidance as a numpy policy for :mod:`modhub.eval`.

    Randomness comes from one ``torch.Generator`` seeded at construction (and re-seeded by
    :meth:`reset`), so the same seed gives the same actions for the same observations.
    """

    def __init__(self, diffusion: DiffusionParts, strategy: InferenceStrategy, critics: Sequence[CriticLike], *,
                 seed: int = 0, sampler: Any = None, backend: Backend = "auto",
                 device: torch.device | str | None = None) -> None:
        self.diffusion = diffusion
        self.strategy = strategy
        self.critics = list(critics)
        self.sampler = parse_sampler_config(sampler) if sampler is not None else diffusion.sampler
        self.generator = torch.Generator().manual_seed(seed)
        if device is not None:  # the networks move; the generator stays on the CPU (same draws on any device)
            diffusion.denoiser.to(device)
            for c in self.critics:
                if isinstance(c, torch.nn.Module):
                    c.to(device)
        # Bound once: every call reuses the prepared strategy (issue 12), actions as the generic path's.
        self.prepared = PreparedPolicy(strategy, diffusion.denoiser, diffusion.schedule, self.critics,
                                       sampler=self.sampler, act_dim=diffusion.act_dim, backend=backend)

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def act_tensor(self, obs: Tensor) -> Tensor:
        """Raw observations ``(B, obs_dim)`` -> actions ``(B, act_dim)`` (on the networks' device)."""
        state = self.diffusion.normstats.normalize_obs(obs.to(torch.float32))
        return self.prepared.act(state, self.generator)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        if x.dim() != 2 or x.shape[1] != self.diffusion.normstats.obs_dim:
            raise ShapeMismatch(f"composed policy: observations must be (B, {self.diffusion.normstats.obs_dim}); "
                                f"got {tuple(x.shape)}")
        return self.act_tensor(x).cpu().numpy()


def selection_network(diffusion: Artifact, guidance: Artifact) -> Literal["q", "q_target"]:
    """Which network of ``guidance`` to use with ``diffusion``: the one the diffusion's recipe ranked with.

    A diffusion artifact names its own critic artifact and the network its ``act()`` used
    (``details.selection_critic``: the target network for DQL/EDP/IDQL joint and unfreeze runs); any
    other guidance is used through its online critic ``q``, the network it was trained and frozen as.
    """
    own = diffusion.manifest.diffusion_details(_source(diffusion)).selection_critic
    if own is not None and own.sha256 == guidance.sha256 and own.network == TARGET_MODULE:
        return TARGET_MODULE
    return "q"


def compose(diffusion: Artifact, guidance: Sequence[Artifact] = (), settings: ComposeSettings | None = None, *,
            seed: int = 0, native: bool = False, device: torch.device | str | None = None) -> ComposedPolicy:
    """Build the policy (``native=True``: the diffusion model's own stored rule; ``device``: where the networks run).

    Its own critic artifact is used through the network its recipe ranked with
    (:func:`selection_network`), so the rebuilt policy acts as the recipe's ``act()`` did.
    """
    settings = settings or ComposeSettings()
    parts = load_diffusion(diffusion)
    critics = [FramedCritic(g.critic, g.normstats, parts.normstats)
               for g in (load_guidance(art, selection_network(diffusion, art)) for art in guidance)]
    if native and parts.inference is not None:
        config: AnyInferenceConfig = parts.inference
    else:
        config = settings.inference_config(len(critics))
    return ComposedPolicy(parts, build_inference(config), critics, seed=seed, sampler=settings.sampler,
                          device=device)


# ---------------------------------------------------------------------------------------------- checks
def facts_of(art: Artifact, ref: str) -> ComponentFacts:
    """The composer's view of one artifact, from its manifest alone."""
    m = art.manifest
    missing = [f for f in ("env_id", "obs_dim", "act_dim", "action_low", "action_high") if getattr(m, f) is None]
    if missing:
        raise ManifestError(f"{ref}: manifest lacks {', '.join(missing)}; the composer cannot check it")
    details = m.typed_details()
    guidance = details if isinstance(details, GuidanceDetails) else None
    return ComponentFacts(
        ref=ref, sha256=art.sha256, kind=m.kind, env_id=m.env_id or "", obs_dim=m.obs_dim or 0, act_dim=m.act_dim or 0,
        action_low=tuple(m.action_low or ()), action_high=tuple(m.action_high or ()),
        dataset_digest=m.dataset_digest, normstats_digest=m.normstats_digest,
        capabilities=guidance.capabilities if guidance is not None else frozenset(),
        schedule=details.schedule if isinstance(details, DiffusionDetails) else None,
        q_stats=guidance.q_stats if guidance is not None else None,
    )


def _sketch_or_none(art: Artifact) -> DatasetSketch | None:
    try:
        return sketch_from_artifact(art)
    except ManifestError:
        return None


def check_pair(guidance: Artifact, diffusion: Artifact | Any, *, guidance_ref: str, diffusion_ref: str,
               settings: ComposeSettings | None = None, slot: int = 0, n_guidance: int = 1,
               diffusion_normstats: NormStats | None = None, thresholds: Thresholds | None = None) -> CompatReport:
    """The compatibility report of one guidance with one diffusion artifact (or a dataset artifact).

    A ``dataset`` artifact may stand in for the diffusion side: that is the check a frozen-guidance
    training run makes against its training data before the first step.
    """
    settings = settings or ComposeSettings()
    g_facts = facts_of(guidance, guidance_ref)
    d_facts = facts_of(diffusion, diffusion_ref)
    g_norm = normstats_from_artifact(guidance)
    d_norm = diffusion_normstats
    if d_norm is None:
        try:
            d_norm = normstats_from_artifact(diffusion)
        except ManifestError:
            d_norm = None
    g_sketch, d_sketch = _sketch_or_none(guidance), _sketch_or_none(diffusion)
    q_other = None
    if d_sketch is not None and g_facts.obs_dim == d_facts.obs_dim and g_facts.act_dim == d_facts.act_dim:
        q_other = q_on_sketch(load_guidance(guidance).critic, g_norm, d_sketch)
    req = requirements(settings, n_guidance)
    return check_alignment(g_facts, d_facts, requires=req[slot] if slot < len(req) else frozenset(),
                           guidance_normstats=g_norm, diffusion_normstats=d_norm, guidance_sketch=g_sketch,
                           diffusion_sketch=d_sketch, q_on_diffusion_data=q_other, thresholds=thresholds)
