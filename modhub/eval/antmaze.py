"""AntMaze environments in modhub's frame, and the waypoint planner that drives an ant through them.

Environments (gymnasium-robotics 1.4.2, ``AntMaze_*-v5``), all with the 29-vector observation of
:mod:`modhub.data.domains` and ``include_cfrc_ext_in_observation=False``:

- evaluation, registered as ``D4RLAntMaze_{UMaze,Medium,Large}-v5`` (:data:`~modhub.data.domains.EVAL_ENV`):
  D4RL's start cell and evaluation goal cell, the episode ends when the torso is within v5's
  0.45 m of the goal (``continuing_task=False``; D4RL: 0.5 m), reward 1 on that step, time limit
  700 / 1000 / 1000. The return of an episode is therefore its success (0 or 1);
- collection (:func:`make_collection_env`): ``continuing_task=True, reset_target=False``, as
  D4RL's and Minari's datasets were made: the goal stays put for the whole episode and reaching
  it does not end it; start and goal cells are chosen per episode (``reset(options=...)``).

v5 adds uniform noise of ±1 m (``position_noise_range`` 0.25 × the 4 m cell) to the start and the
goal. The evaluation env narrows it to ±0.1 m (:data:`EVAL_POSITION_NOISE`), D4RL's start noise,
which keeps the goal within 0.1 m of D4RL's exact one: the 29-vector does not hold the goal, so a
policy learned from data cannot find a goal moved by up to 1 m, and v5's default would cap its
success (the shipped ant aimed at the goal cell's centre reached a ±1 m goal in 6 of 12 umaze
episodes and a ±0.1 m one in 10 of 12: ``bench/behaviour/antmaze_goal_noise.py``). The collection
env keeps v5's noise (it spreads starts and commanded goals); the data's rewards are relabelled to
the evaluation goal, as D4RL's relabel script does (:mod:`modhub.behaviour.antmaze`).

The planner (:class:`MazePlanner`) is Q-iteration on the
maze's cell graph (4-connected free cells, reward 1 for entering the goal cell, γ 0.99), the
method of D4RL's and Minari's AntMaze generation scripts; :class:`WaypointController` turns its
plan into a target point for a goal-reaching policy: the next cell's centre (jittered by up to
0.1 m per waypoint, as Minari's script does), switched when the torso comes within 0.45 m of it,
and the goal itself once the ant is in the goal cell.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from modhub.data.domains import (
    COLLECTION_ENV,
    EVAL_ENV,
    MAX_EPISODE_STEPS,
    cell_to_xy,
    eval_maze_map,
    flatten_antmaze_obs,
    maze_grid,
    xy_to_cell,
)
from modhub.errors import ConfigError

_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
#: evaluation start/goal noise as v5's ``position_noise_range`` (× the 4 m cell): ±0.1 m (module docstring)
EVAL_POSITION_NOISE = 0.025


def _make_raw(maze: str, **kwargs: Any) -> Any:
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    kwargs.setdefault("include_cfrc_ext_in_observation", False)
    return gym.make(COLLECTION_ENV[maze], disable_env_checker=True, **kwargs).unwrapped


def _frame_wrapper(env: Any) -> Any:
    import gymnasium as gym

    class D4RLFrame(gym.ObservationWrapper):
        """Dict observation -> the 29-vector ``achieved_goal ++ observation`` (the goal stays in ``goal``)."""

        def __init__(self, inner: Any) -> None:
            super().__init__(inner)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(29,), dtype=np.float64)

        def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
            return flatten_antmaze_obs(observation["achieved_goal"], observation["observation"])

        @property
        def goal(self) -> np.ndarray:
            # the unwrapped env is gymnasium-robotics' (untyped) AntMazeEnv, which sets goal on reset
            return np.asarray(self.env.unwrapped.goal, dtype=np.float64).copy()  # type: ignore[attr-defined]

    return D4RLFrame(env)


def make_eval_env(maze: str, render_mode: str | None = None) -> Any:
    """Entry point of ``D4RLAntMaze_*-v5`` (the registry adds the time limit)."""
    raw = _make_raw(maze, maze_map=eval_maze_map(maze), continuing_task=False, render_mode=render_mode)
    raw.position_noise_range = EVAL_POSITION_NOISE  # AntMaze-v5 does not take it as an argument; reset reads it
    return _frame_wrapper(raw)


def make_collection_env(maze: str) -> Any:
    """A data-collection env (continuing task, goal kept when reached), time-limited, in the 29-vector frame."""
    import gymnasium as gym

    raw = _make_raw(maze, maze_map=eval_maze_map(maze), continuing_task=True, reset_target=False)
    return gym.wrappers.TimeLimit(_frame_wrapper(raw), MAX_EPISODE_STEPS[maze])


def collection_kwargs(maze: str) -> dict[str, Any]:
    """What :func:`make_collection_env` passes to gymnasium-robotics (recorded in a made dataset)."""
    return {"env_id": COLLECTION_ENV[maze], "maze_map": eval_maze_map(maze), "continuing_task": True,
            "reset_target": False, "include_cfrc_ext_in_observation": False,
            "max_episode_steps": MAX_EPISODE_STEPS[maze]}


def register_antmaze_envs(gym: Any) -> None:
    """Register the evaluation ids once (idempotent)."""
    for maze, env_id in EVAL_ENV.items():
        if env_id not in gym.envs.registry:
            gym.register(id=env_id, entry_point="modhub.eval.antmaze:make_eval_env",
                         kwargs={"maze": maze}, max_episode_steps=MAX_EPISODE_STEPS[maze])


# ---- planning --------------------------------------------------------------------------------------


class MazePlanner:
    """Shortest paths over a maze's free cells by Q-value iteration, one table per goal cell (cached)."""

    def __init__(self, maze: str, *, gamma: float = 0.99) -> None:
        self.maze = maze
        self.grid = maze_grid(maze)
        self.gamma = gamma
        rows, cols = self.grid.shape
        n = rows * cols
        # next state of each (state, move); a move into a wall or off the map stays put
        nxt = np.empty((n, len(_MOVES)), dtype=np.int64)
        for s in range(n):
            i, j = divmod(s, cols)
            for a, (di, dj) in enumerate(_MOVES):
                ni, nj = i + di, j + dj
                ok = 0 <= ni < rows and 0 <= nj < cols and self.grid[ni, nj] == 0
                nxt[s, a] = ni * cols + nj if ok else s
        self._next = nxt
        self._q: dict[tuple[int, int], np.ndarray] = {}

    def _check(self, cell: tuple[int, int]) -> int:
        i, j = cell
        rows, cols = cast(tuple[int, int], self.grid.shape)  # a 2-D grid
        if not (0 <= i < rows and 0 <= j < cols) or self.grid[i, j] != 0:
            raise ConfigError(f"cell {cell} is not a free cell of the {self.maze} maze")
        return i * cols + j

    def q_values(self, goal: tuple[int, int]) -> np.ndarray:
        """Q(s, a) for reaching ``goal``: reward 1 on entering it (then absorbing), iterated to convergence."""
        if goal not in self._q:
            g = self._check(goal)
            reward = (self._next == g).astype(np.float64)
            reward[g] = 0.0
            q = np.zeros_like(reward)
            for _ in range(self.grid.size + 1):  # a path is never longer than the number of cells
                v = q.max(axis=1)
                v[g] = 0.0  # absorbing goal
                q = reward + self.gamma * v[self._next]
            self._q[goal] = q
        return self._q[goal]

    def next_cell(self, cell: tuple[int, int], goal: tuple[int, int]) -> tuple[int, int]:
        """The neighbour of ``cell`` one step along the best path to ``goal`` (``goal`` if already there)."""
        s = self._check(cell)
        if cell == goal:
            return goal
        q = self.q_values(goal)[s]
        if q.max() <= 0:
            raise ConfigError(f"no path from {cell} to {goal} in the {self.maze} maze")
        cols = self.grid.shape[1]
        return tuple(int(x) for x in divmod(int(self._next[s, int(np.argmax(q))]), cols))  # type: ignore[return-value]

    def path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """Cells from ``start`` to ``goal`` inclusive."""
        out = [start]
        while out[-1] != goal:
            out.append(self.next_cell(out[-1], goal))
            if len(out) > self.grid.size:
                raise ConfigError(f"planner loop from {start} to {goal}")  # cannot happen on a converged table
        return out


class WaypointController:
    """Target points for a goal-reaching ant: the next cell centre on the planned path, then the goal.

    ``target(xy)`` is called once per step with the torso position. The waypoint advances when the
    torso is within ``threshold`` of it; if the ant is knocked off the path (its cell is neither
    the waypoint's nor the one before it), the plan restarts from where it is.
    """

    def __init__(self, planner: MazePlanner, goal_xy: np.ndarray, rng: np.random.Generator, *,
                 threshold: float = 0.45, jitter: float = 0.1) -> None:
        self.planner, self.rng = planner, rng
        self.maze = planner.maze
        self.goal_xy = np.asarray(goal_xy, dtype=np.float64)
        self.goal_cell = xy_to_cell(self.maze, self.goal_xy)
        self.threshold, self.jitter = threshold, jitter
        self._from: tuple[int, int] | None = None
        self._cell: tuple[int, int] | None = None
        self._xy = self.goal_xy

    def _aim(self, cell: tuple[int, int]) -> None:
        self._cell = cell
        self._xy = self.goal_xy if cell == self.goal_cell else \
            cell_to_xy(self.maze, cell) - self.rng.uniform(size=2) * self.jitter

    def target(self, xy: np.ndarray) -> np.ndarray:
        here = xy_to_cell(self.maze, xy)
        free = self.planner.grid[here] == 0 if self._inside(here) else False
        if free and here == self.goal_cell:
            self._cell, self._xy = self.goal_cell, self.goal_xy
            return self._xy
        if self._cell is None or (free and here not in (self._cell, self._from)):
            if not free:  # numerically inside a wall cell: keep the current waypoint
                return self._xy
            self._from = here
            self._aim(self.planner.next_cell(here, self.goal_cell))
        elif self._cell != self.goal_cell and np.linalg.norm(self._xy - xy) <= self.threshold:
            self._from = self._cell
            self._aim(self.planner.next_cell(self._cell, self.goal_cell))
        return self._xy

    def _inside(self, cell: tuple[int, int]) -> bool:
        rows, cols = cast(tuple[int, int], self.planner.grid.shape)  # a 2-D grid
        return 0 <= cell[0] < rows and 0 <= cell[1] < cols


def policy_observation(obs29: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """The goal-reaching ant's input (:mod:`modhub.eval.antgoal`): the 27 ant coordinates, then target - torso."""
    obs29 = np.asarray(obs29, dtype=np.float64)
    return np.concatenate([obs29[..., 2:], np.asarray(target_xy) - obs29[..., :2]], axis=-1)
