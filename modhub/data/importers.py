"""Read offline-RL datasets users already have: D4RL HDF5, Minari directories, plain ``.npz``.

No ``d4rl`` or ``minari`` dependency: both formats are read with h5py and json (the layouts that
D4RL's ``offline_env.py`` and Minari's ``minari_storage.py`` write). Every importer validates the
whole file before it builds anything, and an :class:`~modhub.data.dataset.OfflineDataset` is only
returned complete: a missing key, mismatched lengths, a NaN/inf, a wrong dtype or rank raises
:class:`~modhub.errors.DatasetFormatError` naming the key and the problem.

Two ways to turn D4RL-layout arrays into transitions (``mode``):

``"qlearning"`` (default for HDF5 and npz) reproduces ``d4rl.qlearning_dataset(env, dataset,
terminate_on_end=False)`` exactly:

- It loops ``for i in range(N - 1)``: the last row is always dropped.
- ``next_observations[i] = observations[i + 1]``; a stored ``next_observations`` is *ignored*.
- Row ``i`` is *final* if ``timeouts[i]``; a final row is dropped (its successor is the next
  episode's first observation, so it has no valid ``s'``). Without a ``timeouts`` key (old v0
  files) a row is final when D4RL's step counter equals ``max_episode_steps - 1``; the counter
  is reset to 0 at a final row and reset-then-incremented (to 1) at a terminal, D4RL's quirk,
  copied as is.
- ``terminals`` are kept as they are (``bool``).

D4RL's output has no timeouts column; modhub's does, so that episodes stay splittable: a kept row
``i`` gets ``timeouts = True`` when it is not terminal and row ``i + 1`` was final (the episode's
time limit came next). Rows after the data's last episode end form an incomplete tail.

``"full"`` keeps every row as stored and needs ``next_observations`` and ``timeouts``: the right
choice for files that store complete transitions (D4RL MuJoCo v2 files do, and so would an export
of a modhub dataset), because no time-limited step is lost.

Minari episodes store ``T + 1`` observations, so every step has its true ``s'``: ``observations =
obs[:-1]``, ``next_observations = obs[1:]``, ``terminals = terminations``, ``timeouts =
truncations``; nothing is dropped.
"""

from __future__ import annotations

import json
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, cast

import h5py
import numpy as np

from modhub.config import file_sha256
from modhub.data.dataset import OfflineDataset, check_finite
from modhub.data.domains import (
    ADROIT_ENVS,
    D4RL_GOAL_RADIUS,
    adroit_task,
    antmaze_task,
    d4rl_actions_to_v5,
    d4rl_to_v5,
    d4rl_xy_to_v5,
    flatten_antmaze_obs,
)
from modhub.errors import DatasetFormatError, NotFound

ImportMode = Literal["qlearning", "full"]
#: D4RL's MuJoCo time limit, used only by the no-``timeouts`` fallback.
D4RL_MAX_EPISODE_STEPS = 1000
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_ZIP_MAGIC = b"PK\x03\x04"
_REQUIRED = ("observations", "actions", "rewards", "terminals")
_SMALL_META = 64  # metadata arrays up to this many elements are kept as JSON lists


# ---------------------------------------------------------------------------------------------- helpers
def _require_file(path: str | Path) -> Path:
    p = Path(path).expanduser()
    if not p.exists():
        raise NotFound(f"dataset file not found: {p}")
    if not p.is_file():
        raise DatasetFormatError(f"{p}: expected a file, got a directory (a Minari dataset? use load_minari)")
    return p


def _float_array(key: str, value: np.ndarray, rank: int) -> np.ndarray:
    """Validate dtype kind and rank, then cast to float32 (and re-check finiteness after the cast)."""
    arr = np.asarray(value)
    if arr.dtype.kind != "f":
        raise DatasetFormatError(f"{key}: expected a floating-point array, got dtype {arr.dtype}")
    if rank == 1 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]  # D4RL's loader accepts (N, 1) rewards
    if arr.ndim != rank:
        want = "(N,)" if rank == 1 else "(N, dim)"
        raise DatasetFormatError(f"{key}: expected rank {rank} {want}, got shape {arr.shape}")
    check_finite(key, arr)
    with np.errstate(over="ignore"):
        out = arr.astype(np.float32)
    check_finite(f"{key} (after conversion to float32)", out)
    return out


def _flag_array(key: str, value: np.ndarray) -> np.ndarray:
    """Bool flags; (N, 1) and numeric 0/1 (float32 terminals of relabelled AntMaze files) accepted."""
    arr = np.asarray(value)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DatasetFormatError(f"{key}: expected rank 1 (N,), got shape {arr.shape}")
    if arr.dtype == np.bool_:
        return arr.copy()
    if arr.dtype.kind not in "iuf":
        raise DatasetFormatError(f"{key}: expected bool or 0/1 numbers, got dtype {arr.dtype}")
    bad = ~((arr == 0) | (arr == 1))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DatasetFormatError(f"{key}: flags must be 0 or 1; row {row} holds {arr[row]!r}")
    return arr.astype(np.bool_)


def _jsonable(value: Any) -> Any:
    """A metadata value as JSON: bytes decoded, numpy scalars unwrapped, small arrays as lists."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO" and value.size <= _SMALL_META:
            return [_jsonable(v) for v in value.reshape(-1).tolist()]
        if value.ndim == 0:
            return _jsonable(value[()])
        if value.size <= _SMALL_META and value.dtype.kind in "biuf":
            return [_jsonable(v) for v in value.tolist()]
        return {"shape": list(value.shape), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def _final_steps_without_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """D4RL's ``episode_step == max_episode_steps - 1`` fallback, with its reset rules, for every row."""
    n = len(terminals)
    final = np.zeros(n, dtype=np.bool_)
    step = 0
    limit = max_episode_steps - 1
    for i, done in enumerate(terminals.tolist()):
        if step == limit:
            final[i] = True
            step = 0
            continue
        if done:
            step = 0
        step += 1
    return final


def _episode_sums(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Return of each segment ending at ``ends`` (rows after the last end are not an episode)."""
    if not len(ends):
        return np.zeros(0)
    csum = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return cast(np.ndarray, csum[ends + 1] - csum[starts])


def _from_flat(flat: Mapping[str, np.ndarray], *, source: dict[str, Any], env_id: str, mode: str,
               max_episode_steps: int) -> OfflineDataset:
    """Validate D4RL-layout arrays and build the dataset (shared by the HDF5 and npz importers)."""
    if mode not in ("qlearning", "full"):
        raise DatasetFormatError(f"mode must be 'qlearning' or 'full', got {mode!r}")
    missing = [k for k in _REQUIRED if k not in flat]
    if mode == "full":
        missing += [k for k in ("next_observations", "timeouts") if k not in flat]
    if missing:
        have = ", ".join(sorted(k for k in flat if "/" not in k)) or "none"
        extra = " (mode='full' needs next_observations and timeouts)" if mode == "full" else ""
        raise DatasetFormatError(f"missing key(s) {', '.join(missing)}{extra}; top-level keys present: {have}")
    obs = _float_array("observations", flat["observations"], 2)
    act = _float_array("actions", flat["actions"], 2)
    rew = _float_array("rewards", flat["rewards"], 1)
    term = _flag_array("terminals", flat["terminals"])
    timeouts = _flag_array("timeouts", flat["timeouts"]) if "timeouts" in flat else None
    next_obs = _float_array("next_observations", flat["next_observations"], 2) if "next_observations" in flat else None
    n = len(obs)
    lengths = {"actions": len(act), "rewards": len(rew), "terminals": len(term)}
    if timeouts is not None:
        lengths["timeouts"] = len(timeouts)
    if next_obs is not None:
        lengths["next_observations"] = len(next_obs)
        if next_obs.shape[1:] != obs.shape[1:]:
            raise DatasetFormatError(f"next_observations: shape {next_obs.shape} does not match "
                                     f"observations {obs.shape}")
    for key, length in lengths.items():
        if length != n:
            raise DatasetFormatError(f"{key}: has {length} rows but observations has {n}")
    if n == 0:
        raise DatasetFormatError("observations: the file holds no transitions")

    # Episode structure of the raw rows (D4RL's sequence_dataset: split at terminals | final).
    final = timeouts if timeouts is not None else _final_steps_without_timeouts(term, max_episode_steps)
    raw_ends = np.flatnonzero(term | final)
    raw_returns = _episode_sums(rew, raw_ends)
    meta: dict[str, Any] = {
        "source": source | {"mode": mode, "rows": n, "episodes": len(raw_ends),
                            "timeouts_key": timeouts is not None,
                            **({"max_episode_steps": max_episode_steps} if timeouts is None else {})},
    }
    if len(raw_returns):
        meta["source"] |= {"return_mean": float(raw_returns.mean()), "return_min": float(raw_returns.min()),
                           "return_max": float(raw_returns.max())}
    meta["source"]["metadata"] = {k[len("metadata/"):]: _jsonable(v) for k, v in sorted(flat.items())
                                  if k.startswith("metadata/")}
    meta["source"]["infos"] = {k[len("infos/"):]: list(np.shape(v)) for k, v in sorted(flat.items())
                               if k.startswith("infos/")}

    if mode == "full":
        assert next_obs is not None and timeouts is not None
        return OfflineDataset(observations=obs, actions=act, rewards=rew, next_observations=next_obs,
                              terminals=term, timeouts=timeouts, env_id=env_id, metadata=meta)
    if n < 2:
        raise DatasetFormatError("observations: qlearning reconstruction needs at least 2 rows (it shifts "
                                 "observations by one); this file has 1")
    keep = np.flatnonzero(~final[: n - 1])
    if not len(keep):
        raise DatasetFormatError("timeouts: every row is final, so qlearning reconstruction keeps no transition")
    out_term = term[keep]
    out_timeouts = ~out_term & final[keep + 1]
    meta["source"]["dropped_rows"] = int(n - len(keep))
    return OfflineDataset(observations=obs[keep], actions=act[keep], rewards=rew[keep],
                          next_observations=obs[keep + 1], terminals=out_term, timeouts=out_timeouts,
                          env_id=env_id, metadata=meta)


def _default_env_id(path: Path) -> str:
    """D4RL names files by dataset id (``hopper-medium-v2.hdf5``): the stem is the env id by default."""
    return path.stem


# ---------------------------------------------------------------------------------------------- D4RL
def _read_hdf5_flat(path: Path) -> dict[str, np.ndarray]:
    """Every HDF5 dataset in the file keyed by its path (``infos/qpos``), scalars via ``[()]``: D4RL's get_dataset."""
    flat: dict[str, np.ndarray] = {}
    try:
        with h5py.File(path, "r") as f:
            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset):
                    flat[name] = obj[()]
            f.visititems(visit)
    except OSError as exc:
        raise DatasetFormatError(f"{path}: not a readable HDF5 file ({exc})") from exc
    return {k: (np.asarray(v) if not isinstance(v, bytes) else v) for k, v in flat.items()}


def load_d4rl_hdf5(path: str | Path, *, env_id: str | None = None, mode: ImportMode = "qlearning",
                   max_episode_steps: int = D4RL_MAX_EPISODE_STEPS) -> OfflineDataset:
    """A D4RL HDF5 file as an :class:`OfflineDataset` (see the module docstring for ``mode``).

    ``env_id`` defaults to the file's stem (D4RL files are named by dataset id, e.g.
    ``hopper-medium-v2``). Metadata records the file name and sha256, the raw row/episode counts
    and returns, ``metadata/*`` scalars (large arrays such as policy weights by shape only) and
    the ``infos/*`` keys with their shapes.
    """
    p = _require_file(path)
    flat = _read_hdf5_flat(p)
    source = {"format": "d4rl-hdf5", "file": p.name, "sha256": file_sha256(p)}
    name = env_id or _default_env_id(p)
    task = antmaze_task(name)
    if task is not None and max_episode_steps == D4RL_MAX_EPISODE_STEPS:
        max_episode_steps = task.max_episode_steps  # only used by files without timeouts (v0)
    ds = _from_flat(flat, source=source, env_id=name, mode=mode, max_episode_steps=max_episode_steps)
    return _onto_modhub_env(ds, name, flat)


def _onto_modhub_env(ds: OfflineDataset, name: str, flat: Mapping[str, np.ndarray]) -> OfflineDataset:
    """A D4RL AntMaze/Adroit dataset moved onto modhub's environment and frame (others unchanged).

    AntMaze (``antmaze-*-v0/v2``): observations and actions reflected into gymnasium-robotics' v5
    maze (:func:`modhub.data.domains.d4rl_to_v5`), the environment set to the maze's evaluation id;
    the rewards and terminals stay as stored (D4RL's 0.5 m goal radius, recorded). Adroit
    (``pen-human-v1`` ...): the same layouts as gymnasium-robotics' ``AdroitHand*-v1``, so only
    the environment id changes.
    """
    task = antmaze_task(name)
    if task is not None:
        if ds.obs_dim != 29 or ds.act_dim != 8:
            raise DatasetFormatError(f"{name}: D4RL AntMaze data have 29-dim observations and 8-dim actions, got "
                                     f"{ds.obs_dim} and {ds.act_dim}")
        meta = dict(ds.metadata) | _antmaze_meta(task, "d4rl-v2 (reflected y->-y and shifted into v5's frame)")
        meta["goal_radius"] = D4RL_GOAL_RADIUS
        if "infos/goal" in flat:
            goals = np.unique(np.round(np.asarray(flat["infos/goal"], np.float64), 3), axis=0)
            meta["goals_v5"] = d4rl_xy_to_v5(task.maze, goals)[:64].round(3).tolist()
        return ds.replace(observations=d4rl_to_v5(task.maze, ds.observations).astype(np.float32),
                          next_observations=d4rl_to_v5(task.maze, ds.next_observations).astype(np.float32),
                          actions=d4rl_actions_to_v5(ds.actions).astype(np.float32),
                          env_id=task.eval_env_id, metadata=meta)
    adroit = adroit_task(name)
    if adroit is not None:
        env = ADROIT_ENVS[adroit[0]]
        return ds.replace(env_id=env, metadata=dict(ds.metadata) | {"domain": "adroit", "dataset": name,
                                                                     "family": adroit[0], "level": adroit[1]})
    return ds


def _antmaze_meta(task: Any, frame: str) -> dict[str, Any]:
    return {"domain": "antmaze", "dataset": task.name, "maze": task.maze, "schedule": task.schedule,
            "frame": f"modhub AntMaze 29-vector in v5 coordinates, from {frame}"}


# ---------------------------------------------------------------------------------------------- npz
def load_npz(path: str | Path, *, env_id: str | None = None, mode: ImportMode = "qlearning",
             max_episode_steps: int = D4RL_MAX_EPISODE_STEPS) -> OfflineDataset:
    """A ``.npz`` with D4RL's keys, read with ``allow_pickle=False``; same rules as :func:`load_d4rl_hdf5`."""
    p = _require_file(path)
    try:
        with zipfile.ZipFile(p) as zf:
            members = zf.namelist()
    except zipfile.BadZipFile as exc:
        raise DatasetFormatError(f"{p}: not an npz archive (not a zip file)") from exc
    foreign = [m for m in members if not m.endswith(".npy")]
    if foreign:
        raise DatasetFormatError(f"{p}: not an npz archive: member {foreign[0]!r} is not a .npy array "
                                 "(a torch/pickle archive is refused unread)")
    flat: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as npz:
            for key in npz.files:
                try:
                    flat[key] = npz[key]
                except ValueError as exc:
                    raise DatasetFormatError(f"{key}: holds pickled Python objects, refused (allow_pickle=False)") \
                        from exc
    except (OSError, zipfile.BadZipFile) as exc:
        raise DatasetFormatError(f"{p}: unreadable npz archive ({exc})") from exc
    source = {"format": "npz", "file": p.name, "sha256": file_sha256(p)}
    return _from_flat(flat, source=source, env_id=env_id or _default_env_id(p), mode=mode,
                      max_episode_steps=max_episode_steps)


# ---------------------------------------------------------------------------------------------- Minari
_EPISODE_RE = re.compile(r"^episode_(\d+)$")
_MINARI_META_KEYS = ("dataset_id", "total_episodes", "total_steps", "data_format", "minari_version",
                     "algorithm_name", "author", "code_permalink", "description", "ref_min_score", "ref_max_score",
                     "num_episodes_average_score")


def _minari_paths(path: Path) -> tuple[Path, Path]:
    """(metadata.json, main_data.hdf5) for a dataset dir, its ``data/`` dir, or the hdf5 file itself."""
    candidates = [path / "data", path] if path.is_dir() else [path.parent]
    for data_dir in candidates:
        if (data_dir / "metadata.json").is_file():
            return data_dir / "metadata.json", data_dir / "main_data.hdf5"
    raise DatasetFormatError(f"{path}: not a Minari dataset (no data/metadata.json or metadata.json found)")


_ANTMAZE_KEYS = frozenset({"achieved_goal", "desired_goal", "observation"})


def _space_type(meta: Mapping[str, Any], key: str) -> None:
    space = meta.get(key)
    if space is None:
        return
    if isinstance(space, str):
        try:
            space = json.loads(space)
        except json.JSONDecodeError as exc:
            raise DatasetFormatError(f"metadata.json {key}: not valid JSON ({exc})") from exc
    kind = space.get("type") if isinstance(space, dict) else None
    if kind == "Dict" and key == "observation_space" and set(space.get("subspaces") or {}) == _ANTMAZE_KEYS:
        return  # AntMaze's goal dict: flattened into the 29-vector frame by the episode reader
    if kind != "Box":
        raise DatasetFormatError(f"metadata.json {key}: type {kind!r} is not supported; modhub imports flat Box "
                                 "observation and action spaces only")
    shape = space.get("shape")
    if shape is not None and len(shape) != 1:
        raise DatasetFormatError(f"metadata.json {key}: Box of shape {shape} is not a flat vector")


def _minari_env_id(meta: Mapping[str, Any]) -> str:
    spec = meta.get("env_spec")
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except json.JSONDecodeError:
            spec = None
    if isinstance(spec, dict) and isinstance(spec.get("id"), str) and spec["id"]:
        return str(spec["id"])
    dataset_id = meta.get("dataset_id")
    if isinstance(dataset_id, str) and dataset_id:
        return dataset_id
    raise DatasetFormatError("metadata.json: neither env_spec.id nor dataset_id names the environment; "
                             "pass env_id=")


def load_minari(path: str | Path, *, env_id: str | None = None) -> OfflineDataset:
    """A local Minari dataset (``<dataset>/data/{metadata.json, main_data.hdf5}``) as an :class:`OfflineDataset`.

    ``path`` may be the dataset directory, its ``data/`` folder or ``main_data.hdf5``. Only the
    ``hdf5`` data format with flat Box spaces is supported. Episodes are read in numeric id order.
    An episode whose last step is neither terminated nor truncated (collection stopped) gets
    ``timeouts = True`` there, so it stays its own episode; the count is recorded as
    ``source.episodes_cut``. ``env_id`` defaults to ``env_spec.id`` (e.g. ``Hopper-v5``).
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise NotFound(f"Minari dataset not found: {p}")
    meta_path, h5_path = _minari_paths(p)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetFormatError(f"{meta_path}: unreadable metadata.json ({exc})") from exc
    if not isinstance(meta, dict):
        raise DatasetFormatError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    data_format = meta.get("data_format", "hdf5")
    if data_format != "hdf5":
        raise DatasetFormatError(f"metadata.json data_format: {data_format!r} is not supported (only 'hdf5'; "
                                 "arrow/parquet would need pyarrow)")
    _space_type(meta, "observation_space")
    _space_type(meta, "action_space")
    if not h5_path.is_file():
        raise DatasetFormatError(f"{h5_path}: missing (metadata.json says data_format 'hdf5')")

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "act", "rew", "term", "trunc",
                                                           "dict_obs")}
    episodes_cut = 0
    try:
        with h5py.File(h5_path, "r") as f:
            numbered = sorted((int(m.group(1)), name) for name in f if (m := _EPISODE_RE.match(name)))
            if not numbered:
                raise DatasetFormatError(f"{h5_path}: no episode_<id> groups")
            for _, name in numbered:
                cut = _read_minari_episode(f[name], name, parts)
                episodes_cut += int(cut)
    except OSError as exc:
        raise DatasetFormatError(f"{h5_path}: not a readable HDF5 file ({exc})") from exc
    total_steps = sum(len(a) for a in parts["act"])
    for key, actual in (("total_episodes", len(numbered)), ("total_steps", total_steps)):
        if key in meta and int(meta[key]) != actual:
            raise DatasetFormatError(f"metadata.json {key}: says {meta[key]} but main_data.hdf5 holds {actual}")
    obs_dims = {a.shape[1] for a in parts["obs"]}
    act_dims = {a.shape[1] for a in parts["act"]}
    if len(obs_dims) > 1 or len(act_dims) > 1:
        raise DatasetFormatError(f"episodes disagree on dimensions: observations {sorted(obs_dims)}, "
                                 f"actions {sorted(act_dims)}")
    trunc = np.concatenate(parts["trunc"])
    source: dict[str, Any] = {"format": "minari-hdf5", "file": h5_path.name, "sha256": file_sha256(h5_path),
                              "episodes": len(numbered), "rows": total_steps, "episodes_cut": episodes_cut}
    source["metadata"] = {k: _jsonable(meta[k]) for k in _MINARI_META_KEYS if k in meta}
    metadata: dict[str, Any] = {"source": source}
    dataset_id = str(meta.get("dataset_id") or "")
    task = antmaze_task(dataset_id) or (antmaze_task(env_id) if env_id else None)
    if parts["dict_obs"] and task is None:
        raise DatasetFormatError(f"metadata.json dataset_id {dataset_id!r}: goal-dict observations are only read for "
                                 "D4RL/antmaze/* datasets (pass env_id='antmaze-<maze>-<kind>')")
    if task is not None:
        if not parts["dict_obs"]:
            raise DatasetFormatError(f"{dataset_id}: AntMaze episodes must store observations as the goal dict "
                                     "(observation, achieved_goal, desired_goal)")
        metadata |= _antmaze_meta(task, "Minari's goal dict (achieved_goal ++ observation[:27])")
        metadata["goal_radius"] = 0.45
        env_id = task.eval_env_id
    elif env_id is None and adroit_task(dataset_id) is not None:
        family, level = adroit_task(dataset_id)  # type: ignore[misc]
        metadata |= {"domain": "adroit", "dataset": dataset_id, "family": family, "level": level}
        env_id = ADROIT_ENVS[family]
    return OfflineDataset(
        observations=np.concatenate(parts["obs"]), actions=np.concatenate(parts["act"]),
        rewards=np.concatenate(parts["rew"]), next_observations=np.concatenate(parts["next_obs"]),
        terminals=np.concatenate(parts["term"]), timeouts=trunc, env_id=env_id or _minari_env_id(meta),
        metadata=metadata)


def _read_minari_episode(group: Any, name: str, parts: dict[str, list[np.ndarray]]) -> bool:
    """Validate one ``episode_<id>`` group and append its transitions; True if its end was unflagged."""
    if not isinstance(group, h5py.Group):
        raise DatasetFormatError(f"{name}: expected an HDF5 group")
    for key in ("observations", "actions", "rewards", "terminations", "truncations"):
        if key not in group:
            raise DatasetFormatError(f"{name}/{key}: missing")
        if not isinstance(group[key], h5py.Dataset) and not (key == "observations" and _is_goal_dict(group[key])):
            raise DatasetFormatError(f"{name}/{key}: is a group (Dict/Tuple space); only flat Box spaces and "
                                     "AntMaze's goal dict are supported")
    if isinstance(group["observations"], h5py.Group):
        obs = _antmaze_episode_obs(group, name)
        parts["dict_obs"].append(np.ones(1))
    else:
        obs = _float_array(f"{name}/observations", group["observations"][()], 2)
    act = _float_array(f"{name}/actions", group["actions"][()], 2)
    rew = _float_array(f"{name}/rewards", group["rewards"][()], 1)
    term = _flag_array(f"{name}/terminations", group["terminations"][()])
    trunc = _flag_array(f"{name}/truncations", group["truncations"][()])
    steps = len(act)
    if steps == 0:
        raise DatasetFormatError(f"{name}/actions: episode has no steps")
    if len(obs) != steps + 1:
        raise DatasetFormatError(f"{name}/observations: expected T+1 = {steps + 1} rows (actions has {steps}), "
                                 f"got {len(obs)}")
    for key, arr in (("rewards", rew), ("terminations", term), ("truncations", trunc)):
        if len(arr) != steps:
            raise DatasetFormatError(f"{name}/{key}: has {len(arr)} rows but actions has {steps}")
    early = np.flatnonzero((term | trunc)[:-1])
    if len(early):
        raise DatasetFormatError(f"{name}/terminations: episode ends at step {int(early[0])} before its last step "
                                 f"({steps - 1}); a Minari episode ends only at its last step")
    cut = not (term[-1] or trunc[-1])
    if cut:
        trunc = trunc.copy()
        trunc[-1] = True
    parts["obs"].append(obs[:-1])
    parts["next_obs"].append(obs[1:])
    parts["act"].append(act)
    parts["rew"].append(rew)
    parts["term"].append(term)
    parts["trunc"].append(trunc)
    return cut


def _is_goal_dict(node: Any) -> bool:
    return isinstance(node, h5py.Group) and set(node.keys()) >= _ANTMAZE_KEYS


def _antmaze_episode_obs(group: Any, name: str) -> np.ndarray:
    """An AntMaze episode's goal-dict observations as 29-vectors, checked against ``infos/qpos``/``qvel``.

    Minari's generator stored ``infos/qpos = achieved_goal ++ observation[:13]`` and
    ``infos/qvel = observation[13:27]``; a file where they disagree with the flattened observation
    is not in the layout this frame assumes, and is refused.
    """
    node = group["observations"]
    ag = _float_array(f"{name}/observations/achieved_goal", node["achieved_goal"][()], 2)
    ob = _float_array(f"{name}/observations/observation", node["observation"][()], 2)
    if len(ag) != len(ob):
        raise DatasetFormatError(f"{name}/observations: achieved_goal has {len(ag)} rows, observation {len(ob)}")
    if ob.shape[1] < 27 or ag.shape[1] != 2:
        raise DatasetFormatError(f"{name}/observations: expected achieved_goal (T+1, 2) and observation (T+1, >=27), "
                                 f"got {ag.shape} and {ob.shape}")
    obs = flatten_antmaze_obs(ag, ob).astype(np.float32)
    infos = group.get("infos")
    if isinstance(infos, h5py.Group):
        for key, sl in (("qpos", slice(0, 15)), ("qvel", slice(15, 29))):
            if key in infos:
                ref = np.asarray(infos[key][()], dtype=np.float64)
                rows = min(len(ref), len(obs))
                if ref.shape[1:] != (sl.stop - sl.start,) or not np.allclose(ref[:rows], obs[:rows, sl], atol=1e-5):
                    raise DatasetFormatError(f"{name}/infos/{key}: does not equal the flattened observation's "
                                             f"entries {sl.start}:{sl.stop} (achieved_goal ++ observation): not "
                                             "Minari's AntMaze layout")
    return obs


# ---------------------------------------------------------------------------------------------- detection
def detect_format(path: str | Path) -> Literal["d4rl-hdf5", "minari", "npz"]:
    """Which importer reads ``path``: by content (magic bytes, layout), never by extension alone."""
    p = Path(path).expanduser()
    if not p.exists():
        raise NotFound(f"dataset file not found: {p}")
    if p.is_dir():
        _minari_paths(p)
        return "minari"
    with p.open("rb") as f:
        head = f.read(8)
    if head == _HDF5_MAGIC or h5py.is_hdf5(p):
        try:
            with h5py.File(p, "r") as f:
                is_minari = any(_EPISODE_RE.match(name) for name in f) and "observations" not in f
        except OSError as exc:
            raise DatasetFormatError(f"{p}: not a readable HDF5 file ({exc})") from exc
        if is_minari:
            _minari_paths(p)
            return "minari"
        return "d4rl-hdf5"
    if head[:4] == _ZIP_MAGIC:
        return "npz"
    raise DatasetFormatError(f"{p}: unrecognised dataset format (expected a D4RL HDF5 file, an .npz archive or a "
                             "Minari dataset directory)")


def load_dataset_file(path: str | Path, *, env_id: str | None = None, mode: ImportMode = "qlearning",
                      max_episode_steps: int = D4RL_MAX_EPISODE_STEPS) -> OfflineDataset:
    """Detect the format of ``path`` (:func:`detect_format`) and import it.

    ``mode`` and ``max_episode_steps`` apply to D4RL HDF5 and npz files; Minari data is always
    read with its true next observations.
    """
    fmt = detect_format(path)
    if fmt == "minari":
        return load_minari(path, env_id=env_id)
    if fmt == "npz":
        return load_npz(path, env_id=env_id, mode=mode, max_episode_steps=max_episode_steps)
    return load_d4rl_hdf5(path, env_id=env_id, mode=mode, max_episode_steps=max_episode_steps)
