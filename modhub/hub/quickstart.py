"""The main job (``make demo``, ``modhub quickstart``): the GFDT story end to end on a small default.

0. when the package ships a pretrained zoo (:mod:`modhub.hub.zoo`): pull its DQL parts (their dataset
   is remade only with ``zoo_make_data``: the policies do not need it), compose its IQL guidance (a
   partial zoo's TD guidance) with the joint model's diffusion, and evaluate GFDT, joint and the swap
   beside the dataset's own score (converged artifacts, scored in minutes); without a zoo, say so in
   one line. Then the short run, everything trained here:

1. make a small ``hopper-medium`` dataset (rollouts of the shipped behaviour policy) and a small
   ``hopper-random`` one;
2. train an IQL guidance module on hopper-medium, once;
3. train a diffusion policy guidance-first: DQL with that guidance frozen (GFDT);
4. train the published baseline: DQL joint (its critic comes out as its own artifact);
5. compose the swapped pair: the IQL guidance with the joint model's diffusion part (PASS), and
   show the compatibility report of a guidance trained on hopper-random (FAIL: refused);
6. evaluate each policy in the real Hopper-v5 environment and return the score table.

Sized to run in about ten minutes on two cores; every size is a parameter, so the same story
scales to real budgets. The hub keeps everything: rerunning on the same home reuses identical
datasets, and stored evaluations are answered from the store.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import Field

from modhub.compose.checks import CompatReport
from modhub.config import FrozenConfig
from modhub.errors import IncompatibleComposition
from modhub.hub import Hub
from modhub.hub.zoo import ScoreRow, ZooDemo, no_zoo_message, read_zoo, run_zoo_demo
from modhub.training.run import short_budget_ema


class QuickstartConfig(FrozenConfig):
    """Budgets of the story (defaults: about ten minutes on two cores)."""

    dataset_size: int = 20_000
    guidance_steps: int = 2_000
    diffusion_steps: int = 1_500
    episodes: int = 5
    seed: int = 0
    lam: float = 0.05
    hidden: int | None = None
    #: the acting EMA policy's averaging window; None keeps DQL's published schedule, which at this
    #: budget acts with mostly initial weights (see ``modhub.training.run.short_budget_ema``)
    ema_window: int | None = Field(100, ge=1)
    #: run the zoo part first when a zoo is there (``zoo_dir``, default: the one shipped in the package)
    zoo: bool = True
    zoo_dir: str | None = None
    #: remake the zoo's training data when this hub lacks them (minutes for D4RL-size data; the policies do not
    #: need them, and without them the data's score is the one the zoo recorded)
    zoo_make_data: bool = False
    #: then train and evaluate everything here on the budgets above
    short_run: bool = True


@dataclass
class QuickstartResult:
    refs: dict[str, str] = field(default_factory=dict)
    swap_report: CompatReport | None = None
    foreign_report: CompatReport | None = None
    foreign_refusal: str | None = None
    scores: list[ScoreRow] = field(default_factory=list)
    seconds: float = 0.0
    #: the zoo part (None: skipped, or no zoo; ``zoo_note`` then says which)
    zoo: ZooDemo | None = None
    zoo_note: str | None = None
    #: D4RL-normalised mean return of the short run's hopper-medium data itself
    dataset_score: float | None = None


def run_quickstart(hub: Hub, config: QuickstartConfig | None = None,
                   say: Callable[[str], None] = lambda _msg: None) -> QuickstartResult:
    """Run the story on ``hub``; ``say`` receives one line per step (the CLI prints them)."""
    cfg = config or QuickstartConfig()
    res = QuickstartResult()
    t0 = time.perf_counter()
    if cfg.zoo:
        if read_zoo(cfg.zoo_dir) is None:
            res.zoo_note = f"{no_zoo_message(cfg.zoo_dir)}: running the short run only"
            say(res.zoo_note)
        else:
            say("0. pretrained zoo: trained artifacts shipped with modhub, composed and evaluated here")
            res.zoo = run_zoo_demo(hub, zoo=cfg.zoo_dir, episodes=cfg.episodes, seed=cfg.seed,
                                   make_data=cfg.zoo_make_data, say=say)
    else:
        res.zoo_note = "zoo part skipped"
    if cfg.short_run:
        _short_run(hub, cfg, res, say)
    res.seconds = time.perf_counter() - t0
    return res


def _short_run(hub: Hub, cfg: QuickstartConfig, res: QuickstartResult, say: Callable[[str], None]) -> None:
    """Steps 1-6: everything trained here, now, on the config's small budgets."""
    opts: dict[str, Any] = {} if cfg.hidden is None else {"hidden": cfg.hidden}
    diff_opts = {**opts, **({} if cfg.ema_window is None else {"overrides": short_budget_ema(cfg.ema_window)})}
    say(f"short run: everything below is trained now on a small budget ({cfg.guidance_steps} guidance and "
        f"{cfg.diffusion_steps} diffusion steps), far from converged")
    say(f"1. datasets: hopper-medium and hopper-random, {cfg.dataset_size} transitions each")
    medium = hub.make_dataset("hopper-medium", size=cfg.dataset_size, seed=cfg.seed)
    random = hub.make_dataset("hopper-random", size=cfg.dataset_size, seed=cfg.seed)
    res.refs.update(medium=medium.ref, random=random.ref)
    info = hub.dataset_info(medium.ref)
    res.dataset_score = info.normalized_score.get("mean") if info.normalized_score else None
    say(f"   {medium.ref}, {random.ref}")

    say(f"2. guidance: IQL critic on hopper-medium, {cfg.guidance_steps} steps (trained once, reused below)")
    iql = hub.train_guidance(medium.ref, algo="iql", steps=cfg.guidance_steps, seed=cfg.seed, **opts)
    res.refs["iql"] = iql.ref
    say(f"   {iql.ref}")

    ema = f", acting EMA over {cfg.ema_window} steps" if cfg.ema_window else ", DQL's published EMA schedule"
    say(f"3. GFDT: DQL diffusion trained with the frozen IQL guidance, {cfg.diffusion_steps} steps{ema}")
    (gfdt, *_) = hub.train_diffusion(medium.ref, algo="dql", mode="gfdt", guidance_ref=iql.ref,
                                     steps=cfg.diffusion_steps, seed=cfg.seed, **diff_opts)
    res.refs["gfdt"] = gfdt.ref
    say(f"   {gfdt.ref}")

    say(f"4. baseline: DQL joint (critic and diffusion together), {cfg.diffusion_steps} steps")
    joint, joint_critic = hub.train(medium.ref, algo="dql", steps=cfg.diffusion_steps, seed=cfg.seed, **diff_opts)
    res.refs.update(joint=joint.ref, joint_critic=joint_critic.ref)
    say(f"   {joint.ref} and its critic {joint_critic.ref}")

    say("5. compose the swapped pair: IQL guidance x the joint model's diffusion part")
    res.swap_report = hub.compat(iql.ref, joint.ref)
    say(f"   {res.swap_report.summary()}")
    swapped = hub.compose(iql.ref, joint.ref, mode="gradient", lam=cfg.lam)
    res.refs["swapped"] = swapped.ref
    say(f"   {swapped.ref}")

    say("   and a guidance trained on another dataset (hopper-random):")
    foreign = hub.train_guidance(random.ref, algo="iql", steps=max(cfg.guidance_steps // 4, 1), seed=cfg.seed,
                                 **opts)
    res.refs["foreign"] = foreign.ref
    res.foreign_report = hub.compat(foreign.ref, joint.ref)
    say(f"   {res.foreign_report.summary()}")
    try:
        hub.compose(foreign.ref, joint.ref, mode="gradient", lam=cfg.lam)
    except IncompatibleComposition as exc:
        res.foreign_refusal = str(exc)
        say("   compose refused it (pass --force to override; the policy would record forced: true)")

    say(f"6. evaluate in Hopper-v5, {cfg.episodes} episodes each from fixed seeds")
    plans = [("DQL GFDT", "own frozen IQL guidance", gfdt.ref),
             ("DQL joint", "own critic (baseline)", joint.ref),
             ("IQL + DQL-joint diffusion", f"swapped guidance, gradient shift λ={cfg.lam}", swapped.ref)]
    for label, how, ref in plans:
        rec = hub.evaluate(ref, episodes=cfg.episodes, seed=cfg.seed, num_envs=cfg.episodes)
        res.scores.append(ScoreRow(policy=label, how=how, ref=ref, normalized_score=rec.normalized_score,
                                   normalized_ci95=rec.normalized_ci95, return_mean=rec.return_mean))
        say(f"   {label}: normalised {rec.normalized_score:.1f}" if rec.normalized_score is not None
            else f"   {label}: return {rec.return_mean:.1f}")
