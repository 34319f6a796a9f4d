"""modhub's DQL joint step against the original Diffusion-QL's, term by term, from the same weights and noise.

Why: issue 16 says a low DQL score is a bug to find, by comparing our step with the reference
code's maths term by term. This does it numerically rather than by reading: the original agent
(``agents/ql_diffusion.py`` @d871f5c, untouched) and modhub's ``DQL`` (``task=hopper-medium``: η 1,
clip 9 on both networks, lr 3e-4) are given identical weights (the parameters map one to one, in
order), identical inputs and the same torch generator state, and every quantity of one training
step is compared:

1. the VP schedule's tables (betas, ᾱ, posterior variance, its clipped log, posterior coefficients);
2. the denoiser ε(a_t, t, s) and the twin critic on random inputs;
3. the reverse chain (T = 5 DDPM steps, x₀ clipped to the action box, last step noiseless) from the
   same generator state;
4. the BC loss (random t, ε-MSE) from the same generator state;
5. one whole update on one batch: critic loss, BC loss, Q-loss, then every parameter of the
   actor, the critic and the critic's target after the optimisers, the gradient clipping and the
   Polyak step. The random head order is fixed on both sides (Q₁ / |Q₂|): the original draws it
   with ``np.random.uniform``, modhub with torch's generator, so it is the one draw that cannot be
   shared.

A term passes when the largest absolute difference is within float32 round-off of the term's size
(``rtol`` 1e-5 of its largest magnitude, at least 1e-6): the schedules are computed in float64
(modhub) and float32 (original), and modhub's fused Mish rounds differently from ATen's, so bit
equality is not expected. Run (seconds; one thread)::

    OMP_NUM_THREADS=1 python bench/peers/diffusion_ql_terms.py --repo REPO [--out FILE.md]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import dql_original  # bench/peers/dql_original.py (run as a script, this folder is on sys.path)
import numpy as np
import torch
from torch import nn

OBS, ACT, BATCH = 11, 3, 256
RTOL, ATOL = 1e-5, 1e-6


def _copy(dst: nn.Module, src: nn.Module) -> None:
    """Copy ``src``'s parameters into ``dst`` in registration order (the two layouts match one to one)."""
    d, s = list(dst.parameters()), list(src.parameters())
    if [p.shape for p in d] != [p.shape for p in s]:
        raise SystemExit(f"parameter layouts differ: {[tuple(p.shape) for p in d]} vs {[tuple(p.shape) for p in s]}")
    with torch.no_grad():
        for a, b in zip(d, s, strict=True):
            a.copy_(b)


def _pairs(ours: nn.Module, theirs: nn.Module) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    yield from zip((p.detach() for p in ours.parameters()), (p.detach() for p in theirs.parameters()), strict=True)


class Report:
    def __init__(self) -> None:
        self.rows: list[tuple[str, float, float, bool]] = []

    def check(self, term: str, ours: torch.Tensor | float, theirs: torch.Tensor | float) -> None:
        a = torch.as_tensor(ours, dtype=torch.float64)
        b = torch.as_tensor(theirs, dtype=torch.float64)
        if a.shape != b.shape:
            raise SystemExit(f"{term}: shapes differ {tuple(a.shape)} vs {tuple(b.shape)}")
        diff = float((a - b).abs().max()) if a.numel() else 0.0
        scale = float(b.abs().max()) if b.numel() else 0.0
        self.rows.append((term, diff, scale, diff <= max(ATOL, RTOL * scale)))

    def check_modules(self, term: str, ours: nn.Module, theirs: nn.Module, *, atol: float = ATOL) -> None:
        worst = (0.0, 0.0, True)
        for a, b in _pairs(ours, theirs):
            diff = float((a.double() - b.double()).abs().max())
            scale = float(b.abs().max())
            ok = diff <= max(atol, RTOL * scale)
            if diff > worst[0] or not ok:
                worst = (diff, scale, ok and worst[2])
        self.rows.append((term, worst[0], worst[1], worst[2]))

    def markdown(self) -> str:
        lines = ["| term | max abs diff | largest magnitude | within round-off |", "|---|---|---|---|"]
        lines += [f"| {t} | {d:.3g} | {s:.3g} | {'yes' if ok else '**no**'} |" for t, d, s, ok in self.rows]
        return "\n".join(lines) + "\n"


def _seeded(seed: int, fn: Callable[[], Any]) -> Any:
    torch.manual_seed(seed)
    return fn()


def compare(repo: Path, mish: str) -> Report:
    """Every term of one step, from identical weights and generator states, with modhub's Mish ``mish``."""
    from modhub.algos.dql import DQL, DQLConfig
    from modhub.diffusion import samplers
    from modhub.guidance import losses
    from modhub.nn import fused
    from modhub.training.loop import _Clipper

    fused.set_fused_mish(mish)
    torch.manual_seed(0)
    theirs, _ = dql_original.agent(repo, "hopper-medium", OBS, ACT)
    ours = DQL(DQLConfig.create(OBS, ACT, mode="joint", task="hopper-medium"))
    _copy(ours.actor.model, theirs.actor.model)
    ours.actor.ema.copy_from_source()
    _copy(ours.trainer.critic, theirs.critic)
    ours.trainer.target.copy_from_source()
    rep = Report()

    # 1. the schedule's tables (the original's buffers, float32, against modhub's float64 tables cast to float32)
    sch, d = ours.actor.schedule, theirs.actor
    for name, mine, orig in (("betas", sch.betas, d.betas), ("alpha_bars", sch.alpha_bars, d.alphas_cumprod),
                             ("posterior variance", sch.posterior_variance, d.posterior_variance),
                             ("posterior log variance (clipped)", sch.posterior_log_variance,
                              d.posterior_log_variance_clipped),
                             ("posterior coef x0", sch.coef_x0, d.posterior_mean_coef1),
                             ("posterior coef x_t", sch.coef_xt, d.posterior_mean_coef2)):
        rep.check(f"schedule: {name}", mine, orig)

    # 2. networks on random inputs
    g = torch.Generator().manual_seed(1)
    s = torch.randn(BATCH, OBS, generator=g)
    a = torch.rand(BATCH, ACT, generator=g) * 2 - 1
    t = torch.randint(0, 5, (BATCH,), generator=g)
    with torch.no_grad():
        rep.check("denoiser eps(a_t, t, s)", ours.actor.model(a, sch.model_time(t), s), d.model(a, t, s))
        rep.check("critic Q1, Q2", ours.trainer.critic(s, a), torch.stack(theirs.critic(s, a)).squeeze(-1))

    # gradients of the critics' TD loss at one target (before any step): the backward passes, Mish's included
    y = torch.randn(BATCH, generator=g)
    ((ours.trainer.critic(s, a) - y).square().mean(dim=-1).sum()).backward()
    q1, q2 = theirs.critic(s, a)
    (torch.nn.functional.mse_loss(q1, y[:, None]) + torch.nn.functional.mse_loss(q2, y[:, None])).backward()
    rel = [float((p.grad - q.grad).abs().max() / q.grad.abs().max())  # type: ignore[operator,union-attr]
           for p, q in zip(ours.trainer.critic.parameters(), theirs.critic.parameters(), strict=True)]
    worst = max(rel)
    rep.rows.append(("critic TD-loss gradients (largest relative diff)", worst, 1.0, worst <= RTOL))
    ours.trainer.critic.zero_grad(set_to_none=True)
    theirs.critic.zero_grad(set_to_none=True)

    # 3. the reverse chain from one generator state; 4. the BC loss from one generator state
    with torch.no_grad():
        rep.check("reverse chain a ~ pi(s)", _seeded(2, lambda: ours.actor.sample(s, ema=False)),
                  _seeded(2, lambda: d.sample(s)))
    rep.check("BC loss", _seeded(3, lambda: ours.actor.bc_terms(s, a).loss.detach()),
              _seeded(3, lambda: d.loss(a, s).detach()))

    # 5. one whole update on one batch
    rew = torch.randn(BATCH, 1, generator=g)
    not_done = (torch.rand(BATCH, 1, generator=g) > 0.05).float()
    s2 = torch.randn(BATCH, OBS, generator=g)

    class OneBatch:
        def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
            return s, a, s2, rew, not_done

    draw = samplers.draw_chain_noise

    def draw_as_the_original(config: Any, n: int, act_dim: int, schedule: Any, **kw: Any) -> Any:
        # the original also draws noise for the last, noiseless step (and multiplies it by 0); draw it
        # here too, so that both sides' later draws (BC's t and noise, the Q-loss chain) stay in step
        out = draw(config, n, act_dim, schedule, **kw)
        gen = kw.get("generator")
        torch.randn(n, act_dim, generator=gen if isinstance(gen, torch.Generator) else None)
        return out

    np_uniform, head = np.random.uniform, losses._random_head
    np.random.uniform = lambda *a_, **k_: 1.0  # type: ignore[assignment]  # > 0.5: -Q1 / |Q2|
    losses._random_head = lambda n, generator: 0  # type: ignore[assignment]  # head 0, then j = 1: -Q1 / |Q2|
    samplers.draw_chain_noise = draw_as_the_original  # type: ignore[assignment]
    try:
        metrics_theirs = _seeded(4, lambda: theirs.train(OneBatch(), iterations=1, batch_size=BATCH))
        clipper = _Clipper(ours.optimizers, ours.grad_clip)
        batch = {"obs": s, "act": a, "rew": rew.squeeze(-1), "next_obs": s2, "not_done": not_done.squeeze(-1)}
        metrics_ours = _seeded(4, lambda: ours.update(batch, 0))
        for ema in ours.emas.values():
            ema.update(0)
        del clipper
    finally:
        np.random.uniform, losses._random_head = np_uniform, head  # type: ignore[assignment]
        samplers.draw_chain_noise = draw  # type: ignore[assignment]
        fused.set_fused_mish(None)
    for name, key in (("update: critic loss", "critic_loss"), ("update: BC loss", "bc_loss"),
                      ("update: Q-loss", "q_loss"), ("update: actor loss", "actor_loss")):
        theirs_key = {"q_loss": "ql_loss"}.get(key, key)
        rep.check(name, float(metrics_ours[key]), metrics_theirs[theirs_key][0])
    # Adam's first step is lr·g/(|g| + 1e-8): where a gradient entry is within round-off of 1e-8, a few ulps
    # of difference in g move that entry's step by a visible fraction of lr, so the weights after the
    # optimiser are held to 1 % of one step (3e-6); the gradients themselves are compared above
    step_tol = 0.01 * 3e-4
    rep.check_modules("update: actor parameters (to 1 % of lr)", ours.actor.model, d.model, atol=step_tol)
    rep.check_modules("update: critic parameters (to 1 % of lr)", ours.trainer.critic, theirs.critic, atol=step_tol)
    rep.check_modules("update: critic target parameters", ours.trainer.target.module, theirs.critic_target)
    rep.check_modules("update: actor EMA (held until step 1000)", ours.actor.ema.module, theirs.ema_model.model)
    return rep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, required=True, help="a checkout of Diffusion-Policies-for-Offline-RL")
    parser.add_argument("--out", type=Path, default=None, help="also write the tables as Markdown here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cmd = "python bench/peers/diffusion_ql_terms.py " + " ".join(sys.argv[1:])
    text = (f"# modhub's DQL joint step against the original Diffusion-QL's, term by term\n\nMade by `{cmd}`: "
            f"torch {torch.__version__}, one thread; original Diffusion-QL d871f5c (untouched) vs modhub DQL "
            f"(task hopper-medium), obs {OBS}, act {ACT}, batch {BATCH}, identical weights and generator states "
            "(the script's docstring says what is compared and how). Two draws cannot be shared and are aligned "
            "by the harness, not by either side's code: the random head order of the Q-loss (the original's "
            "`np.random.uniform`, modhub's torch generator; both fixed to -Q1/|Q2|), and the noise the original "
            "draws for the last, noiseless reverse step and multiplies by 0 (modhub draws none; the harness draws "
            "it so that later draws stay in step). Neither changes the distribution of anything.\n")
    ok = True
    for mish, what in (("off", "modhub with ATen's Mish (the original's)"),
                       ("on", "modhub with its fused Mish (what training runs at one thread)")):
        rep = compare(args.repo, mish)
        ok &= all(r[3] for r in rep.rows)
        text += f"\n## {what}\n\n" + rep.markdown()
    print(text)
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    if not ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
