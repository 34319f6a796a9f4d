"""The fused Mish kernel (modhub/nn/fused.py): ATen's values, ATen's gradients, ATen's fallbacks."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from modhub.errors import ConfigError
from modhub.nn import fused
from modhub.nn.mlp import mlp


@pytest.fixture
def fused_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fused kernel for this test (the suite runs with MODHUB_FUSED_MISH=off)."""
    monkeypatch.setenv("MODHUB_FUSED_MISH", "on")


# the probe's grid plus the branch points: very negative (e^x underflows), 0, the linear cut at 20
EDGES = torch.tensor([-1e4, -104.0, -88.0, -30.0, -5.0, -1e-3, 0.0, 1e-3, 5.0, 19.99, 20.0, 20.01, 50.0, 1e4])


def _values_and_grads(x: torch.Tensor, f) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.clone().requires_grad_(True)
    y = f(x)
    (y * torch.linspace(-1.0, 2.0, y.numel()).reshape(y.shape)).sum().backward()
    assert x.grad is not None
    return y.detach(), x.grad


@pytest.mark.usefixtures("fused_on")
def test_fused_matches_aten_in_value_and_gradient() -> None:
    x = torch.cat([EDGES, torch.randn(256 * 256 - EDGES.numel(), generator=torch.Generator().manual_seed(0)) * 6])
    y, g = _values_and_grads(x, fused.mish)
    y_ref, g_ref = _values_and_grads(x, nn.functional.mish)
    assert fused.fused_mish_status()["compiled"] is True
    assert torch.isfinite(y).all() and torch.isfinite(g).all()
    assert torch.allclose(y, y_ref, rtol=2e-6, atol=2e-6)
    assert torch.allclose(g, g_ref, rtol=2e-6, atol=4e-6)
    # and the fused path is really a different kernel (not ATen's called twice)
    assert not torch.equal(y, y_ref)


@pytest.mark.usefixtures("fused_on")
def test_member_shaped_and_odd_sized_tensors() -> None:
    """Members run Mish on (S, batch, width); odd lengths work; tiny tensors take ATen's kernel."""
    for shape in [(3, 256, 256), (fused.MIN_NUMEL + 13,), (50, 256), (1, 7)]:
        x = torch.randn(*shape, generator=torch.Generator().manual_seed(1)) * 4
        y, g = _values_and_grads(x, fused.mish)
        y_ref, g_ref = _values_and_grads(x, nn.functional.mish)
        assert torch.allclose(y, y_ref, rtol=2e-6, atol=2e-6), shape
        assert torch.allclose(g, g_ref, rtol=2e-6, atol=4e-6), shape


def test_module_is_a_drop_in_nn_mish() -> None:
    net = mlp(5, 2, (8, 8), act="mish")
    acts = [m for m in net if isinstance(m, nn.Mish)]
    assert len(acts) == 2 and all(type(m) is fused.Mish for m in acts)
    plain = nn.Sequential(nn.Linear(5, 8), nn.Mish(), nn.Linear(8, 8), nn.Mish(), nn.Linear(8, 2))
    assert list(net.state_dict()) == list(plain.state_dict())


@pytest.mark.usefixtures("fused_on")
def test_training_with_fused_mish_tracks_aten() -> None:
    """30 Adam steps of a 3x256 Mish MLP (batch 256: one chunk per layer) on a fixed target: within 1e-4."""

    def run(mode: str) -> torch.Tensor:
        fused.set_fused_mish(mode)
        try:
            torch.manual_seed(0)
            net = mlp(4, 1, (256, 256, 256), act="mish")
            opt = torch.optim.Adam(net.parameters(), lr=1e-3)
            gen = torch.Generator().manual_seed(2)
            x = torch.randn(256, 4, generator=gen)
            target = torch.sin(x).sum(-1, keepdim=True)
            losses = []
            for _ in range(30):
                loss = (net(x) - target).square().mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.detach())
            return torch.stack(losses)
        finally:
            fused.set_fused_mish(None)

    on, off = run("on"), run("off")
    assert on[-1] < 0.5 * on[0]  # it learned
    assert torch.allclose(on, off, rtol=1e-4, atol=1e-6)


@pytest.mark.usefixtures("fused_on")
def test_falls_back_to_aten_where_fusing_does_not_apply() -> None:
    module = fused.Mish()
    x = torch.randn(256, 256, requires_grad=True)
    traced = torch.jit.trace(module, (x,), check_trace=False)  # gradients: the op has no backward
    assert "aten::mish" in str(traced.graph) and "modhub::mish" not in str(traced.graph)
    x16 = torch.randn(256 * 256, dtype=torch.bfloat16)
    assert torch.equal(module(x16), nn.functional.mish(x16))
    assert module(torch.empty(256, 256, device="meta")).device.type == "meta"
    strided = torch.randn(256, 512)[:, ::2]  # not contiguous: ATen's kernel, the same values
    assert torch.equal(module(strided), nn.functional.mish(strided))


@pytest.mark.usefixtures("fused_on")
def test_double_backward_fails_loudly() -> None:
    x = torch.randn(256 * 256, requires_grad=True)
    (g,) = torch.autograd.grad(fused.mish(x).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="element 0 of tensors does not require grad"):
        g.sum().backward()


def test_bad_mode_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MODHUB_FUSED_MISH", "fast")
    with pytest.raises(ConfigError, match=r"MODHUB_FUSED_MISH must be one of \['auto', 'on', 'off'\], got 'fast'"):
        fused.mish(torch.randn(256 * 256))
    with pytest.raises(ConfigError, match="fused Mish mode must be one of"):
        fused.set_fused_mish("always")


def test_compile_failure_auto_warns_and_on_refuses(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("no C++ compiler here")

    monkeypatch.setattr(fused, "_KERNELS", fused._Kernels())
    monkeypatch.setattr(fused, "_compile", broken)
    monkeypatch.setenv("MODHUB_FUSED_MISH", "auto")
    x = torch.randn(256 * 256)
    with pytest.warns(RuntimeWarning, match="fused Mish unavailable, using ATen's .RuntimeError: no C.. compiler here"):
        y = fused.mish(x)
    assert torch.equal(y, nn.functional.mish(x))
    monkeypatch.setenv("MODHUB_FUSED_MISH", "on")
    with pytest.raises(ConfigError, match="MODHUB_FUSED_MISH=on but the fused Mish kernel did not compile: Runtime"):
        fused.mish(x)


@pytest.mark.usefixtures("fused_on")
def test_first_call_inside_inference_mode_still_compiles(monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernels are built by whichever Mish runs first, which may be an evaluation's."""
    monkeypatch.setattr(fused, "_KERNELS", fused._Kernels())
    with torch.inference_mode():
        y = fused.mish(torch.linspace(-3.0, 3.0, 256 * 256))
    assert fused.fused_mish_status() == {"mode": "on", "compiled": True, "failed": None}
    assert torch.allclose(y, nn.functional.mish(torch.linspace(-3.0, 3.0, 256 * 256)), atol=2e-6)


@pytest.mark.usefixtures("fused_on")
def test_no_graph_calls_skip_autograd_and_agree() -> None:
    """Inference (no grad) calls the kernel directly: the same values as the recorded path."""
    x = torch.randn(50, 256, generator=torch.Generator().manual_seed(3)) * 5
    with torch.inference_mode():
        y_inf = fused.mish(x)
    y_grad = fused.mish(x.clone().requires_grad_(True))
    assert y_grad.grad_fn is not None and type(y_grad.grad_fn).__name__ == "_FusedMishFunctionBackward"
    assert torch.equal(y_inf, y_grad.detach())
    assert not torch.equal(y_inf, nn.functional.mish(x))  # the built kernel, not ATen's


@pytest.mark.usefixtures("fused_on")
def test_more_than_one_thread_takes_aten() -> None:
    x = torch.randn(256, 256, generator=torch.Generator().manual_seed(4))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert torch.equal(fused.mish(x), nn.functional.mish(x))
    finally:
        torch.set_num_threads(before)
    assert not torch.equal(fused.mish(x), nn.functional.mish(x))


def test_build_is_cached_per_machine(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """The second build loads the cached object: no compile, the same file."""
    monkeypatch.setenv("MODHUB_KERNEL_CACHE", str(tmp_path / "kernels"))
    first = fused._build_library()
    assert first.parent == tmp_path / "kernels" and first.name.startswith("mish-") and first.suffix == ".so"
    stamp = first.stat().st_mtime_ns
    calls: list[list[str]] = []
    real_run = fused.subprocess.run

    def spy(cmd: list[str], **kwargs: object):  # type: ignore[no-untyped-def]
        calls.append(cmd)
        return real_run(cmd, **kwargs)

    monkeypatch.setattr(fused.subprocess, "run", spy)
    assert fused._build_library() == first
    assert first.stat().st_mtime_ns == stamp
    assert [c[1] for c in calls] == ["--version"]  # only the cache key's compiler version
    assert [p.name for p in (tmp_path / "kernels").iterdir()] == [first.name]  # no build leftovers


def test_failing_compiler_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("MODHUB_KERNEL_CACHE", str(tmp_path / "kernels"))
    monkeypatch.setenv("CC", "false")
    monkeypatch.setattr(fused, "_KERNELS", fused._Kernels())
    monkeypatch.setenv("MODHUB_FUSED_MISH", "on")
    expected = "did not compile: RuntimeError: false could not build the Mish kernel: exit 1"
    with pytest.raises(ConfigError, match=expected):
        fused.mish(torch.randn(256 * 256))


def test_a_kernel_that_loses_nan_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fast-math may drop NaN: the build check must catch it, or a NaN loss would vanish."""

    def nan_to_zero() -> tuple[object, object]:
        return (lambda x: torch.nan_to_num(nn.functional.mish(x), nan=0.0),
                lambda x, g: torch.ops.aten.mish_backward(g, x))

    monkeypatch.setattr(fused, "_KERNELS", fused._Kernels())
    monkeypatch.setattr(fused, "_compile", nan_to_zero)
    monkeypatch.setenv("MODHUB_FUSED_MISH", "auto")
    x = torch.randn(256 * 256)
    with pytest.warns(RuntimeWarning, match="built Mish forward turns NaN into a number"):
        assert torch.equal(fused.mish(x), nn.functional.mish(x))


@pytest.mark.usefixtures("fused_on")
def test_nan_stays_nan_through_the_built_kernels() -> None:
    """The divergence guard sees NaN losses: the real build keeps NaN in value and gradient."""
    x = torch.randn(256 * 256, generator=torch.Generator().manual_seed(5))
    x[[0, 777, 65_000]] = float("nan")
    x.requires_grad_(True)
    y = fused.mish(x)
    y.sum().backward()
    assert x.grad is not None
    assert torch.equal(y.detach().isnan().nonzero().flatten(), torch.tensor([0, 777, 65_000]))
    assert torch.equal(x.grad.isnan().nonzero().flatten(), torch.tensor([0, 777, 65_000]))


@pytest.mark.usefixtures("fused_on")
def test_traced_inference_records_the_fused_op_and_follows_the_mode() -> None:
    """PreparedPolicy's trace backend: the traced graph runs the built kernel, and only while it is on."""
    module = fused.Mish()
    x = torch.randn(50, 256, generator=torch.Generator().manual_seed(6)) * 4
    with torch.inference_mode():
        traced = torch.jit.trace(module, (x,), check_trace=False)
        assert "modhub::mish" in str(traced.graph)
        assert torch.equal(traced(x), fused.mish(x))
        assert not torch.equal(traced(x), nn.functional.mish(x))
        fused.set_fused_mish("off")
        try:
            assert torch.equal(traced(x), nn.functional.mish(x))
        finally:
            fused.set_fused_mish(None)
        small = torch.randn(1, 256)  # below MIN_NUMEL: the op takes ATen's kernel
        assert torch.equal(torch.ops.modhub.mish(small), nn.functional.mish(small))
