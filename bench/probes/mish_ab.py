"""Is a one-exp Mish faster than torch's own on this CPU? (issue 12: Mish is 40 % of the DQL step).

Mish(x) = x·tanh(softplus(x)) = x·n/(n + 2) with n = eˣ(eˣ + 2): one exp instead of exp, log1p
and tanh. Composed from eager ops it makes several passes over memory, so it only pays as a fused
kernel; this probe measures the eager composition against ``aten::mish`` on the step's 256×256
shape, one thread, interleaved. Run on a quiet machine:
``OMP_NUM_THREADS=1 python bench/probes/mish_ab.py``.
"""

from __future__ import annotations

import time

import torch


def one_exp_mish(x: torch.Tensor) -> torch.Tensor:
    """Mish through one exp; above 20 Mish(x) = x to float precision (and eˣ·eˣ would overflow)."""
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return torch.where(x > 20.0, x, x * n / (n + 2.0))


def main() -> None:
    """Print the largest difference from torch's Mish and the time per call of each, twice."""
    torch.set_num_threads(1)
    x = torch.randn(256, 256, generator=torch.Generator().manual_seed(0))
    print("max abs diff", (one_exp_mish(x) - torch.nn.functional.mish(x)).abs().max().item())
    for name, f in (("aten::mish", torch.nn.functional.mish), ("one-exp eager", one_exp_mish)) * 2:
        for _ in range(20):
            f(x)
        t = time.perf_counter()
        for _ in range(500):
            f(x)
        print(f"{name}: {(time.perf_counter() - t) / 500 * 1e6:.0f} us per 256x256 call")


if __name__ == "__main__":
    main()
