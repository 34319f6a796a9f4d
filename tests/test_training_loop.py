"""The training loop: exact resume, divergence guard, clipping, frozen modules, eval isolation, overhead."""

from __future__ import annotations

import json
import random
import signal
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from modhub.data.sampler import BatchSampler
from modhub.data.synthetic import episodes_to_dataset, toy_episodes
from modhub.errors import ConfigError, TrainingDiverged, TrainingInterrupted
from modhub.nn.algorithm import Algorithm, StatefulAlgorithm
from modhub.nn.ema import EMA, EMAConfig
from modhub.nn.mlp import mlp
from modhub.training.checkpoint import CHECKPOINTS, latest_checkpoint, list_checkpoints, load_checkpoint
from modhub.training.loop import METRICS_FILE, LoopConfig, module_digest, train

OBS, ACT, BS = 3, 2, 8
_DATASET = episodes_to_dataset(toy_episodes(6, obs_dim=OBS, act_dim=ACT, max_len=20, seed=0))


class Interrupted(Exception):
    """Stands in for a crash / SIGKILL in the middle of a step."""


class ToyActorCritic:
    """A small joint actor-critic touching every kind of state the loop must restore.

    Dropout and target noise draw from torch's global RNG, the target scale from NumPy's, the
    actor-loss weight from Python's; Adam moments, a cosine scheduler, two EMAs (one held before
    its start), a counter in ``extra_state`` and an optional frozen guidance critic.
    """

    def __init__(self, init_seed: int, *, frozen_guide: bool = False, fail_at: int | None = None,
                 nan_at: int | None = None, loss_at: tuple[int, float] | None = None) -> None:
        torch.manual_seed(init_seed)
        self.actor = nn.Sequential(mlp(OBS, ACT, [16], "mish"), nn.Dropout(0.2), nn.Tanh())
        self.critic = mlp(OBS + ACT, 1, [16], "relu")
        self.modules: dict[str, nn.Module] = {"actor": self.actor, "critic": self.critic}
        self.frozen: frozenset[str] = frozenset()
        if frozen_guide:
            torch.manual_seed(1234)  # the "hub" guidance: same weights in every run
            self.guide = mlp(OBS + ACT, 1, [16], "relu")
            self.modules["guide"] = self.guide
            self.frozen = frozenset({"guide"})
        self.optimizers = {"actor": torch.optim.Adam(self.actor.parameters(), lr=3e-3),
                           "critic": torch.optim.Adam(self.critic.parameters(), lr=3e-3)}
        self.schedulers = {"actor": torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizers["actor"], T_max=40)}
        self.emas = {"actor": EMA(self.actor, EMAConfig(decay=0.9, every=2, start=3, before_start="hold")),
                     "critic_target": EMA(self.critic, EMAConfig.polyak(0.05))}
        self.updates = 0
        self.fail_at, self.nan_at, self.loss_at = fail_at, nan_at, loss_at

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        if step == self.fail_at:
            raise Interrupted(f"crash at step {step}")
        obs, act = batch["obs"], batch["act"]
        with torch.no_grad():
            next_a = self.emas["actor"].module(batch["next_obs"]) + 0.1 * torch.randn(obs.shape[0], ACT)
            scale = float(np.random.uniform(0.95, 1.05))
            target = batch["rew"] + 0.9 * batch["not_done"] * scale * self.emas["critic_target"].module(
                torch.cat([batch["next_obs"], next_a], 1))
        q = self.critic(torch.cat([obs, act], 1))
        critic_loss = (q - target).pow(2).mean()
        self.optimizers["critic"].zero_grad()
        critic_loss.backward()
        self.optimizers["critic"].step()

        pi = self.actor(obs)
        q_net = self.guide if "guide" in self.frozen else self.critic
        q_pi = q_net(torch.cat([obs, pi], 1))
        weight = 0.1 + 0.01 * random.random()
        actor_loss = (pi - act).pow(2).mean() - weight * q_pi.mean() / q_pi.abs().mean().detach()
        self.optimizers["actor"].zero_grad()
        actor_loss.backward()
        self.optimizers["actor"].step()
        self.schedulers["actor"].step()
        self.updates += 1
        out = {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "q_mean": q.mean().item()}
        if step == self.nan_at:
            out["critic_loss"] = float("nan")
        if self.loss_at is not None and step == self.loss_at[0]:
            out["actor_loss"] = self.loss_at[1]
        return out

    def extra_state(self) -> dict[str, Any]:
        return {"updates": self.updates}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.updates = int(state["updates"])


def _sampler(seed: int = 0) -> BatchSampler:
    return BatchSampler(_DATASET, BS, seed=seed)


def _cfg(**kw: Any) -> LoopConfig:
    base: dict[str, Any] = {"steps": 23, "batch_size": BS, "seed": 7, "ckpt_every": 5, "log_every": 4,
                            "eval_every": 7} | kw
    return LoopConfig(**base)


def _eval_hook(step: int, algo: Algorithm) -> dict[str, float]:
    # Consumes global RNG and switches modes: the loop must isolate both from training.
    algo.modules["actor"].eval()
    x = torch.randn(4, OBS)
    with torch.no_grad():
        ret = float(algo.modules["actor"](x).sum())
    return {"eval/return": ret + float(np.random.rand())}


def _state(algo: ToyActorCritic) -> dict[str, Tensor]:
    out: dict[str, Tensor] = {}
    for n, m in algo.modules.items():
        out |= {f"m/{n}/{k}": v for k, v in m.state_dict().items()}
    for n, e in algo.emas.items():
        out |= {f"e/{n}/{k}": v for k, v in e.state_dict().items()}
    for n, o in algo.optimizers.items():
        for pid, st in o.state_dict()["state"].items():
            out |= {f"o/{n}/{pid}/{k}": v if isinstance(v, Tensor) else torch.tensor(v) for k, v in st.items()}
    return out


def _curves(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in rec.items() if not k.startswith(("time/", "mem/"))} for rec in history]


def test_resume_after_crash_equals_uninterrupted_run_bit_for_bit(tmp_path: Path) -> None:
    ref_algo = ToyActorCritic(0)
    ref = train(ref_algo, _sampler(), _cfg(), checkpoint_dir=tmp_path / "ref", hooks=[_eval_hook])
    ref_after = torch.rand(3)

    crashed = ToyActorCritic(0, fail_at=17)
    with pytest.raises(Interrupted):
        train(crashed, _sampler(), _cfg(), checkpoint_dir=tmp_path / "run", hooks=[_eval_hook])
    assert latest_checkpoint(tmp_path / "run", CHECKPOINTS).name == "step-000000015"

    torch.manual_seed(999)  # the resumed process starts from other weights and other RNG states
    np.random.seed(999)
    resumed_algo = ToyActorCritic(5)
    sampler = _sampler(seed=0)
    res = train(resumed_algo, sampler, _cfg(), checkpoint_dir=tmp_path / "run", hooks=[_eval_hook])
    assert res.summary["resumed_from"] == 15 and res.steps == 23

    want, got = _state(ref_algo), _state(resumed_algo)
    assert want.keys() == got.keys()
    for k in want:
        assert torch.equal(want[k], got[k]), f"{k} differs after resume"
    assert resumed_algo.updates == ref_algo.updates == 23
    assert resumed_algo.schedulers["actor"].get_last_lr() == ref_algo.schedulers["actor"].get_last_lr()
    assert _curves(res.history) == _curves(ref.history)
    assert res.evals == ref.evals and [e["step"] for e in ref.evals] == [7, 14, 21, 23]
    assert [r["step"] for r in ref.history] == [4, 8, 12, 16, 20, 23]
    assert torch.equal(torch.rand(3), ref_after)  # even the global RNG continues identically
    assert ref.checkpoint is not None
    ref_sampler = load_checkpoint(ref.checkpoint).extra_state["loop"]["sampler"]
    assert torch.equal(sampler.state_dict()["generator"], ref_sampler["generator"])
    assert [p.name for p in list_checkpoints(tmp_path / "ref", CHECKPOINTS)] == ["step-000000020", "step-000000023"]
    metrics = json.loads((tmp_path / "run" / METRICS_FILE).read_text())
    assert metrics["steps"] == 23 and len(metrics["history"]) == 6

    # Resuming a finished run does nothing and keeps its records.
    again = train(ToyActorCritic(0), _sampler(), _cfg(), checkpoint_dir=tmp_path / "ref", hooks=[_eval_hook])
    assert again.summary["steps_run"] == 0 and _curves(again.history) == _curves(ref.history)


class SignalAt(ToyActorCritic):
    """Sends the process ``signum`` during the update of ``step``, as Ctrl-C or a scheduler's SIGTERM would."""

    def __init__(self, init_seed: int, step: int, signum: int, times: int = 1) -> None:
        super().__init__(init_seed)
        self.signal_step, self.signum, self.times = step, signum, times

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        if step == self.signal_step:
            for _ in range(self.times):
                # To this thread, not the process: a process-directed signal may be delivered to one of torch's
                # threads, and two sent back to back could then merge into one pending signal; a thread-directed
                # one is taken here, before the next bytecode runs.
                signal.pthread_kill(threading.get_ident(), self.signum)
        return super().update(batch, step)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_after_the_step_with_its_checkpoint_and_resume_is_exact(tmp_path: Path, signum: int) -> None:
    """SIGINT/SIGTERM mid-step: the step finishes, is checkpointed (off the ckpt_every grid), the run stops."""
    ref_algo = ToyActorCritic(0)
    ref = train(ref_algo, _sampler(), _cfg(), checkpoint_dir=tmp_path / "ref", hooks=[_eval_hook])
    before = signal.getsignal(signum)
    with pytest.raises(TrainingInterrupted, match=rf"stopped by {signal.Signals(signum).name} after step 12 of 23; "
                       r"checkpoint .*step-000000012 saved: run the same command again") as err:
        train(SignalAt(0, step=11, signum=signum), _sampler(), _cfg(), checkpoint_dir=tmp_path / "run",
              hooks=[_eval_hook])
    assert err.value.exit_code == 128 + signum and signal.getsignal(signum) is before  # handlers put back
    assert [p.name for p in list_checkpoints(tmp_path / "run", CHECKPOINTS)] == ["step-000000010", "step-000000012"]
    resumed_algo = ToyActorCritic(5)
    res = train(resumed_algo, _sampler(), _cfg(), checkpoint_dir=tmp_path / "run", hooks=[_eval_hook])
    assert res.summary["resumed_from"] == 12
    want, got = _state(ref_algo), _state(resumed_algo)
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    assert _curves(res.history) == _curves(ref.history) and res.evals == ref.evals


def test_a_second_signal_stops_at_once_and_no_checkpoint_dir_keeps_ctrl_c(tmp_path: Path) -> None:
    """Ctrl-C twice is Ctrl-C (KeyboardInterrupt mid-step); without checkpoints the loop installs nothing."""
    # Python's own Ctrl-C handler, whatever an earlier test in this process left installed: the second signal
    # goes to the handler found at the start, and only this one raises KeyboardInterrupt
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(SignalAt(0, step=11, signum=signal.SIGINT, times=2), _sampler(), _cfg(),
                  checkpoint_dir=tmp_path / "run")
        assert [p.name for p in list_checkpoints(tmp_path / "run", CHECKPOINTS)] == ["step-000000005",
                                                                                      "step-000000010"]
        with pytest.raises(KeyboardInterrupt):
            train(SignalAt(0, step=3, signum=signal.SIGINT), _sampler(), _cfg())
    finally:
        signal.signal(signal.SIGINT, previous)


def test_time_based_checkpoints_fall_on_log_windows_and_resume_exactly(tmp_path: Path) -> None:
    """``ckpt_seconds`` (a session's end kills long runs): checkpoints only at log-window ends."""
    cfg = _cfg(ckpt_every=None, ckpt_seconds=1e-9)  # "due" at every window boundary
    ref_algo = ToyActorCritic(0)
    ref = train(ref_algo, _sampler(), cfg, checkpoint_dir=tmp_path / "ref", hooks=[_eval_hook])
    crashed = ToyActorCritic(0, fail_at=18)
    with pytest.raises(Interrupted):
        train(crashed, _sampler(), cfg, checkpoint_dir=tmp_path / "run", hooks=[_eval_hook])
    assert latest_checkpoint(tmp_path / "run", CHECKPOINTS).name == "step-000000016"  # log_every 4, not step 17
    resumed = ToyActorCritic(5)
    res = train(resumed, _sampler(), cfg, checkpoint_dir=tmp_path / "run", hooks=[_eval_hook])
    assert res.summary["resumed_from"] == 16
    want, got = _state(ref_algo), _state(resumed)
    assert all(torch.equal(want[k], got[k]) for k in want)
    assert _curves(res.history) == _curves(ref.history) and res.evals == ref.evals
    # the default (600 s) never fires in a run this short: only the final checkpoint
    train(ToyActorCritic(0), _sampler(), _cfg(ckpt_every=None), checkpoint_dir=tmp_path / "default")
    assert [p.name for p in list_checkpoints(tmp_path / "default", CHECKPOINTS)] == ["step-000000023"]


def test_evaluation_frequency_does_not_change_training() -> None:
    a, b = ToyActorCritic(0), ToyActorCritic(0)
    train(a, _sampler(), _cfg(steps=12, eval_every=None, ckpt_every=None))
    train(b, _sampler(), _cfg(steps=12, eval_every=2, ckpt_every=None), hooks=[_eval_hook])
    for k, v in _state(a).items():
        assert torch.equal(v, _state(b)[k]), k
    assert b.actor.training  # the hook's .eval() was undone


def test_bf16_precision_runs_matmuls_in_bf16_and_keeps_fp32_state() -> None:
    seen: list[torch.dtype] = []
    a, b = ToyActorCritic(0), ToyActorCritic(0)
    a.critic[0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    train(a, _sampler(), _cfg(steps=6, eval_every=None, ckpt_every=None, precision="bf16"))
    train(b, _sampler(), _cfg(steps=6, eval_every=None, ckpt_every=None))
    assert seen and set(seen) == {torch.bfloat16}  # autocast was on inside update
    state_a, state_b = _state(a), _state(b)
    assert all(v.dtype == state_b[k].dtype for k, v in state_a.items())  # weights and moments stay fp32
    assert any(not torch.equal(v, state_b[k]) for k, v in state_a.items())  # and the numbers did change
    with pytest.raises(ValueError, match="precision"):
        _cfg(precision="fp16")


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(TrainingDiverged, match=r"step 12: critic_loss = nan is not finite") as info:
        train(ToyActorCritic(0, nan_at=12), _sampler(), _cfg(steps=20), checkpoint_dir=tmp_path / "bad")
    assert "step-000000010" in str(info.value)
    assert [p.name for p in list_checkpoints(tmp_path / "bad", CHECKPOINTS)] == ["step-000000005", "step-000000010"]
    diverged = json.loads((tmp_path / "bad" / METRICS_FILE).read_text())["diverged"]
    assert diverged["step"] == 12 and diverged["metric"] == "critic_loss"

    # The kept checkpoint is exactly the state of a clean 10-step run, and it still verifies.
    clean = ToyActorCritic(0)
    train(clean, _sampler(), _cfg(steps=10), checkpoint_dir=tmp_path / "clean")
    probe = ToyActorCritic(3)
    load_checkpoint(tmp_path / "bad" / "step-000000010", modules=probe.modules, optimizers=probe.optimizers,
                    schedulers=probe.schedulers, emas=probe.emas)
    for k, v in _state(clean).items():
        assert torch.equal(v, _state(probe)[k]), k


def test_exploding_loss_stops_the_run() -> None:
    with pytest.raises(TrainingDiverged, match=r"step 3: actor_loss = 1e\+09 exceeds explode_threshold=1e\+06"):
        train(ToyActorCritic(0, loss_at=(3, 1e9)), _sampler(), _cfg(steps=6, explode_threshold=1e6))
    # only metrics named *loss* face the threshold: q_mean (~0.1) passes a 1e-12 threshold...
    with pytest.raises(TrainingDiverged, match=r"_loss = .* exceeds"):
        train(ToyActorCritic(0), _sampler(), _cfg(steps=3, explode_threshold=1e-12))


class _Linear:
    """One weight, SGD lr=1, loss = g·w: the step is exactly −clip(g)."""

    def __init__(self, grad: float) -> None:
        self.w = nn.Linear(1, 1, bias=False)
        nn.init.zeros_(self.w.weight)
        self.modules = {"w": self.w}
        self.optimizers = {"sgd": torch.optim.SGD(self.w.parameters(), lr=1.0)}
        self.schedulers: dict[str, Any] = {}
        self.emas: dict[str, EMA] = {}
        self.frozen: frozenset[str] = frozenset()
        self.grad = grad

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        loss = self.grad * self.w.weight.sum()
        self.optimizers["sgd"].zero_grad()
        loss.backward()
        self.optimizers["sgd"].step()
        return {"loss": 0.0}


def test_gradient_clipping_per_optimiser_is_applied_and_recorded() -> None:
    algo = _Linear(1000.0)
    res = train(algo, _sampler(), _cfg(steps=1, log_every=1, grad_clip={"sgd": 2.0}, ckpt_every=None))
    assert algo.w.weight.item() == pytest.approx(-2.0, rel=1e-5)
    assert res.history[0]["grad_norm/sgd"] == pytest.approx(1000.0)
    assert res.summary["grad_clip"] == {"sgd": 2.0}
    unclipped = _Linear(1000.0)
    train(unclipped, _sampler(), _cfg(steps=1, ckpt_every=None))
    assert unclipped.w.weight.item() == pytest.approx(-1000.0)
    with pytest.raises(ConfigError, match="not optimisers"):
        train(_Linear(1.0), _sampler(), _cfg(steps=1, grad_clip={"actor": 1.0}))
    bad = _Linear(float("inf"))
    with pytest.raises(TrainingDiverged, match="gradient norm of optimiser 'sgd' is"):
        train(bad, _sampler(), _cfg(steps=1, grad_clip=1.0))
    assert bad.w.weight.item() == 0.0  # stopped before the step


def test_frozen_guidance_is_bit_identical_and_guarded(tmp_path: Path) -> None:
    algo = ToyActorCritic(0, frozen_guide=True)
    before = {k: v.clone() for k, v in algo.guide.state_dict().items()}
    actor_before = module_digest(algo.actor)
    train(algo, _sampler(), _cfg(steps=10), checkpoint_dir=tmp_path / "g")
    for k, v in before.items():
        assert torch.equal(algo.guide.state_dict()[k], v)
    assert module_digest(algo.actor) != actor_before  # the actor did learn through the frozen guide
    assert not algo.guide.training and not any(p.requires_grad for p in algo.guide.parameters())
    ck = load_checkpoint(latest_checkpoint(tmp_path / "g", CHECKPOINTS))
    assert ck.module_names == ("actor", "critic")  # frozen weights come from the hub, not the checkpoint

    leaky = ToyActorCritic(0, frozen_guide=True)
    leaky.optimizers["critic"] = torch.optim.Adam([*leaky.critic.parameters(), *leaky.guide.parameters()])
    with pytest.raises(ConfigError, match="frozen module 'guide'"):
        train(leaky, _sampler(), _cfg(steps=2))

    class Writes(ToyActorCritic):
        def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
            with torch.no_grad():
                self.guide[0].bias.add_(1.0)
            return super().update(batch, step)

    with pytest.raises(ConfigError, match="frozen module 'guide' changed"):
        train(Writes(0, frozen_guide=True), _sampler(), _cfg(steps=3, ckpt_every=None))


def test_resume_refusals(tmp_path: Path) -> None:
    train(ToyActorCritic(0), _sampler(), _cfg(steps=5), checkpoint_dir=tmp_path)
    with pytest.raises(ConfigError, match="resume=True"):
        train(ToyActorCritic(0), _sampler(), _cfg(steps=10), checkpoint_dir=tmp_path, resume=False)
    fresh = ToyActorCritic(3)
    digest = module_digest(fresh.actor)
    with pytest.raises(ConfigError, match="seed: 7 -> 8"):
        train(fresh, _sampler(), _cfg(steps=10, seed=8), checkpoint_dir=tmp_path)
    assert module_digest(fresh.actor) == digest  # a refused resume restores nothing
    with pytest.raises(ConfigError, match="batch_size"):
        train(ToyActorCritic(0), _sampler(), _cfg(steps=10, batch_size=16), checkpoint_dir=tmp_path)
    with pytest.raises(ConfigError, match="past steps=3"):
        train(ToyActorCritic(0), _sampler(), _cfg(steps=3), checkpoint_dir=tmp_path)
    with pytest.raises(ConfigError, match="frozen"):
        train(ToyActorCritic(0, frozen_guide=True), _sampler(), _cfg(steps=10), checkpoint_dir=tmp_path)
    # a longer run continues the same one
    res = train(ToyActorCritic(0), _sampler(), _cfg(steps=8), checkpoint_dir=tmp_path)
    assert res.summary["resumed_from"] == 5 and res.steps == 8


def test_protocols_and_records() -> None:
    algo = ToyActorCritic(0)
    assert isinstance(algo, Algorithm) and isinstance(algo, StatefulAlgorithm)
    res = train(algo, _sampler(), _cfg(steps=8, ckpt_every=None, eval_every=None))
    rec = res.history[-1]
    assert rec["time/step_ms"] > 0 and rec["mem/peak_rss_mb"] > 50  # torch alone is ~200 MB
    assert res.summary["steps_run"] == 8 and res.summary["steps_per_s"] > 0
    assert json.dumps(res.to_json())
    with pytest.raises(ConfigError, match="not an Algorithm"):
        train(object(), _sampler(), _cfg(steps=1))  # type: ignore[arg-type]


class _Trivial:
    """Does nothing: what remains of a step is the loop's own cost."""

    def __init__(self) -> None:
        self.modules: dict[str, nn.Module] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.schedulers: dict[str, Any] = {}
        self.emas: dict[str, EMA] = {}
        self.frozen: frozenset[str] = frozenset()

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        return {"loss": 0.0}


class _ConstSampler:
    def __init__(self) -> None:
        self.batch = {"obs": torch.zeros(1, 1)}

    def sample(self) -> dict[str, Tensor]:
        return self.batch

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        pass


def test_loop_reports_its_overhead() -> None:
    """The summary splits wall time into work and loop overhead; how small it is: tests/test_timing.py (slow)."""
    res = train(_Trivial(), _ConstSampler(), LoopConfig(steps=200, batch_size=1, log_every=100))
    assert res.summary["wall_s"] > 0 and res.summary["loop_overhead_us"] >= 0


_CHILD = """
import sys, torch
sys.path.insert(0, {tests!r})
torch.set_num_threads(1)
from safetensors.torch import save_file
from test_training_loop import Interrupted, ToyActorCritic, _cfg, _eval_hook, _sampler, _state
from modhub.training.loop import train
algo = ToyActorCritic({init}, fail_at={fail})
try:
    train(algo, _sampler(), _cfg(), checkpoint_dir={ckpt!r}, hooks=[_eval_hook])
except Interrupted:
    sys.exit(3)
save_file({{k: v.contiguous() for k, v in _state(algo).items()}}, {out!r})
"""


@pytest.mark.slow
def test_resume_in_a_new_process_is_bit_identical(tmp_path: Path) -> None:
    """The real case: the crashed process is gone; a fresh interpreter resumes from disk (two interpreter starts)."""
    import subprocess
    import sys

    from safetensors.torch import load_file

    ref = ToyActorCritic(0)
    train(ref, _sampler(), _cfg(), checkpoint_dir=tmp_path / "ref", hooks=[_eval_hook])
    tests = str(Path(__file__).resolve().parent)
    out = tmp_path / "final.safetensors"
    for init, fail, code in ((0, 12, 3), (4, None, 0)):
        script = _CHILD.format(tests=tests, init=init, fail=fail, ckpt=str(tmp_path / "run"), out=str(out))
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
        assert proc.returncode == code, proc.stderr[-2000:]
    got = load_file(out)
    want = _state(ref)
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert torch.equal(got[k], v.reshape(got[k].shape)), k
