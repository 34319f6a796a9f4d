"""Where a recipe's networks live: moving an algorithm to a device, and the CUDA-graph option for its step.

Why here and not in each recipe: a recipe is a set of named networks (``modules``), their EMA or
target copies (``emas``) and optimisers over those networks' parameters (``modhub.nn.algorithm``);
moving the networks moves everything a step touches, because

- ``nn.Module.to`` swaps each parameter's data in place, so the optimisers keep the same
  parameter objects (and their lazily created state is made on the parameters' device, also after
  a checkpoint is loaded: ``Optimizer.load_state_dict`` casts to each parameter's device);
- noise-schedule tables follow the tensors they index (``NoiseSchedule`` keeps one copy per
  device), and every tensor the samplers, losses and the batch sampler create names the device
  of the tensors it works with (``tests/test_device.py`` checks the factory calls of a step and
  of ``act`` on the CPU);
- batches come from a :class:`modhub.data.BatchSampler` built with ``device=``: its packed
  arrays live on the device and only the indices are drawn on the CPU (a portable generator).

CUDA graphs (``graphs=True``, CUDA only): each network's forward is compiled with
``torch.compile(mode="reduce-overhead")`` (inductor plus CUDA-graph trees), which removes the
launch overhead of the many small kernels of a Hopper-sized step. Not measured here (no GPU on
the development machines); ``bench/device/run.sh`` measures it when a GPU is lent. Deliberately
not captured: the optimiser step and the loop's clipping hooks (their Python-side norms and
finiteness checks read values back every step, which a captured graph cannot do).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from modhub.config import resolve_device
from modhub.errors import ConfigError


def networks(algorithm: Any) -> list[nn.Module]:
    """Every network an algorithm holds: its named modules and the modules of its EMA/target copies, once each."""
    out: list[nn.Module] = []
    seen: set[int] = set()
    emas = getattr(algorithm, "emas", {})
    for m in [*getattr(algorithm, "modules", {}).values(), *(e.module for e in emas.values())]:
        if id(m) not in seen:
            seen.add(id(m))
            out.append(m)
    return out


def place(algorithm: Any, device: str | torch.device | None, *, graphs: bool = False) -> str:
    """Move every network of ``algorithm`` to ``device`` (``auto``/``cpu``/``cuda``); return the device used.

    Call it before the first step (optimiser state does not exist yet) or after loading: either
    way the optimisers' state follows their parameters. ``graphs`` compiles each network with
    CUDA graphs (see the module docstring); it needs a CUDA device.
    """
    name = resolve_device(str(device) if device is not None else "cpu")
    if graphs and not name.startswith("cuda"):
        raise ConfigError(f"CUDA graphs need a CUDA device; this run is on {name!r}")
    for net in networks(algorithm):
        net.to(name)
        if not name.startswith("cuda") and getattr(net, "_compiled_call_impl", None) is not None:
            # Back on the CPU (writing artifacts after a CUDA-graph run): plain eager calls again,
            # not a CPU recompilation of every network. nn.Module.compile keeps its wrapper here.
            net._compiled_call_impl = None
    for opt in getattr(algorithm, "optimizers", {}).values():
        for state in opt.state.values():
            for k, v in list(state.items()):
                # Adam's 'step' counter stays on the CPU unless the optimiser is capturable/fused (torch's own rule).
                if isinstance(v, torch.Tensor) and k != "step":
                    state[k] = v.to(name)
    if graphs:
        for net in networks(algorithm):
            net.compile(mode="reduce-overhead")
    return name


__all__ = ["networks", "place"]
