"""S recipes that differ only in seed, trained as one stacked model (issue 12, "members").

:class:`Members` takes S recipes built from one config (each initialised under its own seed,
exactly as the single-seed run would be) and makes them one ``Algorithm`` for the loop:

- every trained network and EMA/target copy is stacked along a leading member axis in place
  (:func:`modhub.nn.members.stack_members`, ``baddbmm`` layers: see that module for why not
  ``vmap``), and each optimiser is re-pointed at the stacked tensors: Adam/AdamW, LR schedules
  (the same schedule for every member), EMA and Polyak updates are element-wise, so one of each
  over stacked tensors is S independent ones;
- the recipe's noise comes from one generator per member (:class:`modhub.rng.MemberGenerators`),
  seeded as ``torch.manual_seed(seed_m)`` seeds the single run's global generator, and every
  batch mean, DQL's ``|Q|.mean().detach()`` normaliser and random head are per member;
- the loop sees ``members = S`` and clips each member's gradient norm on its own, and stops a
  diverging member alone (:mod:`modhub.training.loop`);
- a frozen guidance that is the same for every member (one GFDT guidance for all seeds) is *not*
  stacked: it takes the ``(S, B, ·)`` batch as an ordinary one. Frozen guidance that differs
  between members (each seed guided by its own seed's pretrained critic, as the paper's cells
  pair them) is stacked like a trained network but gets no optimiser: its member slices stay
  each member's own critic, and the loop checks the stack's digest as it checks any frozen module.
  Why stack it rather than refuse: a cell's three GFDT or Unfreeze seeds then train as one model,
  which is what made the joint cells' members run cheaper than three single runs.

:meth:`Members.member` copies member ``m``'s slices back into an ordinary single-seed recipe,
from which the usual artifact code writes a file byte-compatible with a single-seed run's.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from modhub.algos.common import Parts
from modhub.errors import ConfigError
from modhub.nn.members import load_member, member_state_dict, repoint_optimizer, stack_members
from modhub.rng import MemberGenerators


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    """Whether two modules hold the same tensors under the same names (the same object trivially does)."""
    if a is b:
        return True
    sa, sb = a.state_dict(), b.state_dict()
    return list(sa) == list(sb) and all(torch.equal(sb[k], v) for k, v in sa.items())


class Members:
    """An ``Algorithm`` over S stacked copies of one recipe (see the module docstring)."""

    def __init__(self, recipes: Sequence[Parts], seeds: Sequence[int]) -> None:
        if len(recipes) != len(seeds) or not recipes:
            raise ConfigError(f"members: {len(recipes)} recipes for {len(seeds)} seeds")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"members: seeds must differ, got {list(seeds)}")
        configs = {repr(getattr(r, "config", None)) for r in recipes}
        if len(configs) != 1:
            raise ConfigError("members: every recipe must have the same config (they may differ only in seed)")
        base = recipes[0]
        for name, module in base.modules.items():
            if name not in base.frozen and any(r.modules[name] is module for r in recipes[1:]):
                raise ConfigError(f"members: trained module {name!r} is one object shared by several members; "
                                  "give each member its own copy (e.g. of a pretrained critic it continues training)")
        # a frozen module the same in every member is shared as it is; one that differs is stacked (no optimiser)
        self.stacked_frozen: frozenset[str] = frozenset(
            name for name in base.frozen if not all(_same_state(base.modules[name], r.modules[name])
                                                    for r in recipes[1:]))
        # Member 0's single-seed container: the base itself is stacked in place below.
        self._singles: list[Parts] = [copy.deepcopy(base), *recipes[1:]]
        self.seeds = tuple(int(s) for s in seeds)
        self.rng = MemberGenerators(self.seeds)
        mapping: dict[int, torch.nn.Parameter] = {}
        for name in base.modules:
            if name in base.frozen and name not in self.stacked_frozen:
                continue
            stacked = stack_members([r.modules[name] for r in recipes], self.rng)
            if name not in base.frozen:  # a stacked frozen module's parameters are in no optimiser
                mapping.update(stacked)
        for name in base.emas:
            stack_members([r.emas[name].module for r in recipes], self.rng)
        for opt in base.optimizers.values():
            repoint_optimizer(opt, mapping)
        base.set_rng(self.rng)
        self.base = base
        self.members = len(recipes)
        self.modules = base.modules
        self.optimizers = base.optimizers
        self.schedulers = base.schedulers
        self.emas = base.emas
        self.frozen = base.frozen

    @property
    def config(self) -> Any:
        return getattr(self.base, "config", None)

    @property
    def grad_clip(self) -> dict[str, float]:
        return dict(getattr(self.base, "grad_clip", {}) or {})

    def update(self, batch: Mapping[str, Tensor], step: int) -> Mapping[str, Any]:
        """One step of every member: the recipe's own update on ``(S, B, ·)`` batches, metrics ``(S,)``."""
        return self.base.update(batch, step)  # type: ignore[attr-defined, no-any-return]

    def extra_state(self) -> dict[str, Any]:
        """The members' generators (the loop saves torch's global one, which members do not use)."""
        return {"seeds": list(self.seeds), "generators": self.rng.state()}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        if list(state.get("seeds", ())) != list(self.seeds):
            raise ConfigError(f"members checkpoint has seeds {state.get('seeds')}, this run {list(self.seeds)}")
        self.rng.load_state(list(state["generators"]))

    def member(self, index: int) -> Parts:
        """Member ``index`` as an ordinary single-seed recipe (its networks and EMA copies filled from the stack)."""
        single = self._singles[index]
        for name, module in self.base.modules.items():
            if name in self.stacked_frozen:  # the single holds its own guidance as given: the slice must still be it
                own = single.modules[name].state_dict()
                if any(not torch.equal(v, own[k]) for k, v in member_state_dict(module, index).items()):
                    raise ConfigError(f"members: member {index}'s frozen module {name!r} changed during training; "
                                      "this is a modhub bug")
            if name in self.base.frozen:  # each single holds its own frozen guidance (stacked or shared) as built
                continue
            single.modules[name].load_state_dict(member_state_dict(module, index))
        for name, ema in self.base.emas.items():
            single.emas[name].module.load_state_dict(member_state_dict(ema.module, index))
            single.emas[name].num_updates = ema.num_updates
        return single

    def load_member(self, index: int, single: Parts) -> None:
        """Put a single-seed recipe's networks and EMA copies into slice ``index`` (e.g. to start from weights)."""
        for name, module in self.base.modules.items():
            if name not in self.base.frozen:
                load_member(module, index, single.modules[name].state_dict())
        for name, ema in self.base.emas.items():
            load_member(ema.module, index, single.emas[name].module.state_dict())
