"""D4RL's dataset recipes, rebuilt on gymnasium's MuJoCo v5 tasks from the shipped behaviour policies.

The 15 names follow D4RL: ``{hopper,halfcheetah,walker2d}-{random,medium,medium-replay,expert,medium-expert}``.
How each level is made (D4RL's own recipe, from its ``scripts/generation/mujoco/`` collect, convert-buffer and
stitch scripts):

- ``random``: uniform random actions in the action bounds.
- ``medium``: the first SAC snapshot whose *sampled-action* return reaches about a third of expert
  (bands below), rolled out with sampled actions (D4RL sampled ``distr.sample()``, not the mean).
- ``expert``: a late snapshot of the same run, rolled out with sampled actions.
- ``medium-replay``: the SAC replay buffer up to the medium snapshot, exactly as training filled it.
- ``medium-expert``: ``medium`` (truncated at its last complete episode) followed by ``expert``.

Only policy rollouts happen on a user's machine: the actors ship in ``modhub/assets/behaviour/``
(~280 KB each) with a JSON recipe per environment saying how they were made. Medium-replay is
not a rollout of one policy; rather than committing the buffer (tens of MB) the repo ships only
its *actions* and episode lengths: every training episode was reset with a seed derived from the
run seed and the episode index (:func:`modhub.behaviour.trainer.episode_seed`) and MuJoCo is
deterministic, so replaying the actions re-derives observations, rewards and episode ends exactly.
The recipe stores the digest of the original buffer, and a replay that does not reproduce it
(another MuJoCo build) is an error, not a silently different dataset.

Seeds: episode ``i`` of a level's dataset is reset with seed ``base + i``, where ``base`` is derived
from ``(seed, level)``, and its action noise comes from a generator seeded by that episode seed.
``medium-expert`` reuses the ``medium`` and ``expert`` bases, so its two parts are byte-identical
to the standalone datasets of the same seed. A dataset is reproducible bit-for-bit from
``(name, size, seed, num_envs)``: ``num_envs`` (default 8, recorded in the metadata) matters at the
last bit because a batched matrix product rounds differently for different batch sizes (~1e-7,
measured), and MuJoCo amplifies any difference over an episode. The statistics do not depend on it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modhub.behaviour.sac import TanhGaussianActor, load_actor, read_actor_metadata
from modhub.behaviour.trainer import (
    CHECKPOINT_DIR,
    CHECKPOINTS,
    BehaviourConfig,
    ReplayBuffer,
    derived_seed,
    episode_seed,
    library_versions,
    load_curve,
    plot_curve,
    snapshot_path,
    snapshot_steps,
)
from modhub.config import file_sha256, latest_checkpoint
from modhub.data.dataset import OfflineDataset, concat
from modhub.errors import ArtifactCorrupt, ConfigError, InvalidRef, NotFound
from modhub.eval.envs import EnvSpec, env_spec, make_env
from modhub.eval.policy import RandomPolicy, TorchPolicy
from modhub.eval.rollout import collect_transitions, run_episodes

FAMILIES: dict[str, str] = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
LEVELS: tuple[str, ...] = ("random", "medium", "medium-replay", "expert", "medium-expert")
DATASET_NAMES: tuple[str, ...] = tuple(f"{f}-{lv}" for f in FAMILIES for lv in LEVELS)
#: Sampled-action return bands for "medium" (D4RL's medium data average ~1400 / 4800 / 3300).
MEDIUM_BANDS: dict[str, tuple[float, float]] = {
    "hopper": (1000.0, 2000.0), "halfcheetah": (4000.0, 5500.0), "walker2d": (2500.0, 3800.0),
}
#: Minimum sampled-action return for "expert" (D4RL's expert data average ~3500 / 10600 / 4900).
EXPERT_MIN: dict[str, float] = {"hopper": 3000.0, "halfcheetah": 10000.0, "walker2d": 4300.0}
DEFAULT_SIZE = 1_000_000
#: the locomotion recipe has not changed since data were first made (``Hub.made_dataset`` checks it)
RECIPE_VERSION = 1
RECIPE_FORMAT = "modhub.behaviour.recipe/1"
REPLAY_FORMAT = "modhub.behaviour.replay-actions/1"
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets" / "behaviour"
BENCH_DIR = Path(__file__).resolve().parent.parent.parent / "bench" / "behaviour"

_LEVEL_STREAM = {"random": 11, "medium": 12, "expert": 14}
_NOISE_STREAM = 0x5AC
_SHIP_EVAL_STREAM = 77


def parse_name(name: str) -> tuple[str, str]:
    """``"hopper-medium-replay"`` -> ``("hopper", "medium-replay")``; anything else is an :class:`InvalidRef`."""
    family, _, level = name.partition("-")
    if family not in FAMILIES or level not in LEVELS:
        raise InvalidRef(f"unknown dataset name {name!r}; expected one of: {', '.join(DATASET_NAMES)}")
    return family, level


def level_seed_base(seed: int, level: str) -> int:
    """Reset seed of episode 0 of a level's dataset (episode i uses base + i)."""
    if seed < 0:
        raise ConfigError(f"seed must be >= 0, got {seed}")
    return derived_seed(seed, _LEVEL_STREAM[level])


# ---- policies ------------------------------------------------------------------------------------


class SampledActorPolicy:
    """A SAC actor with *sampled* actions, its noise drawn from one generator per episode.

    An :class:`~modhub.eval.policy.EpisodeAwarePolicy`: episode seeds arrive through
    ``on_episode_start``, so the episodes do not depend on how many vector environments run them.
    """

    def __init__(self, actor: TanhGaussianActor) -> None:
        self.actor = actor.eval()
        self.act_dim = actor.config.act_dim
        self._rngs: list[np.random.Generator] = []

    def on_episode_start(self, slots: np.ndarray, seeds: np.ndarray) -> None:
        need = int(np.max(slots)) + 1 if len(slots) else 0
        while len(self._rngs) < need:
            self._rngs.append(np.random.default_rng())
        for slot, s in zip(slots.tolist(), seeds.tolist(), strict=True):
            self._rngs[slot] = np.random.default_rng((int(s), _NOISE_STREAM))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if len(self._rngs) < obs.shape[0]:
            raise ConfigError("SampledActorPolicy needs on_episode_start before the first call (run it through "
                              "modhub.eval.rollout, which calls it)")
        noise = np.stack([self._rngs[i].standard_normal(self.act_dim) for i in range(obs.shape[0])])
        return self.actor.act_with_noise(obs, noise.astype(np.float32))


def _actor_policy(actor: TanhGaussianActor, deterministic: bool) -> Any:
    return TorchPolicy(actor.deterministic) if deterministic else SampledActorPolicy(actor)


# ---- recipes -------------------------------------------------------------------------------------


def load_recipe(family: str, assets_dir: Path | None = None) -> dict[str, Any]:
    """The JSON recipe of ``family``'s shipped behaviour policies (how they were made, measured returns)."""
    path = Path(assets_dir or ASSETS_DIR) / f"{family}.json"
    if not path.exists():
        raise NotFound(f"no behaviour policies are shipped for {family!r} yet ({path} is missing); train them with "
                       "`python -m modhub.behaviour.trainer suite` and ship with `python -m modhub.behaviour.collect "
                       f"ship {family}`")
    recipe: dict[str, Any] = json.loads(path.read_text())
    if recipe.get("format") != RECIPE_FORMAT:
        raise ArtifactCorrupt(f"{path}: unknown recipe format {recipe.get('format')!r}")
    return recipe


def behaviour_actor(
    family: str, level: str, assets_dir: Path | None = None
) -> tuple[TanhGaussianActor, dict[str, Any]]:
    """The shipped actor for ``level`` ("medium" or "expert"), checked against its recipe's sha256."""
    recipe = load_recipe(family, assets_dir)
    entry = recipe.get("policies", {}).get(level)
    if entry is None:
        raise NotFound(f"the {family} recipe has no {level!r} policy yet (levels shipped: "
                       f"{sorted(recipe.get('policies', {}))})")
    path = Path(assets_dir or ASSETS_DIR) / entry["file"]
    if not path.exists():
        raise NotFound(f"shipped policy file {path} is missing")
    if file_sha256(path) != entry["sha256"]:
        raise ArtifactCorrupt(f"{path}: sha256 differs from the one recorded in {family}.json")
    return load_actor(path), entry


def _policy_identity(family: str, level: str, entry: dict[str, Any], recipe: dict[str, Any]) -> dict[str, Any]:
    return {
        "kind": "sac-actor", "name": f"{family}-{level}-behaviour", "file": entry["file"], "sha256": entry["sha256"],
        "train_env_id": recipe["env_id"], "train_seed": entry.get("run", recipe)["train"]["seed"],
        "train_run": entry.get("run", {}).get("run"), "train_step": entry["step"],
        "actions": "sampled", "measured_returns": entry.get("returns"),
    }


def _base_metadata(name: str, spec: EnvSpec, seed: int) -> dict[str, Any]:
    return {
        "name": name, "recipe": "d4rl", "env": spec.model_dump(mode="json"), "seed": seed,
        "versions": library_versions(),
    }


def _with_stats(ds: OfflineDataset) -> OfflineDataset:
    """Record size and return statistics in the metadata (computed from the data itself)."""
    stats = ds.return_stats()
    return ds.replace(metadata=dict(ds.metadata) | {"size": len(ds), "return_stats": stats})


def _rollout_level(family: str, level: str, size: int, seed: int, num_envs: int, progress: bool,
                   assets_dir: Path | None) -> OfflineDataset:
    env_id = FAMILIES[family]
    base = level_seed_base(seed, level)
    if level == "random":
        spec = env_spec(env_id)
        policy: Any = RandomPolicy(spec.action_low, spec.action_high)
        behaviour = {"kind": "uniform-random", "name": "uniform-random",
                     "actions": "uniform in the action bounds (numpy, one generator per episode)"}
    else:
        actor, entry = behaviour_actor(family, level, assets_dir)
        policy = SampledActorPolicy(actor)
        behaviour = _policy_identity(family, level, entry, load_recipe(family, assets_dir))
    tr = collect_transitions(policy, env_id, size, seed=base, num_envs=num_envs, progress=progress)
    meta = _base_metadata(f"{family}-{level}", tr.env, seed) | {
        "level": level, "behaviour_policy": behaviour, "episode_seed_base": base, "num_envs": num_envs,
        "rollout_wall_s": tr.wall_s,
    }
    return _with_stats(tr.dataset.replace(metadata=meta))


def make_dataset(name: str, size: int | None = None, seed: int = 0, *, num_envs: int = 8, progress: bool = False,
                 assets_dir: str | Path | None = None) -> OfflineDataset:
    """Make one of the 15 D4RL-style datasets from the shipped behaviour policies (rollouts only).

    ``size``: transitions; default 1M like D4RL (medium-expert: 1M + 1M; medium-replay: whatever the
    buffer held up to the medium snapshot). For ``medium-expert`` a given size is split in half
    (the medium half then loses its cut-off last episode, as in D4RL); for ``medium-replay`` it keeps
    the most recent whole episodes of the buffer, at most ``size`` transitions. ``num_envs`` only
    changes speed.
    """
    family, level = parse_name(name)
    if size is not None and size < 1:
        raise ConfigError(f"size must be a positive number of transitions, got {size}")
    assets = Path(assets_dir) if assets_dir is not None else None
    if level in ("random", "medium", "expert"):
        return _rollout_level(family, level, size or DEFAULT_SIZE, seed, num_envs, progress, assets)
    if level == "medium-expert":
        if size is not None and size < 2:
            raise ConfigError("medium-expert needs size >= 2 (half medium, half expert)")
        n_med = size // 2 if size else DEFAULT_SIZE
        n_exp = size - size // 2 if size else DEFAULT_SIZE
        med = _rollout_level(family, "medium", n_med, seed, num_envs, progress, assets)
        exp = _rollout_level(family, "expert", n_exp, seed, num_envs, progress, assets)
        spec = EnvSpec.model_validate(med.metadata["env"])
        meta = _base_metadata(name, spec, seed) | {
            "level": level,
            "behaviour_policy": {"kind": "mixture", "parts": [med.metadata["behaviour_policy"],
                                                              exp.metadata["behaviour_policy"]]},
            "parts": [{"name": d.metadata["name"], "episode_seed_base": d.metadata["episode_seed_base"],
                       "size": len(d)} for d in (med, exp)],
        }
        return _with_stats(concat([med, exp], truncate_incomplete=True, metadata=meta))
    return _medium_replay(family, size, seed, assets)


# ---- medium-replay: re-derived from shipped actions ----------------------------------------------


def replay_actions(env_id: str, train_seed: int, actions: np.ndarray, lengths: np.ndarray, *,
                   first_episode: int = 0) -> dict[str, np.ndarray]:
    """Re-step a training run's episodes with their recorded actions; returns D4RL-style arrays.

    Episode ``first_episode + k`` is reset with the training run's own seed for it and fed its
    ``lengths[k]`` actions. Every episode but the last must end (terminate or time out) exactly at
    its recorded length, otherwise the physics differs from the run's and :class:`ArtifactCorrupt`
    says so; the last one may be cut (its final transition is then marked a timeout).
    """
    env = make_env(env_id)
    n = int(lengths.sum())
    if actions.shape[0] != n:
        raise ArtifactCorrupt(f"replay: {actions.shape[0]} actions for episodes totalling {n} steps")
    obs_dim = env.observation_space.shape[0]
    out = {
        "observations": np.zeros((n, obs_dim), np.float32), "actions": np.ascontiguousarray(actions, np.float32),
        "rewards": np.zeros(n, np.float32), "next_observations": np.zeros((n, obs_dim), np.float32),
        "terminals": np.zeros(n, np.bool_), "timeouts": np.zeros(n, np.bool_),
    }
    i = 0
    try:
        for k, length in enumerate(lengths.tolist()):
            obs, _ = env.reset(seed=episode_seed(train_seed, first_episode + k))
            obs = obs.astype(np.float32)
            last = k == len(lengths) - 1
            for t in range(length):
                nobs, rew, term, trunc, _ = env.step(out["actions"][i])
                nobs = nobs.astype(np.float32)
                out["observations"][i], out["next_observations"][i], out["rewards"][i] = obs, nobs, float(rew)
                out["terminals"][i], out["timeouts"][i] = bool(term), bool(trunc and not term)
                ended = bool(term or trunc)
                i += 1
                obs = nobs
                if ended != (t == length - 1) and not (last and not ended):
                    raise ArtifactCorrupt(
                        f"replaying {env_id} episode {first_episode + k}: the environment "
                        f"{'ended' if ended else 'did not end'} at step {t + 1} of a recorded {length}; the physics "
                        f"differs from the training run's (recorded versions in the recipe; now {library_versions()})")
            if last and not (out["terminals"][i - 1] or out["timeouts"][i - 1]):
                out["timeouts"][i - 1] = True  # the buffer was cut here: a truncation, not a terminal
    finally:
        env.close()
    return out


def _medium_replay(family: str, size: int | None, seed: int, assets_dir: Path | None) -> OfflineDataset:
    recipe = load_recipe(family, assets_dir)
    entry = recipe.get("medium_replay")
    if entry is None:
        raise NotFound(f"the {family} recipe has no medium-replay actions yet")
    path = Path(assets_dir or ASSETS_DIR) / entry["file"]
    if not path.exists() or file_sha256(path) != entry["sha256"]:
        raise ArtifactCorrupt(f"{path}: missing, or its sha256 differs from the one recorded in {family}.json")
    with np.load(path, allow_pickle=False) as z:
        if str(z["format"]) != REPLAY_FORMAT:
            raise ArtifactCorrupt(f"{path}: unknown format {z['format']!r}")
        actions, lengths = z["actions"], z["episode_lengths"].astype(np.int64)
    first = 0
    if size is not None and size < int(lengths.sum()):
        # keep the most recent whole episodes that fit in `size` (the ones closest to the medium policy)
        from_end = np.cumsum(lengths[::-1])
        keep = int(np.searchsorted(from_end, size, side="right"))
        if keep == 0:
            raise ConfigError(f"size {size} is shorter than the last episode ({int(lengths[-1])} steps) of "
                              f"{family}-medium-replay")
        first = len(lengths) - keep
        actions = actions[int(lengths[:first].sum()):]
        lengths = lengths[first:]
    arrays = replay_actions(recipe["env_id"], int(recipe["train"]["seed"]), actions, lengths, first_episode=first)
    spec = env_spec(recipe["env_id"])
    meta = _base_metadata(f"{family}-medium-replay", spec, seed) | {
        "level": "medium-replay",
        "behaviour_policy": {
            "kind": "sac-replay-buffer", "name": f"{family}-medium-replay-behaviour",
            "train_env_id": recipe["env_id"], "train_seed": recipe["train"]["seed"],
            "up_to_step": entry["transitions"], "medium_policy": _policy_identity(
                family, "medium", recipe["policies"]["medium"], recipe),
            "actions_file": entry["file"], "actions_sha256": entry["sha256"],
        },
        "first_episode": first,
        "note": "seed is unused: medium-replay is the training buffer itself, the same for every seed",
    }
    ds = _with_stats(OfflineDataset(**arrays, env_id=recipe["env_id"], metadata=meta))
    if first == 0 and ds.digest() != entry["digest"]:
        raise ArtifactCorrupt(f"{family}-medium-replay: the replayed data hash to {ds.digest()}, the training buffer "
                              f"to {entry['digest']}: this MuJoCo/gymnasium build simulates differently "
                              f"(recorded {recipe['versions']}, now {library_versions()})")
    return ds


def buffer_dataset(run_dir: Path, upto: int) -> tuple[OfflineDataset, np.ndarray]:
    """The first ``upto`` transitions of a run's replay buffer as a dataset, plus its episode lengths.

    Read from the run's latest checkpoint (which must be at or past ``upto``).
    """
    cfg = BehaviourConfig.model_validate_json((Path(run_dir) / "config.json").read_text())
    ckpt = latest_checkpoint(Path(run_dir) / CHECKPOINT_DIR, CHECKPOINTS)
    if ckpt is None:
        raise NotFound(f"{run_dir} has no checkpoint yet")
    buf = ReplayBuffer.load(ckpt / "replay.npz", cfg.buffer_capacity)
    if buf.total != buf.size or buf.size < upto:
        raise ConfigError(f"{ckpt}: buffer holds {buf.size} of {buf.total} transitions, cannot give the first {upto}")
    data = buf.ordered()
    term, trunc = data["terminated"][:upto].copy(), data["truncated"][:upto].copy()
    timeouts = trunc & ~term
    if not (term[-1] or timeouts[-1]):
        timeouts[-1] = True
    ends = np.flatnonzero(term | timeouts)
    lengths = np.diff(np.r_[-1, ends]).astype(np.int64)
    ds = OfflineDataset(observations=data["obs"][:upto], actions=data["act"][:upto], rewards=data["rew"][:upto],
                        next_observations=data["next_obs"][:upto], terminals=term, timeouts=timeouts,
                        env_id=cfg.env_id)
    return ds, lengths


# ---- choosing and shipping snapshots -------------------------------------------------------------


@dataclass(frozen=True)
class Measured:
    step: int
    sampled_mean: float
    sampled_std: float
    deterministic_mean: float
    deterministic_std: float
    episodes: int

    def as_json(self) -> dict[str, Any]:
        return {"sampled": {"mean": self.sampled_mean, "std": self.sampled_std, "episodes": self.episodes},
                "deterministic": {"mean": self.deterministic_mean, "std": self.deterministic_std,
                                  "episodes": self.episodes}}


def measure_snapshot(path: Path, env_id: str, episodes: int, *, num_envs: int = 8) -> Measured:
    """Fresh returns of a snapshot with sampled and deterministic actions (seeds apart from any dataset's)."""
    actor = load_actor(path)
    base = derived_seed(0, _SHIP_EVAL_STREAM)
    res = {}
    for det in (False, True):
        with torch.inference_mode():
            st = run_episodes(_actor_policy(actor, det), env_id, episodes, seed=base, num_envs=num_envs)
        res[det] = (float(st.returns.mean()), float(st.returns.std()))
    step = int(read_actor_metadata(path).get("step", -1))
    return Measured(step, res[False][0], res[False][1], res[True][0], res[True][1], episodes)


def measure_run(run_dir: Path, *, from_step: int = 0, episodes: int = 20, out: Path | None = None,
                log: Any = print) -> dict[str, dict[str, Any]]:
    """Every snapshot at or after ``from_step`` measured as :func:`measure_snapshot` does (step -> returns).

    Why: the 5-episode curve is too noisy to tell 4200 from 4300; this is how a run is watched for
    the expert threshold before shipping. With ``out``, results accumulate in that JSON file and a
    snapshot measured before is not measured again (each takes ~10 s on one core for Walker2d).
    """
    run_dir = Path(run_dir)
    env_id = _env_id(run_dir)
    done: dict[str, dict[str, Any]] = json.loads(out.read_text()) if out is not None and out.exists() else {}
    for step, path in snapshot_steps(run_dir):
        if step < from_step or str(step) in done:
            continue
        m = measure_snapshot(path, env_id, episodes)
        done[str(step)] = m.as_json()
        log(f"step {step}: sampled {m.sampled_mean:.1f} ± {m.sampled_std:.1f}, "
            f"deterministic {m.deterministic_mean:.1f} ± {m.deterministic_std:.1f} ({episodes} episodes)")
        if out is not None:
            out.write_text(json.dumps(dict(sorted(done.items(), key=lambda kv: int(kv[0]))), indent=1) + "\n")
    return done


def choose_medium(run_dir: Path, band: tuple[float, float], *, episodes: int = 20, tries: int = 6,
                  log: Any = print) -> tuple[Path, Measured]:
    """The first snapshot whose sampled-action return falls in ``band``, confirmed on ``episodes`` fresh episodes."""
    lo, hi = band
    cands = [int(r["step"]) for r in load_curve(run_dir) if lo <= r["sampled_mean"] <= hi]
    for step in cands[:tries]:
        path = _snapshot(run_dir, step)
        m = measure_snapshot(path, _env_id(run_dir), episodes)
        log(f"medium candidate step {step}: sampled {m.sampled_mean:.1f} ± {m.sampled_std:.1f}, "
            f"deterministic {m.deterministic_mean:.1f}")
        if lo <= m.sampled_mean <= hi:
            return path, m
    raise NotFound(f"{run_dir}: no snapshot's sampled-action return is confirmed in {band} "
                   f"(curve candidates: {cands[:tries]})")


def choose_expert(run_dir: Path, minimum: float, *, episodes: int = 20, tries: int = 4, late_fraction: float = 0.5,
                  measured: Mapping[str, Mapping[str, Any]] | None = None, log: Any = print) -> tuple[Path, Measured]:
    """Among late snapshots, the best-measured (sampled actions) one at or above ``minimum``.

    "Late" = the last ``late_fraction`` of the run's steps. SAC's sampled-action return keeps
    swinging after the deterministic one has plateaued (Hopper: 3100-3200 at 145-155k, 1100-2500 at
    175-205k with deterministic ~3200 throughout), so the final snapshot is not always an expert
    *with sampled actions*; the ``tries`` best late snapshots are measured afresh on ``episodes``
    episodes and the best is kept. They are ranked by the 5-episode curve, or, for the steps in
    ``measured`` (what :func:`measure_run` wrote), by that measurement: near a threshold the curve
    cannot rank them (Walker2d: a 4325 on the curve measured 4199 on 20 episodes).
    """
    curve = load_curve(run_dir)
    last = max(int(r["step"]) for r in curve)
    known = measured or {}

    def estimate(step: int, curve_mean: float) -> float:
        return float(known[str(step)]["sampled"]["mean"]) if str(step) in known else curve_mean

    late = sorted((estimate(int(r["step"]), r["sampled_mean"]), int(r["step"])) for r in curve
                  if r["step"] >= (1 - late_fraction) * last)
    best: tuple[Path, Measured] | None = None
    for _, step in late[::-1][:tries]:
        path = _snapshot(run_dir, step)
        m = measure_snapshot(path, _env_id(run_dir), episodes)
        log(f"expert candidate step {step}: sampled {m.sampled_mean:.1f} ± {m.sampled_std:.1f}, "
            f"deterministic {m.deterministic_mean:.1f}")
        if best is None or m.sampled_mean > best[1].sampled_mean:
            best = (path, m)
    if best is None or best[1].sampled_mean < minimum:
        got = f"{best[1].sampled_mean:.1f}" if best else "none"
        raise NotFound(f"{run_dir}: no late snapshot reaches a sampled return of {minimum} (best {got}); train longer")
    return best


def _env_id(run_dir: Path) -> str:
    return BehaviourConfig.model_validate_json((Path(run_dir) / "config.json").read_text()).env_id


def _snapshot(run_dir: Path, step: int) -> Path:
    path = snapshot_path(run_dir, step)
    if not path.exists():
        raise NotFound(f"snapshot {path} is missing")
    return path


def _save_if_changed(actor: TanhGaussianActor, dest: Path, meta: dict[str, str]) -> None:
    """Write ``dest`` unless it already holds these weights and metadata.

    safetensors writes its metadata map in no fixed order, so saving equal content twice can give
    different bytes; keeping the existing file keeps the shipped sha256 (and git) stable on a re-ship.
    """
    if dest.exists():
        try:
            old, old_meta = load_actor(dest), read_actor_metadata(dest)
        except (ArtifactCorrupt, NotFound):
            old, old_meta = None, {}
        new_meta = {"format": old_meta.get("format"), "actor_config": actor.config.model_dump_json()} | meta
        if old is not None and old_meta == new_meta and old.config == actor.config:
            new_sd, old_sd = actor.state_dict(), old.state_dict()
            if all(torch.equal(new_sd[k], old_sd[k]) for k in new_sd):
                return
    actor.save(dest, meta)


def ship(family: str, run_dir: str | Path, *, levels: Sequence[str] = ("medium", "expert"),
         assets_dir: str | Path | None = None, bench_dir: str | Path | None = None,
         medium_band: tuple[float, float] | None = None, expert_min: float | None = None,
         episodes: int = 20, extra_runs: Sequence[str | Path] = (), measured: Path | None = None,
         log: Any = print) -> dict[str, Any]:
    """Choose the medium/expert snapshots of a finished run, copy them into the assets with a recipe.

    Also writes the medium-replay action file (when "medium" is shipped) and the return curve (CSV +
    PNG) into ``bench_dir``. ``extra_runs`` (e.g. a stalled seed) are plotted beside it and recorded.
    ``measured`` is a :func:`measure_run` JSON file of this run that ranks the expert candidates.
    """
    if family not in FAMILIES:
        raise InvalidRef(f"unknown family {family!r}; expected one of {sorted(FAMILIES)}")
    unknown = sorted(set(levels) - {"medium", "expert"})
    if unknown:
        raise ConfigError(f"only medium and expert are shipped policies, not {unknown}")
    run_dir = Path(run_dir)
    assets = Path(assets_dir or ASSETS_DIR)
    bench = Path(bench_dir or BENCH_DIR)
    assets.mkdir(parents=True, exist_ok=True)
    cfg = BehaviourConfig.model_validate_json((run_dir / "config.json").read_text())
    if cfg.env_id != FAMILIES[family]:
        raise ConfigError(f"{run_dir} trained {cfg.env_id}, not {FAMILIES[family]}")
    ckpt = latest_checkpoint(run_dir / CHECKPOINT_DIR, CHECKPOINTS)
    if ckpt is None:
        raise NotFound(f"{run_dir} has no checkpoint")
    state = json.loads((ckpt / "state.json").read_text())
    try:
        recipe = load_recipe(family, assets)
    except NotFound:
        recipe = {"policies": {}}
    if measured is not None and not measured.exists():
        raise NotFound(f"measured returns {measured} do not exist (write them with `collect measure --out`)")
    known = json.loads(measured.read_text()) if measured is not None else {}
    made = _run_provenance(family, run_dir, cfg, state, levels, measured, min(map(int, known), default=0), episodes)
    recipe |= {
        "format": RECIPE_FORMAT, "env_id": cfg.env_id,
        "selection": {"medium_band_sampled": list(medium_band or MEDIUM_BANDS[family]),
                      "expert_min_sampled": expert_min if expert_min is not None else EXPERT_MIN[family],
                      "episodes_measured": episodes},
        "other_runs": sorted(set(recipe.get("other_runs", [])) | {str(Path(r).name) for r in extra_runs}),
    }
    if "medium" in levels or "train" not in recipe:
        # the top level describes the run of the medium policy and the medium-replay buffer;
        # each policy entry also names its own run (an expert may come from a longer or forked one)
        recipe |= made
    # choose every level before writing any, so that a level that cannot be shipped leaves the assets as they were
    chosen: dict[str, tuple[Path, Measured]] = {}
    for level in levels:
        if level == "medium":
            chosen[level] = choose_medium(run_dir, medium_band or MEDIUM_BANDS[family], episodes=episodes, log=log)
        else:
            chosen[level] = choose_expert(run_dir, expert_min if expert_min is not None else EXPERT_MIN[family],
                                          episodes=episodes, measured=known, log=log)
        if chosen[level][1].step > state["step"]:
            # a stopped run can hold snapshots past its last checkpoint; the recorded remake command trains
            # to the checkpoint's step, so it would not reach this snapshot
            raise ConfigError(f"{run_dir}: the chosen {level} snapshot (step {chosen[level][1].step}) is newer than "
                              f"the run's last checkpoint (step {state['step']}); resume the run past it first")
    for level, (path, m) in chosen.items():
        dest = assets / f"{family}-{level}.safetensors"
        _save_if_changed(load_actor(path), dest, {"env_id": cfg.env_id, "seed": str(cfg.seed), "step": str(m.step),
                                                  "level": level, "family": family})
        recipe["policies"][level] = {"file": dest.name, "sha256": file_sha256(dest), "step": m.step,
                                     "returns": m.as_json(), "run": made}
        log(f"shipped {dest.name} (step {m.step}, sampled {m.sampled_mean:.1f})")
        if level == "medium":
            ds, lengths = buffer_dataset(run_dir, m.step)
            act_path = assets / f"{family}-medium-replay.npz"
            with open(act_path, "wb") as f:
                np.savez_compressed(f, format=np.array(REPLAY_FORMAT), actions=ds.actions, episode_lengths=lengths)
            recipe["medium_replay"] = {"file": act_path.name, "sha256": file_sha256(act_path),
                                       "transitions": len(ds), "episodes": len(lengths), "digest": ds.digest(),
                                       "return_stats": ds.return_stats()}
            log(f"shipped {act_path.name} ({act_path.stat().st_size / 2**20:.2f} MB, {len(ds)} transitions)")
    recipe_path = assets / f"{family}.json"
    recipe_path.write_text(json.dumps(recipe, indent=2, sort_keys=True) + "\n")
    bench.mkdir(parents=True, exist_ok=True)
    runs = {run_dir.name: run_dir} | {Path(r).name: Path(r) for r in extra_runs}
    plot_curve(runs, bench / f"{cfg.env_id}.png", title=f"SAC on {cfg.env_id}: evaluation return",
               band=tuple(recipe["selection"]["medium_band_sampled"]),
               expert_min=recipe["selection"]["expert_min_sampled"])
    for name, rd in runs.items():
        shutil.copyfile(rd / "curve.csv", bench / f"{name}.csv")
    return recipe


def _run_provenance(family: str, run_dir: Path, cfg: BehaviourConfig, state: dict[str, Any],
                    levels: Sequence[str], measured: Path | None, measured_from: int, episodes: int) -> dict[str, Any]:
    """How the run in ``run_dir`` was made: the commands that remake it, its config, cost and library versions."""
    steps = _remake_commands(cfg, run_dir, int(state["step"]))
    ship_cmd = f"python -m modhub.behaviour.collect ship {family} {run_dir} --levels {','.join(levels)}"
    if measured is not None:
        steps.append(f"python -m modhub.behaviour.collect measure {run_dir} --from-step {measured_from} "
                     f"--episodes {episodes} --out {measured}")
        ship_cmd += f" --measured {measured}"
    steps.append(ship_cmd)
    return {
        "run": run_dir.name,
        "command": "  &&  ".join(steps),
        "train": cfg.model_dump(mode="json") | {"steps_trained": state["step"], "episodes": state["episode"],
                                               "updates": state["timing"]["updates"],
                                               "wall_s": state["timing"]["wall_s"]},
        "sac": json.loads((run_dir / "sac_config.json").read_text()),
        "versions": state["versions"],
    }


def _remake_commands(cfg: BehaviourConfig, run_dir: Path, steps: int) -> list[str]:
    """The commands that remake ``run_dir`` at ``steps``: its ancestors' first (forks of forks included)."""
    behaviour = "python -m modhub.behaviour.trainer"
    if cfg.parent is None:
        default = BehaviourConfig(env_id=cfg.env_id, seed=cfg.seed).model_dump(mode="json")
        # compact JSON: a value must stay one shell word (hidden=[32,32])
        sets = "".join(f" --set {k}={json.dumps(v, separators=(',', ':'))}"
                       for k, v in sorted(cfg.model_dump(mode="json").items()) if v != default[k])
        return [f"{behaviour} train --env {cfg.env_id} --seed {cfg.seed} --steps {steps}{sets}"]
    parent_dir = run_dir.parent / cfg.parent.run
    mine, theirs = cfg.model_dump(mode="json", exclude={"parent"}), cfg.parent.config.model_dump(mode="json")
    changed = " ".join(f"--set {k}={json.dumps(v, separators=(',', ':'))}" for k, v in sorted(mine.items())
                       if v != theirs[k])
    return [*_remake_commands(cfg.parent.config, parent_dir, cfg.parent.step),
            f"{behaviour} fork {parent_dir} {run_dir} {changed}",
            f"{behaviour} train --run-dir {run_dir} --steps {steps}"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m modhub.behaviour.collect")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_ship = sub.add_parser("ship", help="choose medium/expert snapshots of a run and write them into the assets")
    p_ship.add_argument("family", choices=sorted(FAMILIES))
    p_ship.add_argument("run_dir", type=Path)
    p_ship.add_argument("--levels", default="medium,expert")
    p_ship.add_argument("--extra-run", action="append", default=[], type=Path)
    p_ship.add_argument("--measured", type=Path, help="`measure --out` JSON of this run: ranks the expert candidates")
    p_measure = sub.add_parser("measure", help="re-measure a run's snapshots on fresh episodes (what ship would see)")
    p_measure.add_argument("run_dir", type=Path)
    p_measure.add_argument("--from-step", type=int, default=0)
    p_measure.add_argument("--episodes", type=int, default=20)
    p_measure.add_argument("--out", type=Path, help="JSON file; snapshots already in it are not measured again")
    p_make = sub.add_parser("make", help="make a dataset and save it as .npz (the hub's `data make` registers it)")
    p_make.add_argument("name", choices=DATASET_NAMES)
    p_make.add_argument("--size", type=int)
    p_make.add_argument("--seed", type=int, default=0)
    p_make.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.cmd == "ship":
        ship(args.family, args.run_dir, levels=args.levels.split(","), extra_runs=args.extra_run,
             measured=args.measured)
    elif args.cmd == "measure":
        measure_run(args.run_dir, from_step=args.from_step, episodes=args.episodes, out=args.out)
    else:
        ds = make_dataset(args.name, args.size, args.seed, progress=True)
        with open(args.out, "wb") as f:
            # mypy matches the ** dict against savez's allow_pickle: bool too; its keys are the array names
            np.savez(f, **ds.arrays())  # type: ignore[arg-type]
        print(json.dumps(ds.metadata["return_stats"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
