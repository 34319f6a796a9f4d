"""The original Diffusion-QL's training step beside modhub's DQL joint step, on this machine (issue 12).

Why: issue 12's targets are relative to the peers ("≥ 1.5× the original Diffusion-QL"), and its
peer figures were measured on another CPU; a speed claim needs the peer timed on the same machine,
in the same process, interleaved. The original code is not vendored: pass a checkout of
https://github.com/Zhendong-Wang/Diffusion-Policies-for-Offline-RL (Apache-2.0) with ``--repo``.

Both run the Hopper shapes of ``bench speed`` (obs 11, act 3, batch 256, width 256, T = 5, VP
schedule) on the same synthetic Hopper-shaped data, one torch thread: the original as its
``main.py`` configures hopper-medium (η 1, lr 3e-4, gradient-norm clip 9, no max-Q backup, EMA
every 5 steps), through its own ``Data_Sampler`` and ``Diffusion_QL.train``; modhub's DQL joint as
``bench speed`` builds it, with ATen's Mish and with the fused one. Rounds of 15 updates after 3
warm-up updates, interleaved, process time (a shared machine distorts it less than wall time);
the minimum over rounds is the figure.

The original is loaded and configured by ``dql_original.py`` (``main.py``'s own row for the task).

Run (nothing else running)::

    git clone https://github.com/Zhendong-Wang/Diffusion-Policies-for-Offline-RL /tmp/dql-ref
    OMP_NUM_THREADS=1 python bench/peers/diffusion_ql_step.py --repo /tmp/dql-ref
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import dql_original  # bench/peers/dql_original.py (run as a script, this folder is on sys.path)
import numpy as np
import torch

from modhub.bench.speed import SpeedConfig, build_algorithm, hopper_shaped_dataset
from modhub.data.sampler import BatchSampler
from modhub.nn import fused

ROUNDS, WARMUP, CALLS = 5, 3, 15


def _original(repo: Path, data: dict[str, np.ndarray]) -> Callable[[], None]:
    """One update of the original agent (``train(iterations=1)``) as a callable."""
    agent, row = dql_original.agent(repo, "hopper-medium", 11, 3)
    _, data_sampler = dql_original.import_original(repo)
    sampler = data_sampler(data, "cpu", reward_tune=row["reward_tune"])
    return lambda: (agent.train(sampler, iterations=1, batch_size=row["batch_size"]), None)[1]


def _modhub(mode: str) -> Callable[[], None]:
    """One update of modhub's DQL joint step as ``bench speed`` builds it, Mish ``mode`` off/on."""
    cfg = SpeedConfig()
    algo = build_algorithm("dql", "joint", cfg)
    sampler = BatchSampler(hopper_shaped_dataset(100_000), 256, seed=0)
    step = [0]

    def update() -> None:
        fused.set_fused_mish(mode)
        algo.update(sampler.sample(), step[0])
        step[0] += 1

    return update


def main() -> None:
    """Print CPU ms per update (min and median over rounds) and steps/s per contender."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, required=True, help="a checkout of Diffusion-Policies-for-Offline-RL")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    ds = hopper_shaped_dataset(100_000)
    data = {"observations": ds.observations, "actions": ds.actions, "next_observations": ds.next_observations,
            "rewards": ds.rewards.reshape(-1), "terminals": ds.terminals.reshape(-1).astype(np.float32)}
    contenders = {"original Diffusion-QL": _original(args.repo, data),
                  "modhub DQL joint, ATen Mish": _modhub("off"),
                  "modhub DQL joint, fused Mish": _modhub("on")}
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(ROUNDS):
        for name, update in contenders.items():
            for _ in range(WARMUP):
                update()
            t = time.process_time()
            for _ in range(CALLS):
                update()
            times[name].append((time.process_time() - t) / CALLS * 1e3)
    fused.set_fused_mish(None)
    print(f"{torch.__version__}, one thread; {ROUNDS} rounds x {CALLS} updates, CPU ms per update")
    print("| contender | ms/update (min) | median | steps/s (from min) |")
    print("|---|---|---|---|")
    for name, v in times.items():
        v.sort()
        print(f"| {name} | {v[0]:.1f} | {v[len(v) // 2]:.1f} | {1e3 / v[0]:.1f} |")


if __name__ == "__main__":
    main()
