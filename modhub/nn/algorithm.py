"""The contract between an offline-RL recipe and the one training loop (typing only).

A recipe (DQL, EDP, IDQL, IQL/TD critics in ``modhub.algos``, layer 3) is *losses plus one
update*; everything around it (seeding, batches, clipping, EMA stepping, checkpoints, exact
resume, divergence guard, evaluation, progress) is ``modhub.training.loop``'s. The protocol
lives here, in layer 1, so recipes can name it without importing the loop (layer 4). The loop
is duck-typed against it: any object with these attributes works, no inheritance needed.

An algorithm is deliberately **not** an ``nn.Module`` (``nn.Module.modules`` is a method and
would clash): it is a plain object holding named networks, their optimisers and EMA copies,
so a network can be exported without dragging training state along (CleanDiffuser keeps the
optimiser and EMA inside its model object, and saving or swapping a model then carries them).

Rules the loop relies on (and checks where it can):

- ``modules``: every network whose weights matter, by a stable name (checkpoint keys derive
  from it). EMA copies are *not* listed here; they are in ``emas``.
- ``optimizers`` / ``schedulers``: by name; gradient clipping is configured per optimiser name.
  ``update`` does its own ``zero_grad``/``backward``/``step`` (recipes interleave critic and actor
  steps); the loop clips by a pre-step hook it installs on each optimiser, so recipes never
  clip themselves. Schedulers are stepped by ``update`` too (their period is the recipe's).
- ``emas``: by name; the loop calls ``ema.update(step)`` for each, in name order, right after
  ``update`` returns. Recipes must not step them themselves.
- ``frozen``: names of modules that must not change (a GFDT guidance). The loop puts them in
  eval mode with gradients off once, refuses an optimiser that holds their parameters, does not
  checkpoint their weights (they come from the hub) but records and re-checks their digest.
- ``update(batch, step)``: one training step on ``batch`` at 0-based ``step``; returns metrics
  as plain floats. Keys containing ``"loss"`` are losses: the divergence guard applies its
  explosion threshold to them (every metric must be finite). Randomness must come from torch's,
  NumPy's or Python's global generators (the loop seeds, saves and restores them) or from
  generators whose state the recipe exposes through ``extra_state``.
- ``extra_state`` (optional): a JSON-able dict (tensors allowed) of anything else the recipe
  mutates during training, e.g. a warm-up counter; ``load_extra_state`` restores it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from modhub.nn.ema import EMA


@runtime_checkable
class Algorithm(Protocol):
    """What ``modhub.training.loop.train`` needs from a training recipe."""

    modules: Mapping[str, nn.Module]
    optimizers: Mapping[str, Optimizer]
    schedulers: Mapping[str, LRScheduler]
    emas: Mapping[str, EMA]
    frozen: frozenset[str]

    def update(self, batch: Mapping[str, Tensor], step: int) -> Mapping[str, float]:
        """One training step at 0-based ``step``; returns losses/metrics as floats."""
        ...


@runtime_checkable
class StatefulAlgorithm(Algorithm, Protocol):
    """An algorithm with extra mutable state beyond networks, optimisers, schedulers and EMAs."""

    def extra_state(self) -> dict[str, Any]:
        """JSON-able state (tensors allowed) that must survive a checkpoint."""
        ...

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        ...
