"""The device path, checked on the CPU: every tensor modhub creates names a device, and placement moves a whole run.

No GPU runs CI, so the CUDA path is checked by what it depends on: a tensor factory called
without ``device=`` (and not copying a tensor) lands on the CPU whatever device the networks are
on, which on a GPU is a device mismatch or a silent host round trip. A TorchFunctionMode records
every such call made from modhub's own code during training steps and ``act`` calls of every
recipe; there must be none. ``bench/device/run.sh`` runs the real thing when a GPU is lent.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from torch.overrides import TorchFunctionMode

import modhub
from modhub.bench.speed import SpeedConfig, build_algorithm, hopper_shaped_dataset
from modhub.compose.policy import ComposedPolicy, ComposeSettings, DiffusionParts
from modhub.config import resolve_device
from modhub.data import BatchSampler
from modhub.data.normstats import NormStats
from modhub.errors import ConfigError
from modhub.guidance.critic import Critic
from modhub.guidance.inference import build_inference
from modhub.training.device import networks, place
from modhub.training.loop import LoopConfig, train

PACKAGE = str(Path(modhub.__file__).parent)
TORCH = str(Path(torch.__file__).parent)
FACTORIES = {torch.randn, torch.rand, torch.randint, torch.zeros, torch.ones, torch.empty, torch.full, torch.arange,
             torch.tensor, torch.as_tensor, torch.linspace, torch.eye, torch.randperm}


class FactoryDevices(TorchFunctionMode):
    """Records (file:line) of modhub code that creates a tensor without saying on which device."""

    def __init__(self) -> None:
        super().__init__()
        self.unplaced: list[str] = []

    def __torch_function__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        copies = func in (torch.tensor, torch.as_tensor) and args and isinstance(args[0], torch.Tensor)
        if func in FACTORIES and kwargs.get("device") is None and not copies:
            frame = sys._getframe(1)
            while frame is not None and frame.f_code.co_filename.startswith((TORCH, __file__)):
                frame = frame.f_back  # type: ignore[assignment]  # skip torch's own frames and this mode
            if frame is not None and frame.f_code.co_filename.startswith(PACKAGE):
                self.unplaced.append(f"{Path(frame.f_code.co_filename).relative_to(PACKAGE)}:{frame.f_lineno} "
                                     f"{getattr(func, '__name__', func)}")
        return func(*args, **kwargs)


CASES = (("dql", "joint"), ("edp", "joint"), ("idql", "joint"), ("iql", None), ("td", "stage1"), ("dql", "gfdt"))


@pytest.mark.parametrize(("algo", "mode"), CASES)
def test_training_steps_and_act_create_every_tensor_on_a_named_device(algo: str, mode: str | None) -> None:
    cfg = SpeedConfig(hidden=16, batch=8)
    torch.manual_seed(0)
    rec = build_algorithm(algo, mode, cfg)
    assert place(rec, "auto") == resolve_device("auto")
    sampler = BatchSampler(hopper_shaped_dataset(64), 8, seed=0, device="cpu")
    with FactoryDevices() as mode_:
        train(rec, sampler, LoopConfig(steps=3, batch_size=8, log_every=3), progress=False)
        if hasattr(rec, "act"):
            states = torch.randn(2, cfg.obs_dim, device="cpu")
            rec.act(states, torch.Generator().manual_seed(0))
            rec.act(states, torch.Generator().manual_seed(0))
    assert sorted(set(mode_.unplaced)) == []


def test_composed_gradient_shift_and_sampler_name_their_devices() -> None:
    cfg = SpeedConfig(hidden=16)
    rec = build_algorithm("dql", "joint", cfg)
    parts = DiffusionParts(denoiser=rec.actor.ema.module, schedule=rec.actor.schedule, sampler=rec.config.actor.sampler,
                           inference=None, normstats=NormStats.identity(cfg.obs_dim, -torch.ones(3).numpy(),
                                                                       torch.ones(3).numpy()), act_dim=3)
    pol = ComposedPolicy(parts, build_inference(ComposeSettings().inference_config(1)), [Critic(rec.critic).eval()],
                         device="cpu")
    with FactoryDevices() as mode_:
        pol(torch.zeros(2, cfg.obs_dim).numpy())
        batch = BatchSampler(hopper_shaped_dataset(64), 4, seed=0, device="cpu").sample()
    assert sorted(set(mode_.unplaced)) == []
    assert {t.device.type for t in batch.values()} == {"cpu"}


def test_a_factory_without_device_is_caught() -> None:
    """The recorder itself: a modhub-side factory call without device= is reported with its place."""
    from modhub.diffusion import schedules

    with FactoryDevices() as mode_:
        schedules.make_schedule({"name": "vp", "steps": 3})  # builds its float64 tables on the CPU by design
    assert any(u.startswith("diffusion/schedules.py") and u.endswith("tensor") for u in mode_.unplaced)


def test_place_moves_networks_and_optimiser_state_and_refuses_missing_cuda() -> None:
    rec = build_algorithm("dql", "joint", SpeedConfig(hidden=8))
    nets = networks(rec)
    assert len(nets) == len({id(n) for n in nets}) >= 4  # actor, its EMA, critic, its target
    assert place(rec, "cpu") == "cpu"
    assert all(p.device.type == "cpu" for n in nets for p in n.parameters())
    with pytest.raises(ConfigError, match="unknown device 'gpu'; expected auto, cpu, cuda or cuda:N"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"device 'cuda' asked for, but this torch .* sees no CUDA GPU"):
            place(rec, "cuda")
        with pytest.raises(ConfigError, match="CUDA graphs need a CUDA device; this run is on 'cpu'"):
            place(rec, "cpu", graphs=True)


def test_run_identity_names_a_device_only_off_the_cpu() -> None:
    """A CPU run keeps the run folder it had before --device existed (resume across the upgrade)."""
    from modhub.hub.training import resolved
    from modhub.training.request import TrainRequest
    from modhub.training.run import RunOptions

    assert "device" not in RunOptions(steps=1, device="cpu").identity()
    assert RunOptions(steps=1, device="cuda", cuda_graphs=True).identity()["device"] == "cuda"
    auto = resolved(TrainRequest.of(algo="iql", steps=1, seed=0, device="auto")).identity()
    assert auto["options"] == ({"steps": 1} if not torch.cuda.is_available() else {"steps": 1, "device": "cuda"})


def test_placing_on_the_cpu_drops_a_compiled_forward() -> None:
    """After a CUDA-graph run the networks come back to the CPU as plain modules (no CPU recompilation)."""
    rec = build_algorithm("iql", None, SpeedConfig(hidden=8))

    def compiled(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the compiled forward ran on the CPU")

    for net in networks(rec):
        net._compiled_call_impl = compiled  # what nn.Module.compile installs (compiling itself is slow to import)
    place(rec, "cpu")
    assert all(getattr(net, "_compiled_call_impl", None) is None for net in networks(rec))
    assert rec.critic(torch.zeros(2, 11), torch.zeros(2, 3)).shape == (2, 2)
