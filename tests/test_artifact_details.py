"""Typed, versioned ``details`` of diffusion and guidance artifacts: written as version 2, old ones migrated on read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from composefixtures import diffusion_source, guidance_source, toy
from pydantic import ValidationError

from modhub.artifacts import Architecture, Manifest, read_artifact, read_header, write_artifact
from modhub.artifacts.codecs import MODULES_ARCHITECTURE, diffusion_artifact_parts, guidance_artifact_parts
from modhub.artifacts.details import DETAILS_VERSION, DiffusionDetails, GuidanceDetails, migrate_v1
from modhub.artifacts.io import META_FORMAT, META_KIND, META_MANIFEST
from modhub.artifacts.manifest import FORMAT_VERSION
from modhub.artifacts.safefile import write_stream
from modhub.compose.checks import QStats
from modhub.compose.policy import facts_of, load_diffusion, load_guidance
from modhub.data.normstats import NormStats
from modhub.data.synthetic import toy_dataset
from modhub.diffusion.configs import DDIMConfig, DDPMConfig, LinearScheduleConfig, VPScheduleConfig
from modhub.errors import ManifestError
from modhub.guidance.configs import SelectionConfig
from modhub.nn.build import build_network
from modhub.nn.critics import TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig

WEIGHTS = {"w": np.arange(6, dtype=np.float32)}
BOX = dict(env_id="Toy-v0", obs_dim=3, act_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))


def _raw_artifact(path: Path, kind: str, details: dict[str, Any], **fields: Any) -> Path:
    """A file whose header carries ``details`` exactly as given, bypassing the writer's validation (an old file)."""
    manifest = {"kind": kind, "details": details, **fields}
    meta = {META_FORMAT: json.dumps(FORMAT_VERSION), META_KIND: json.dumps(kind), META_MANIFEST: json.dumps(manifest)}
    with open(path, "wb") as f:
        write_stream(f, WEIGHTS, meta)
    return path


def _modules(*names: str) -> dict[str, Any]:
    return {"name": MODULES_ARCHITECTURE, "config": {"modules": {n: {} for n in names}}}


# ---------------------------------------------------------------------------------------------- writing
def test_writers_record_version_2_and_readers_get_the_configs_back() -> None:
    data = toy_dataset(20, obs_dim=3, act_dim=2, seed=0)
    norm = NormStats.compute(data)
    den = build_network(DQLDenoiserConfig(obs_dim=3, act_dim=2, hidden=(8,)))
    schedule, sampler, rule = LinearScheduleConfig(steps=7, rescale=True), DDIMConfig(steps=3), SelectionConfig.dql()
    _, arch, det = diffusion_artifact_parts(den, schedule=schedule, sampler=sampler, inference=rule, normstats=norm,
                                            sketch=None)
    assert det["version"] == DETAILS_VERSION == 2
    # the stored record is the configs' JSON (what readers have always parsed), typed on read
    assert det["schedule"] == schedule.model_dump(mode="json") and det["sampler"] == sampler.model_dump(mode="json")
    m = Manifest(kind="diffusion", architecture=arch, details=det, **BOX)
    typed = m.diffusion_details("test")
    assert (typed.schedule, typed.sampler, typed.inference) == (schedule, sampler, rule)
    assert typed.sampling("test") == (schedule, sampler)

    q = build_network(TwinQConfig(obs_dim=3, act_dim=2, hidden=(8,)))
    stats = QStats(mean=1.0, std=2.0, quantiles={"0.01": -3.0, "0.99": 5.0})
    _, g_arch, g_det = guidance_artifact_parts(q, normstats=norm, sketch=None, q_stats=stats.model_dump(),
                                               differentiable=False)
    g = Manifest(kind="guidance", architecture=g_arch, details=g_det, **BOX).guidance_details("test")
    assert g_det["capabilities"] == ["q"] and g.capabilities == frozenset({"q"}) and g.q_stats == stats


def test_a_writer_cannot_build_a_manifest_its_readers_refuse() -> None:
    with pytest.raises(ValidationError, match=r"details\.schedule\.steps: Input should be greater than or equal to 1"):
        Manifest(kind="diffusion", details={"version": 2, "schedule": {"name": "vp", "steps": 0}})
    with pytest.raises(ValidationError, match=r"details\.selction_critic: Extra inputs are not permitted"):
        Manifest(kind="diffusion", details={"version": 2, "selction_critic": {"sha256": "a" * 64, "network": "q"}})


# ---------------------------------------------------------------------------------------------- old artifacts
@pytest.mark.parametrize("key", ["num_steps", "steps", "T"])
def test_old_schedules_step_count_under_any_of_its_old_names_loads(tmp_path: Path, key: str) -> None:
    old = {"schedule": {"name": "vp", key: 5}, "normstats": {"unused": True}}
    path = _raw_artifact(tmp_path / "old.safetensors", "diffusion", old, **BOX)
    head = read_header(path)
    typed = head.manifest.diffusion_details(str(path))
    assert typed.schedule == VPScheduleConfig(steps=5)
    # no sampler recorded: DDPM's defaults, what the composer sampled such a model with
    assert typed.sampler == DDPMConfig() and typed.inference is None and typed.version == DETAILS_VERSION
    # the stored manifest stays what the old writer wrote (same bytes, same sha256): the migration is the reader's
    assert head.manifest.details == old and "version" not in json.loads(head.manifest.to_json())["details"]
    # the composer's check reads the typed field: "vp T=5" whichever name the step count was under
    facts = facts_of(read_artifact(path), "diffusion/old:v1")
    assert facts.schedule == VPScheduleConfig(steps=5)


def test_old_diffusion_fallbacks_map_to_one_typed_answer() -> None:
    out = migrate_v1("diffusion", {"schedule": {"name": "vp", "num_steps": 4, "T": 9}, "sampler": {}, "inference": {},
                                   "extra_key_of_an_old_writer": 1})
    assert out == {"schedule": {"name": "vp", "steps": 4}, "sampler": DDPMConfig().model_dump(mode="json"),
                   "version": DETAILS_VERSION}
    typed = Manifest(kind="diffusion", details={"schedule": {"name": "cd_cosine", "T": 5},
                                                "inference": {"name": "select", "n_candidates": 8}}).typed_details()
    assert isinstance(typed, DiffusionDetails)
    assert typed.schedule is not None and (typed.schedule.name, typed.schedule.steps) == ("cd_cosine", 5)
    assert typed.inference == SelectionConfig(n_candidates=8)


def test_old_guidance_without_capabilities_gets_its_modules_ones(tmp_path: Path) -> None:
    # before: the loader assumed q + q_grad and the checks assumed nothing; now both read one field
    for modules, caps in ((("q",), {"q", "q_grad"}), (("q", "v"), {"q", "q_grad", "v"}), ((), set())):
        m = Manifest(kind="guidance", architecture=Architecture.model_validate(_modules(*modules)),
                     details={"q_stats": {}, "q_mean": 1.5})
        typed = m.guidance_details("test")
        assert typed.capabilities == frozenset(caps) and typed.q_stats is None
    # a recorded (even empty) list is taken as written
    assert Manifest(kind="guidance", architecture=Architecture.model_validate(_modules("q")),
                    details={"capabilities": []}).guidance_details("t").capabilities == frozenset()
    path = _raw_artifact(tmp_path / "g.safetensors", "guidance", {"capabilities": ["q", "v"],
                                                                 "q_stats": {"mean": 1.0, "std": 0.5}}, **BOX)
    typed = read_header(path).manifest.guidance_details(str(path))
    assert typed.capabilities == frozenset({"q", "v"}) and typed.q_stats == QStats(mean=1.0, std=0.5)


def test_kinds_without_a_layout_keep_free_details() -> None:
    for kind in ("dataset", "normstats", "policy"):
        assert Manifest(kind=kind, details={"anything": [1, 2]}).typed_details() is None  # type: ignore[arg-type]
    with pytest.raises(ManifestError, match="t: expected a diffusion artifact, got a dataset artifact"):
        Manifest(kind="dataset").diffusion_details("t")


# ---------------------------------------------------------------------------------------------- refusals
@pytest.mark.parametrize(("kind", "details", "message"), [
    ("diffusion", {"version": 2, "schedule": {"name": "vp", "steps": 0}},
     r"diffusion artifact details\.schedule\.steps: Input should be greater than or equal to 1"),
    ("diffusion", {"schedule": {"name": "vp", "steps": 3, "beta_min": 5.0, "beta_max": 1.0}},
     r"diffusion artifact details\.schedule: vp schedule needs beta_min <= beta_max.*after migrating version-1"),
    ("diffusion", {"version": 2, "sampler": {"name": "ddpm", "variance": "wide"}},
     r"details\.sampler\.variance: Input should be 'posterior' or 'beta'"),
    ("diffusion", {"schedule": {"name": "vp"}}, r"details\.schedule\.steps: Field required \(after migrating"),
    ("diffusion", {"version": 2, "selection_critic": {"sha256": "abc", "network": "q"}},
     r"details\.selection_critic\.sha256: String should match pattern"),
    ("guidance", {"version": 2, "capabilities": ["q", "telepathy"]},
     r"guidance artifact details\.capabilities: unknown capabilities \['telepathy'\]"),
    ("guidance", {"version": 2, "q_stats": {"mean": "high", "std": 1.0}}, r"details\.q_stats\.mean: Input should be"),
    ("guidance", {"version": 2, "q_mean": 1.5}, r"details\.q_mean: Extra inputs are not permitted"),
    ("guidance", {"version": 3}, r"details\.version: 3 is not a details layout this modhub reads"),
])
def test_invalid_details_name_the_artifact_and_the_field(tmp_path: Path, kind: str, details: dict[str, Any],
                                                         message: str) -> None:
    path = _raw_artifact(tmp_path / "bad.safetensors", kind, details)
    with pytest.raises(ManifestError, match=rf"{path.name} \(modhub\.manifest\): invalid manifest: .*{message}"):
        read_header(path)


def test_missing_records_are_reported_by_the_job_that_needs_them(tmp_path: Path) -> None:
    # a diffusion artifact pushed with a hand-written manifest: storable, not samplable
    path = _raw_artifact(tmp_path / "bare.safetensors", "diffusion", {}, **BOX)
    head = read_header(path)
    typed = head.manifest.diffusion_details(str(path))
    assert typed.schedule is None
    with pytest.raises(ManifestError, match=r"bare\.safetensors: details\.schedule is not recorded"):
        typed.sampling(str(path))
    v2 = DiffusionDetails(schedule=VPScheduleConfig(steps=2))
    with pytest.raises(ManifestError, match=r"d: details\.sampler is not recorded"):
        v2.sampling("d")
    assert GuidanceDetails().capabilities == frozenset()


def test_composer_and_checks_read_the_same_capabilities(tmp_path: Path) -> None:
    """An old guidance without capabilities: the loader and the check now agree (both from its modules)."""
    data = toy(0)
    tensors, manifest = guidance_source(data)
    old_details = {k: v for k, v in manifest.details.items() if k not in ("version", "capabilities")}
    old = manifest.model_copy(update={"details": old_details})
    path = tmp_path / "g.safetensors"
    write_artifact(path, tensors, Manifest.model_validate(old.model_dump()))
    art = read_artifact(path)
    facts = facts_of(art, "guidance/old:v1")
    critic = load_guidance(art).critic
    assert facts.capabilities == critic.capabilities == frozenset({"q", "q_grad"})


def test_old_diffusion_artifact_composes(tmp_path: Path) -> None:
    tensors, manifest = diffusion_source(toy(0), steps=3)
    det = dict(manifest.details)
    det.pop("version")
    det.pop("sampler")
    sched = dict(det.pop("schedule"))
    det["schedule"] = {**{k: v for k, v in sched.items() if k != "steps"}, "T": sched["steps"]}
    path = tmp_path / "d.safetensors"
    write_artifact(path, tensors, Manifest.model_validate({**manifest.model_dump(), "details": det}))
    parts = load_diffusion(read_artifact(path))
    assert parts.schedule.steps == 3 and parts.sampler == DDPMConfig()
