"""D4RL's AntMaze datasets, remade here: a goal-reaching SAC ant driven through the maze by a planner.

The recipe of D4RL (and of Minari's re-creation), on gymnasium-robotics' v5 mazes:

1. a goal-reaching ant policy, trained online in an open arena on random relative targets
   (:mod:`modhub.eval.antgoal`, ``python -m modhub.behaviour.trainer train --env ModhubAntGoal-v1
   --preset antgoal``),
   shipped as ``modhub/assets/behaviour/antgoal.safetensors`` with its recipe ``antgoal.json``
   (``python -m modhub.behaviour.antmaze ship RUN_DIR``);
2. a waypoint planner (:class:`~modhub.eval.antmaze.WaypointController`, Q-iteration on the cell
   graph) gives it the next target point each step; its deterministic action plus Gaussian noise
   σ = 0.2, clipped to [-1, 1], is what the ant does (D4RL's ``--noisy`` collection);
3. the data-collection env keeps the goal when it is reached (``continuing_task=True,
   reset_target=False``); each episode runs to the time limit (700 / 1000 steps). Starts and
   goals per episode: ``umaze`` D4RL's fixed start and goal cells; ``diverse`` a random start and a
   random other goal cell, anywhere in the maze; ``play`` a random pair from the hand-picked
   :data:`~modhub.data.domains.PLAY_PAIRS`;
4. rewards are sparse (1 while the torso is within v5's 0.45 m of the goal, else 0) and
   ``terminals`` are set where the reward is 1, as D4RL's relabelled v2 files store them
   (``timeouts`` at each episode's last step).

The observation is modhub's AntMaze frame (:mod:`modhub.data.domains`); the dataset's environment is
the maze's evaluation id (``D4RLAntMaze_*-v5``), where policies trained on it are scored. What
differs from D4RL's v2 files is listed in the dataset's ``metadata.differences_from_d4rl_v2``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modhub.behaviour.collect import ASSETS_DIR, BENCH_DIR, RECIPE_FORMAT, _remake_commands, load_recipe
from modhub.behaviour.sac import TanhGaussianActor, load_actor
from modhub.behaviour.trainer import (
    CHECKPOINT_DIR,
    CHECKPOINTS,
    BehaviourConfig,
    derived_seed,
    library_versions,
    save_figure,
    snapshot_steps,
)
from modhub.config import file_sha256, latest_checkpoint
from modhub.data.dataset import OfflineDataset
from modhub.data.domains import (
    ANTMAZE_TASKS,
    EVAL_GOAL_CELL,
    PLAY_PAIRS,
    START_CELL,
    V5_GOAL_RADIUS,
    AntMazeTask,
    cell_to_xy,
    open_cells,
)
from modhub.errors import ArtifactCorrupt, ConfigError, InvalidRef, NotFound
from modhub.eval.antgoal import ANT_GOAL_ID, ANT_GOAL_VERSIONS
from modhub.eval.antmaze import (
    MazePlanner,
    WaypointController,
    collection_kwargs,
    make_collection_env,
    policy_observation,
)
from modhub.eval.envs import env_spec

FAMILY = "antgoal"  # the recipe file and asset prefix of the goal-reaching policy
POLICY_LEVEL = "goal-reaching"
ACTION_NOISE = 0.2
DEFAULT_SIZE = 1_000_000
TRAIN_COMMAND = (f"OMP_NUM_THREADS=1 python -m modhub.behaviour.trainer train --env {ANT_GOAL_ID} --seed 0 "
                 "--steps 5000000 --preset antgoal")
_EPISODE_STREAM, _SCHEDULE_STREAM, _NOISE_STREAM = 21, 22, 23

#: What a dataset made here keeps or changes from D4RL's antmaze-*-v2 files (D4RL's generation and relabelling
#: scripts against gymnasium-robotics 1.4.2's AntMaze_*-v5 code)
DIFFERENCES_FROM_D4RL_V2: dict[str, str] = {
    "observation": "kept: D4RL's 29-vector qpos[:15]++qvel[:14], but in v5 coordinates (origin at the maze centre, "
                   "rows along -y): a D4RL state maps here by a reflection y->-y plus a shift "
                   "(modhub.data.domains.d4rl_to_v5)",
    "goal_radius": "changed: rewards and terminals use v5's 0.45 m (D4RL relabelled at 0.5 m)",
    "reward": "kept: sparse, 1 inside the goal radius of the maze's evaluation goal (its cell centre) else 0, "
              "relabelled for every schedule as D4RL's relabel script did with env.target_goal (it relabelled each "
              "row from its observation; here from the next observation, as v5's reward); IQL's r-1 is an "
              "algorithm setting, not the data's",
    "commanded_goal": "kept: umaze drives the ant to the evaluation goal itself; diverse and play command their "
                      "own goals (v5's ±1 m jitter), which earn no reward unless they pass the evaluation goal",
    "terminals": "kept: True where the reward is 1 (D4RL v2's relabelled files); timeouts at each episode's last step",
    "episodes": "changed: 700/1000-step episodes end with a timeout row (D4RL's generator wrote 1001 rows, no "
                "timeouts column in v0)",
    "start_goal_noise": "changed: collection keeps v5's jitter of up to ±1 m per axis for starts and commanded goals "
                        "(D4RL: start ±0.1); the evaluation env narrows start and goal to ±0.1 m (D4RL: goal exact)",
    "simulator": "changed: MuJoCo 4.0.1 via gymnasium-robotics 1.4.2 (D4RL: mujoco-py, MuJoCo 2.0)",
    "behaviour_policy": "changed: modhub's own goal-reaching SAC ant (modhub.eval.antgoal), not D4RL's",
}


def parse_name(name: str) -> AntMazeTask:
    task = ANTMAZE_TASKS.get(name)
    if task is None:
        raise InvalidRef(f"unknown AntMaze dataset {name!r}; expected one of: {', '.join(ANTMAZE_TASKS)}")
    return task


def missing_policy_message(name: str) -> str:
    """The one-line error of ``data make antmaze-*`` before the goal-reaching policy ships."""
    return (f"{name} is made by driving modhub's goal-reaching ant policy through the maze, and that policy is not "
            f"shipped yet (modhub/assets/behaviour/{FAMILY}.json is missing): train it with `{TRAIN_COMMAND}` "
            f"(CPU-hours), ship it with `python -m modhub.behaviour.antmaze ship RUN_DIR`, or import D4RL's "
            f"{name}-v2.hdf5 / Minari's D4RL/antmaze/{name.removeprefix('antmaze-')}-v1 with `modhub data import`")


def goal_policy(assets_dir: Path | None = None) -> tuple[TanhGaussianActor, dict[str, Any]]:
    """The shipped goal-reaching actor and its recipe entry (sha256 checked), or :class:`NotFound`.

    The entry gains ``train_env_id``, the recipe's goal-ant version, which must be one modhub registers.
    """
    root = Path(assets_dir or ASSETS_DIR)
    if not (root / f"{FAMILY}.json").exists():
        raise NotFound(missing_policy_message("antmaze-*"))
    recipe = load_recipe(FAMILY, root)
    entry = recipe.get("policies", {}).get(POLICY_LEVEL)
    if entry is None:
        raise NotFound(f"{root / (FAMILY + '.json')} ships no {POLICY_LEVEL!r} policy")
    path = root / entry["file"]
    if not path.is_file():
        raise NotFound(f"shipped policy file {path} is missing")
    if file_sha256(path) != entry["sha256"]:
        raise ArtifactCorrupt(f"{path}: sha256 differs from the one recorded in {FAMILY}.json")
    env_id = recipe.get("env_id")
    if env_id not in ANT_GOAL_VERSIONS:
        raise ArtifactCorrupt(f"{root / (FAMILY + '.json')}: its policy was trained on {env_id!r}, not on a goal-ant "
                              f"version modhub knows ({', '.join(ANT_GOAL_VERSIONS)})")
    return load_actor(path), entry | {"train_env_id": env_id}


#: 2: rewards relabelled to the evaluation goal, umaze driven to it exactly (1: rewards of each episode's own goal)
RECIPE_VERSION = 2


def eval_goal_xy(maze: str) -> np.ndarray:
    """The evaluation goal the data's rewards are relabelled to: the centre of D4RL's goal cell (v5 frame)."""
    return cell_to_xy(maze, EVAL_GOAL_CELL[maze])


def relabel_rewards(next_observations: np.ndarray, maze: str) -> np.ndarray:
    """Sparse rewards of the evaluation goal: 1 where the torso ends the step within v5's goal radius of it.

    Why: D4RL relabelled every AntMaze file to its evaluation target (``env.target_goal``), so that
    a diverse or play dataset, whose episodes chase goals of their own, still rewards the one goal
    that is scored.
    """
    dist: np.ndarray = np.linalg.norm(next_observations[:, :2] - eval_goal_xy(maze), axis=1)
    return (dist <= V5_GOAL_RADIUS).astype(np.float32)


# ---- episodes ------------------------------------------------------------------------------------


def episode_cells(task: AntMazeTask, rng: np.random.Generator) -> tuple[tuple[int, int], tuple[int, int]]:
    """(start cell, goal cell) of one collection episode under the task's schedule."""
    if task.schedule == "fixed":
        return START_CELL, EVAL_GOAL_CELL[task.maze]
    if task.schedule == "play":
        pairs = PLAY_PAIRS[task.maze]
        return pairs[int(rng.integers(len(pairs)))]
    cells = open_cells(task.maze)
    i, j = rng.choice(len(cells), size=2, replace=False)
    return cells[int(i)], cells[int(j)]


@dataclass
class Episode:
    observations: np.ndarray
    actions: np.ndarray
    next_observations: np.ndarray  # the data's rewards are relabelled from these (relabel_rewards)
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    goal_xy: np.ndarray

    @property
    def reached(self) -> bool:
        """Whether the ant came within the goal radius of the goal it was driven to (its own episode goal)."""
        return bool((np.linalg.norm(self.next_observations[:, :2] - self.goal_xy, axis=1) <= V5_GOAL_RADIUS).any())


def run_episode(actor: TanhGaussianActor, env: Any, planner: MazePlanner, task: AntMazeTask, seed: int, *,
                noise: float = ACTION_NOISE, max_steps: int | None = None,
                cells: tuple[tuple[int, int], tuple[int, int]] | None = None) -> Episode:
    """One planner-driven episode in a collection env, seeded by ``seed`` (reset, cells, jitter, noise)."""
    sched_rng = np.random.default_rng((seed, _SCHEDULE_STREAM))
    noise_rng = np.random.default_rng((seed, _NOISE_STREAM))
    start, goal = cells if cells is not None else episode_cells(task, sched_rng)
    obs, _ = env.reset(seed=seed, options={"reset_cell": np.array(start), "goal_cell": np.array(goal)})
    # the fixed schedule drives to the evaluation goal itself (v5 jitters the env's own goal by up to 1 m)
    goal_xy = eval_goal_xy(task.maze) if task.schedule == "fixed" else env.unwrapped.goal.copy()
    ctrl = WaypointController(planner, goal_xy, sched_rng)
    rows: dict[str, list[np.ndarray]] = {"o": [], "a": [], "n": []}
    limit = max_steps or task.max_episode_steps
    for _ in range(limit):
        target = ctrl.target(obs[:2])
        with torch.no_grad():
            x = torch.as_tensor(policy_observation(obs, target), dtype=torch.float32)
            act = actor.deterministic(x).numpy().astype(np.float64)
        if noise > 0:
            act = act + noise * noise_rng.standard_normal(act.shape)
        act = np.clip(act, -1.0, 1.0).astype(np.float32)
        next_obs, _, term, trunc, _ = env.step(act)
        rows["o"].append(obs)
        rows["a"].append(act)
        rows["n"].append(next_obs)
        obs = next_obs
        if term or trunc:
            break
    return Episode(np.asarray(rows["o"], np.float32), np.asarray(rows["a"], np.float32),
                   np.asarray(rows["n"], np.float32), start, goal, goal_xy)


def make_dataset(name: str, size: int | None = None, seed: int = 0, *, assets_dir: Path | None = None,
                 actor: TanhGaussianActor | None = None, noise: float = ACTION_NOISE,
                 progress: bool = False) -> OfflineDataset:
    """Make ``antmaze-*`` (1M transitions by default) with the shipped goal-reaching policy.

    ``actor`` replaces the shipped policy (tests, or a policy not shipped yet); the metadata then
    says so. Episode ``k`` is seeded by ``derived_seed(seed, k)``: the data is reproducible from
    ``(name, size, seed)`` and the policy.
    """
    task = parse_name(name)
    size = DEFAULT_SIZE if size is None else size
    if size < 1:
        raise ConfigError(f"size must be a positive number of transitions, got {size}")
    if actor is None:
        actor, entry = goal_policy(assets_dir)
        identity: dict[str, Any] = {"kind": "sac-actor", "name": f"{FAMILY}-{POLICY_LEVEL}-behaviour",
                                    "file": entry["file"], "sha256": entry["sha256"],
                                    "train_env_id": entry["train_env_id"],
                                    "train_env_kwargs": ANT_GOAL_VERSIONS[entry["train_env_id"]],
                                    "train_seed": entry["run"]["train"]["seed"], "train_run": entry["run"]["run"],
                                    "train_step": entry["step"], "actions": f"deterministic + N(0, {noise}^2), clipped",
                                    "measured_returns": entry.get("measured")}
    else:
        identity = {"kind": "given-actor", "actions": f"deterministic + N(0, {noise}^2), clipped"}
    env = make_collection_env(task.maze)
    planner = MazePlanner(task.maze)
    parts: list[Episode] = []
    total, k = 0, 0
    while total < size:
        ep = run_episode(actor, env, planner, task, derived_seed(seed, _EPISODE_STREAM, k), noise=noise)
        parts.append(ep)
        total += len(ep.actions)
        k += 1
        if progress and k % 50 == 0:
            print(f"{name}: {total}/{size} transitions, {k} episodes", flush=True)
    env.close()
    n_last = len(parts[-1].actions) - (total - size)
    timeouts = [np.zeros(len(p.actions), np.bool_) for p in parts]
    for t in timeouts[:-1]:
        t[-1] = True
    cut = n_last < len(parts[-1].actions)
    if not cut:
        timeouts[-1][-1] = True
    obs, act, nxt = (np.concatenate([getattr(p, f) for p in parts])[:size]
                     for f in ("observations", "actions", "next_observations"))
    rewards = [relabel_rewards(p.next_observations, task.maze) for p in parts]
    rew = np.concatenate(rewards)[:size]
    term = rew > 0
    tmo = np.concatenate(timeouts)[:size] & ~term
    reached = [p.reached for p in parts]
    meta = {
        "name": name, "recipe": "d4rl-antmaze", "seed": seed, "size": size, "domain": "antmaze", "maze": task.maze,
        "schedule": task.schedule, "env": env_spec(task.eval_env_id).model_dump(mode="json"),
        "collection_env": collection_kwargs(task.maze), "action_noise": noise, "goal_radius": V5_GOAL_RADIUS,
        "behaviour_policy": identity, "behaviour_family": FAMILY, "versions": library_versions(),
        "episodes": len(parts), "last_episode_cut": cut, "recipe_version": RECIPE_VERSION,
        "goal_reached_rate": float(np.mean(reached)), "episode_reached": reached,
        "eval_goal_xy": [round(float(x), 4) for x in eval_goal_xy(task.maze)],
        "eval_goal_episode_rate": float(np.mean([bool(r.any()) for r in rewards])),
        "episode_cells": [[list(p.start_cell), list(p.goal_cell)] for p in parts],
        "episode_goals": [[round(float(x), 4) for x in p.goal_xy] for p in parts],
        "differences_from_d4rl_v2": DIFFERENCES_FROM_D4RL_V2,
    }
    return OfflineDataset(observations=obs, actions=act, rewards=rew, next_observations=nxt, terminals=term,
                          timeouts=tmo, env_id=task.eval_env_id, metadata=meta)


# ---- measuring and shipping the goal-reaching policy ----------------------------------------------


def success_rate(actor: TanhGaussianActor, maze: str, episodes: int, seed: int = 0, *,
                 noise: float = ACTION_NOISE) -> float:
    """Share of planner-driven episodes from D4RL's start that reach D4RL's evaluation goal."""
    task = AntMazeTask(f"eval-{maze}", maze, "fixed")
    env = make_collection_env(maze)
    planner = MazePlanner(maze)
    hits = [run_episode(actor, env, planner, task, derived_seed(seed, 31, i), noise=noise).reached
            for i in range(episodes)]
    env.close()
    return float(np.mean(hits))


def ship(run_dir: str | Path, *, step: int | None = None, tries: int = 4, episodes: int = 10,
         mazes: Sequence[str] = ("umaze", "medium"), assets_dir: str | Path | None = None,
         bench_dir: str | Path | None = None, log: Any = print) -> dict[str, Any]:
    """Measure the last ``tries`` snapshots (or ``step``) by maze success with noise σ 0.2; ship the best.

    Writes ``antgoal.safetensors`` and ``antgoal.json`` (recipe: remake commands, config, versions,
    measured success per maze) into the assets and the run's curve CSV into ``bench/behaviour/``.
    """
    run_dir = Path(run_dir)
    cfg = BehaviourConfig.model_validate_json((run_dir / "config.json").read_text())
    if cfg.env_id not in ANT_GOAL_VERSIONS:  # an older version's run still ships, and says which it is
        raise ConfigError(f"{run_dir} trained {cfg.env_id}, not the goal-reaching ant ({ANT_GOAL_ID}; "
                          f"known versions: {', '.join(ANT_GOAL_VERSIONS)})")
    ckpt = latest_checkpoint(run_dir / CHECKPOINT_DIR, CHECKPOINTS)
    if ckpt is None:
        raise NotFound(f"{run_dir} has no checkpoint")
    state = json.loads((ckpt / "state.json").read_text())
    snaps = {s: p for s, p in snapshot_steps(run_dir) if s <= int(state["step"])}
    if not snaps:
        raise NotFound(f"{run_dir} has no snapshot at or before its last checkpoint")
    candidates = [step] if step is not None else sorted(snaps)[-tries:]
    best: tuple[float, int, dict[str, float]] | None = None
    for s in candidates:
        if s not in snaps:
            raise NotFound(f"{run_dir} has no snapshot of step {s}")
        actor = load_actor(snaps[s])
        rates = {m: success_rate(actor, m, episodes) for m in mazes}
        log(f"step {s}: success with noise {ACTION_NOISE}: {rates}")
        score = float(np.mean(list(rates.values())))
        if best is None or score > best[0]:
            best = (score, s, rates)
    assert best is not None
    _, chosen, rates = best
    assets, bench = Path(assets_dir or ASSETS_DIR), Path(bench_dir or BENCH_DIR)
    assets.mkdir(parents=True, exist_ok=True)
    dest = assets / f"{FAMILY}.safetensors"
    load_actor(snaps[chosen]).save(dest, {"env_id": cfg.env_id, "seed": str(cfg.seed), "step": str(chosen),
                                         "level": POLICY_LEVEL, "family": FAMILY})
    steps = _remake_commands(cfg, run_dir, int(state["step"]))
    steps.append(f"python -m modhub.behaviour.antmaze ship {run_dir} --step {chosen} --episodes {episodes}")
    run = {"run": run_dir.name, "command": "  &&  ".join(steps),
           "train": cfg.model_dump(mode="json") | {"steps_trained": state["step"], "episodes": state["episode"],
                                                  "updates": state["timing"]["updates"],
                                                  "wall_s": state["timing"]["wall_s"]},
           "sac": json.loads((run_dir / "sac_config.json").read_text()), "versions": state["versions"]}
    recipe = {"format": RECIPE_FORMAT, "env_id": cfg.env_id, "env_kwargs": ANT_GOAL_VERSIONS[cfg.env_id], **run,
              "policies": {POLICY_LEVEL: {"file": dest.name, "sha256": file_sha256(dest), "step": chosen,
                                          "measured": {"success_rate": rates, "episodes": episodes,
                                                       "action_noise": ACTION_NOISE}, "run": run}}}
    (assets / f"{FAMILY}.json").write_text(json.dumps(recipe, indent=2, sort_keys=True) + "\n")
    bench.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run_dir / "curve.csv", bench / f"{run_dir.name}.csv")
    log(f"shipped {dest.name} (step {chosen}, success {rates})")
    return recipe


def episode_bounds(ds: OfflineDataset) -> tuple[np.ndarray, np.ndarray]:
    """First and last row of every collection episode.

    An episode ends where the next row does not start from this row's next observation (or at a
    timeout): the timeout flag alone misses episodes whose last row is at the goal, since D4RL's
    layout stores such a row as a terminal, not a timeout.
    """
    jump = np.any(ds.observations[1:] != ds.next_observations[:-1], axis=1)
    ends = np.flatnonzero(np.r_[jump | ds.timeouts[:-1], True])
    return np.r_[0, ends[:-1] + 1], ends


def plot_trajectories(ds: OfflineDataset, out_png: str | Path, *, max_episodes: int = 60) -> Path:
    """The torso's path of up to ``max_episodes`` episodes over the maze's walls, goals marked; a PNG.

    Green: episodes that reached their goal, red: the others; the title gives the dataset's
    goal-reaching rate. Why: a rate alone does not show whether the ant follows the corridors.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Rectangle
    except ImportError as exc:
        from modhub.errors import MissingDependency

        raise MissingDependency("plotting needs matplotlib: pip install 'modhub[plot]'") from exc
    from modhub.data.domains import MAZE_SCALE, cell_to_xy, maze_grid

    maze = str(ds.metadata["maze"])
    grid = maze_grid(maze)
    fig, ax = plt.subplots(figsize=(0.6 * grid.shape[1] + 1, 0.6 * grid.shape[0] + 1))
    for (i, j), wall in np.ndenumerate(grid):
        if wall:
            x, y = cell_to_xy(maze, (i, j))
            ax.add_patch(Rectangle((x - MAZE_SCALE / 2, y - MAZE_SCALE / 2), MAZE_SCALE, MAZE_SCALE,
                                   color="0.35"))
    starts, ends = episode_bounds(ds)
    goals = ds.metadata.get("episode_goals") or []
    own = ds.metadata.get("episode_reached")  # the goal each episode was driven to (rewards: the evaluation goal's)
    for k, (a, b) in enumerate(zip(starts[:max_episodes], ends[:max_episodes], strict=False)):
        xy = ds.observations[a: b + 1, :2]
        hit = bool(own[k]) if isinstance(own, list) and k < len(own) else bool(ds.rewards[a: b + 1].max() > 0)
        ax.plot(xy[:, 0], xy[:, 1], lw=0.6, alpha=0.7, color="tab:green" if hit else "tab:red")
        if k < len(goals):
            ax.plot(*goals[k], marker="*", ms=7, color="gold", mec="k", mew=0.4)
    ax.set_aspect("equal")
    ax.set_xlim(-grid.shape[1] * MAZE_SCALE / 2, grid.shape[1] * MAZE_SCALE / 2)
    ax.set_ylim(-grid.shape[0] * MAZE_SCALE / 2, grid.shape[0] * MAZE_SCALE / 2)
    rate = ds.metadata.get("goal_reached_rate")
    ax.set_title(f"{ds.metadata.get('name')}\ngoal reached in {100 * float(rate or 0):.0f}% of "
                 f"{ds.metadata.get('episodes')} episodes (first {min(max_episodes, len(starts))} drawn)",
                 fontsize=9)  # two lines: umaze's figure is narrow
    return save_figure(fig, out_png)


def picture(ds: OfflineDataset, out_png: str | Path, **extra: Any) -> dict[str, Any]:
    """:func:`plot_trajectories` plus its numbers in a ``.json`` twin beside the PNG; returns those numbers.

    ``extra`` (the hub ref and digest, when the data came from a hub) goes into the twin, so that a
    committed picture names the exact data it shows.
    """
    png = plot_trajectories(ds, out_png)
    summary = {"name": ds.metadata.get("name"), "size": len(ds), "episodes": ds.metadata.get("episodes"),
               "goal_reached_rate": ds.metadata.get("goal_reached_rate"), "png": png.name, **extra}
    png.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m modhub.behaviour.antmaze", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_ship = sub.add_parser("ship", help="measure the run's last snapshots in the mazes and ship the best")
    p_ship.add_argument("run_dir", type=Path)
    p_ship.add_argument("--step", type=int, default=None)
    p_ship.add_argument("--tries", type=int, default=4)
    p_ship.add_argument("--episodes", type=int, default=10)
    p_rate = sub.add_parser("success", help="planner-driven success rate of one snapshot per maze")
    p_rate.add_argument("actor", type=Path)
    p_rate.add_argument("--episodes", type=int, default=10)
    p_rate.add_argument("--maze", action="append", default=None)
    p_make = sub.add_parser("make", help="make a dataset with the shipped policy; write its trajectory PNG "
                                         "and goal-reaching rate (the hub's `data make` registers it)")
    p_make.add_argument("name", choices=sorted(ANTMAZE_TASKS))
    p_make.add_argument("--size", type=int, default=None)
    p_make.add_argument("--seed", type=int, default=0)
    p_make.add_argument("--png", type=Path, default=None, help="default: bench/behaviour/NAME.png")
    args = parser.parse_args(argv)
    if args.cmd == "ship":
        ship(args.run_dir, step=args.step, tries=args.tries, episodes=args.episodes)
    elif args.cmd == "make":
        ds = make_dataset(args.name, args.size, args.seed, progress=True)
        print(json.dumps(picture(ds, args.png or BENCH_DIR / f"{args.name}.png")))
    else:
        actor = load_actor(args.actor)
        for maze in args.maze or ["umaze", "medium", "large"]:
            print(maze, success_rate(actor, maze, args.episodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
