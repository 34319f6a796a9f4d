"""A guidance strategy bound once to its denoiser, schedule, sampler and critics: ``act`` without per-call set-up.

Why (issue 12, "the action, without overhead"): at Hopper sizes one action is a few hundred
small tensor operations and almost no arithmetic, so what a call costs is Python and dispatch:
building the policy object, parsing configs, checking capabilities, running the time MLP at
every one of the T steps, module-call hooks, autograd bookkeeping. :class:`PreparedPolicy` does
the set-up once and then runs each call as

1. the chain's randomness from the caller's generator, by the samplers' own
   :func:`~modhub.diffusion.samplers.draw_chain_noise` (so the draw order is the generic path's);
2. one pass of a prepared chain module (:class:`_Chain`) under :func:`torch.inference_mode`: all
   B×N candidates as one batch through :func:`~modhub.diffusion.samplers.run_chain` (the one copy
   of the sampler math), the denoiser fed the T time embeddings computed once
   (:meth:`~modhub.nn.denoisers._Denoiser.time_embedding`, recomputed only when a parameter
   changes), then the candidates' values and selection probabilities
   (:func:`~modhub.guidance.inference.candidate_values`, ``selection_probs``);
3. the draw among candidates (``choose_index``) with the caller's generator, outside the module.

Every step is the same sequence of ATen operations on the same shapes as the generic path
(``strategy.act``), so for a fixed generator the actions are *identical*, bit for bit
(``tests/test_guidance.py`` checks this per backend). Backends for step 2:

- ``trace``: ``torch.jit.trace`` of the chain module per input shape: the graph runs in
  TorchScript's C++ interpreter, without Python per operation. It shares the modules'
  parameters, so training updates are seen; a change of train/eval mode or of the parameter
  objects re-traces.
- ``auto`` (the default): ``trace`` for chains of fewer than ``TRACE_BELOW_ROWS`` rows, ``eager``
  from there on. Measured with ``bench speed --section latency`` (AMD EPYC, one thread, quiet):
  DQL's 50-candidate rule 3.7 ms traced vs 4.65 eager and one action 0.67 vs 1.11, but 256 states
  9.2 traced vs 8.1 eager and IDQL's 256 candidates 79.7 vs 71.4: at large batches the work is the
  matmuls and the fused Mish, and TorchScript's interpreter only adds its own cost.
- ``eager``: the same module in Python (no tracing cost; what runs for a denoiser that is not a
  modhub network or a critic that is not an ``nn.Module``).
- ``compile``: ``torch.compile`` of the module (inductor; on CUDA ``mode="reduce-overhead"``,
  i.e. CUDA graphs). Identical actions were measured on CPU, but the first call per shape
  compiles for about a minute on two cores, so it is an option, not the default.
- ``reference``: the generic ``strategy.act`` (the comparison baseline).

What has no fast path: gradient-shift and double-guidance strategies need autograd inside the
chain (``∇ₐQ`` at every step), so they run the generic path under ``no_grad``. Measured on this
project's two-core machine (loaded, interleaved, minimum of 7 repeats; figures for decisions, not
for reporting): one action 2.6 ms generic, 1.4 ms eager, 0.43 ms traced; torch.compile was no
faster than tracing at batch 1 and 50 and took 60-130 s to compile each shape.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from modhub.diffusion.samplers import DDPMConfig, draw_chain_noise, model_times, parse_sampler_config, run_chain
from modhub.diffusion.schedules import NoiseSchedule
from modhub.errors import ConfigError, ShapeMismatch
from modhub.guidance.configs import SelectionConfig
from modhub.guidance.critic import CriticLike
from modhub.guidance.inference import (
    CandidateSelection,
    InferenceStrategy,
    NoGuidance,
    SamplerChoice,
    candidate_values,
    choose_index,
    gather_choice,
    selection_probs,
)

Backend = Literal["auto", "trace", "eager", "compile", "reference"]

#: ``auto`` runs chains of this many rows (states × candidates) and more in eager mode, fewer traced
TRACE_BELOW_ROWS = 128
BACKENDS: tuple[str, ...] = ("auto", "trace", "eager", "compile", "reference")


def _module_device(model: Any) -> torch.device | None:
    """The device of a module's first parameter or buffer (``None`` for a plain callable or an empty module)."""
    if isinstance(model, nn.Module):
        for t in (*model.parameters(), *model.buffers()):
            return t.device
    return None


class _Chain(nn.Module):
    """One call's deterministic part: states and pre-drawn noise in, candidates (and their values) out.

    A module so ``torch.jit.trace`` keeps the denoiser and critic as submodules (their parameters
    are looked up, not copied, at every run) and so ``torch.compile`` sees one graph.
    """

    def __init__(self, model: Any, schedule: NoiseSchedule, sampler: SamplerChoice, n: int, act_dim: int,
                 critic: CriticLike | None, selection: SelectionConfig | None) -> None:
        super().__init__()
        self.model = model
        self.critic = critic
        self.schedule, self.sampler, self.n, self.act_dim = schedule, sampler, n, act_dim
        self.selection = selection
        self.embedded = callable(getattr(model, "denoise_embedded", None))

    def forward(self, state: Tensor, x: Tensor, noise: Tensor, embs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, n = state.shape[0], self.n
        s = state.unsqueeze(1).expand(b, n, state.shape[1])
        flat = s.reshape(-1, state.shape[1])
        model = self.model
        if self.embedded:
            def denoise(a: Tensor, i: int) -> Tensor:
                return model.denoise_embedded(a, embs[i], flat)  # type: ignore[no-any-return]
        else:
            times = model_times(self.schedule, state.device)

            def denoise(a: Tensor, i: int) -> Tensor:
                return model(a, times[i], flat)  # type: ignore[no-any-return]
        a0 = run_chain(self.sampler, denoise, x, noise if noise.numel() else None, self.schedule, state=flat)
        cands = a0.reshape(b, n, self.act_dim)
        if self.selection is None or self.critic is None:
            empty = cands.new_empty(0)
            return cands, empty, empty
        values = candidate_values(self.selection, self.critic, state, cands)
        probs = selection_probs(self.selection, values)
        return cands, values, probs if probs is not None else values.new_empty(0)


class PreparedPolicy:
    """``act(states, generator)`` for a no-guidance or candidate-selection strategy, set up once.

    Any other strategy (gradient shift, double guidance) is run by its generic ``act`` under
    ``no_grad``, so every strategy can be prepared and callers need not know which are fast.
    """

    def __init__(self, strategy: InferenceStrategy, model: Any, schedule: NoiseSchedule,
                 critics: Sequence[CriticLike] = (), *, sampler: Any = None, act_dim: int | None = None,
                 backend: Backend = "auto") -> None:
        if backend not in BACKENDS:
            raise ConfigError(f"unknown inference backend {backend!r}; expected one of {', '.join(BACKENDS)}")
        strategy._check(critics)
        self.strategy, self.model, self.schedule = strategy, model, schedule
        self.critics = tuple(critics)
        self.sampler: SamplerChoice = parse_sampler_config(sampler) if sampler is not None else DDPMConfig()
        found = act_dim if act_dim is not None else getattr(model, "act_dim", None)
        if not isinstance(found, int):
            raise ConfigError("prepared policy: pass act_dim= (the denoiser has no act_dim attribute)")
        self.act_dim = found
        self.selection: SelectionConfig | None = None
        self.n = 1
        if isinstance(strategy, CandidateSelection):
            self.selection, self.n = strategy.config, strategy.config.n_candidates
        fast = isinstance(strategy, NoGuidance | CandidateSelection)
        modules = isinstance(model, nn.Module) and all(isinstance(c, nn.Module) for c in self.critics)
        #: ``auto`` traces only chains of fewer than TRACE_BELOW_ROWS rows (see the module docstring)
        self.auto = backend == "auto" and bool(modules)
        if backend == "auto":
            backend = "trace" if modules else "eager"
        if backend in ("trace", "compile") and not modules:
            backend = "eager"  # nothing to trace into: a closed-form denoiser or a protocol critic
        self.backend: str = backend if fast else "reference"
        critic = self.critics[0] if self.selection is not None else None
        self._chain = _Chain(model, schedule, self.sampler, self.n, self.act_dim, critic, self.selection)
        self._subs = [sub for m in self._modules() for sub in m.modules()]
        self._embs: tuple[tuple[Any, ...], Tensor] | None = None
        self._runners: dict[tuple[Any, ...], Callable[..., tuple[Tensor, Tensor, Tensor]]] = {}

    def __getstate__(self) -> dict[str, Any]:
        """Copies (``copy.deepcopy`` of a recipe, pickling) start with empty caches: traces belong to their modules."""
        state = dict(self.__dict__)
        state.update(_embs=None, _runners={})
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._subs = [sub for m in self._modules() for sub in m.modules()]

    # ------------------------------------------------------------------ cached pieces
    def _modules(self) -> list[nn.Module]:
        return [m for m in (self.model, *self.critics) if isinstance(m, nn.Module)]

    def _keys(self) -> tuple[tuple[Any, ...], tuple[int, ...]]:
        """(which parameter and buffer objects, in which train/eval mode; their in-place versions).

        A traced graph depends on the first (it holds the objects and bakes the mode); the time
        embeddings on both (an optimiser or EMA step bumps a parameter's version). Read from the
        submodules listed once at construction (``nn.Module.parameters()`` walks and names the
        whole tree on every call, a large share of a one-action call): a parameter or buffer
        swapped inside a submodule is seen, a submodule swapped for another needs a new policy.
        """
        structure: list[Any] = []
        versions: list[int] = []
        t: Tensor | None  # a parameter, then a buffer
        for sub in self._subs:
            for t in sub._parameters.values():
                if t is not None:
                    structure.append(id(t))
                    versions.append(t._version)
            for t in sub._buffers.values():
                if t is not None:
                    structure.append(id(t))
                    versions.append(t._version)
            structure.append(sub.training)
        return tuple(structure), tuple(versions)

    def _embeddings(self, device: torch.device, dtype: torch.dtype, keys: tuple[Any, ...]) -> Tensor:
        """The T time embeddings, each computed as ``forward`` computes it; recomputed when a parameter changed."""
        full = (device, dtype, keys)
        if self._embs is not None and self._embs[0] == full:
            return self._embs[1]
        if self._chain.embedded:
            embs = torch.stack([self.model.time_embedding(t) for t in model_times(self.schedule, device)])
        else:
            embs = torch.empty(0, device=device, dtype=dtype)
        self._embs = (full, embs)
        return embs

    def _runner(self, state: Tensor, x: Tensor, noise: Tensor, embs: Tensor,
                structure: tuple[Any, ...]) -> Callable[..., tuple[Tensor, Tensor, Tensor]]:
        full = (tuple(state.shape), tuple(x.shape), tuple(noise.shape), state.device, state.dtype, structure)
        run = self._runners.get(full)
        if run is not None:
            return run
        if self.backend_for(x.shape[0]) == "trace":
            # Tracing runs the module once: keep its draws (dropout in train mode) off the global generators.
            devices = [state.device] if state.device.type == "cuda" else []
            with warnings.catch_warnings(), torch.random.fork_rng(devices=devices):
                # torch >= 2.10 marks TorchScript deprecated; it is still the fastest identical backend here.
                warnings.filterwarnings("ignore", message=r".*torch\.jit\.trace.*deprecated", category=Warning)
                # torch.jit re-exports TracerWarning outside its __all__, and leaves trace unannotated
                warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)  # type: ignore[attr-defined]
                run = torch.jit.trace(  # type: ignore[no-untyped-call]
                    self._chain, (state, x, noise, embs), check_trace=False)
        elif self.backend == "compile":
            mode = "reduce-overhead" if state.device.type == "cuda" else None
            compiled = torch.compile(self._chain, dynamic=False, mode=mode)

            def run(*args: Tensor) -> tuple[Tensor, Tensor, Tensor]:
                # CUDA graphs reuse their output buffers on the next replay: hand out copies.
                out = compiled(*args)
                return tuple(o.clone() for o in out) if mode else out
        else:
            run = self._chain
        if len(self._runners) >= 16:  # shapes seen once (a last, smaller batch) must not pile up
            self._runners.pop(next(iter(self._runners)))
        self._runners[full] = run
        return run

    def backend_for(self, rows: int) -> str:
        """The backend a chain of ``rows`` rows (states × candidates) runs on: ``auto`` resolved by size."""
        if self.auto and rows >= TRACE_BELOW_ROWS:
            return "eager"
        return self.backend

    # ------------------------------------------------------------------ acting
    def act(self, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` → ``(B, act_dim)``: the strategy's actions, identical to its generic ``act``."""
        if state.dim() != 2:
            raise ShapeMismatch(f"act: states must be (batch, obs_dim); got {tuple(state.shape)}")
        if self.backend == "reference":
            with torch.no_grad():
                return self.strategy.act(self.model, state, self.schedule, self.critics, generator=generator,
                                         sampler=self.sampler, act_dim=self.act_dim)
        with torch.inference_mode():
            device = _module_device(self.model) or state.device
            if state.device != device:
                state = state.to(device)
            rows = state.shape[0] * self.n
            x, noise = draw_chain_noise(self.sampler, rows, self.act_dim, self.schedule, generator=generator,
                                        device=state.device, dtype=state.dtype)
            noise_in = noise if noise is not None else x.new_empty(0)
            structure, versions = self._keys()
            embs = self._embeddings(state.device, state.dtype, (structure, versions))
            run = self._runner(state, x, noise_in, embs, structure)
            cands, values, probs = run(state, x, noise_in, embs)
            if self.selection is None:
                return cands[:, 0]
            index = choose_index(self.selection, values, probs if probs.numel() else None, generator=generator)
            return gather_choice(cands, index)

    __call__ = act


__all__ = ["BACKENDS", "Backend", "PreparedPolicy"]
