"""Where training noise comes from: torch's global generator, an explicit one, or one generator per member.

Why a foundation module: a *members* run (issue 12: S seeds trained as one model, weights stacked
along a leading member axis) must give member ``m`` exactly the noise the single-seed run with
seed ``s_m`` draws, in the same order, from a generator seeded the same way. Every draw in the
training path (ε-loss timesteps and noise, the sampler's ``x_T`` and step noise, DQL's random
head, IDQL's dropout) goes through the helpers below, which the diffusion, nn and guidance
layers share (they may not import each other).

``Source`` is what those functions accept as ``generator``:

- ``None``: torch's global generator (the single-seed training path, seeded by the loop);
- a ``torch.Generator``: inference with an explicit generator;
- :class:`MemberGenerators`: one CPU generator per member. Shapes passed to the helpers then
  *include* the leading member axis ``S``; member ``m`` draws ``shape[1:]`` from its own
  generator, so its values equal the single-seed run's draw of that shape bit for bit.

:func:`lead` gives the leading member shape (``(S,)`` or ``()``) and :func:`batch_mean` the mean
over everything but it: the one place that says "a batch mean is per member".
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


class MemberGenerators:
    """One seeded CPU ``torch.Generator`` per member, seeded as ``torch.manual_seed(seed)`` seeds the global one."""

    def __init__(self, seeds: Sequence[int]) -> None:
        if not seeds:
            raise ValueError("a members run needs at least one seed")
        self.seeds = tuple(int(s) for s in seeds)
        self.generators = [torch.Generator().manual_seed(s) for s in self.seeds]

    @property
    def size(self) -> int:
        return len(self.generators)

    def state(self) -> list[Tensor]:
        """Every generator's state (uint8 tensors: checkpoint-ready)."""
        return [g.get_state().clone() for g in self.generators]

    def load_state(self, states: Sequence[Tensor]) -> None:
        if len(states) != self.size:
            raise ValueError(f"{len(states)} generator states for {self.size} members")
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s.clone())

    def __repr__(self) -> str:
        return f"MemberGenerators(seeds={list(self.seeds)})"


Source = torch.Generator | MemberGenerators | None


def lead(generator: Source) -> tuple[int, ...]:
    """The leading member shape of tensors drawn from ``generator``: ``(S,)`` for members, else ``()``."""
    return (generator.size,) if isinstance(generator, MemberGenerators) else ()


def _per_member(generator: MemberGenerators, shape: Sequence[int]) -> tuple[int, ...]:
    shape = tuple(int(d) for d in shape)
    if not shape or shape[0] != generator.size:
        raise ValueError(f"a members draw needs the member axis first: shape {shape} for {generator.size} members")
    return shape[1:]


def randn(shape: Sequence[int], generator: Source, *, device: torch.device | str | None = None,
          dtype: torch.dtype | None = None) -> Tensor:
    """Standard normal noise of ``shape`` (members: stacked per-member draws of ``shape[1:]``)."""
    if isinstance(generator, MemberGenerators):
        inner = _per_member(generator, shape)  # drawn on the members' CPU generators, then moved
        return torch.stack([torch.randn(inner, generator=g, dtype=dtype) for g in generator.generators]).to(device)
    return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)


def randint(low: int, high: int, shape: Sequence[int], generator: Source, *,
            device: torch.device | str | None = None) -> Tensor:
    """Integers in ``[low, high)`` of ``shape`` (members as :func:`randn`)."""
    if isinstance(generator, MemberGenerators):
        inner = _per_member(generator, shape)
        return torch.stack([torch.randint(low, high, inner, generator=g) for g in generator.generators]).to(device)
    return torch.randint(low, high, tuple(shape), generator=generator, device=device)


def dropout_mask(like: Tensor, p: float, generator: MemberGenerators) -> Tensor:
    """Members' inverted-dropout multipliers for ``like`` ``(S, ...)``: ``bernoulli(1 − p)/(1 − p)``.

    The same draw as torch's CPU ``F.dropout`` (``empty_like(x).bernoulli_(1 − p)`` then
    ``div_(1 − p)``), from each member's generator, so a member's dropout equals the single run's.
    """
    inner = _per_member(generator, like.shape)
    masks = [torch.empty(inner, dtype=like.dtype).bernoulli_(1.0 - p, generator=g) for g in generator.generators]
    return torch.stack(masks).div_(1.0 - p).to(like.device)


def batch_mean(x: Tensor, generator: Source) -> Tensor:
    """Mean over every axis but the member axis: a scalar for one run, ``(S,)`` for members."""
    if isinstance(generator, MemberGenerators):
        return x.reshape(generator.size, -1).mean(dim=1)
    return x.mean()
