"""A short learning check on a device: the bimodal bandit of the test suite, trained by the real loop there.

Why this one: the device machine has no MuJoCo, and the question is whether the *device path*
learns (placement, the on-device sampler, the step, ``act`` through the prepared policy), not
how well a recipe scores. The bandit (``tests/test_algos_fixtures.bandit``: 70 % of actions near
−0.5 with reward 0, 30 % near +0.5 with reward 1) has a known answer: a Q-guided policy must put
at least 90 % of its actions in the high-reward mode (the suite's own threshold,
``tests/test_algos_bandit.py``), where the data has 30 %. Each recipe's joint mode is trained
with the suite's test-scale config through :func:`modhub.training.loop.train` on each device
asked for, and its share of high actions is reported (run from the repository root):

    python bench/device/learning_check.py --device cuda --device cpu --out learning.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # this tree's modhub and its test fixtures

from test_algos_bandit import BATCH, RECIPES, STEPS, _config, _high_share  # noqa: E402
from test_algos_fixtures import BANDIT_P_HIGH, bandit  # noqa: E402

from modhub.config import resolve_device  # noqa: E402
from modhub.training.device import place  # noqa: E402
from modhub.training.loop import LoopConfig, train  # noqa: E402

THRESHOLD = 0.9


class DeviceSampler:
    """Batches of the bandit drawn by a CPU generator (portable state) from tensors kept on the device."""

    def __init__(self, data: dict[str, torch.Tensor], device: str, batch_size: int, seed: int) -> None:
        self.data = {k: v.to(device) for k, v in data.items()}
        self.n = next(iter(data.values())).shape[0]
        self.device, self.batch_size = device, batch_size
        self.gen = torch.Generator().manual_seed(seed)

    def sample(self) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.n, (self.batch_size,), generator=self.gen, device="cpu").to(self.device)
        return {k: v.index_select(0, idx) for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"gen": self.gen.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.gen.set_state(state["gen"])


def check(name: str, device: str, steps: int) -> dict[str, Any]:
    torch.manual_seed(0)
    algo = RECIPES[name][1](_config(name, "joint"))
    place(algo, device)
    t0 = time.perf_counter()
    result = train(algo, DeviceSampler(bandit(), device, BATCH, seed=0),
                   LoopConfig(steps=steps, batch_size=BATCH, log_every=steps), progress=False)
    wall = time.perf_counter() - t0
    place(algo, "cpu")  # _high_share draws its states on the CPU
    share = _high_share(algo)
    return {"algo": name, "mode": "joint", "device": device, "steps": steps, "high_share": share,
            "data_high_share": BANDIT_P_HIGH, "threshold": THRESHOLD, "passed": share >= THRESHOLD,
            "steps_per_s": result.summary["steps_per_s"], "wall_s": wall,
            "final": {k: v for k, v in result.history[-1].items() if "loss" in k}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", action="append", help="auto, cpu, cuda (repeatable; default auto)")
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    rows = [check(name, resolve_device(d), args.steps) for d in (args.device or ["auto"]) for name in RECIPES]
    for r in rows:
        print(f"{r['algo']:5s} {r['device']:6s} high share {r['high_share']:.3f} (data {r['data_high_share']}, "
              f"needs >= {r['threshold']}) {'PASS' if r['passed'] else 'FAIL'}  {r['steps_per_s']:.1f} steps/s")
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1), encoding="utf-8")
    return 0 if all(r["passed"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
