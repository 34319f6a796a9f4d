"""The vectorised rollout engine: N seeded episodes, optionally recorded as D4RL-style transitions.

Design (and why):

* ``gymnasium.vector.SyncVectorEnv``, not ``AsyncVectorEnv``: on two cores the async IPC costs more
  than a MuJoCo step (measured on this project's machine: 0.3-1.0 ms of IPC per vector step against
  0.04-0.25 ms per MuJoCo step; Hopper-v5 ran 7.5k steps/s synchronously, 3.5k with two async
  workers). What vectorising buys is one batched policy call per vector step.
* ``autoreset_mode=DISABLED`` and explicit masked resets. Gymnasium 1.x's default NEXT_STEP mode
  spends a step on each reset and SAME_STEP hides the true final observation in ``info``; neither
  can reset an episode with a seed of our choosing. Here the engine resets finished slots itself
  (``reset(seed=[...], options={"reset_mask": done})``), so the observation returned by the
  terminating ``step`` *is* the episode's true final observation, nothing is dropped or duplicated,
  and **episode i always starts from seed ``seed + i``**, whatever the number of environments.
  With a deterministic policy (or one that seeds its noise in ``on_episode_start``, see
  :mod:`modhub.eval.policy`) returns are therefore independent of ``num_envs``.
* Once all wanted episodes are running, the spare slots keep stepping on extra episodes whose
  results are discarded: SyncVectorEnv steps all slots, and this keeps the policy's batch shape
  fixed. The waste is at most ``num_envs - 1`` episodes at the tail.
* Recording appends one array per field per vector step (no per-environment Python work) and
  reorders into episode order at the end with one stable sort.
* Actions are clipped to the action bounds before stepping and recorded as clipped (the action the
  environment actually executed). Non-finite actions are an error, not silently clipped.
* A transition's ``terminal`` is the environment's ``terminated``; ``timeout`` is ``truncated and not
  terminated`` (a time limit is not a terminal, so a critic must still bootstrap through it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from modhub.errors import ConfigError, RolloutError, ShapeMismatch
from modhub.eval.envs import EnvSpec, import_gymnasium, make_env, resolve_env
from modhub.eval.policy import Policy


@dataclass(frozen=True)
class EpisodeStats:
    """Per-episode outcome of :func:`run_episodes`, in episode (= seed) order."""

    env: EnvSpec
    seeds: np.ndarray  # (E,) int64, seeds[i] == seed + i
    returns: np.ndarray  # (E,) float64, sum of the environment's float64 rewards
    lengths: np.ndarray  # (E,) int64
    terminated: np.ndarray  # (E,) bool: ended by termination (fell), not by the time limit
    env_steps: int  # all env steps taken, including discarded spare-slot steps
    wall_s: float

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.wall_s if self.wall_s > 0 else float("inf")


@dataclass(frozen=True)
class Transitions:
    """D4RL-style flat transitions, episodes concatenated in seed order.

    ``observations[t+1] == next_observations[t]`` inside an episode; at an episode end
    ``next_observations[t]`` is the true final observation and ``terminals[t] or timeouts[t]`` holds.
    If the target size cut the last episode short, its last transition has ``timeouts`` set and
    ``last_episode_cut`` is True. Observations, actions and rewards are float32 (D4RL's dtypes);
    ``episode_returns`` are float64 sums of the raw rewards. ``qpos``/``qvel`` (the MuJoCo state
    *before* each step, D4RL's ``infos/qpos``) are present when ``record_physics`` was asked for.
    """

    env: EnvSpec
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    episode_starts: np.ndarray  # (E,) int64 index of each episode's first transition
    episode_seeds: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    last_episode_cut: bool
    env_steps: int
    wall_s: float
    qpos: np.ndarray | None = None
    qvel: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.rewards.shape[0])


def _vector_env(env_id: str, num_envs: int, env_kwargs: dict[str, Any]) -> tuple[Any, EnvSpec]:
    import_gymnasium()  # MissingDependency with an install hint, before the bare import below
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    first = make_env(env_id, **env_kwargs)
    spec = EnvSpec.from_env(first, env_id, env_kwargs)
    fns = [lambda: first] + [lambda: make_env(env_id, **env_kwargs)] * (num_envs - 1)
    envs = SyncVectorEnv(fns, copy=False, autoreset_mode=AutoresetMode.DISABLED)
    return envs, spec


def _check_args(num_envs: int, seed: int) -> None:
    if num_envs < 1:
        raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
    if seed < 0:
        raise ConfigError(f"seed must be >= 0 (gymnasium seeds are non-negative), got {seed}")


class _Engine:
    """One vector env + policy; steps all slots and resets finished ones with the next episode seeds."""

    def __init__(self, policy: Policy, env_id: str, num_envs: int, seed: int, env_kwargs: dict[str, Any],
                 clip_actions: bool, record_physics: bool) -> None:
        self.policy = policy
        self.envs, self.spec = _vector_env(env_id, num_envs, env_kwargs)
        self.n = num_envs
        self.seed = seed
        self.low = np.asarray(self.spec.action_low, dtype=np.float32)
        self.high = np.asarray(self.spec.action_high, dtype=np.float32)
        self.clip = clip_actions
        self.hook = getattr(policy, "on_episode_start", None)
        self.slot_ep = np.arange(num_envs, dtype=np.int64)
        self.next_ep = num_envs
        self.ep_ret = np.zeros(num_envs, dtype=np.float64)
        self.ep_len = np.zeros(num_envs, dtype=np.int64)
        self.env_steps = 0
        self.datas = [e.unwrapped.data for e in self.envs.envs] if record_physics else None
        seeds = (seed + self.slot_ep).tolist()
        obs, _ = self.envs.reset(seed=seeds)
        self.obs = np.array(obs, dtype=np.float32)
        if self.hook is not None:
            self.hook(np.arange(num_envs), np.asarray(seeds, dtype=np.int64))

    def physics(self) -> tuple[np.ndarray, np.ndarray]:
        assert self.datas is not None
        return (np.array([d.qpos for d in self.datas], dtype=np.float32),
                np.array([d.qvel for d in self.datas], dtype=np.float32))

    def act(self) -> np.ndarray:
        raw = self.policy(self.obs)
        act = np.asarray(raw, dtype=np.float32)
        if act.shape != (self.n, self.spec.act_dim):
            raise ShapeMismatch(
                f"policy returned actions of shape {act.shape} for {self.n} observations; "
                f"expected ({self.n}, {self.spec.act_dim}) for {self.spec.env_id}"
            )
        finite = np.isfinite(act)
        if not finite.all():
            bad = np.flatnonzero(~finite.all(axis=1)).tolist()
            raise RolloutError(f"policy returned non-finite actions for batch rows {bad} in {self.spec.env_id}")
        if self.clip:  # minimum/maximum: np.clip's dispatch costs more than the clipping on (B, 3) arrays
            act = np.minimum(np.maximum(act, self.low), self.high)
        return act

    def step(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step all slots; return (next_obs, reward, terminated, truncated) of the step just taken."""
        nobs, rew, term, trunc, _ = self.envs.step(act)
        next_obs = np.array(nobs, dtype=np.float32)
        rew = np.asarray(rew, dtype=np.float64)
        term = np.asarray(term, dtype=bool)
        trunc = np.asarray(trunc, dtype=bool)
        self.env_steps += self.n
        self.ep_ret += rew
        self.ep_len += 1
        self.obs = next_obs
        return next_obs, rew, term, trunc

    def restart(self, done: np.ndarray) -> None:
        """Reset the finished slots with the next episode seeds (in episode order)."""
        slots = np.flatnonzero(done)
        new_eps = self.next_ep + np.arange(slots.size, dtype=np.int64)
        self.next_ep += slots.size
        self.slot_ep[slots] = new_eps
        self.ep_ret[slots] = 0.0
        self.ep_len[slots] = 0
        seeds: list[int | None] = [None] * self.n
        for s, e in zip(slots.tolist(), new_eps.tolist(), strict=True):
            seeds[s] = self.seed + e
        obs, _ = self.envs.reset(seed=seeds, options={"reset_mask": done.copy()})
        self.obs = np.array(obs, dtype=np.float32)
        if self.hook is not None:
            self.hook(slots, self.seed + new_eps)

    def close(self) -> None:
        self.envs.close()


def _progress(enabled: bool, total: int, what: str) -> Any:
    if not enabled:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    bar.start()
    bar.add_task(what, total=total)
    return bar


def run_episodes(
    policy: Policy,
    env_id: str | EnvSpec,
    episodes: int,
    *,
    seed: int = 0,
    num_envs: int = 8,
    env_kwargs: dict[str, Any] | None = None,
    clip_actions: bool = True,
    progress: bool = False,
) -> EpisodeStats:
    """Run episodes ``0..episodes-1`` (episode i from seed ``seed + i``) and return their outcomes.

    ``num_envs`` is capped at ``episodes``; it changes speed, never results (for a deterministic
    or episode-seeded policy). ``env_id`` may be an :class:`EnvSpec` (its kwargs are used).
    """
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    _check_args(num_envs, seed)
    n = min(num_envs, episodes)
    t0 = time.perf_counter()
    env_id, kwargs = resolve_env(env_id, env_kwargs)
    eng = _Engine(policy, env_id, n, seed, kwargs, clip_actions, record_physics=False)
    returns = np.zeros(episodes, dtype=np.float64)
    lengths = np.zeros(episodes, dtype=np.int64)
    terminated = np.zeros(episodes, dtype=bool)
    finished = 0
    bar = _progress(progress, episodes, f"{env_id} episodes")
    try:
        while finished < episodes:
            _, _, term, trunc = eng.step(eng.act())
            done = term | trunc
            if not done.any():
                continue
            slots = np.flatnonzero(done)
            eps = eng.slot_ep[slots]
            keep = eps < episodes
            returns[eps[keep]] = eng.ep_ret[slots[keep]]
            lengths[eps[keep]] = eng.ep_len[slots[keep]]
            terminated[eps[keep]] = term[slots[keep]]
            finished += int(keep.sum())
            if bar is not None:
                bar.update(bar.task_ids[0], completed=finished)
            if finished < episodes:
                eng.restart(done)
    finally:
        eng.close()
        if bar is not None:
            bar.stop()
    return EpisodeStats(
        env=eng.spec,
        seeds=seed + np.arange(episodes, dtype=np.int64),
        returns=returns,
        lengths=lengths,
        terminated=terminated,
        env_steps=eng.env_steps,
        wall_s=time.perf_counter() - t0,
    )


def collect_transitions(
    policy: Policy,
    env_id: str | EnvSpec,
    transitions: int,
    *,
    seed: int = 0,
    num_envs: int = 8,
    env_kwargs: dict[str, Any] | None = None,
    clip_actions: bool = True,
    record_physics: bool = False,
    progress: bool = False,
) -> Transitions:
    """Record exactly ``transitions`` transitions from episodes ``seed, seed+1, ...`` in order.

    The result is the concatenation of whole episodes 0..k-1 plus the first part of episode k,
    exactly as a single environment would produce it: independent of ``num_envs``.
    """
    if transitions < 1:
        raise ConfigError(f"transitions must be >= 1, got {transitions}")
    _check_args(num_envs, seed)
    t0 = time.perf_counter()
    env_id, kwargs = resolve_env(env_id, env_kwargs)
    eng = _Engine(policy, env_id, num_envs, seed, kwargs, clip_actions, record_physics)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "act", "rew", "nobs", "term", "tout", "ep")}
    if record_physics:
        rec["qpos"], rec["qvel"] = [], []
    fin_len: dict[int, int] = {}  # finished episode -> length
    prefix_ep, prefix_len = 0, 0  # episodes 0..prefix_ep-1 are finished and hold prefix_len steps
    bar = _progress(progress, transitions, f"{env_id} transitions")
    try:
        while True:
            if record_physics:
                qpos, qvel = eng.physics()
                rec["qpos"].append(qpos)
                rec["qvel"].append(qvel)
            obs = eng.obs
            act = eng.act()
            ep = eng.slot_ep.copy()
            nobs, rew, term, trunc = eng.step(act)
            rec["obs"].append(obs)
            rec["act"].append(act)
            rec["rew"].append(rew)
            rec["nobs"].append(nobs)
            rec["term"].append(term)
            rec["tout"].append(trunc & ~term)
            rec["ep"].append(ep)
            done = term | trunc
            any_done = bool(done.any())
            if any_done:
                for s in np.flatnonzero(done).tolist():
                    fin_len[int(ep[s])] = int(eng.ep_len[s])
            while prefix_ep in fin_len:
                prefix_len += fin_len.pop(prefix_ep)
                prefix_ep += 1
            running = np.flatnonzero(eng.slot_ep == prefix_ep)
            current = int(eng.ep_len[running[0]]) if running.size and not done[running[0]] else 0
            if bar is not None and (any_done or len(rec["ep"]) % 256 == 0):
                bar.update(bar.task_ids[0], completed=min(prefix_len + current, transitions))
            if prefix_len + current >= transitions or prefix_len >= transitions:
                break
            if any_done:
                eng.restart(done)
    finally:
        eng.close()
        if bar is not None:
            bar.stop()
    return _assemble(rec, eng, transitions, seed, time.perf_counter() - t0)


def _assemble(rec: dict[str, list[np.ndarray]], eng: _Engine, target: int, seed: int, wall_s: float) -> Transitions:
    """Flatten step-major records, keep the episodes needed, order them by episode, cut at ``target``."""
    ep = np.concatenate(rec["ep"])
    # A stable sort by episode id keeps time order inside each episode (records are step-major).
    # Episodes 0..k-1 are complete and episode k has at least the missing steps, so the first
    # ``target`` rows are exactly what a single environment would have recorded.
    order = np.argsort(ep, kind="stable")[:target]

    def take(key: str, dtype: Any) -> np.ndarray:
        return np.concatenate(rec[key]).astype(dtype, copy=False)[order]

    rew64 = take("rew", np.float64)
    terminals = take("term", bool)
    timeouts = take("tout", bool)
    ep_sorted = ep[order]
    cut = not (terminals[-1] or timeouts[-1])
    if cut:
        timeouts[-1] = True
    starts = np.flatnonzero(np.r_[True, ep_sorted[1:] != ep_sorted[:-1]])
    lengths = np.diff(np.r_[starts, ep_sorted.size])
    returns = np.add.reduceat(rew64, starts)
    # guard the invariants the docstring promises; a failure here is a bug, not a user error
    assert np.array_equal(ep_sorted[starts], np.arange(starts.size)), "episodes must be contiguous from 0"
    return Transitions(
        env=eng.spec,
        observations=take("obs", np.float32),
        actions=take("act", np.float32),
        rewards=rew64.astype(np.float32),
        next_observations=take("nobs", np.float32),
        terminals=terminals,
        timeouts=timeouts,
        episode_starts=starts.astype(np.int64),
        episode_seeds=seed + np.arange(starts.size, dtype=np.int64),
        episode_returns=returns,
        episode_lengths=lengths.astype(np.int64),
        last_episode_cut=cut,
        env_steps=eng.env_steps,
        wall_s=wall_s,
        qpos=take("qpos", np.float32) if "qpos" in rec else None,
        qvel=take("qvel", np.float32) if "qvel" in rec else None,
    )
