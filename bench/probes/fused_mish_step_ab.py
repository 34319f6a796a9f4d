"""Fused Mish against ATen's inside the real DQL step (issue 12), as process time per step.

Interleaved A/B in one process: the DQL joint and GFDT recipes of ``bench speed`` (Hopper shapes,
batch 256, width 256, T = 5), 4 rounds of 15 updates per kernel after 3 warm-up updates each.
Process time (not wall time) so that a shared machine distorts it less; report the minimum.
Run: ``OMP_NUM_THREADS=1 python bench/probes/fused_mish_step_ab.py``.
"""

from __future__ import annotations

import time

import torch

from modhub.bench.speed import SpeedConfig, build_algorithm, hopper_shaped_dataset
from modhub.data.sampler import BatchSampler
from modhub.nn import fused


def main() -> None:
    """Print CPU ms per update (min and median over rounds) and the wall minimum, per kernel."""
    torch.set_num_threads(1)
    cfg = SpeedConfig()
    ds = hopper_shaped_dataset(20000)
    for mode in ("joint", "gfdt"):
        algo = build_algorithm("dql", mode, cfg)
        sampler = BatchSampler(ds, 256, seed=0)
        res: dict[str, list[tuple[float, float]]] = {"off": [], "on": []}
        step = 0
        for _ in range(4):
            for m in ("off", "on"):
                fused.set_fused_mish(m)
                for _ in range(3):
                    algo.update(sampler.sample(), step)
                    step += 1
                t, w = time.process_time(), time.perf_counter()
                for _ in range(15):
                    algo.update(sampler.sample(), step)
                    step += 1
                res[m].append(((time.process_time() - t) / 15 * 1e3, (time.perf_counter() - w) / 15 * 1e3))
        for m, v in res.items():
            cpu = sorted(x[0] for x in v)
            print(f"dql {mode} fused={m}: cpu ms/update min {cpu[0]:.1f} median {cpu[len(cpu) // 2]:.1f} | "
                  f"wall min {min(x[1] for x in v):.1f}", flush=True)


if __name__ == "__main__":
    main()
