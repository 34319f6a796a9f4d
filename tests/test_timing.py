"""Timing limits, outside the default suite.

Wall-clock assertions fail on a loaded 2-core CI machine for reasons that have nothing to do with
the code, so they live here, marked slow, and run on a quiet machine (``pytest -m slow
tests/test_timing.py``). The behaviour they time is tested, untimed, in the default suite
(``test_diffusion.py::test_bc_denoiser_reproduces_both_modes``,
``test_training_loop.py::test_loop_reports_its_overhead``).
"""

from __future__ import annotations

import time

import pytest
from test_diffusion import train_bimodal_bc
from test_training_loop import _ConstSampler, _Trivial

from modhub.training.loop import LoopConfig, train

pytestmark = pytest.mark.slow


def test_loop_overhead_is_small(capsys: pytest.CaptureFixture[str]) -> None:
    steps = 5000
    res = train(_Trivial(), _ConstSampler(), LoopConfig(steps=steps, batch_size=1, log_every=100))
    per_step_us = 1e6 * res.summary["wall_s"] / steps
    with capsys.disabled():
        print(f"\nloop overhead: {res.summary['loop_overhead_us']:.1f} us/step outside sample+update; "
              f"{per_step_us:.1f} us/step in all for a trivial algorithm")
    # A DQL step at Hopper sizes is ~30-50 ms; 200 us would be well under 1%.
    assert per_step_us < 200


def test_bimodal_bc_trains_in_under_30_s() -> None:
    start = time.perf_counter()
    train_bimodal_bc()
    assert time.perf_counter() - start < 30
