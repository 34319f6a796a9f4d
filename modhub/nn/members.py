"""Members: S copies of one network with their weights stacked along a leading member axis.

A members run (issue 12) trains S independent seeds as one model: every input carries a leading
member axis ``(S, *batch, features)``, every trained weight a leading ``S`` (``(S, out, in)``), and
member ``m``'s slice of every output depends on member ``m``'s weights and inputs only. Adam and
AdamW are element-wise, and EMA/Polyak updates are ``lerp`` over whole tensors, so one optimiser
and one EMA over the stacked tensors *are* S independent ones.

How the member axis is computed: a member-batched linear layer on ``torch.baddbmm``
(:class:`MemberLinear`), not ``torch.func.stack_module_state`` + ``vmap(functional_call)``.
Measured on the (loaded, 2-core) development machine: 1 thread, a 3×256 Mish MLP (DQL's
denoiser trunk), batch 256, forward + backward, the two interleaved in one process, medians of 5:
vmap took 1.03× (S = 1), 1.05× (S = 3) and 1.16× (S = 8) the time of baddbmm. ``vmap`` lowers
``F.linear`` to the same batched matmul, so it can at best tie; it costs per-call functorch
dispatch, needs the recipes rewritten as pure functions of their parameters (``torch.func.grad``
around every loss, the optimiser outside), and its random ops cannot draw from one generator per
member. Stacked modules keep ordinary autograd, optimisers,
schedulers, EMA and state-dict names (``heads.0.0.weight``) with a leading ``S``: a member's slice
has the single-seed tensor's name, shape and dtype (:func:`member_state_dict`).

Members are built in place (:func:`stack_members`): the first member's module keeps its identity
(so every reference a recipe holds, its EMA's source, its critic adapter, stays valid) and its
leaves are replaced by member leaves filled from all S members. A module that is *not* stacked
(a frozen GFDT guidance shared by every member) takes ``(S, B, d)`` inputs as an ordinary batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modhub import rng
from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.embeddings import TimeFeatures
from modhub.rng import MemberGenerators


def _check_lead(x: Tensor, size: int, what: str) -> None:
    if x.dim() < 2 or x.shape[0] != size:
        raise ShapeMismatch(f"{what}: input must be (members={size}, ..., features); got {tuple(x.shape)}")


class MemberLinear(nn.Module):
    """S independent ``nn.Linear`` layers: ``(S, *batch, in) → (S, *batch, out)`` by one ``baddbmm``."""

    def __init__(self, weight: Tensor, bias: Tensor | None) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias) if bias is not None else None
        self.size, self.out_features, self.in_features = weight.shape

    @classmethod
    def stack(cls, layers: Sequence[nn.Linear]) -> MemberLinear:
        bias = torch.stack([lay.bias.detach() for lay in layers]) if layers[0].bias is not None else None
        return cls(torch.stack([lay.weight.detach() for lay in layers]).clone(),
                   bias.clone() if bias is not None else None)

    def forward(self, x: Tensor) -> Tensor:
        _check_lead(x, self.size, "member linear")
        shape = x.shape
        x3 = x.reshape(self.size, -1, shape[-1])
        wt = self.weight.transpose(1, 2)
        y = torch.baddbmm(self.bias.unsqueeze(1), x3, wt) if self.bias is not None else torch.bmm(x3, wt)
        return y.reshape(*shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"members={self.size}, in_features={self.in_features}, out_features={self.out_features}"


def _member_view(p: Tensor, x: Tensor) -> Tensor:
    """``(S, d)`` → ``(S, 1, ..., 1, d)`` to broadcast against ``x`` ``(S, ..., d)``."""
    return p.view(p.shape[0], *([1] * (x.dim() - 2)), p.shape[-1])


class MemberLayerNorm(nn.Module):
    """S independent ``nn.LayerNorm`` over the last axis (affine weights ``(S, d)``)."""

    def __init__(self, weight: Tensor | None, bias: Tensor | None, eps: float, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight) if weight is not None else None
        self.bias = nn.Parameter(bias) if bias is not None else None
        self.eps, self.dim = eps, dim
        self.size = weight.shape[0] if weight is not None else None

    @classmethod
    def stack(cls, layers: Sequence[nn.LayerNorm]) -> MemberLayerNorm:
        first = layers[0]
        if len(first.normalized_shape) != 1:
            raise ConfigError("member LayerNorm supports normalisation over the last axis only")
        w = torch.stack([lay.weight.detach() for lay in layers]).clone() if first.weight is not None else None
        b = torch.stack([lay.bias.detach() for lay in layers]).clone() if first.bias is not None else None
        return cls(w, b, first.eps, first.normalized_shape[0])

    def forward(self, x: Tensor) -> Tensor:
        y = F.layer_norm(x, (self.dim,), None, None, self.eps)
        if self.weight is not None:
            y = y * _member_view(self.weight, y)
        if self.bias is not None:
            y = y + _member_view(self.bias, y)
        return y


class MemberDropout(nn.Module):
    """Dropout whose mask member ``m`` draws from its own generator (the single run's CPU draw)."""

    def __init__(self, p: float, generators: MemberGenerators) -> None:
        super().__init__()
        self.p = p
        self.generators = generators

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        return x * rng.dropout_mask(x, self.p, self.generators)


class MemberTimeFeatures(nn.Module):
    """:class:`~modhub.nn.embeddings.TimeFeatures` for S members (IDQL's Fourier kernel becomes ``(S, dim/2)``).

    A scalar ``t`` (the samplers' one step for the whole batch) gives ``(S, 1, dim)``, so the
    member time MLP runs once per member and the denoiser broadcasts it over the batch.
    """

    # as in TimeFeatures: the fourier kernels ``(S, dim/2)``, or the shared frequency buffer
    kernel: nn.Parameter
    freqs: Tensor

    def __init__(self, template: TimeFeatures, kernels: Tensor | None, size: int) -> None:
        super().__init__()
        self.kind = template.kind
        self.size = size
        if kernels is not None:
            self.kernel = nn.Parameter(kernels)
        else:
            self.register_buffer("freqs", template.freqs.clone(), persistent=False)

    @classmethod
    def stack(cls, features: Sequence[TimeFeatures]) -> MemberTimeFeatures:
        kernels = torch.stack([f.kernel.detach() for f in features]).clone() if features[0].kind == "fourier" else None
        return cls(features[0], kernels, len(features))

    def forward(self, t: Tensor) -> Tensor:
        t = t.to(torch.float32)
        if t.dim() == 0:
            t = t.expand(self.size, 1)
        elif t.shape[0] != self.size:
            raise ShapeMismatch(f"member time features: t must be a scalar or (members={self.size}, ...); "
                                f"got {tuple(t.shape)}")
        tt = t.unsqueeze(-1)
        if self.kind == "fourier":
            f = (2.0 * math.pi) * tt * _member_view(self.kernel, tt)
            return torch.cat([f.cos(), f.sin()], dim=-1)
        f = tt * self.freqs
        if self.kind == "sinusoidal":
            return torch.cat([f.sin(), f.cos()], dim=-1)
        return torch.cat([f.cos(), f.sin()], dim=-1)


def _set_submodule(root: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, leaf = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, leaf, new)


def stack_members(members: Sequence[nn.Module], generators: MemberGenerators) -> dict[int, nn.Parameter]:
    """Turn ``members[0]`` *in place* into the stacked module of all ``members``; return ``{id(old): new}``.

    Every ``nn.Linear``, ``nn.LayerNorm``, ``nn.Dropout`` and ``TimeFeatures`` is replaced by its
    member version filled from the S modules (same architecture required); the returned map
    re-points an optimiser built over the first member's parameters (:func:`repoint_optimizer`).
    A parameter outside those leaves is refused: it would be shared by all members silently.
    """
    target, size = members[0], len(members)
    if size != generators.size:
        raise ConfigError(f"{size} member modules for {generators.size} generators")
    mapping: dict[int, nn.Parameter] = {}
    for name, sub in list(target.named_modules()):
        subs = [m.get_submodule(name) if name else m for m in members]
        if any(type(s) is not type(sub) for s in subs):
            raise ConfigError(f"members differ in architecture at {name or 'the root'!r}")
        new: nn.Module
        if isinstance(sub, nn.Linear):
            new = MemberLinear.stack(subs)  # type: ignore[arg-type]
        elif isinstance(sub, nn.LayerNorm):
            new = MemberLayerNorm.stack(subs)  # type: ignore[arg-type]
        elif isinstance(sub, nn.Dropout):
            new = MemberDropout(sub.p, generators)
        elif isinstance(sub, TimeFeatures):
            new = MemberTimeFeatures.stack(subs)  # type: ignore[arg-type]
        else:
            continue
        if not name:
            raise ConfigError("stack_members needs a container module, not a bare layer")
        new.train(sub.training)
        new.requires_grad_(any(p.requires_grad for p in sub.parameters()) or not list(sub.parameters()))
        for pname, p in sub.named_parameters(recurse=False):
            mapping[id(p)] = getattr(new, pname)
        _set_submodule(target, name, new)
    stacked = {id(p) for p in mapping.values()}
    loose = [n for n, p in target.named_parameters() if id(p) not in stacked]
    if loose:
        raise ConfigError(f"parameters {loose} are not in a layer members can stack")
    return mapping


def repoint_optimizer(optimizer: torch.optim.Optimizer, mapping: dict[int, nn.Parameter]) -> None:
    """Point a fresh optimiser (no state yet) at the stacked parameters that replaced its own."""
    if optimizer.state:
        raise ConfigError("an optimiser with state cannot be re-pointed at stacked parameters")
    for group in optimizer.param_groups:
        group["params"] = [mapping[id(p)] for p in group["params"]]


def member_state_dict(module: nn.Module, index: int) -> dict[str, Tensor]:
    """Member ``index``'s state dict (every entry's slice along the member axis, contiguous copies)."""
    return {k: v[index].clone() for k, v in module.state_dict().items()}


def load_member(module: nn.Module, index: int, state: dict[str, Tensor]) -> None:
    """Write one member's (single-seed shaped) state into slice ``index`` of a stacked module."""
    own = module.state_dict()
    missing = set(own) ^ set(state)
    if missing:
        raise ConfigError(f"member state keys differ from the stacked module's: {sorted(missing)}")
    with torch.no_grad():
        for k, v in state.items():
            own[k][index].copy_(v)
