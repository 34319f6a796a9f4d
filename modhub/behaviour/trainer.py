"""Online SAC in gymnasium's MuJoCo v5 tasks: the behaviour policies every made dataset comes from.

A D4RL-style suite costs several CPU-hours (about 10 ms per SAC update on one thread), longer
than any one sitting, so a run is built to be stopped and resumed at any time without changing
its result:

- every random draw goes through state that is checkpointed: a NumPy ``Generator`` (random start
  actions, replay sampling) and a ``torch.Generator`` (sampled actions, reparameterisation noise);
  evaluation uses generators derived from ``(seed, step)`` so it never perturbs training;
- each training episode is reset with a seed derived from ``(seed, episode index)``, and a
  checkpoint is only taken at an episode boundary. The environment's state therefore never needs
  to be serialised (MuJoCo's warm-start buffers make a qpos/qvel restore inexact): resuming resets
  the next episode with the same seed an uninterrupted run would have used;
- a checkpoint holds actor, critics, targets, α, optimiser states (safetensors), counters, RNG
  states, episode log and return curve (JSON), and the replay buffer (``.npz`` read with
  ``allow_pickle=False``). It is written to a temporary folder and renamed, the last two are kept,
  so a kill mid-write loses nothing.

``train(until)`` stops at the first episode boundary at or after ``until`` steps, so "train to N,
resume, train to M" gives exactly the same run as "train to M".

Command line (one core, one process)::

    OMP_NUM_THREADS=1 python -m modhub.behaviour.trainer suite            # resume whatever is unfinished
    OMP_NUM_THREADS=1 python -m modhub.behaviour.trainer train --env Hopper-v5 --seed 0 --steps 300000
    # the goal-reaching ant behind the AntMaze datasets (modhub.eval.antgoal), Minari-like settings
    OMP_NUM_THREADS=1 python -m modhub.behaviour.trainer train --env ModhubAntGoal-v1 --seed 0 --steps 5000000 \
        --preset antgoal
    # continue a run's latest checkpoint with learned α, in a run of its own (see fork_run)
    python -m modhub.behaviour.trainer fork RUNS/W-seed0 RUNS/W-seed0-autoalpha --set auto_alpha=true
    OMP_NUM_THREADS=1 python -m modhub.behaviour.trainer train --run-dir RUNS/W-seed0-autoalpha --steps 1000000
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from pydantic import Field
from safetensors.torch import load_file, save_file

from modhub.behaviour.sac import SAC, SACActorConfig, SACConfig, TanhGaussianActor
from modhub.config import (
    CheckpointLayout,
    FrozenConfig,
    code_version,
    file_sha256,
    latest_checkpoint,
    list_checkpoints,
    set_threads,
)
from modhub.errors import ArtifactCorrupt, ConfigError, MissingDependency, NotFound
from modhub.eval.envs import make_env

CHECKPOINT_FORMAT = "modhub.behaviour.checkpoint/1"
#: a run's checkpoints live in ``<run_dir>/checkpoints/``, one folder ``step000480000/`` each, complete once its
#: ``state.json`` is written (the name has no dash, unlike the offline loop's: runs on disk must keep resuming)
CHECKPOINT_DIR = "checkpoints"
CHECKPOINTS = CheckpointLayout(prefix="step", marker="state.json")
DEFAULT_RUNS_ROOT = Path.home() / ".cache" / "modhub" / "behaviour-runs"


class ParentRun(FrozenConfig):
    """The checkpoint a forked run started from (see :func:`fork_run`): enough to find and verify it."""

    run: str  # the parent run's directory name
    checkpoint: str  # its checkpoint folder, e.g. "step000480000"
    step: int = Field(ge=0)
    episode: int = Field(ge=0)
    state_sha256: str  # of the checkpoint's state.json
    learner_sha256: str  # of its learner.safetensors
    config: BehaviourConfig


class BehaviourConfig(FrozenConfig):
    """One online SAC run. The step budget is not part of it: a run can always be extended.

    ``parent`` is set on a forked run: it continues another run's checkpoint (networks, replay
    buffer, counters, random streams) with some learner hyperparameters changed.
    """

    env_id: str
    seed: int = Field(ge=0)
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    alpha: float = 0.2
    auto_alpha: bool = False
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    alpha_lr: float = Field(3e-4, gt=0)  # with auto_alpha; ``alpha`` is then the initial value
    target_entropy: float | None = None  # with auto_alpha; None: -act_dim
    start_steps: int = Field(10_000, ge=1)
    updates_per_step: int = Field(1, ge=1)
    #: the ``updates_per_step`` updates run once every this many env steps (from ``start_steps`` on).
    #: An update (~10-45 ms on one thread) costs 25-100 env steps of Ant here, so collecting several
    #: transitions per update (Minari's goal ant: 16 envs, one update per vector step) is nearly free.
    env_steps_per_update: int = Field(1, ge=1)
    #: std of Gaussian noise added to the policy's sampled training actions, in units of half the
    #: action range, then clipped to the bounds (SB3's ``action_noise``; the noisy action is stored).
    #: Random warm-up actions get none. Drawn from the run's NumPy stream, so resume stays exact.
    action_noise: float = Field(0.0, ge=0)
    buffer_capacity: int = Field(1_000_000, ge=1)
    eval_every: int = Field(5_000, ge=1)
    eval_episodes: int = Field(5, ge=1)
    snapshot_every: int = Field(5_000, ge=1)
    log_every: int = Field(1_000, ge=1)
    checkpoint_every: int = Field(50_000, ge=1)
    checkpoint_seconds: float = Field(480.0, gt=0)
    keep_checkpoints: int = Field(2, ge=1)
    parent: ParentRun | None = None

    def sac_config(self, actor: SACActorConfig) -> SACConfig:
        return SACConfig(
            actor=actor, critic_hidden=self.hidden, actor_lr=self.actor_lr, critic_lr=self.critic_lr,
            gamma=self.gamma, tau=self.tau, batch_size=self.batch_size, alpha=self.alpha, auto_alpha=self.auto_alpha,
            alpha_lr=self.alpha_lr, target_entropy=self.target_entropy,
        )

    def updates_at(self, step: int) -> int:
        """Gradient updates a run has made after ``step`` env steps (the schedule of :meth:`BehaviourRun.train`)."""
        if step < self.start_steps:
            return 0
        return ((step - self.start_steps) // self.env_steps_per_update + 1) * self.updates_per_step



ParentRun.model_rebuild()

#: what a fork may not change: the environment, the random streams, the shapes of networks and buffer
FORK_FIXED = frozenset({"env_id", "seed", "hidden", "buffer_capacity", "start_steps", "parent"})

#: named sets of config fields (``train --preset NAME``; ``--set`` overrides them). The run's
#: config.json records every value, so a preset is only a short way of writing them.
PRESETS: dict[str, dict[str, Any]] = {
    # The goal-reaching ant (ModhubAntGoal-v1). Minari's (train_ant.py): SB3 SAC, 4x256 ReLU, lr 3e-4,
    # gamma 0.991, tau 0.03, learned alpha from 0.1, batch 256, 10k warm-up steps, action noise
    # N(0, 0.3^2), 16 envs with one update per vector step, 10M+ env steps (625k updates). Scaled to
    # one CPU core: 8 env steps per update, so 5M env steps buy Minari's 625k updates with half its
    # data; evaluations, snapshots and logs sparser, because a run is millions of steps long.
    "antgoal": {
        "hidden": (256, 256, 256, 256), "actor_lr": 3e-4, "critic_lr": 3e-4, "gamma": 0.991, "tau": 0.03,
        "auto_alpha": True, "alpha": 0.1, "alpha_lr": 3e-4, "batch_size": 256, "start_steps": 10_000,
        "action_noise": 0.3, "env_steps_per_update": 8, "eval_every": 25_000, "snapshot_every": 50_000,
        "log_every": 10_000,
    },
}


def derived_seed(*parts: int) -> int:
    """A 32-bit seed from a tuple of integers (NumPy's SeedSequence: well mixed, stable across versions)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


# Streams: distinct first words keep the derived seeds of different uses apart.
_TRAIN_RESET, _EVAL_RESET, _EVAL_TORCH, _NUMPY, _TORCH, _INIT = 1, 2, 3, 4, 5, 6


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of a run with ``seed`` (also used to replay a buffer)."""
    return derived_seed(seed, _TRAIN_RESET, episode)


def actor_config_for(env: Any, hidden: Sequence[int]) -> SACActorConfig:
    space_o, space_a = env.observation_space, env.action_space
    if len(space_o.shape) != 1 or len(space_a.shape) != 1:
        raise ConfigError(f"SAC needs flat Box spaces, got observation {space_o} and action {space_a}")
    return SACActorConfig(
        obs_dim=int(space_o.shape[0]), act_dim=int(space_a.shape[0]), hidden=tuple(hidden),
        action_low=tuple(float(x) for x in space_a.low), action_high=tuple(float(x) for x in space_a.high),
    )


def library_versions() -> dict[str, str]:
    """Versions that decide whether a run (or a rollout of its policies) reproduces bit-for-bit."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"torch": torch.__version__, "numpy": np.__version__, "modhub": code_version()}
    for pkg in ("gymnasium", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return out


# ---- replay buffer -------------------------------------------------------------------------------


class ReplayBuffer:
    """Preallocated ring buffer of float32 transitions; ``terminated`` and ``truncated`` kept apart.

    Only true terminations stop bootstrapping; ``truncated`` is kept so the buffer can be turned
    into a dataset (medium-replay) with correct episode ends.
    """

    KEYS = ("obs", "act", "rew", "next_obs", "terminated", "truncated")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros((capacity,), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros((capacity,), np.bool_)
        self.truncated = np.zeros((capacity,), np.bool_)
        self.ptr = 0
        self.size = 0
        self.total = 0  # transitions ever added (ring position = total % capacity)

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, term: bool, trunc: bool) -> None:
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i] = obs, act, rew, next_obs
        self.terminated[i], self.truncated[i] = term, trunc
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.total += 1

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, size=batch_size)
        return {
            "obs": torch.from_numpy(self.obs[idx]),
            "act": torch.from_numpy(self.act[idx]),
            "rew": torch.from_numpy(self.rew[idx]),
            "next_obs": torch.from_numpy(self.next_obs[idx]),
            "done": torch.from_numpy(self.terminated[idx].astype(np.float32)),
        }

    def ordered(self) -> dict[str, np.ndarray]:
        """Contents oldest first (views when the ring has not wrapped)."""
        if self.size < self.capacity:
            return {k: getattr(self, k)[: self.size] for k in self.KEYS}
        order = np.concatenate([np.arange(self.ptr, self.capacity), np.arange(0, self.ptr)])
        return {k: getattr(self, k)[order] for k in self.KEYS}

    def save(self, path: Path) -> None:
        meta = np.array([self.capacity, self.obs_dim, self.act_dim, self.ptr, self.size, self.total], np.int64)
        arrays = {k: getattr(self, k)[: self.size] for k in self.KEYS}
        with open(path, "wb") as f:
            np.savez(f, meta=meta, **arrays)

    @classmethod
    def load(cls, path: Path, capacity: int) -> ReplayBuffer:
        try:
            with np.load(path, allow_pickle=False) as z:
                cap, obs_dim, act_dim, ptr, size, total = (int(x) for x in z["meta"])
                if cap != capacity:
                    raise ArtifactCorrupt(f"{path}: replay capacity {cap} differs from the run config's {capacity}")
                buf = cls(cap, obs_dim, act_dim)
                for k in cls.KEYS:
                    arr = z[k]
                    if arr.shape[0] != size:
                        raise ArtifactCorrupt(f"{path}: replay array {k!r} has {arr.shape[0]} rows, expected {size}")
                    getattr(buf, k)[:size] = arr
        except (OSError, ValueError, KeyError) as exc:
            raise ArtifactCorrupt(f"{path}: unreadable replay buffer: {exc}") from exc
        buf.ptr, buf.size, buf.total = ptr, size, total
        return buf


# ---- evaluation ----------------------------------------------------------------------------------


def episode_returns(
    actor: TanhGaussianActor, env: Any, seeds: Sequence[int], *, deterministic: bool,
    generator: torch.Generator | None = None,
) -> tuple[list[float], list[int]]:
    """Returns and lengths of one episode per reset seed (the training loop's periodic evaluation)."""
    returns, lengths = [], []
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        total, n, done = 0.0, 0, False
        while not done:
            a = actor.act(obs, deterministic=deterministic, generator=generator)
            obs, r, term, trunc, _ = env.step(a)
            total += float(r)
            n += 1
            done = bool(term or trunc)
        returns.append(total)
        lengths.append(n)
    return returns, lengths


# ---- the run -------------------------------------------------------------------------------------


@dataclass
class _Timing:
    update_s: float = 0.0
    env_s: float = 0.0
    act_s: float = 0.0
    eval_s: float = 0.0
    checkpoint_s: float = 0.0
    wall_s: float = 0.0
    updates: int = 0


@dataclass
class _Progress:
    step: int = 0
    episode: int = 0
    episodes: list[dict[str, float]] = field(default_factory=list)
    evals: list[dict[str, float]] = field(default_factory=list)
    last_stats: dict[str, float] = field(default_factory=dict)


def _lock_run_dir(run_dir: Path) -> IO[bytes]:
    """An exclusive, non-blocking ``flock`` on ``run_dir/LOCK``; the kernel drops it if the process dies."""
    f = open(run_dir / "LOCK", "ab")  # noqa: SIM115 (held open: the lock lives as long as the file)
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise ConfigError(f"{run_dir} is being trained by another process (or is already open in this one); "
                          "train each run from one process at a time") from None
    return f


class BehaviourRun:
    """One SAC run in its own directory: ``open`` creates or resumes, ``train(until)`` advances it."""

    def __init__(self, run_dir: Path, config: BehaviourConfig, *, log: Callable[[str], None] | None = None) -> None:
        set_threads()
        self.run_dir = Path(run_dir)
        self.config = config
        self.env = make_env(config.env_id)
        self.eval_env = make_env(config.env_id)
        self.actor_config = actor_config_for(self.env, config.hidden)
        self.sac_config = config.sac_config(self.actor_config)
        self.sac = SAC(self.sac_config, init_seed=derived_seed(config.seed, _INIT))
        self.buffer = ReplayBuffer(config.buffer_capacity, self.actor_config.obs_dim, self.actor_config.act_dim)
        self.rng = np.random.default_rng(derived_seed(config.seed, _NUMPY))
        self.gen = torch.Generator().manual_seed(derived_seed(config.seed, _TORCH))
        self.progress = _Progress()
        self.timing = _Timing()
        self._log_sink = log
        self._lock: IO[bytes] | None = None
        self._wall_mark = time.monotonic()
        self._low = np.asarray(self.actor_config.action_low, np.float32)
        self._high = np.asarray(self.actor_config.action_high, np.float32)

    # -- construction

    @classmethod
    def open(cls, run_dir: str | Path, config: BehaviourConfig | None = None, **kw: Any) -> BehaviourRun:
        """Resume the run in ``run_dir`` from its latest checkpoint, or start it with ``config``.

        The run directory is locked (``flock`` on ``run_dir/LOCK``) until :meth:`close` or process
        exit: a second process, or a second open in this one, is refused instead of interleaving
        checkpoints and snapshots of two diverging runs.
        """
        run_dir = Path(run_dir)
        cfg_path = run_dir / "config.json"
        if not cfg_path.exists() and config is None:
            raise NotFound(f"{run_dir} holds no behaviour run (no config.json) and no config was given")
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = _lock_run_dir(run_dir)
        try:
            run = cls._open_locked(run_dir, cfg_path, config, **kw)
        except BaseException:
            lock.close()
            raise
        run._lock = lock
        return run

    def close(self) -> None:
        """Release the run directory's lock (the object can still be read, but should not train)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    @classmethod
    def _open_locked(cls, run_dir: Path, cfg_path: Path, config: BehaviourConfig | None, **kw: Any) -> BehaviourRun:
        if cfg_path.exists():
            stored = BehaviourConfig.model_validate_json(cfg_path.read_text())
            if config is not None and config != stored:
                raise ConfigError(
                    f"{run_dir} holds a run with a different config; use another directory.\n"
                    f"stored: {stored.model_dump()}\ngiven:  {config.model_dump()}"
                )
            run = cls(run_dir, stored, **kw)
            ckpt = latest_checkpoint(run_dir / CHECKPOINT_DIR, CHECKPOINTS)
            if ckpt is not None:
                run._restore(ckpt)
            return run
        assert config is not None  # checked by open()
        run = cls(run_dir, config, **kw)
        run._write_config_files()
        return run

    def _write_config_files(self) -> None:
        """``sac_config.json`` (derived, for readers), then ``config.json``: its presence marks a run."""
        (self.run_dir / "sac_config.json").write_text(json.dumps(self.sac_config.model_dump(mode="json"), indent=2))
        (self.run_dir / "config.json").write_text(self.config.model_dump_json(indent=2))

    # -- logging

    def log(self, msg: str) -> None:
        line = f"[{self.run_dir.name}] {msg}"  # the folder names the run (a fork shares env and seed)
        if self._log_sink is not None:
            self._log_sink(line)
        else:
            print(line, flush=True)
        with open(self.run_dir / "train.log", "a") as f:
            f.write(time.strftime("%Y-%m-%d %H:%M:%S ") + line + "\n")

    # -- training

    def _act(self, obs: np.ndarray) -> np.ndarray:
        if self.progress.step < self.config.start_steps:
            return self.rng.uniform(self._low, self._high).astype(np.float32)
        act = self.sac.actor.act(obs, deterministic=False, generator=self.gen)
        if self.config.action_noise > 0:  # no draw at 0: runs without noise keep their random streams
            half = (self._high - self._low) / 2
            noise = self.config.action_noise * half * self.rng.standard_normal(act.shape)
            act = np.clip(act + noise, self._low, self._high).astype(np.float32)
        return act

    def train(self, until: int) -> None:
        """Advance to the first episode boundary at or after ``until`` environment steps."""
        cfg, p, t = self.config, self.progress, self.timing
        last_ckpt_step, last_ckpt_time = p.step, time.monotonic()
        window_start, window_updates, window_update_s = time.monotonic(), 0, 0.0
        if p.step >= until:
            return
        self._wall_mark = time.monotonic()
        self.log(f"training from step {p.step} to {until} (episode {p.episode})")
        while p.step < until:
            t0 = time.monotonic()
            obs, _ = self.env.reset(seed=episode_seed(cfg.seed, p.episode))
            obs = obs.astype(np.float32)
            ep_ret, ep_len, done = 0.0, 0, False
            t.env_s += time.monotonic() - t0
            while not done:
                t0 = time.monotonic()
                act = self._act(obs)
                t1 = time.monotonic()
                next_obs, rew, term, trunc, _ = self.env.step(act)
                next_obs = next_obs.astype(np.float32)
                t2 = time.monotonic()
                t.act_s += t1 - t0
                t.env_s += t2 - t1
                self.buffer.add(obs, act, float(rew), next_obs, bool(term), bool(trunc))
                obs = next_obs
                ep_ret += float(rew)
                ep_len += 1
                done = bool(term or trunc)
                p.step += 1
                if p.step >= cfg.start_steps and (p.step - cfg.start_steps) % cfg.env_steps_per_update == 0:
                    for _ in range(cfg.updates_per_step):
                        p.last_stats = self.sac.update(self.buffer.sample(self.rng, cfg.batch_size), self.gen)
                    dt = time.monotonic() - t2
                    t.update_s += dt
                    t.updates += cfg.updates_per_step
                    window_updates += cfg.updates_per_step
                    window_update_s += dt
                if p.step % cfg.snapshot_every == 0:
                    self.save_snapshot()
                if p.step % cfg.eval_every == 0:
                    self.evaluate()
                if p.step % cfg.log_every == 0:
                    now = time.monotonic()
                    rate = window_updates / max(now - window_start, 1e-9)
                    inner = window_updates / max(window_update_s, 1e-9) if window_updates else 0.0
                    recent = [e["return"] for e in p.episodes[-10:]]
                    stats = " ".join(f"{k} {v:.3g}" for k, v in p.last_stats.items())
                    self.log(
                        f"step {p.step} ep {p.episode} train-return(last10) "
                        f"{(np.mean(recent) if recent else float('nan')):.1f} | {rate:.1f} upd/s overall, "
                        f"{inner:.1f} inside update | {stats}"
                    )
                    window_start, window_updates, window_update_s = now, 0, 0.0
            p.episodes.append({"episode": p.episode, "end_step": p.step, "return": ep_ret, "length": ep_len,
                               "terminated": float(bool(term))})
            p.episode += 1
            due = (p.step - last_ckpt_step >= cfg.checkpoint_every
                   or time.monotonic() - last_ckpt_time >= cfg.checkpoint_seconds or p.step >= until)
            if due:
                self.checkpoint()
                last_ckpt_step, last_ckpt_time = p.step, time.monotonic()

    def evaluate(self) -> dict[str, float]:
        """Deterministic and sampled-action returns of the current actor; appended to the curve."""
        cfg, p = self.config, self.progress
        t0 = time.monotonic()
        seeds = [derived_seed(cfg.seed, _EVAL_RESET, p.step, i) for i in range(cfg.eval_episodes)]
        det_r, det_l = episode_returns(self.sac.actor, self.eval_env, seeds, deterministic=True)
        gen = torch.Generator().manual_seed(derived_seed(cfg.seed, _EVAL_TORCH, p.step))
        smp_r, smp_l = episode_returns(self.sac.actor, self.eval_env, seeds, deterministic=False, generator=gen)
        dt = time.monotonic() - t0
        self.timing.eval_s += dt
        recent = [e["return"] for e in p.episodes[-10:]]
        row = {
            "step": float(p.step), "episodes": float(p.episode),
            "det_mean": float(np.mean(det_r)), "det_std": float(np.std(det_r)), "det_len": float(np.mean(det_l)),
            "sampled_mean": float(np.mean(smp_r)), "sampled_std": float(np.std(smp_r)),
            "sampled_len": float(np.mean(smp_l)),
            "train_return_last10": float(np.mean(recent)) if recent else float("nan"),
            "updates": float(self.timing.updates),
        }
        p.evals.append(row)
        self._write_curve()
        self.log(
            f"eval step {p.step}: deterministic {row['det_mean']:.1f} ± {row['det_std']:.1f} (len {row['det_len']:.0f})"
            f", sampled {row['sampled_mean']:.1f} ± {row['sampled_std']:.1f} (len {row['sampled_len']:.0f})"
            f" [{dt:.1f}s]"
        )
        return row

    def _write_curve(self) -> None:
        rows = self.progress.evals
        if not rows:
            return
        tmp = self.run_dir / "curve.csv.tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            for r in rows:
                w.writerow({k: (int(v) if k in ("step", "episodes", "updates") else round(v, 3)) for k, v in r.items()})
        tmp.replace(self.run_dir / "curve.csv")
        curve = {"env_id": self.config.env_id, "seed": self.config.seed, "evals": rows}
        _write_json(self.run_dir / "curve.json", curve)

    def snapshot_path(self, step: int) -> Path:
        return snapshot_path(self.run_dir, step)

    def save_snapshot(self) -> Path:
        meta = {"env_id": self.config.env_id, "seed": str(self.config.seed), "step": str(self.progress.step),
                "run_config": self.config.model_dump_json()}
        return self.sac.actor.save(self.snapshot_path(self.progress.step), meta)

    # -- checkpoints

    def checkpoint(self) -> Path:
        t0 = time.monotonic()
        self.timing.wall_s += t0 - self._wall_mark
        self._wall_mark = t0
        p = self.progress
        root = self.run_dir / CHECKPOINT_DIR
        final = CHECKPOINTS.path(root, p.step)
        tmp = root / f".tmp-{final.name}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        tensors, sac_json = self.sac.state_tensors()
        tensors["torch_generator"] = self.gen.get_state()
        save_file(tensors, str(tmp / "learner.safetensors"), metadata={"format": CHECKPOINT_FORMAT})
        self.buffer.save(tmp / "replay.npz")
        self.timing.checkpoint_s += time.monotonic() - t0
        state = {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.model_dump(mode="json"),
            "step": p.step, "episode": p.episode,
            "episodes": p.episodes, "evals": p.evals, "last_stats": p.last_stats,
            "numpy_rng": self.rng.bit_generator.state,
            "sac": sac_json,
            "timing": asdict(self.timing),
            "versions": library_versions(),
            "written_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        _write_json(tmp / "state.json", state)  # written last: its presence marks a complete checkpoint
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
        for old in list_checkpoints(root, CHECKPOINTS)[: -self.config.keep_checkpoints]:
            shutil.rmtree(old)
        self.log(f"checkpoint {final.name} ({_dir_mb(final):.1f} MB, {time.monotonic() - t0:.1f}s)")
        return final

    def _restore(self, ckpt: Path, *, fork: bool = False) -> None:
        """Load ``ckpt``: one of this run's own checkpoints, or (``fork``) the parent's it starts from."""
        state = json.loads((ckpt / "state.json").read_text())
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ArtifactCorrupt(f"{ckpt}: unknown checkpoint format {state.get('format')!r}")
        expected = self.config.parent.config if fork and self.config.parent is not None else self.config
        if BehaviourConfig.model_validate(state["config"]) != expected:
            raise ArtifactCorrupt(f"{ckpt}: checkpoint config differs from {self.run_dir / 'config.json'}")
        tensors = load_file(str(ckpt / "learner.safetensors"))
        self.gen.set_state(tensors.pop("torch_generator"))
        self.sac.load_state_tensors(tensors, state["sac"], with_this_config=fork)
        self.buffer = ReplayBuffer.load(ckpt / "replay.npz", self.config.buffer_capacity)
        self.rng.bit_generator.state = state["numpy_rng"]
        p = self.progress
        p.step, p.episode = int(state["step"]), int(state["episode"])
        # a fork's curve holds its own evaluations only: the parent's curve is the parent's (and its
        # snapshots are not in this run's folder, so ``collect.ship`` could not choose them)
        p.episodes, p.evals, p.last_stats = state["episodes"], [] if fork else state["evals"], state["last_stats"]
        self.timing = _Timing(**state["timing"])  # a fork's totals include what its parent spent
        now = library_versions()
        for pkg in ("torch", "numpy", "gymnasium", "mujoco"):
            if state["versions"].get(pkg) != now[pkg]:
                self.log(f"warning: checkpoint made with {pkg} {state['versions'].get(pkg)}, now {now[pkg]}: "
                         "the resumed run will not match an uninterrupted one bit-for-bit")
        self._forget_after(p.step)
        self.log(f"{'forked from ' + str(ckpt) if fork else 'resumed from ' + ckpt.name} "
                 f"(step {p.step}, episode {p.episode})")

    def _forget_after(self, step: int) -> None:
        """Drop what a killed process wrote past the checkpoint (snapshots, curve rows).

        The resumed run rewrites them identically if it trains on; if it stops here instead (an
        early stop, a shorter budget) they would be products of steps this run never took, and
        ``collect.ship`` could choose one of them.
        """
        for snap_step, snap in snapshot_steps(self.run_dir):
            if snap_step > step:
                snap.unlink()
        self._write_curve()


def fork_run(parent_dir: str | Path, child_dir: str | Path, changes: Mapping[str, Any], *,
             log: Callable[[str], None] | None = None) -> BehaviourRun:
    """A new run in ``child_dir`` that continues ``parent_dir``'s latest checkpoint with ``changes``.

    Why: SAC's fixed-α recipe (lr 1e-3, α 0.2) gets to D4RL's medium levels fast, but its Walker2d
    seed 0 sat at 3400-3700 sampled return from 355k to 480k steps; a fork tries other learner
    settings from there (learned α, a lower lr) without paying for those steps again. Networks, Adam
    moments, replay buffer, counters and random streams carry over, so the fork is the parent's run
    up to its checkpoint and a different run after it; ``changes`` may touch learner and
    bookkeeping fields, never :data:`FORK_FIXED`. The child's config records the parent
    (run, checkpoint, sha256 of its state and learner files, config), and its first checkpoint is
    written at once, so resuming the child never reads the parent again.
    """
    parent_dir, child_dir = Path(parent_dir), Path(child_dir)
    if (child_dir / "config.json").exists():
        raise ConfigError(f"{child_dir} already holds a run; resume it instead of forking into it")
    bad = sorted(set(changes) & FORK_FIXED)
    if bad:
        raise ConfigError(f"a fork cannot change {bad}: they fix the environment, random streams and shapes")
    unknown = sorted(set(changes) - set(BehaviourConfig.model_fields))
    if unknown:
        raise ConfigError(f"unknown behaviour config fields {unknown}")
    cfg_path = parent_dir / "config.json"
    if not cfg_path.exists():
        raise NotFound(f"{parent_dir} holds no behaviour run (no config.json)")
    parent_cfg = BehaviourConfig.model_validate_json(cfg_path.read_text())
    ckpt = latest_checkpoint(parent_dir / CHECKPOINT_DIR, CHECKPOINTS)
    if ckpt is None:
        raise NotFound(f"{parent_dir} has no checkpoint to fork from")
    state = json.loads((ckpt / "state.json").read_text())
    ref = ParentRun(run=parent_dir.name, checkpoint=ckpt.name, step=int(state["step"]), episode=int(state["episode"]),
                    state_sha256=file_sha256(ckpt / "state.json"),
                    learner_sha256=file_sha256(ckpt / "learner.safetensors"), config=parent_cfg)
    config = BehaviourConfig.model_validate(parent_cfg.model_dump() | dict(changes) | {"parent": ref})
    if config.model_copy(update={"parent": None}) == parent_cfg:
        raise ConfigError("the fork changes nothing; resume the parent instead")
    child_dir.mkdir(parents=True, exist_ok=True)
    lock = _lock_run_dir(child_dir)
    try:
        run = BehaviourRun(child_dir, config, log=log)
        run._restore(ckpt, fork=True)
        if (file_sha256(ckpt / "state.json"), file_sha256(ckpt / "learner.safetensors")) != (
                ref.state_sha256, ref.learner_sha256):
            raise ConfigError(f"{ckpt} changed while it was read (is the parent still training?); fork again")
        run.checkpoint()
        run._write_config_files()  # last: config.json marks a complete fork
    except BaseException:
        lock.close()
        raise
    run._lock = lock
    return run


def parse_changes(items: Sequence[str]) -> dict[str, Any]:
    """``["auto_alpha=true", "actor_lr=3e-4"]`` -> ``{"auto_alpha": True, "actor_lr": 0.0003}`` (values are JSON)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected FIELD=JSON, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{item!r}: the value is not JSON ({exc.msg}); quote strings as JSON") from exc
    return out


def train_to(run: BehaviourRun, steps: int, *, stop_sampled: float | None = None, chunk: int = 10_000) -> bool:
    """Train ``run`` to ``steps``, or until an evaluation's sampled return reaches ``stop_sampled``.

    Chunked training is the same run as one call: ``train(until)`` stops at episode boundaries and
    resumes from in-memory state (tests/test_sac.py checks the equality). Returns whether the target
    was reached.
    """
    def reached() -> bool:
        return stop_sampled is not None and any(e["sampled_mean"] >= stop_sampled for e in run.progress.evals)

    while run.progress.step < steps and not reached():
        run.train(min(steps, run.progress.step + chunk) if stop_sampled is not None else steps)
    if reached():
        run.log(f"reached sampled return {stop_sampled} at step {run.progress.step}; stopping")
    return reached()


_SNAPSHOT_PREFIX = "actor-step"


def snapshot_path(run_dir: Path, step: int) -> Path:
    """Where a run keeps its actor snapshot of ``step`` (with :func:`snapshot_steps`, the one place
    that knows the file name)."""
    return Path(run_dir) / "snapshots" / f"{_SNAPSHOT_PREFIX}{step:09d}.safetensors"


def snapshot_steps(run_dir: Path) -> list[tuple[int, Path]]:
    """Every actor snapshot a run holds, as (step, path), in step order."""
    found = (Path(run_dir) / "snapshots").glob(f"{_SNAPSHOT_PREFIX}*.safetensors")
    return sorted((int(p.stem.removeprefix(_SNAPSHOT_PREFIX)), p) for p in found)


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True))
    tmp.replace(path)


def _dir_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.iterdir()) / 2**20


def load_curve(run_dir: str | Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "curve.json"
    if not path.exists():
        raise NotFound(f"{run_dir} has no curve.json yet (no evaluation has run)")
    return list(json.loads(path.read_text())["evals"])


def plot_curve(runs: Mapping[str, str | Path], out_png: str | Path, title: str, *,
               band: tuple[float, float] | None = None, expert_min: float | None = None) -> Path:
    """Deterministic and sampled eval returns by step, one line pair per run, into a PNG.

    ``band`` shades the medium target band and ``expert_min`` draws the expert threshold, so the
    figure shows at a glance where the shipped levels come from.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependency("plotting return curves needs matplotlib: pip install 'modhub[plot]'") from exc
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, run_dir in runs.items():
        rows = load_curve(run_dir)
        steps = [r["step"] for r in rows]
        line = ax.plot(steps, [r["det_mean"] for r in rows], label=f"{label} deterministic")[0]
        ax.plot(steps, [r["sampled_mean"] for r in rows], "--", color=line.get_color(), label=f"{label} sampled")
    if band is not None and all(map(math.isfinite, band)):
        ax.axhspan(band[0], band[1], color="tab:orange", alpha=0.12, label="medium band (sampled)")
    if expert_min is not None and math.isfinite(expert_min):
        ax.axhline(expert_min, color="tab:green", ls=":", label="expert threshold (sampled)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out_png)


def save_figure(fig: Any, out_png: str | os.PathLike[str]) -> Path:
    """Write a behaviour figure (curve, maze trajectories) as PNG, making its folder, and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# ---- the suite driver ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SuitePlan:
    """One environment of the suite: its step budget, the seeds to try in order, and when a seed has stalled."""

    env_id: str
    steps: int
    seeds: tuple[int, ...]
    stall_step: int | None = None  # at this step, a run whose best deterministic eval is below
    stall_return: float = 0.0  # stall_return is abandoned for the next seed (Hopper SAC is seed-sensitive)
    overrides: tuple[tuple[str, Any], ...] = ()  # BehaviourConfig fields other than the defaults
    #: stop early once an evaluation's sampled-action return reaches this: the expert level is then
    #: in the run, and the rest of the budget (HalfCheetah: hours) would buy nothing the datasets use.
    #: It sits a little above the expert threshold because ``ship`` re-measures on 20 fresh episodes.
    stop_sampled: float | None = None
    chunk: int = 10_000  # with ``stop_sampled``, how often (env steps) the curve is looked at

    def config(self, seed: int) -> BehaviourConfig:
        return BehaviourConfig(env_id=self.env_id, seed=seed, **dict(self.overrides))


SUITE: tuple[SuitePlan, ...] = (
    SuitePlan("Hopper-v5", 300_000, (0, 1, 2), stall_step=120_000, stall_return=1000.0),
    SuitePlan("HalfCheetah-v5", 600_000, (0, 1), stop_sampled=10_100.0),  # first reached at 285k (10245)
    # seed 0 sat at 3400-3650 sampled from 355k to 480k: the budget was raised from 600k to 1.2M
    SuitePlan("Walker2d-v5", 1_200_000, (0, 1), stall_step=300_000, stall_return=2500.0, stop_sampled=4_600.0),
)


def run_dir_for(root: Path, env_id: str, seed: int) -> Path:
    return Path(root) / f"{env_id}-seed{seed}"


def _stalled(run: BehaviourRun, plan: SuitePlan) -> bool:
    if plan.stall_step is None or run.progress.step < plan.stall_step:
        return False
    best = max((e["det_mean"] for e in run.progress.evals if e["step"] <= plan.stall_step), default=-math.inf)
    return best < plan.stall_return


def run_suite(root: Path = DEFAULT_RUNS_ROOT, plans: Sequence[SuitePlan] = SUITE,
              log: Callable[[str], None] | None = None, envs: Sequence[str] | None = None) -> None:
    """Train each environment in turn, resuming whatever is unfinished; rerunning it is always safe.

    ``envs`` restricts the suite to some environments, so that two cores can train two of them at
    once (each run directory is locked, so two processes never train the same run).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if envs is not None:
        unknown = sorted(set(envs) - {p.env_id for p in plans})
        if unknown:
            raise ConfigError(f"no suite plan for {unknown}; the suite has {[p.env_id for p in plans]}")
        plans = [p for p in plans if p.env_id in set(envs)]
    for plan in plans:
        for seed in plan.seeds:
            rd = run_dir_for(root, plan.env_id, seed)
            if (rd / "STALLED").exists():
                continue
            run = BehaviourRun.open(rd, plan.config(seed), log=log)
            if plan.stall_step is not None and run.progress.step < plan.stall_step:
                run.train(plan.stall_step)
            if _stalled(run, plan):
                run.close()
                best = max(e["det_mean"] for e in run.progress.evals)
                (rd / "STALLED").write_text(
                    f"best deterministic eval {best:.1f} < {plan.stall_return} by step {plan.stall_step}\n")
                run.log(f"seed {seed} stalled (best {best:.1f} < {plan.stall_return}); trying the next seed")
                continue
            train_to(run, plan.steps, stop_sampled=plan.stop_sampled, chunk=plan.chunk)
            (rd / "DONE").write_text(f"{run.progress.step}\n")
            run.close()
            break


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m modhub.behaviour.trainer", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_suite = sub.add_parser("suite", help="train Hopper, HalfCheetah, Walker2d in turn, resuming what is unfinished")
    p_suite.add_argument("--root", type=Path, default=DEFAULT_RUNS_ROOT)
    p_suite.add_argument("--env", action="append", default=None,
                         help="only this environment (repeatable); run one suite per core with different --env")
    p_train = sub.add_parser("train", help="train (or resume) one run")
    p_train.add_argument("--env", help="start or resume ROOT/ENV-seedSEED (or give --run-dir)")
    p_train.add_argument("--seed", type=int, default=0)
    p_train.add_argument("--run-dir", type=Path, help="resume this run (e.g. a fork) instead of --env/--seed")
    p_train.add_argument("--steps", type=int, required=True)
    p_train.add_argument("--stop-sampled", type=float, default=None,
                         help="stop once an evaluation's sampled-action return reaches this")
    p_train.add_argument("--root", type=Path, default=DEFAULT_RUNS_ROOT)
    p_train.add_argument("--preset", choices=sorted(PRESETS), default=None,
                         help="start from a named set of config fields (antgoal: Minari-like SAC for the goal ant); "
                              "--set overrides them; give the same ones to resume")
    p_train.add_argument("--set", dest="changes", action="append", default=[], metavar="FIELD=JSON",
                         help="a config field other than its default for a new --env run (e.g. eval_every=10000); "
                              "give the same ones to resume it; repeatable")
    p_fork = sub.add_parser("fork", help="continue a run's latest checkpoint in a new run with other hyperparameters")
    p_fork.add_argument("parent", type=Path)
    p_fork.add_argument("child", type=Path)
    p_fork.add_argument("--set", dest="changes", action="append", required=True, metavar="FIELD=JSON",
                        help='a changed config field, value as JSON (e.g. auto_alpha=true, actor_lr=3e-4); repeatable')
    p_plot = sub.add_parser("plot", help="write a return-curve PNG and CSV for runs")
    p_plot.add_argument("run_dirs", nargs="+", type=Path)
    p_plot.add_argument("--out", type=Path, required=True, help="PNG path; the CSVs are copied beside it")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.cmd == "suite":
        run_suite(args.root, envs=args.env)
    elif args.cmd == "train":
        if (args.env is None) == (args.run_dir is None):
            parser.error("train needs exactly one of --env and --run-dir")
        if args.run_dir is not None:
            if args.changes or args.preset:
                parser.error("--set and --preset only apply to --env runs "
                             "(a --run-dir run keeps its own config; fork it instead)")
            run = BehaviourRun.open(args.run_dir)
        else:
            changes = parse_changes(args.changes)
            unknown = sorted(set(changes) - set(BehaviourConfig.model_fields) | (set(changes) & {"env_id", "seed"}))
            if unknown:
                raise ConfigError(f"--set cannot set {unknown} (env and seed have their own options)")
            fields = dict(PRESETS[args.preset]) if args.preset else {}
            run = BehaviourRun.open(run_dir_for(args.root, args.env, args.seed),
                                    BehaviourConfig(env_id=args.env, seed=args.seed, **(fields | changes)))
        train_to(run, args.steps, stop_sampled=args.stop_sampled)
        run.close()
    elif args.cmd == "fork":
        fork_run(args.parent, args.child, parse_changes(args.changes)).close()
    else:
        runs = {d.name: d for d in args.run_dirs}
        plot_curve(runs, args.out, title=", ".join(runs))
        for name, d in runs.items():
            shutil.copyfile(d / "curve.csv", args.out.parent / f"{name}.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
