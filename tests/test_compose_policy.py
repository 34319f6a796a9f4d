from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modhub.artifacts.codecs import diffusion_artifact_parts, guidance_artifact_parts
from modhub.artifacts.io import Artifact, read_artifact, write_artifact
from modhub.artifacts.manifest import Manifest
from modhub.compose.checks import QStats, Status
from modhub.compose.policy import ComposeSettings, check_pair, compose, requirements
from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.data.synthetic import toy_dataset
from modhub.diffusion.schedules import VPScheduleConfig, make_schedule
from modhub.errors import ConfigError, IncompatibleComposition
from modhub.nn.build import build_network
from modhub.nn.critics import TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig

OBS, ACT = 3, 2


def _write(tmp: Path, name: str, tensors: dict, manifest: Manifest) -> Artifact:
    path = tmp / f"{name}.safetensors"
    return read_artifact(path, write_artifact(path, tensors, manifest))


def _common(data: OfflineDataset) -> dict:
    return dict(env_id="Toy-v0", obs_dim=OBS, act_dim=ACT, action_low=(-1.0,) * ACT, action_high=(1.0,) * ACT,
                dataset_digest=data.digest())


@pytest.fixture()
def parts(tmp_path: Path) -> tuple[Artifact, Artifact, NormStats]:
    torch.manual_seed(0)
    data = toy_dataset(30, obs_dim=OBS, act_dim=ACT, seed=0)
    norm = NormStats.compute(data)
    sketch = DatasetSketch.from_dataset(data, size=256)
    den = build_network(DQLDenoiserConfig(obs_dim=OBS, act_dim=ACT, hidden=(16, 16)))
    sched = VPScheduleConfig(steps=3)
    t, arch, det = diffusion_artifact_parts(den, schedule=sched.model_dump(mode="json"),
                                            sampler={"name": "ddpm"}, inference=None, normstats=norm, sketch=sketch)
    diff = _write(tmp_path, "d", t, Manifest(kind="diffusion", algo="dql", architecture=arch, details=det,
                                             normstats_digest=norm.digest(), **_common(data)))
    q = build_network(TwinQConfig(obs_dim=OBS, act_dim=ACT, hidden=(16, 16)))
    with torch.no_grad():
        own_q = q(torch.tensor(norm.normalize_obs(sketch.obs)), torch.tensor(sketch.act)).amin(0).numpy()
    t, arch, det = guidance_artifact_parts(q, normstats=norm, sketch=sketch,
                                           q_stats=QStats.of(own_q).model_dump())
    guid = _write(tmp_path, "g", t, Manifest(kind="guidance", algo="iql", architecture=arch, details=det,
                                             normstats_digest=norm.digest(), **_common(data)))
    return diff, guid, norm


def test_composed_actions_equal_the_hand_computed_gradient_shift(parts: tuple[Artifact, Artifact, NormStats]) -> None:
    diff, guid, norm = parts
    lam = 0.2
    policy = compose(diff, [guid], ComposeSettings(mode="gradient", lam=lam), seed=7)
    obs = np.random.default_rng(1).normal(size=(4, OBS)).astype(np.float32)
    got = policy(obs)

    # by hand: DDPM with posterior variance, x0 clipped to ±1, mean shifted by λ·∇ₐminQ(s, a_t)/‖·‖ each step
    from modhub.compose.policy import load_diffusion, load_guidance

    d, g = load_diffusion(diff), load_guidance(guid)
    sch = make_schedule(d.schedule.config)
    s = torch.as_tensor(norm.normalize_obs(obs))
    gen = torch.Generator().manual_seed(7)
    x = torch.randn((4, ACT), generator=gen)
    noise = torch.randn((sch.steps - 1, 4, ACT), generator=gen)
    for i in range(sch.steps - 1, -1, -1):
        with torch.no_grad():
            eps = d.denoiser(x, sch.model_time(i), s)
        x0 = (sch.sqrt_recip_alpha_bars_f[i] * x - sch.sqrt_recipm1_alpha_bars_f[i] * eps).clamp(-1, 1)
        mean = sch.coef_x0_f[i] * x0 + sch.coef_xt_f[i] * x
        a = x.detach().clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(g.critic.q_min(s, a).sum(), a)
        mean = mean + lam * grad / (grad.norm(dim=-1, keepdim=True) + 1e-6)
        x = mean + float(np.exp(0.5 * sch.posterior_log_variance_f[i])) * noise[sch.steps - 1 - i] if i > 0 else mean
    expected = x.clamp(-1, 1).detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_same_seed_same_actions_and_lambda_zero_is_plain_sampling(parts: tuple[Artifact, Artifact, NormStats]) -> None:
    diff, guid, _ = parts
    obs = np.zeros((3, OBS), dtype=np.float32)
    a1 = compose(diff, [guid], ComposeSettings(lam=0.1), seed=3)(obs)
    a2 = compose(diff, [guid], ComposeSettings(lam=0.1), seed=3)(obs)
    np.testing.assert_array_equal(a1, a2)
    plain = compose(diff, [], ComposeSettings(mode="none"), seed=3)(obs)
    zero = compose(diff, [guid], ComposeSettings(lam=0.0), seed=3)(obs)
    np.testing.assert_array_equal(plain, zero)


def test_selection_and_double_guidance_settings(parts: tuple[Artifact, Artifact, NormStats]) -> None:
    diff, guid, _ = parts
    obs = np.zeros((2, OBS), dtype=np.float32)
    assert compose(diff, [guid], ComposeSettings(mode="select", candidates=8))(obs).shape == (2, ACT)
    assert compose(diff, [guid, guid], ComposeSettings(mode="both", candidates=4))(obs).shape == (2, ACT)
    with pytest.raises(ConfigError, match="double guidance"):
        compose(diff, [guid, guid], ComposeSettings(mode="select"))
    assert requirements(ComposeSettings(mode="select", value="advantage"), 1) == [frozenset({"q", "v"})]
    with pytest.raises(IncompatibleComposition, match="lacks"):
        compose(diff, [guid], ComposeSettings(mode="select", value="advantage"))


def test_check_pair_on_artifacts(parts: tuple[Artifact, Artifact, NormStats]) -> None:
    diff, guid, _ = parts
    report = check_pair(guid, diff, guidance_ref="guidance/g:v1", diffusion_ref="diffusion/d:v1")
    assert report.verdict is Status.PASS, report.summary()
    assert report.check("q_scale").status is Status.PASS
    assert report.guidance_sha256 == guid.sha256 and report.diffusion_sha256 == diff.sha256
