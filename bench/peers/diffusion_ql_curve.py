"""The original Diffusion-QL trained on one of modhub's datasets, scored on modhub's evaluation: a reference curve.

Why: issue 16 asks, when modhub's DQL scores low on hopper-medium, whether the recipe or the data is
the cause. This script takes the data out of the question: the authors' own agent
(``agents/ql_diffusion.py``, its ``Data_Sampler``, ``train`` and ``sample_action``, untouched) is
trained on the very dataset modhub trains on (from a hub, sha256-verified) and rolled out in the
same environment with the same episode seeds as modhub's learning curve (``EvalOptions``: seeds
10000, ...). If its curve matches modhub's within the noise, modhub's step is not the reason a
score is low; if the original does clearly better, the difference is modhub's to find.

Settings: ``main.py``'s own row for the task, read from the checkout by ``dql_original.py``
(``hopper-medium-v2``: lr 3e-4, η 1, gradient-norm clip 9, no max-Q backup, ``reward_tune='no'``),
with its argparse defaults (discount 0.99, τ 0.005, T = 5, VP schedule, batch 256, no lr decay),
``torch.manual_seed(seed)`` and ``np.random.seed(seed)`` as ``main.py`` seeds. Observations are fed
raw, as the original does.

Run (one thread; it takes about 0.1-0.2 s of CPU per update on a 2-core EPYC)::

    OMP_NUM_THREADS=1 python bench/peers/diffusion_ql_curve.py --repo REPO --home HOME --out OUT.json

(defaults: ``--dataset hopper-medium --steps 20000 --eval-every 10000 --episodes 10 --seed 0``).

It checkpoints nothing; the JSON is rewritten after every curve point, so an interrupted run keeps
the points it reached. ``--report RUN --md FILE`` trains nothing: it writes the original's points
(from ``--out``) beside a modhub run's curve and losses (a run folder with ``checkpoints/metrics.json``)
as a Markdown table (``bench/results/peer-curve.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import dql_original  # bench/peers/dql_original.py (run as a script, this folder is on sys.path)
import numpy as np
import torch


def _window(history: list[dict[str, Any]], step: int, key: str) -> float:
    values = [h[key] for h in history if step - 1000 < h["step"] <= step and key in h]
    return float(np.mean(values)) if values else float("nan")


def report(peer_json: Path, run: Path, md: Path) -> None:
    """The original's curve beside a modhub run's, at the original's steps (scores, critic and BC losses)."""
    peer = json.loads(peer_json.read_text(encoding="utf-8"))
    metrics = json.loads((run / "checkpoints" / "metrics.json").read_text(encoding="utf-8"))
    ours = {int(p["step"]): p for p in metrics.get("evals") or []}
    rows = []
    for p in peer["points"]:
        step, o = int(p["step"]), ours.get(int(p["step"]))
        mine = (f"{o['eval/score']:.1f} [{o['eval/score_ci95_low']:.1f}, {o['eval/score_ci95_high']:.1f}]"
                if o else "not reached")
        rows.append(f"| {step} | {p['eval/score']:.1f} [{p['ci95'][0]:.1f}, {p['ci95'][1]:.1f}] | {mine} | "
                    f"{p['critic_loss']:.1f} / {_window(metrics['history'], step, 'critic_loss'):.1f} | "
                    f"{p['bc_loss']:.4f} / {_window(metrics['history'], step, 'bc_loss'):.4f} |")
    md.write_text(
        f"# The original Diffusion-QL on a modhub dataset, beside a modhub DQL run\n\n"
        f"Made by `python bench/peers/diffusion_ql_curve.py --report {run} --out {peer_json} --md {md}` from the "
        f"original's run `{peer['command']}` (Diffusion-Policies-for-Offline-RL d871f5c, untouched; settings "
        f"{json.dumps(peer['settings'])}) and the modhub run folder `{run.name}`. Both trained on "
        f"{peer['dataset']} and scored by `modhub.eval.evaluate` in {peer['env_id']} with the same episode seeds; "
        "D4RL-normalised, 95 % bootstrap interval over the episodes (each side is one training seed, so the "
        "interval says nothing about seed-to-seed spread). Losses: means over the 1000 steps before the point "
        "(critic: the sum of the two heads' MSE, as both codes report it).\n\n"
        "| step | original: score [95 % CI] | modhub: score [95 % CI] | critic loss original / modhub | "
        "BC loss original / modhub |\n|---|---|---|---|---|\n" + "\n".join(rows) + "\n", encoding="utf-8")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, required=True, help="a checkout of Diffusion-Policies-for-Offline-RL")
    parser.add_argument("--home", type=Path, required=True, help="the hub holding the dataset")
    parser.add_argument("--dataset", default="hopper-medium", help="a D4RL task main.py has a row for")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=10_000, help="first episode seed (modhub's curve: 10000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="the original's curve (JSON), written or read")
    parser.add_argument("--report", type=Path, default=None, help="a modhub run folder: write the comparison only")
    parser.add_argument("--md", type=Path, default=None, help="with --report: the Markdown file to write")
    args = parser.parse_args()
    if args.report is not None:
        if args.md is None:
            parser.error("--report needs --md")
        report(args.out, args.report, args.md)
        return

    from modhub import Hub
    from modhub.eval import evaluate

    torch.set_num_threads(1)
    with Hub(home=args.home) as hub:
        version = hub.resolve(f"dataset/{args.dataset}")
        ds = hub.load_dataset(f"dataset/{args.dataset}")
    data = {"observations": np.array(ds.observations), "actions": np.array(ds.actions),
            "next_observations": np.array(ds.next_observations), "rewards": np.array(ds.rewards).reshape(-1),
            "terminals": np.asarray(ds.terminals).reshape(-1).astype(np.float32)}
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    agent, row = dql_original.agent(args.repo, args.dataset, ds.obs_dim, ds.act_dim)
    _, data_sampler = dql_original.import_original(args.repo)
    sampler = data_sampler(data, "cpu", row["reward_tune"])

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.stack([agent.sample_action(np.asarray(o, dtype=np.float32)) for o in obs])

    out: dict[str, Any] = {
        "what": "the original Diffusion-QL agent trained on a modhub dataset, scored by modhub.eval.evaluate",
        "command": "python bench/peers/diffusion_ql_curve.py " + " ".join(sys.argv[1:]),
        "dataset": version.pinned_ref, "dataset_digest": version.manifest.dataset_digest, "env_id": ds.env_id,
        "settings": {**row, "seed": args.seed},
        "torch": torch.__version__, "points": []}
    t0, cpu0, done = time.time(), time.process_time(), 0
    while done < args.steps:
        n = min(args.eval_every, args.steps - done)
        metrics = agent.train(sampler, iterations=n, batch_size=row["batch_size"])
        done += n
        train_cpu = time.process_time() - cpu0
        res = evaluate(policy, ds.env_id, args.episodes, args.eval_seed, min(args.episodes, 5))
        point = {"step": done, "eval/score": res.normalized_score, "eval/return": res.return_mean,
                 "ci95": list(res.normalized_ci95) if res.normalized_ci95 else None,
                 "critic_loss": float(np.mean(metrics["critic_loss"][-1000:])),
                 "bc_loss": float(np.mean(metrics["bc_loss"][-1000:])),
                 "train_cpu_s": train_cpu, "wall_s": time.time() - t0}
        out["points"].append(point)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
        print(json.dumps(point), flush=True)
        cpu0 = time.process_time()


if __name__ == "__main__":
    main()
