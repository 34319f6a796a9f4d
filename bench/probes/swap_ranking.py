"""How a swapped guidance ranks a diffusion model's candidates, against the model's own critic (issue 16's zoo swap).

Why: in the zoo, IQL guidance steering the DQL joint model's diffusion by that model's own rule (a softmax draw
over 50 candidates by min Q, temperature 1) scored 62.5 where the model with its own critic scored 98.5 and the
probe's stage-1 TD guidance, swapped the same way, 97.1. This measures, on dataset states, what each critic does
with the same candidates under the model's own selection rule (its stored inference config, through
modhub.guidance.inference): how far apart the values are, how many candidates the draw effectively spreads
over, and how well the ranking agrees with the own critic's.

The states are the dataset's, or (``--rollouts K``) those the policy visits: K episodes of the diffusion
model with the critic ``--rollout-guidance`` names (default: its own) by the model's own rule, in its
environment. The two differ: the medium data are a mediocre hopper's states, the joint policy's are a good
one's, and the critics' spread over candidates need not be the same on both.

    python bench/probes/swap_ranking.py --home /work/campaign/home --out bench/results/swap-ranking.md
    python bench/probes/swap_ranking.py --home /work/campaign/home --rollouts 4 \
        --out bench/results/swap-ranking-rollouts.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from _emit import emit  # bench/probes/_emit.py, beside this script

from modhub.artifacts import Artifact
from modhub.compose.policy import (
    FramedCritic,
    compose,
    load_diffusion,
    load_guidance,
    selection_network,
)
from modhub.diffusion.samplers import sample
from modhub.errors import ConfigError
from modhub.eval.envs import env_spec
from modhub.eval.rollout import collect_transitions
from modhub.guidance.configs import SelectionConfig, parse_inference_config
from modhub.guidance.inference import candidate_values, selection_probs
from modhub.hub import Hub


def rollout_states(diffusion: Artifact, guidance: Artifact, env_id: str, episodes: int, seed: int) -> tuple[
        np.ndarray, list[float]]:
    """Observations of ``episodes`` whole episodes of the model with ``guidance`` by its own rule, and their returns.

    Through the evaluation's own recorder (:func:`collect_transitions`: episodes in seed order, independent
    of the vector width), asked for enough steps that the first ``episodes`` episodes are whole; the rest
    is cut off, so no spare slot's extra episode adds states.
    """
    spec = env_spec(env_id)
    if spec.max_episode_steps is None:
        raise ConfigError(f"{env_id} has no episode limit: say how many steps to record instead")
    policy = compose(diffusion, [guidance], seed=seed, native=True)
    ds = collect_transitions(policy, spec, episodes * spec.max_episode_steps, seed=seed,
                             num_envs=min(episodes, 8)).dataset
    starts = ds.episode_starts
    end = int(starts[episodes]) if len(starts) > episodes else len(ds)
    return ds.observations[:end], ds.episode_returns[:episodes].tolist()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--home", required=True, help="the hub holding the artifacts and the dataset")
    parser.add_argument("--diffusion", default="diffusion/probe-hm-dql-joint:v1")
    parser.add_argument("--own", default="guidance/probe-hm-dql-joint-critic:v1", help="the model's own critic")
    parser.add_argument("--swapped", nargs="+", default=["guidance/probe-hm-td:v1", "guidance/probe-hm-iql:v1"])
    parser.add_argument("--dataset", default="hopper-medium")
    parser.add_argument("--states", type=int, default=512)
    parser.add_argument("--candidates", type=int, default=None, help="default: the model's own rule's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rollouts", type=int, default=0,
                        help="draw the states from this many episodes of the policy instead of the dataset")
    parser.add_argument("--rollout-guidance", default=None,
                        help="the critic that steers those rollouts by the model's rule (default: --own)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    with Hub(home=args.home) as hub:
        diffusion = hub.load(args.diffusion)
        critics = {ref: hub.load(ref) for ref in (args.own, *args.swapped)}
        data = hub.load_dataset(args.dataset)
        steer_ref = args.rollout_guidance or args.own
        steer = critics[steer_ref] if steer_ref in critics else hub.load(steer_ref)
    parts = load_diffusion(diffusion)
    rule = parse_inference_config(parts.inference) if parts.inference is not None else None
    if not isinstance(rule, SelectionConfig):
        raise ConfigError(f"{args.diffusion} does not select among candidates by value (its rule: {rule}); "
                          "this probe reads a selection rule")
    if args.candidates is not None:
        rule = rule.model_copy(update={"n_candidates": args.candidates})
    n = rule.n_candidates
    g = torch.Generator().manual_seed(args.seed)
    if args.rollouts > 0:
        if diffusion.manifest.env_id is None:
            raise ConfigError(f"{args.diffusion} records no env_id to roll out in")
        pool, returns = rollout_states(diffusion, steer, diffusion.manifest.env_id, args.rollouts, args.seed)
        source = (f"{args.states} states drawn from the {len(pool)} that {args.rollouts} episodes (seeds "
                  f"{args.seed}-{args.seed + args.rollouts - 1}) of the model steered by `{steer_ref}` visited "
                  f"(episode returns {', '.join(f'{r:.0f}' for r in returns)})")
    else:
        pool = data.observations
        source = f"{args.states} states drawn from `{args.dataset}`"
    rows = torch.randint(0, len(pool), (args.states,), generator=g)
    # on dataset states the behaviour's own action is known: how far each critic's pick lies from it
    behaviour = None if args.rollouts > 0 else torch.as_tensor(data.actions[rows.numpy()], dtype=torch.float32)
    state = parts.normstats.normalize_obs(torch.as_tensor(pool[rows.numpy()], dtype=torch.float32))
    with torch.no_grad():
        actions = sample(parts.denoiser, state.repeat_interleave(n, dim=0), parts.schedule, act_dim=parts.act_dim,
                         generator=g, config=parts.sampler).clamp(-1.0, 1.0).reshape(args.states, n, -1)
        q = {}
        for ref, art in critics.items():
            gp = load_guidance(art, selection_network(diffusion, art))
            q[ref] = candidate_values(rule, FramedCritic(gp.critic, gp.normstats, parts.normstats), state, actions)
    own = q[args.own]
    lines = [
        "# Swapped guidance: how each critic ranks the same candidates",
        "",
        f"Made by `python bench/probes/swap_ranking.py {shlex.join(sys.argv[1:] if argv is None else argv)}`: "
        f"{source} (seed {args.seed}), {n} candidates each from "
        f"`{args.diffusion}`, each critic in its own frame, ranked by the model's rule: {rule.mode} of "
        f"{rule.q_reduce} {rule.value} at temperature {rule.temperature:g}.",
        "",
        "Effective candidates: exp(entropy) of the rule's draw (all of them when uniform, 1 for a greedy rule). "
        "Agreement: per-state Pearson correlation of the critic's Q with the own critic's over the",
        "candidates. Regret: the own critic's Q of this critic's top candidate minus the own critic's best.",
        "Saturated: share of states whose top candidate has a coordinate at the action bound (|a| >= 0.99; "
        f"{(actions.abs() >= 0.99).any(-1).float().mean():.3f} of all candidates).",
        *(["Off data: the top candidate's distance to the dataset's own action at that state, over the mean "
           "candidate's (1: no preference; above 1: the critic picks the candidates farthest from the data)."]
          if behaviour is not None else []),
        "",
        "| critic | Q mean | spread median | spread 90 % | spread 99 % | effective candidates median "
        "| states with < 10 effective | agreement median | regret median | saturated top |"
        + (" off data |" if behaviour is not None else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if behaviour is not None else ""),
    ]
    to_data = None if behaviour is None else (actions - behaviour[:, None, :]).norm(dim=-1)  # (states, n)
    for ref, values in q.items():
        p = selection_probs(rule, values)
        effective = torch.ones(len(values)) if p is None else (-(p * p.clamp_min(1e-12).log()).sum(1)).exp()
        spread = values.max(1).values - values.min(1).values
        xc, yc = values - values.mean(1, keepdim=True), own - own.mean(1, keepdim=True)
        agree = (xc * yc).sum(1) / (xc.norm(dim=1) * yc.norm(dim=1)).clamp_min(1e-9)
        regret = own.gather(1, values.argmax(1, keepdim=True)).squeeze(1) - own.max(1).values
        name = f"{ref} (own)" if ref == args.own else ref
        sharp = (effective < 10).float().mean()
        top = values.argmax(1, keepdim=True)
        saturated = (actions.gather(1, top[..., None].expand(-1, -1, actions.shape[-1])).abs() >= 0.99).any(-1)
        off = "" if to_data is None else f" {to_data.gather(1, top).mean() / to_data.mean():.2f} |"
        lines.append(f"| `{name}` | {values.mean():.1f} | {spread.median():.2f} | {spread.quantile(0.9):.2f} | "
                     f"{spread.quantile(0.99):.2f} | {effective.median():.1f} | {sharp:.3f} | "
                     f"{agree.median():.2f} | {regret.median():.2f} | {saturated.float().mean():.3f} |{off}")
    text = "\n".join(lines) + "\n"
    return emit(text, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
