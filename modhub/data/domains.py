"""AntMaze and Adroit as modhub knows them: tasks, mazes, the one observation frame, dataset names.

Pure data and NumPy (no gymnasium): the importers (this layer), the environments
(:mod:`modhub.eval.antmaze`), the dataset maker (:mod:`modhub.behaviour.antmaze`), the algorithms'
domain settings and the composer all read the same tables.

**The AntMaze frame.** Every AntMaze observation in modhub is D4RL's 29-vector
``qpos[:15] ++ qvel[:14]`` (torso x, y, z, quaternion w x y z, 8 joint angles; 6 free-joint
velocities, 8 joint velocities) in **gymnasium-robotics v5 coordinates**. From a v5 dict
observation (``include_cfrc_ext_in_observation=False``) it is ``achieved_goal ++ observation``,
which is also Minari's layout (``infos/qpos = achieved_goal ++ observation[:13]``,
``infos/qvel = observation[13:]``). The goal is not in the observation, as in D4RL (the
evaluation goal is fixed per maze; collection goals are kept in the dataset's metadata).

D4RL's own files use another frame: the origin at the start cell's centre and the maze's row
index growing along **+y**, where v5 puts the origin at the maze centre with rows growing along
**-y**. The two mazes are mirror images, so a D4RL state maps onto v5 by the reflection
y -> -y plus a shift, with the ant reflected too (:func:`d4rl_to_v5`): its legs swap in pairs
(front-left <-> back-right, front-right <-> back-left), hip angles change sign, ankle angles
keep theirs, the quaternion becomes (w, -x, y, -z), linear velocity (vx, -vy, vz), the body-frame
angular velocity (-wx, wy, -wz). Actions swap and flip like the joints. The physics is
mirror-symmetric (the ant model is), which ``tests/test_domains.py`` checks in MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast

import numpy as np

from modhub.errors import ConfigError, ShapeMismatch

Domain = Literal["locomotion", "antmaze", "adroit"]
MAZE_SCALE = 4.0  # metres per cell, D4RL and v5
#: v5's success radius (``maze_v4.py`` uses 0.45, its docstring says 0.5); D4RL relabelled at 0.5
V5_GOAL_RADIUS = 0.45
D4RL_GOAL_RADIUS = 0.5

_R, _G = "r", "g"

#: The three mazes (1 = wall), as gymnasium-robotics and D4RL define them (same arrays in both).
MAZES: dict[str, tuple[tuple[int, ...], ...]] = {
    "umaze": (
        (1, 1, 1, 1, 1),
        (1, 0, 0, 0, 1),
        (1, 1, 1, 0, 1),
        (1, 0, 0, 0, 1),
        (1, 1, 1, 1, 1),
    ),
    "medium": (
        (1, 1, 1, 1, 1, 1, 1, 1),
        (1, 0, 0, 1, 1, 0, 0, 1),
        (1, 0, 0, 1, 0, 0, 0, 1),
        (1, 1, 0, 0, 0, 1, 1, 1),
        (1, 0, 0, 1, 0, 0, 0, 1),
        (1, 0, 1, 0, 0, 1, 0, 1),
        (1, 0, 0, 0, 1, 0, 0, 1),
        (1, 1, 1, 1, 1, 1, 1, 1),
    ),
    "large": (
        (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
        (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1),
        (1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1),
        (1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1),
        (1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1),
        (1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1),
        (1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1),
        (1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1),
        (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
    ),
}
#: D4RL's start cell (its frame's origin) and evaluation goal cell, (row, col): umaze's goal is
#: D4RL's (0, 8), medium's (20, 20), large's (32, 24) in its own frame.
START_CELL: tuple[int, int] = (1, 1)
EVAL_GOAL_CELL: dict[str, tuple[int, int]] = {"umaze": (3, 1), "medium": (6, 6), "large": (7, 9)}
MAX_EPISODE_STEPS: dict[str, int] = {"umaze": 700, "medium": 1000, "large": 1000}
#: the gymnasium-robotics id each maze's data is collected in (start and goal set per episode)
COLLECTION_ENV: dict[str, str] = {
    "umaze": "AntMaze_UMaze-v5", "medium": "AntMaze_Medium_Diverse_GR-v5", "large": "AntMaze_Large_Diverse_GR-v5",
}
#: modhub's evaluation ids (registered by modhub.eval.antmaze): the collection id with D4RL's
#: fixed start and goal cells, an episode that ends at the goal, and the 29-vector observation
EVAL_ENV: dict[str, str] = {m: f"D4RLAntMaze_{n}-v5" for m, n in
                            (("umaze", "UMaze"), ("medium", "Medium"), ("large", "Large"))}

#: Hand-picked (start cell, goal cell) pairs of the ``play`` datasets (D4RL: "specific hand-picked
#: locations from hand-picked starts"; these are modhub's picks: dead ends, junctions and the
#: evaluation goal's region, each pair at least three cells apart).
PLAY_PAIRS: dict[str, tuple[tuple[tuple[int, int], tuple[int, int]], ...]] = {
    "medium": (
        ((6, 5), (4, 6)), ((4, 6), (6, 5)), ((6, 1), (4, 4)), ((4, 4), (6, 1)),
        ((6, 1), (4, 2)), ((1, 6), (4, 6)), ((4, 6), (1, 6)), ((1, 1), (6, 6)),
    ),
    "large": (
        ((7, 1), (5, 4)), ((5, 4), (7, 1)), ((1, 10), (7, 10)), ((7, 10), (1, 10)),
        ((3, 1), (1, 8)), ((1, 8), (3, 1)), ((7, 4), (3, 9)), ((1, 1), (7, 9)),
    ),
}

ScheduleKind = Literal["fixed", "diverse", "play"]


@dataclass(frozen=True)
class AntMazeTask:
    """One D4RL AntMaze dataset: its maze and how starts and goals were chosen when it was made."""

    name: str
    maze: str
    schedule: ScheduleKind

    @property
    def eval_env_id(self) -> str:
        return EVAL_ENV[self.maze]

    @property
    def collection_env_id(self) -> str:
        return COLLECTION_ENV[self.maze]

    @property
    def max_episode_steps(self) -> int:
        return MAX_EPISODE_STEPS[self.maze]


ANTMAZE_TASKS: dict[str, AntMazeTask] = {t.name: t for t in (
    AntMazeTask("antmaze-umaze", "umaze", "fixed"),
    AntMazeTask("antmaze-umaze-diverse", "umaze", "diverse"),
    AntMazeTask("antmaze-medium-play", "medium", "play"),
    AntMazeTask("antmaze-medium-diverse", "medium", "diverse"),
    AntMazeTask("antmaze-large-play", "large", "play"),
    AntMazeTask("antmaze-large-diverse", "large", "diverse"),
)}

#: Adroit: D4RL family -> gymnasium-robotics id (same observation and action layouts as D4RL's v1)
ADROIT_ENVS: dict[str, str] = {
    "pen": "AdroitHandPen-v1", "door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
    "relocate": "AdroitHandRelocate-v1",
}
ADROIT_LEVELS: tuple[str, ...] = ("human", "cloned", "expert")


def open_cells(maze: str) -> list[tuple[int, int]]:
    """Every free (row, col) of ``maze``, row-major."""
    grid = maze_grid(maze)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(grid == 0), strict=True)]


def maze_grid(maze: str) -> np.ndarray:
    if maze not in MAZES:
        raise ConfigError(f"unknown maze {maze!r}; expected one of {sorted(MAZES)}")
    return np.asarray(MAZES[maze], dtype=np.int64)


def eval_maze_map(maze: str) -> list[list[int | str]]:
    """The maze with D4RL's start ('r') and evaluation goal ('g') cells marked, as v5's ``maze_map``."""
    rows: list[list[int | str]] = [list(r) for r in MAZES[maze]]
    (si, sj), (gi, gj) = START_CELL, EVAL_GOAL_CELL[maze]
    rows[si][sj], rows[gi][gj] = _R, _G
    return rows


def cell_to_xy(maze: str, cell: tuple[int, int] | np.ndarray) -> np.ndarray:
    """Centre of a cell in v5 coordinates (gymnasium-robotics' ``cell_rowcol_to_xy``)."""
    rows, cols = maze_grid(maze).shape
    i, j = float(cell[0]), float(cell[1])
    return np.array([(j + 0.5) * MAZE_SCALE - cols * MAZE_SCALE / 2, rows * MAZE_SCALE / 2 - (i + 0.5) * MAZE_SCALE])


def xy_to_cell(maze: str, xy: np.ndarray) -> tuple[int, int]:
    """The (row, col) holding a v5 point (gymnasium-robotics' ``cell_xy_to_rowcol``)."""
    rows, cols = maze_grid(maze).shape
    i = int(np.floor((rows * MAZE_SCALE / 2 - float(xy[1])) / MAZE_SCALE))
    j = int(np.floor((float(xy[0]) + cols * MAZE_SCALE / 2) / MAZE_SCALE))
    return i, j


# ---- the frame -----------------------------------------------------------------------------------

ANT_OBS_DIM = 29
#: qpos[7:15] is hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4 (legs: 1 front-left
#: (+x,+y), 2 front-right (-x,+y), 3 back (-x,-y), 4 right-back (+x,-y)); y -> -y maps leg 1 <-> 4, 2 <-> 3
_JOINT_PERM = np.array([6, 7, 4, 5, 2, 3, 0, 1])
_JOINT_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
#: actuators (ant.xml): hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3
_ACT_PERM = np.array([2, 3, 0, 1, 6, 7, 4, 5])
_ACT_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])


def mirror_ant_state(x: np.ndarray) -> np.ndarray:
    """Reflect ant 29-vectors (``qpos[:15] ++ qvel[:14]``, shape (..., 29)) through the plane y = 0."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] != ANT_OBS_DIM:
        raise ShapeMismatch(f"an ant state has {ANT_OBS_DIM} entries (qpos[:15] ++ qvel[:14]), got {x.shape[-1]}")
    out = x.copy()
    out[..., 1] = -x[..., 1]  # torso y
    out[..., 3:7] = x[..., 3:7] * np.array([1.0, -1.0, 1.0, -1.0])  # quaternion (w, x, y, z)
    out[..., 7:15] = x[..., 7:15][..., _JOINT_PERM] * _JOINT_SIGN
    out[..., 15:18] = x[..., 15:18] * np.array([1.0, -1.0, 1.0])  # linear velocity
    out[..., 18:21] = x[..., 18:21] * np.array([-1.0, 1.0, -1.0])  # angular velocity (a pseudovector)
    out[..., 21:29] = x[..., 21:29][..., _JOINT_PERM] * _JOINT_SIGN
    return out


def mirror_ant_action(a: np.ndarray) -> np.ndarray:
    """The action that drives a mirrored ant as ``a`` drives the original (shape (..., 8))."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] != 8:
        raise ShapeMismatch(f"an ant action has 8 entries, got {a.shape[-1]}")
    return cast(np.ndarray, a[..., _ACT_PERM] * _ACT_SIGN)


def _d4rl_offset(maze: str) -> np.ndarray:
    """v5 coordinates of D4RL's origin (the start cell's centre), reflected: x' = x + ox, y' = oy - y."""
    return cell_to_xy(maze, START_CELL)


def d4rl_xy_to_v5(maze: str, xy: np.ndarray) -> np.ndarray:
    """D4RL maze coordinates (..., 2) to v5's."""
    xy = np.asarray(xy, dtype=np.float64)
    o = _d4rl_offset(maze)
    return np.stack([xy[..., 0] + o[0], o[1] - xy[..., 1]], axis=-1)


def d4rl_to_v5(maze: str, obs: np.ndarray) -> np.ndarray:
    """D4RL AntMaze observations (N, 29) in modhub's frame: the mirrored ant, shifted (see the module doc)."""
    out = mirror_ant_state(obs)
    o = _d4rl_offset(maze)
    out[..., 0] += o[0]
    out[..., 1] += o[1]  # mirror already negated y: y' = oy - y
    return out


def v5_to_d4rl(maze: str, obs: np.ndarray) -> np.ndarray:
    """The inverse of :func:`d4rl_to_v5` (the reflection is its own inverse): modhub's frame to D4RL's."""
    x = np.asarray(obs, dtype=np.float64).copy()
    o = _d4rl_offset(maze)
    x[..., 0] -= o[0]
    x[..., 1] -= o[1]
    return mirror_ant_state(x)


def d4rl_actions_to_v5(actions: np.ndarray) -> np.ndarray:
    """D4RL ant actions in the mirrored (v5) maze: the legs swapped and the hips flipped."""
    return mirror_ant_action(actions)


def flatten_antmaze_obs(achieved_goal: np.ndarray, observation: np.ndarray) -> np.ndarray:
    """v5/Minari dict parts to the 29-vector: ``achieved_goal ++ observation[..., :27]``.

    ``observation`` may carry v5's contact forces after the 27 coordinates (105 wide); they are
    not part of D4RL's frame and are dropped.
    """
    ag, ob = np.asarray(achieved_goal), np.asarray(observation)
    if ag.shape[-1] != 2 or ob.shape[-1] < 27 or ag.shape[:-1] != ob.shape[:-1]:
        raise ShapeMismatch(f"AntMaze parts must be achieved_goal (..., 2) and observation (..., >=27), got "
                            f"{ag.shape} and {ob.shape}")
    return np.concatenate([ag, ob[..., :27]], axis=-1)


# ---- names ----------------------------------------------------------------------------------------


def antmaze_task(name: str) -> AntMazeTask | None:
    """The task a D4RL/Minari dataset name refers to, or None.

    Names like ``antmaze-medium-play-v2``, ``D4RL/antmaze/medium-play-v1`` or ``antmaze-umaze``.
    """
    key = name.strip().lower().replace("_", "-")
    if key.startswith("d4rl/antmaze/"):
        key = "antmaze-" + key.removeprefix("d4rl/antmaze/")
    return ANTMAZE_TASKS.get(_strip_version(key))


def adroit_task(name: str) -> tuple[str, str] | None:
    """(family, level) of an Adroit dataset name (``pen-human-v1``, ``D4RL/pen/expert-v2``), or None."""
    key = name.strip().lower()
    if key.startswith("d4rl/"):
        parts = key.split("/")
        if len(parts) != 3:
            return None
        key = f"{parts[1]}-{parts[2]}"
    family, _, level = _strip_version(key).partition("-")
    if family in ADROIT_ENVS and level in ADROIT_LEVELS:
        return family, level
    return None


def _strip_version(key: str) -> str:
    head, sep, tail = key.rpartition("-v")
    return head if sep and tail.isdigit() else key


def domain_of(env_id: str) -> Domain:
    """Which domain an environment id belongs to (``D4RLAntMaze_UMaze-v5``, ``AdroitHandPen-v1``, ``Hopper-v5``)."""
    if env_id.startswith(("D4RLAntMaze_", "AntMaze_")) or antmaze_task(env_id) is not None:
        return "antmaze"
    if env_id.startswith("AdroitHand") or adroit_task(env_id) is not None:
        return "adroit"
    return "locomotion"


def maze_of(env_id: str) -> str | None:
    """The maze of an AntMaze environment id, else None."""
    for maze, eid in EVAL_ENV.items():
        if env_id == eid or env_id == COLLECTION_ENV[maze]:
            return maze
    task = antmaze_task(env_id)
    return task.maze if task is not None else None
