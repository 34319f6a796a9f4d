r"""Rollout scores of swapped guidance under several selection rules (issue 16's zoo swap, the open question).

Why: the zoo's IQL guidance steering the DQL joint model's diffusion by that model's own rule (a softmax draw
over 50 candidates by min Q) scores far below the model with its own critic. ``swap_ranking.py`` looks at how
the critics rank candidates on fixed states; this rolls each pairing out, so that the question "does the
swapped critic help, do nothing, or hurt?" is answered in the environment, against two baselines: one
candidate per state (the diffusion model's own samples, no choice made) and the model's own critic.

Every row is one ``Hub.evaluate`` of a (guidance, diffusion) pair, 20 episodes from seed 0, stored in the hub
and reused on a rerun (``--rerun`` rolls out again). Rows whose artifacts are not in the hub are skipped and
listed.

    python bench/probes/swap_rollouts.py --home /work/campaign/home --candidates 16 \
        --out bench/results/swap-rollouts.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from _emit import emit  # bench/probes/_emit.py, beside this script

from modhub.compose.settings import ComposeSettings
from modhub.errors import NotFound
from modhub.hub import Hub

#: LABEL=DIFFUSION_REF,OWN_CRITIC_REF: the budget probe's DQL joint model (the zoo's until the thirteenth session)
#: and the zoo's DQL GFDT (seed 0, hopper-medium)
MODELS = (
    "DQL joint=diffusion/probe-hm-dql-joint:v1,guidance/probe-hm-dql-joint-critic:v1",
    "DQL GFDT=diffusion/hopper-medium-dql-gfdt-s0-fa00edb9:v1,guidance/hopper-medium-td-m-494e7aa8:v1",
)
#: LABEL=GUIDANCE_REF swapped into each model (beside its own critic)
GUIDANCE = ("stage-1 TD (probe, 300k)=guidance/probe-hm-td:v1", "IQL=guidance/probe-hm-iql:v1")


def rules(native: ComposeSettings, also: Sequence[int] = ()) -> list[tuple[str, ComposeSettings]]:
    """(label, settings) of the rules to roll out, each explicit (they never lean on a default).

    One candidate (no choice), the model's own rule, greedy over as many candidates; then, for each
    count in ``also``, a softmax draw at the own rule's temperature and the greedy pick.
    """
    n, t = native.candidates, native.temperature
    out = [("one candidate (no choice)", ComposeSettings(mode="select", candidates=1, selection="argmax")),
           (f"own rule ({native.selection} of {n}, T={t:g})", native),
           (f"greedy of {n}", ComposeSettings(mode="select", candidates=n, selection="argmax"))]
    for k in also:
        out += [(f"softmax of {k}, T={t:g}", ComposeSettings(mode="select", candidates=k, selection="softmax",
                                                            temperature=t)),
                (f"greedy of {k}", ComposeSettings(mode="select", candidates=k, selection="argmax"))]
    return out


def _pair(text: str) -> tuple[str, str]:
    label, sep, value = text.partition("=")
    if not sep or not label or not value:
        raise argparse.ArgumentTypeError(f"expected LABEL=VALUE, got {text!r}")
    return label, value


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--home", required=True, help="the hub holding the artifacts")
    parser.add_argument("--model", type=_pair, action="append", default=None,
                        help="LABEL=DIFFUSION_REF,OWN_CRITIC_REF (repeatable; default: the zoo's two DQL models)")
    parser.add_argument("--guidance", type=_pair, action="append", default=None,
                        help="LABEL=GUIDANCE_REF swapped in (repeatable; default: the probe's TD and the zoo's IQL)")
    parser.add_argument("--candidates", type=int, nargs="*", default=[],
                        help="also a softmax draw and the greedy pick over this many candidates (e.g. 16, the "
                             "composer's default count)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--rerun", action="store_true", help="roll out again even where an evaluation is stored")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    models = args.model or [_pair(m) for m in MODELS]
    swapped = args.guidance or [_pair(g) for g in GUIDANCE]
    rows: list[str] = []
    skipped: list[str] = []
    with Hub(home=args.home) as hub:
        for model, refs in models:
            d_ref, _, own = refs.partition(",")
            try:
                native = hub.native_settings(d_ref)
            except NotFound as exc:
                skipped.append(f"{model}: {exc}")
                continue
            for g_label, g_ref in [("own critic", None), *swapped]:
                for r_label, settings in rules(native, args.candidates):
                    no_choice = settings.candidates == 1
                    if no_choice and g_ref is not None:
                        continue  # one candidate: the critic is never asked, one row per model is enough
                    guidance = g_ref or own
                    try:
                        rec = hub.evaluate((guidance, d_ref), episodes=args.episodes, settings=settings,
                                           rerun=args.rerun)
                    except NotFound as exc:
                        skipped.append(f"{model} with {g_label}, {r_label}: {exc}")
                        continue
                    lo, hi = rec.normalized_ci95 or (float("nan"), float("nan"))
                    lengths = sorted(rec.result.lengths)
                    rows.append(f"| {model} | {'(not asked)' if no_choice else g_label} | {r_label} | "
                                f"{rec.normalized_score:.1f} [{lo:.1f}, {hi:.1f}] | {lengths[len(lengths) // 2]} "
                                f"| `{guidance}` |")
    made_by = shlex.join(sys.argv[1:] if argv is None else list(argv))
    lines = [
        "# Swapped guidance in rollouts: does the critic help, do nothing, or hurt?",
        "",
        f"Made by `python bench/probes/swap_rollouts.py {made_by}`: each model's environment, {args.episodes} "
        "episodes from seed 0 per row (D4RL-normalised mean, 95 % bootstrap interval; the median episode "
        "length). One candidate: the diffusion model's own samples, no choice made.",
        "",
        "| diffusion | critic | rule | score | median length | guidance ref |",
        "|---|---|---|---|---|---|",
        *rows,
    ]
    if skipped:
        lines += ["", "Skipped (not in this hub):", *(f"- {s}" for s in skipped)]
    text = "\n".join(lines) + "\n"
    return emit(text, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
