r"""GAI from finished cells: each BC diffusion seed guided at inference only by the same seed's stage-1 guidance.

Why: the paper's GAI mode (BC training, guidance only at inference) needs no training of its own: it is a BC
diffusion model composed with a pretrained guidance. The mid campaign trains DQL BC and the stage-1 TD guidance
for three seeds each, so GAI's row can be read off them by rolling the compositions out, without a cell. The
rule is the guided cells' own: by default each BC model's native rule, which for a bc model is its recipe's gai
rule (``Hub.native_settings``; DQL's softmax draw over 50 candidates by min Q), or ``--rule-from`` another
model's (e.g. the campaign's GFDT cell), so GAI differs from GFDT only in how the diffusion was trained. (The
sweep's GAI cells are the same compositions since ``dc3c820``.)

Pairs are matched by the seed each artifact's manifest records. Each row is one ``Hub.evaluate`` (20 episodes
from seed 0, stored and reused on a rerun); the summary is the mean over seeds with its 95 % t-interval, and the
paired difference GAI − BC alone (one candidate per state: the BC model's own samples).

    python bench/probes/gai_rollouts.py --home /work/campaign/home \
        --bc 'diffusion/hopper-medium-dql-bc-m-be0c2224:v*' --guidance 'guidance/hopper-medium-td-m-494e7aa8:v*' \
        --rule-from diffusion/hopper-medium-dql-gfdt-s0-fa00edb9:v1 --out bench/results/gai-hopper-medium.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from _emit import emit  # bench/probes/_emit.py, beside this script

from modhub.bench.paper import SeedStat
from modhub.compose.settings import ComposeSettings
from modhub.errors import ConfigError
from modhub.hub import Hub
from modhub.registry import ArtifactVersion


def versions(hub: Hub, pattern: str) -> list[ArtifactVersion]:
    """``kind/name:v*`` -> every version of that name; anything else -> the one version it resolves to."""
    if pattern.endswith(":v*"):
        kind, _, name = pattern[:-3].partition("/")
        found = [v for v in hub.registry.ls(kind, latest_only=False) if v.name == name]
        if not found:
            raise ConfigError(f"no versions of {pattern[:-3]!r} in this hub")
        return found
    return [hub.registry.resolve(pattern)]


def by_seed(vs: Sequence[ArtifactVersion], what: str) -> dict[int, ArtifactVersion]:
    out: dict[int, ArtifactVersion] = {}
    for v in vs:
        seed = v.manifest.seed
        if seed is None:
            raise ConfigError(f"{v.ref} records no training seed: {what} cannot be paired by seed")
        if seed in out:
            raise ConfigError(f"{what}: {out[seed].ref} and {v.ref} both record seed {seed}; name one version each")
        out[seed] = v
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--home", required=True)
    parser.add_argument("--bc", nargs="+", required=True, help="BC diffusion refs (or kind/name:v* for all versions)")
    parser.add_argument("--guidance", nargs="+", required=True, help="guidance refs (or kind/name:v*)")
    parser.add_argument("--rule-from", default=None,
                        help="a diffusion model whose stored inference rule GAI uses (default: each BC model's own "
                             "native rule, which is its recipe's gai rule: Hub.native_settings)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    rows: list[str] = []
    alone: list[float] = []
    guided: list[float] = []
    with Hub(home=args.home) as hub:
        bc = by_seed([v for p in args.bc for v in versions(hub, p)], "the BC models")
        gs = by_seed([v for p in args.guidance for v in versions(hub, p)], "the guidance")
        seeds = sorted(set(bc) & set(gs))
        if not seeds:
            raise ConfigError(f"no seed is shared: BC seeds {sorted(bc)}, guidance seeds {sorted(gs)}")
        one = ComposeSettings(mode="select", candidates=1, selection="argmax")
        rules = []
        for seed in seeds:
            d, g = bc[seed].ref, gs[seed].ref
            source = args.rule_from or d
            rule = hub.native_settings(source)
            if rule.mode != "select":
                raise ConfigError(f"{source}'s rule is not a selection among candidates ({rule}); GAI here "
                                  "reads the guided cells' selection rule")
            rules.append(rule)
            a = hub.evaluate((g, d), episodes=args.episodes, settings=one)
            b = hub.evaluate((g, d), episodes=args.episodes, settings=rule)
            assert a.normalized_score is not None and b.normalized_score is not None  # D4RL-scored environments
            alone.append(a.normalized_score)
            guided.append(b.normalized_score)
            rows.append(f"| {seed} | `{d}` | `{g}` | {a.normalized_score:.1f} | {b.normalized_score:.1f} | "
                        f"{b.normalized_score - a.normalized_score:+.1f} |")
    stats = [SeedStat.of(x) for x in (alone, guided, [b - a for a, b in zip(alone, guided, strict=True)])]
    summary = " | ".join(s.fmt() if s is not None else "-" for s in stats)
    made_by = shlex.join(sys.argv[1:] if argv is None else list(argv))
    text = "\n".join([
        "# GAI read off finished cells: BC diffusion guided at inference only",
        "",
        f"Made by `python bench/probes/gai_rollouts.py {made_by}`: each BC seed composed with the same seed's "
        f"guidance, {args.episodes} episodes from seed 0 per score (D4RL-normalised). Rule: "
        + (f"`{args.rule_from}`'s own" if args.rule_from else "each BC model's native rule (its recipe's gai rule)")
        + f" ({rule.selection} of {rule.candidates} candidates by Q, T={rule.temperature:g}); BC alone: one "
        "candidate per state. Summary: mean over seeds ± 95 % t-interval half-width.",
        "",
        "| seed | BC diffusion | guidance | BC alone | GAI | GAI − BC |",
        "|---|---|---|---|---|---|",
        *rows,
        f"| mean | | | {summary} |",
    ]) + "\n"
    return emit(text, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
