"""SAC (modhub.behaviour.sac) and its online loop with exact resume (modhub.behaviour.trainer)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from safetensors.torch import save_file

from modhub.behaviour.sac import SAC, SACActorConfig, SACConfig, TanhGaussianActor, load_actor, read_actor_metadata
from modhub.errors import ArtifactCorrupt, ConfigError, NotFound


def _actor_cfg(obs_dim: int = 4, act_dim: int = 2, hidden: tuple[int, ...] = (32, 32)) -> SACActorConfig:
    return SACActorConfig(obs_dim=obs_dim, act_dim=act_dim, hidden=hidden,
                       action_low=(-2.0,) * act_dim, action_high=(1.0,) * act_dim)


def test_actor_config_rejects_bad_bounds() -> None:
    with pytest.raises(ConfigError, match="act_dim"):
        SACActorConfig(obs_dim=3, act_dim=2, action_low=(-1.0,), action_high=(1.0,))
    with pytest.raises(ConfigError, match="low < high"):
        SACActorConfig(obs_dim=3, act_dim=1, action_low=(1.0,), action_high=(1.0,))


def test_log_prob_matches_torch_transformed_distribution() -> None:
    """Our closed-form tanh-Gaussian log-density equals torch.distributions' on the same draw."""
    from torch.distributions import AffineTransform, Independent, Normal, TanhTransform, TransformedDistribution

    torch.manual_seed(0)
    actor = TanhGaussianActor(_actor_cfg())
    obs = torch.randn(64, 4)
    gen = torch.Generator().manual_seed(3)
    act, logp = actor.sample(obs, gen)
    mean, log_std = actor._dist_params(obs)
    dist = TransformedDistribution(
        Independent(Normal(mean, log_std.exp()), 1),
        [TanhTransform(), AffineTransform(actor.action_bias, actor.action_scale, event_dim=1)],
    )
    inner = act.clamp(-2 + 1e-5, 1 - 1e-5)
    mask = (act > -2 + 1e-4) & (act < 1 - 1e-4)  # tanh inversion is ill-conditioned at the bounds
    rows = mask.all(-1)
    assert rows.sum() > 10
    torch.testing.assert_close(logp[rows], dist.log_prob(inner)[rows], atol=2e-3, rtol=1e-4)
    assert bool(((act >= -2) & (act <= 1)).all())


def test_actor_roundtrip_and_refusals(tmp_path: Path) -> None:
    torch.manual_seed(0)
    actor = TanhGaussianActor(_actor_cfg())
    path = actor.save(tmp_path / "actor.safetensors", {"note": "x"})
    back = load_actor(path)
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    np.testing.assert_array_equal(actor.act(obs, deterministic=True), back.act(obs, deterministic=True))
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    np.testing.assert_array_equal(actor.act(obs, deterministic=False, generator=g1),
                                  back.act(obs, deterministic=False, generator=g2))
    assert back.config == actor.config

    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ArtifactCorrupt, match="not a modhub SAC actor"):
        load_actor(tmp_path / "other.safetensors")
    (tmp_path / "pickle.pt").write_bytes(b"\x80\x04garbage")
    with pytest.raises(ArtifactCorrupt):
        load_actor(tmp_path / "pickle.pt")
    with pytest.raises(NotFound):
        load_actor(tmp_path / "missing.safetensors")


def test_sac_improves_on_a_contextual_bandit() -> None:
    """γ = 0, reward -‖a - a*(s)‖²: the actor's mean must move towards a*(s) after a few hundred updates."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=(4, 2)).astype(np.float32)

    def target(obs: np.ndarray) -> np.ndarray:
        return 0.8 * np.tanh(obs @ w)

    cfg = SACConfig(actor=SACActorConfig(obs_dim=4, act_dim=2, hidden=(64, 64), action_low=(-1.0,) * 2,
                                      action_high=(1.0,) * 2),
                    critic_hidden=(64, 64), gamma=0.0, alpha=0.01, batch_size=128)
    sac = SAC(cfg, init_seed=0)
    gen = torch.Generator().manual_seed(0)
    test_obs = rng.normal(size=(512, 4)).astype(np.float32)

    def error() -> float:
        return float(np.mean(np.sum((sac.actor.act(test_obs, deterministic=True) - target(test_obs)) ** 2, -1)))

    before = error()
    n = 4096
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    rew = -np.sum((act - target(obs)) ** 2, -1).astype(np.float32)
    for _ in range(600):
        idx = rng.integers(0, n, 128)
        stats = sac.update({"obs": torch.from_numpy(obs[idx]), "act": torch.from_numpy(act[idx]),
                            "rew": torch.from_numpy(rew[idx]), "next_obs": torch.from_numpy(obs[idx]),
                            "done": torch.ones(128)}, gen)
    after = error()
    assert math.isfinite(stats["critic_loss"])
    assert after < 0.25 * before, (before, after)


def test_state_tensors_roundtrip_continues_identically() -> None:
    cfg = SACConfig(actor=_actor_cfg(), critic_hidden=(32, 32), auto_alpha=True, batch_size=16)
    rng = np.random.default_rng(0)

    def batch() -> dict[str, torch.Tensor]:
        return {"obs": torch.from_numpy(rng.normal(size=(16, 4)).astype(np.float32)),
                "act": torch.from_numpy(rng.uniform(-2, 1, (16, 2)).astype(np.float32)),
                "rew": torch.from_numpy(rng.normal(size=16).astype(np.float32)),
                "next_obs": torch.from_numpy(rng.normal(size=(16, 4)).astype(np.float32)),
                "done": torch.zeros(16)}

    a = SAC(cfg, init_seed=1)
    ga = torch.Generator().manual_seed(5)
    for _ in range(5):
        a.update(batch(), ga)
    tensors, js = a.state_tensors()
    b = SAC(cfg, init_seed=99)
    b.load_state_tensors(tensors, js)
    gb = torch.Generator()
    gb.set_state(ga.get_state())
    x = batch()
    sa, sb = a.update(x, ga), b.update(dict(x), gb)
    assert sa == sb
    for (ka, va), (kb, vb) in zip(a.state_tensors()[0].items(), b.state_tensors()[0].items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    with pytest.raises(ArtifactCorrupt):
        SAC(SACConfig(actor=_actor_cfg(hidden=(16,)), critic_hidden=(32, 32))).load_state_tensors(tensors, js)


# ---- the online loop on a real environment ---------------------------------------------------------

gym = pytest.importorskip("gymnasium")


def _small_run_config(**kw: object) -> object:
    from modhub.behaviour.trainer import BehaviourConfig

    base: dict[str, object] = dict(env_id="Hopper-v5", seed=3, hidden=(32, 32), start_steps=100, batch_size=32,
                                   eval_every=200, eval_episodes=2, snapshot_every=200, log_every=100)
    base.update(kw)
    return BehaviourConfig(**base)  # type: ignore[arg-type]


@pytest.mark.gym
def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import CHECKPOINT_DIR, CHECKPOINTS, BehaviourRun
    from modhub.config import latest_checkpoint

    cfg = _small_run_config()
    logs: list[str] = []
    straight = BehaviourRun.open(tmp_path / "a", cfg, log=logs.append)
    straight.train(600)
    first = BehaviourRun.open(tmp_path / "b", cfg, log=logs.append)
    first.train(300)
    assert 300 <= first.progress.step < 600
    with pytest.raises(ConfigError, match="another process"):
        BehaviourRun.open(tmp_path / "b", log=logs.append)  # still open: a second trainer is refused
    first.close()
    resumed = BehaviourRun.open(tmp_path / "b", log=logs.append)  # config read back from the run dir
    assert resumed.progress.step == first.progress.step
    resumed.train(600)

    assert resumed.progress.step == straight.progress.step >= 600
    assert resumed.progress.episodes == straight.progress.episodes
    assert resumed.progress.evals == straight.progress.evals and len(straight.progress.evals) == 3
    ta, ja = straight.sac.state_tensors()
    tb, jb = resumed.sac.state_tensors()
    assert json.dumps(ja) == json.dumps(jb) and ta.keys() == tb.keys()  # tuples come back from JSON as lists
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    assert torch.equal(straight.gen.get_state(), resumed.gen.get_state())
    assert straight.rng.bit_generator.state == resumed.rng.bit_generator.state
    for k, v in straight.buffer.ordered().items():
        np.testing.assert_array_equal(v, resumed.buffer.ordered()[k], err_msg=k)
    # snapshots were written at the same steps with the same weights
    snaps_a = sorted(p.name for p in (tmp_path / "a" / "snapshots").iterdir())
    assert snaps_a == sorted(p.name for p in (tmp_path / "b" / "snapshots").iterdir()) and len(snaps_a) == 3
    sa, sb = (load_actor(tmp_path / d / "snapshots" / snaps_a[-1]).state_dict() for d in ("a", "b"))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert read_actor_metadata(tmp_path / "a" / "snapshots" / snaps_a[-1]) == \
        read_actor_metadata(tmp_path / "b" / "snapshots" / snaps_a[-1])
    # the curve is on disk, and timeouts are not terminals in the buffer
    assert (tmp_path / "b" / "curve.csv").read_text().count("\n") == 4
    assert not np.any(straight.buffer.terminated & straight.buffer.truncated)
    assert latest_checkpoint(tmp_path / "b" / CHECKPOINT_DIR, CHECKPOINTS) is not None
    assert any("eval step 600" in line for line in logs)


@pytest.mark.gym
def test_several_env_steps_per_update_keep_the_books_and_resume_exactly(tmp_path: Path) -> None:
    """env_steps_per_update=3 with action noise and learned α: updates at steps 100, 103, ...; split == straight."""
    from modhub.behaviour.trainer import BehaviourRun

    cfg = _small_run_config(env_steps_per_update=3, action_noise=0.3, auto_alpha=True, alpha=0.1, alpha_lr=1e-3,
                            target_entropy=-2.0, gamma=0.991, tau=0.03, eval_every=10_000, snapshot_every=250)
    assert (cfg.updates_at(99), cfg.updates_at(100), cfg.updates_at(102), cfg.updates_at(103)) == (0, 1, 1, 2)
    assert cfg.model_copy(update={"updates_per_step": 2}).updates_at(400) == 2 * 101
    sac_cfg = cfg.sac_config(_actor_cfg())
    assert (sac_cfg.alpha_lr, sac_cfg.target_entropy, sac_cfg.gamma, sac_cfg.tau) == (1e-3, -2.0, 0.991, 0.03)
    quiet = dict(log=lambda s: None)
    straight = BehaviourRun.open(tmp_path / "a", cfg, **quiet)
    straight.train(500)
    p = straight.progress
    assert straight.buffer.size == p.step == sum(int(e["length"]) for e in p.episodes) >= 500
    assert straight.timing.updates == (p.step - 100) // 3 + 1 == cfg.updates_at(p.step)
    assert straight.sac.alpha != 0.1  # α is learned from its initial value
    # the noise reached the stored actions: some sit on the bounds after clipping, none outside
    acts = straight.buffer.act[100:p.step]
    assert np.abs(acts).max() <= 1.0 and (np.abs(acts) == 1.0).mean() > 0.01
    first = BehaviourRun.open(tmp_path / "b", cfg, **quiet)
    first.train(250)
    assert first.timing.updates == cfg.updates_at(first.progress.step)
    first.close()
    resumed = BehaviourRun.open(tmp_path / "b", **quiet)
    resumed.train(500)
    assert resumed.progress.step == p.step and resumed.progress.episodes == p.episodes
    assert resumed.timing.updates == straight.timing.updates
    ta, tb = straight.sac.state_tensors()[0], resumed.sac.state_tensors()[0]
    assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)
    assert straight.rng.bit_generator.state == resumed.rng.bit_generator.state
    assert torch.equal(straight.gen.get_state(), resumed.gen.get_state())
    for k, v in straight.buffer.ordered().items():
        np.testing.assert_array_equal(v, resumed.buffer.ordered()[k], err_msg=k)
    with pytest.raises(ValidationError):
        _small_run_config(env_steps_per_update=0)


@pytest.mark.gym
def test_checkpoints_keep_last_two_and_ignore_incomplete(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import CHECKPOINT_DIR, CHECKPOINTS, BehaviourRun
    from modhub.config import latest_checkpoint

    run = BehaviourRun.open(tmp_path / "r", _small_run_config(checkpoint_every=100), log=lambda s: None)
    run.train(450)
    ckpts = sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir())
    assert len(ckpts) == 2
    # a checkpoint folder without state.json (killed mid-write) is never chosen
    partial = tmp_path / "r" / "checkpoints" / "step999999999"
    partial.mkdir()
    (partial / "learner.safetensors").write_bytes(b"")
    latest = latest_checkpoint(tmp_path / "r" / CHECKPOINT_DIR, CHECKPOINTS)
    assert latest is not None and latest.name == ckpts[-1]
    run.close()
    again = BehaviourRun.open(tmp_path / "r", log=lambda s: None)
    assert again.progress.step == run.progress.step


@pytest.mark.gym
def test_open_refuses_a_different_config(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import BehaviourRun

    BehaviourRun.open(tmp_path / "r", _small_run_config(), log=lambda s: None).close()
    with pytest.raises(ConfigError, match="different config"):
        BehaviourRun.open(tmp_path / "r", _small_run_config(seed=4), log=lambda s: None)
    with pytest.raises(NotFound):
        BehaviourRun.open(tmp_path / "nothing")


@pytest.mark.gym
def test_suite_moves_to_the_next_seed_when_one_stalls(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import SuitePlan, run_suite

    small = tuple(dict(hidden=(16,), start_steps=50, batch_size=16, eval_every=100, eval_episodes=1,
                       snapshot_every=100, log_every=10_000).items())
    stalling = SuitePlan("Hopper-v5", 300, (0, 1), stall_step=200, stall_return=1e9, overrides=small)
    run_suite(tmp_path, [stalling], log=lambda s: None)
    for seed in (0, 1):
        assert (tmp_path / f"Hopper-v5-seed{seed}" / "STALLED").exists()
        assert not (tmp_path / f"Hopper-v5-seed{seed}" / "DONE").exists()
    fine = SuitePlan("Hopper-v5", 150, (0, 1), stall_step=100, stall_return=-1e9, overrides=small)
    run_suite(tmp_path / "ok", [fine], log=lambda s: None)
    done = int((tmp_path / "ok" / "Hopper-v5-seed0" / "DONE").read_text())
    assert done >= 150  # the first episode boundary at or after the budget
    assert not (tmp_path / "ok" / "Hopper-v5-seed1").exists()
    before = sorted(p.name for p in (tmp_path / "ok" / "Hopper-v5-seed0" / "checkpoints").iterdir())
    run_suite(tmp_path / "ok", [fine], log=lambda s: None)  # rerunning a finished suite trains nothing
    assert sorted(p.name for p in (tmp_path / "ok" / "Hopper-v5-seed0" / "checkpoints").iterdir()) == before


@pytest.mark.gym
def test_suite_stops_once_the_sampled_target_is_reached(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import SuitePlan, run_suite

    small = tuple(dict(hidden=(16,), start_steps=50, batch_size=16, eval_every=100, eval_episodes=1,
                       snapshot_every=100, log_every=10_000).items())
    plans = [SuitePlan("Hopper-v5", 5_000, (0,), overrides=small, stop_sampled=-1e9, chunk=120),
             SuitePlan("Walker2d-v5", 200, (0,), overrides=small)]
    with pytest.raises(ConfigError, match="no suite plan"):
        run_suite(tmp_path, plans, log=lambda s: None, envs=["Ant-v5"])
    run_suite(tmp_path, plans, log=lambda s: None, envs=["Hopper-v5"])
    done = int((tmp_path / "Hopper-v5-seed0" / "DONE").read_text())
    assert 120 <= done < 5_000  # stopped after the first chunk that held a qualifying evaluation
    assert not (tmp_path / "Walker2d-v5-seed0").exists()  # filtered out


@pytest.mark.gym
def test_resume_forgets_what_a_killed_process_wrote_past_the_checkpoint(tmp_path: Path) -> None:
    import shutil

    from modhub.behaviour.trainer import BehaviourRun

    run = BehaviourRun.open(tmp_path / "r", _small_run_config(checkpoint_every=10_000), log=lambda s: None)
    run.train(300)  # ends with a checkpoint
    at = run.progress.step
    run.train(700)  # snapshots and evals at 400 and 600, then a checkpoint...
    run.close()
    shutil.rmtree(sorted((tmp_path / "r" / "checkpoints").iterdir())[-1])  # ...that the kill prevented
    again = BehaviourRun.open(tmp_path / "r", log=lambda s: None)
    assert again.progress.step == at
    snaps = sorted(int(p.stem.removeprefix("actor-step")) for p in (tmp_path / "r" / "snapshots").iterdir())
    assert snaps == [200]  # 400 and 600 were products of steps this run has not taken
    assert (tmp_path / "r" / "curve.csv").read_text().count("\n") == 1 + len(again.progress.evals) == 2


@pytest.mark.gym
def test_fork_continues_the_parent_with_new_hyperparameters(tmp_path: Path) -> None:
    from modhub.behaviour.trainer import BehaviourRun, fork_run, main, parse_changes

    quiet = dict(log=lambda s: None)
    parent = BehaviourRun.open(tmp_path / "p", _small_run_config(), **quiet)
    parent.train(300)
    at, parent_sac = parent.progress.step, parent.sac.state_tensors()[0]
    parent.close()

    with pytest.raises(ConfigError, match="cannot change"):
        fork_run(tmp_path / "p", tmp_path / "bad", {"seed": 9})
    with pytest.raises(ConfigError, match="changes nothing"):
        fork_run(tmp_path / "p", tmp_path / "bad", {"alpha": 0.2})
    with pytest.raises(ConfigError, match="unknown"):
        fork_run(tmp_path / "p", tmp_path / "bad", {"alfa": 0.1})
    with pytest.raises(ConfigError, match="FIELD=JSON"):
        parse_changes(["auto_alpha"])
    assert not (tmp_path / "bad" / "config.json").exists()

    child = fork_run(tmp_path / "p", tmp_path / "c", parse_changes(["auto_alpha=true", "actor_lr=3e-4"]), **quiet)
    cfg = child.config
    assert cfg.auto_alpha and cfg.actor_lr == 3e-4 and cfg.parent is not None
    assert cfg.parent.step == at and cfg.parent.run == "p" and cfg.parent.config == _small_run_config()
    # the parent's learner, buffer and counters carried over; the child's own hyperparameters apply
    child_sac = child.sac.state_tensors()[0]
    assert all(torch.equal(parent_sac[k], child_sac[k]) for k in parent_sac)
    assert child.progress.step == at and child.buffer.size == at and child.progress.evals == []
    assert child.sac.alpha_opt is not None and child.sac.actor_opt.param_groups[0]["lr"] == 3e-4
    assert math.isclose(child.sac.alpha, 0.2, rel_tol=1e-6)
    with pytest.raises(ConfigError, match="already holds a run"):
        fork_run(tmp_path / "p", tmp_path / "c", {"auto_alpha": True})
    child.train(500)
    assert child.sac.alpha < 0.2  # α is learned now (entropy is above the -act_dim target)
    snaps = sorted(int(p.stem.removeprefix("actor-step")) for p in (tmp_path / "c" / "snapshots").iterdir())
    assert snaps == [400] and [int(e["step"]) for e in child.progress.evals] == [400]
    child.close()
    # the child resumes from its own checkpoints, and a fork trained in two calls equals one trained straight
    assert main(["train", "--run-dir", str(tmp_path / "c"), "--steps", "700"]) == 0
    straight = fork_run(tmp_path / "p", tmp_path / "c2", {"auto_alpha": True, "actor_lr": 3e-4}, **quiet)
    straight.train(700)
    resumed = BehaviourRun.open(tmp_path / "c", **quiet)
    assert resumed.progress.step == straight.progress.step and resumed.progress.evals == straight.progress.evals
    ta, tb = straight.sac.state_tensors()[0], resumed.sac.state_tensors()[0]
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
