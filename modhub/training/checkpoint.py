"""Training checkpoints: safetensors for tensors, JSON for structure, sha256 for integrity. No pickle.

Why not ``torch.save``: a ``.pt`` file is a pickle, and loading one runs arbitrary code; d3rlpy
and CleanDiffuser both checkpoint that way (d3rlpy's ``dump_learnable`` pickles, CleanDiffuser calls
``torch.save``). Here an optimiser's
``state_dict`` (and a scheduler's, an RNG state, any extra loop state) is split by a small codec:
every tensor goes into one safetensors file under a readable key, and the remaining structure
(param groups, ints, floats, tuples, dicts with int keys) into JSON that references those keys.

On disk, one directory per checkpoint::

    <dir>/step-000001000/tensors.safetensors   all tensors (modules, optimisers, EMAs, RNG, extras)
    <dir>/step-000001000/state.json            the non-tensor structure, step, versions
    <dir>/step-000001000/index.json            sha256 and size of the two files above

A checkpoint is built in a hidden temp directory next to its final place, every file fsynced,
then renamed into place and the parent fsynced: a directory named ``step-*`` with an index is
always complete, whatever crashed when. After a successful save, all but the newest ``keep``
checkpoints are removed, so a failed save never costs the previous good one.

On load the index is read first; only the two known file names are accepted, each file is
hashed (:class:`ArtifactCorrupt` on any mismatch), the tensor file's header is sniffed
(:class:`UnsafeFormat` for anything that is not safetensors, such as a pickle), and tensors are
parsed from the very bytes that were hashed. Small and general so the online SAC trainer can
checkpoint its replay buffer with it too (``tensors=``).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import struct
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save_file as st_save_file
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from modhub.config import CheckpointLayout, code_version, hash_file

# the one finder of complete checkpoints (shared with the behaviour trainer), re-exported beside the layout
from modhub.config import latest_checkpoint as latest_checkpoint
from modhub.config import list_checkpoints as list_checkpoints
from modhub.errors import ArtifactCorrupt, ConfigError, NotFound, UnsafeFormat
from modhub.nn.ema import EMA

SCHEMA_VERSION = 1
TENSORS_FILE = "tensors.safetensors"
STATE_FILE = "state.json"
INDEX_FILE = "index.json"
#: ``<dir>/step-000001000/``, complete once its index is written (find them with :func:`latest_checkpoint`)
CHECKPOINTS = CheckpointLayout(prefix="step-", marker=INDEX_FILE)
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
_MARKERS = ("__tensor__", "__ndarray__", "__tuple__", "__items__", "__float__")


# --------------------------------------------------------------------------- codec


class _Encoder:
    """Moves every tensor of a nested structure into ``tensors`` and returns JSON that points at them."""

    def __init__(self) -> None:
        self.tensors: dict[str, Tensor] = {}
        self._storages: set[int] = set()

    def put(self, key: str, tensor: Tensor) -> str:
        if key in self.tensors:
            n = 1
            while f"{key}~{n}" in self.tensors:
                n += 1
            key = f"{key}~{n}"
        t = tensor.detach().to("cpu")
        ptr = t.untyped_storage().data_ptr()
        # safetensors refuses non-contiguous tensors and tensors sharing storage (tied weights, views):
        # copy only those, so a large replay buffer is not duplicated in memory for nothing.
        if not t.is_contiguous() or (ptr in self._storages and t.numel()):
            t = t.clone(memory_format=torch.contiguous_format)
            ptr = t.untyped_storage().data_ptr()
        self._storages.add(ptr)
        self.tensors[key] = t
        return key

    def encode(self, obj: Any, path: str) -> Any:
        if isinstance(obj, Tensor):
            return {"__tensor__": self.put(path, obj)}
        if obj is None or isinstance(obj, bool | str):
            return obj
        if isinstance(obj, int):
            return int(obj)
        if isinstance(obj, float):
            return obj if np.isfinite(obj) else {"__float__": repr(obj)}
        if isinstance(obj, np.ndarray):
            dtype = obj.dtype.str
            arr = obj.astype(np.int64) if obj.dtype.kind == "u" else obj
            return {"__ndarray__": [self.put(path, torch.from_numpy(np.ascontiguousarray(arr))), dtype]}
        if isinstance(obj, np.generic):
            return self.encode(obj.item(), path)
        if isinstance(obj, tuple):
            return {"__tuple__": [self.encode(v, f"{path}/{i}") for i, v in enumerate(obj)]}
        if isinstance(obj, list):
            return [self.encode(v, f"{path}/{i}") for i, v in enumerate(obj)]
        if isinstance(obj, Mapping):
            if all(isinstance(k, str) and not k.startswith("__") for k in obj):
                return {k: self.encode(v, f"{path}/{k}") for k, v in obj.items()}
            return {"__items__": [[self.encode(k, f"{path}/key{i}"), self.encode(v, f"{path}/{k}")]
                                  for i, (k, v) in enumerate(obj.items())]}
        raise ConfigError(
            f"cannot checkpoint a {type(obj).__name__} at {path!r}: only tensors, NumPy arrays, numbers, strings, "
            "None, lists, tuples and dicts are stored (no pickle); convert it or keep it out of the state"
        )


def _decode(obj: Any, tensors: Mapping[str, Tensor]) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if len(obj) == 1:
        (marker, value), = obj.items()
        if marker == "__tensor__":
            return _tensor(tensors, value)
        if marker == "__ndarray__":
            key, dtype = value
            return _tensor(tensors, key).numpy().astype(np.dtype(dtype))
        if marker == "__tuple__":
            return tuple(_decode(v, tensors) for v in value)
        if marker == "__items__":
            return {_hashable(_decode(k, tensors)): _decode(v, tensors) for k, v in value}
        if marker == "__float__":
            return float(value)
    return {k: _decode(v, tensors) for k, v in obj.items()}


def _hashable(key: Any) -> Any:
    return tuple(key) if isinstance(key, list) else key


def _tensor(tensors: Mapping[str, Tensor], key: str) -> Tensor:
    try:
        return tensors[key]
    except KeyError:
        raise ArtifactCorrupt(f"checkpoint state refers to tensor {key!r}, absent from the tensor file") from None


# --------------------------------------------------------------------------- RNG


def capture_rng_state() -> dict[str, Any]:
    """Global RNG states of Python, NumPy and torch (and CUDA when in use), checkpoint-ready."""
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]  # unannotated in torch
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


# --------------------------------------------------------------------------- files


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> None:
    """Write JSON to ``path`` via a temp file, fsync and rename (readers see old or new, never half)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_name(kind: str, name: str) -> None:
    if not _NAME.match(name):
        raise ConfigError(f"{kind} name {name!r} must match [A-Za-z0-9_.-]+ (it becomes a checkpoint key)")




def _refuse_non_safetensors(data: bytes, where: Path) -> None:
    """Refuse anything that is not a safetensors file before a parser sees it.

    A safetensors file is an 8-byte little-endian header length then a JSON object, so byte 8
    is always ``{``; a pickle (``0x80`` PROTO) or a zip (``PK``, torch.save) never passes. The
    first bytes alone cannot decide: a 640-byte safetensors header also starts with ``0x80 0x02``.
    """
    if len(data) < 10 or data[8:9] != b"{":
        kind = ("a pickle stream" if data[:1] == b"\x80" else "a zip archive (torch.save?)" if data[:2] == b"PK"
                else "not a safetensors file")
        raise UnsafeFormat(f"{where} is {kind}; refused without loading it (modhub never unpickles)")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > len(data) - 8:
        raise ArtifactCorrupt(f"{where} is truncated: its header claims {header_len} bytes")


def checkpoint_path(directory: str | os.PathLike[str], step: int) -> Path:
    """Where the checkpoint of ``step`` completed updates lives (whether or not it exists)."""
    return CHECKPOINTS.path(directory, step)


# --------------------------------------------------------------------------- save


def save_checkpoint(
    directory: str | os.PathLike[str],
    step: int,
    *,
    modules: Mapping[str, nn.Module] | None = None,
    optimizers: Mapping[str, Optimizer] | None = None,
    schedulers: Mapping[str, LRScheduler] | None = None,
    emas: Mapping[str, EMA] | None = None,
    extra_state: Mapping[str, Any] | None = None,
    tensors: Mapping[str, Tensor] | None = None,
    include_rng: bool = True,
    keep: int | None = 2,
) -> Path:
    """Write the checkpoint of ``step`` atomically under ``directory``; prune to the newest ``keep``.

    ``extra_state`` may hold tensors, arrays and tuples anywhere (the codec splits them out);
    ``tensors`` are stored as they are under their own keys (large buffers: a replay buffer).
    ``include_rng`` records Python's, NumPy's and torch's global RNG states as of this call.
    """
    if step < 0:
        raise ConfigError(f"checkpoint step must be >= 0, got {step}")
    if keep is not None and keep < 1:
        raise ConfigError(f"keep must be >= 1 (or None to keep all), got {keep}")
    enc = _Encoder()
    state: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "step": step,
        "torch_version": torch.__version__,
        "code_version": code_version(),
        "modules": {},
        "optimizers": {},
        "schedulers": {},
        "emas": {},
        "tensors": {},
    }
    for name, module in (modules or {}).items():
        _check_name("module", name)
        state["modules"][name] = {k: enc.put(f"module/{name}/{k}", v) for k, v in module.state_dict().items()}
    for name, opt in (optimizers or {}).items():
        _check_name("optimizer", name)
        state["optimizers"][name] = enc.encode(opt.state_dict(), f"optim/{name}")
    for name, sched in (schedulers or {}).items():
        _check_name("scheduler", name)
        state["schedulers"][name] = enc.encode(sched.state_dict(), f"sched/{name}")
    for name, ema in (emas or {}).items():
        _check_name("ema", name)
        state["emas"][name] = {"config": ema.config.model_dump(mode="json"),
                               "state": {k: enc.put(f"ema/{name}/{k}", v) for k, v in ema.state_dict().items()}}
    for key, tensor in (tensors or {}).items():
        state["tensors"][key] = enc.put(f"tensor/{key}", tensor)
    state["extra"] = enc.encode(dict(extra_state or {}), "extra")
    state["rng"] = enc.encode(capture_rng_state(), "rng") if include_rng else None

    state_bytes = json.dumps(state, sort_keys=True, allow_nan=False).encode()
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
    final = checkpoint_path(root, step)
    try:
        st_save_file(enc.tensors, tmp / TENSORS_FILE, metadata={"modhub.checkpoint": str(SCHEMA_VERSION)})
        with open(tmp / TENSORS_FILE, "rb+") as fh:
            os.fsync(fh.fileno())
        blob_sha, blob_size = hash_file(tmp / TENSORS_FILE)
        _write_synced(tmp / STATE_FILE, state_bytes)
        index = {
            "schema_version": SCHEMA_VERSION,
            "step": step,
            "files": {
                TENSORS_FILE: {"sha256": blob_sha, "bytes": blob_size},
                STATE_FILE: {"sha256": _sha256(state_bytes), "bytes": len(state_bytes)},
            },
        }
        _write_synced(tmp / INDEX_FILE, json.dumps(index, indent=1, sort_keys=True).encode())
        _fsync_dir(tmp)
        if final.exists():
            # Re-saving a step (after resuming from an older checkpoint): move the old one aside first,
            # since a directory cannot be renamed over a non-empty one.
            old = Path(tempfile.mkdtemp(prefix=".old-", dir=root))
            os.rename(final, old / final.name)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep is not None:
        for old_ckpt in list_checkpoints(root, CHECKPOINTS)[:-keep]:
            shutil.rmtree(old_ckpt, ignore_errors=True)
    return final


# --------------------------------------------------------------------------- load


@dataclass(frozen=True)
class Checkpoint:
    """What :func:`load_checkpoint` read; modules/optimisers/schedulers/EMAs given were restored in place."""

    path: Path
    step: int
    extra_state: dict[str, Any]
    tensors: dict[str, Tensor]
    rng_state: dict[str, Any] | None
    module_names: tuple[str, ...]
    info: dict[str, Any] = field(default_factory=dict)


def read_checkpoint_files(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """Verify a checkpoint directory and return its decoded-ready state JSON and raw tensors."""
    ckpt = Path(path)
    if not ckpt.exists():
        raise NotFound(f"no checkpoint at {ckpt}")
    if ckpt.is_file():
        if ckpt.suffix == ".safetensors":
            ckpt = ckpt.parent
        else:
            raise UnsafeFormat(f"{ckpt} is not a modhub checkpoint directory (safetensors + JSON); refused, "
                               "nothing was unpickled")
    index_path = ckpt / INDEX_FILE
    if not index_path.is_file():
        raise ArtifactCorrupt(f"{ckpt} has no {INDEX_FILE}: incomplete or not a modhub checkpoint")
    try:
        index = json.loads(index_path.read_bytes())
        files = index["files"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ArtifactCorrupt(f"{index_path} is not a valid checkpoint index: {exc}") from None
    if set(files) != {TENSORS_FILE, STATE_FILE}:
        raise UnsafeFormat(f"{index_path} lists {sorted(files)}; a checkpoint holds exactly "
                           f"{TENSORS_FILE} and {STATE_FILE}")
    if index.get("schema_version") != SCHEMA_VERSION:
        raise ArtifactCorrupt(f"{ckpt}: checkpoint schema {index.get('schema_version')!r}, "
                              f"this code reads {SCHEMA_VERSION}")
    for name in files:
        if not (ckpt / name).is_file():
            raise ArtifactCorrupt(f"{ckpt}: {name} is missing")
    state_raw = (ckpt / STATE_FILE).read_bytes()
    rec = files[STATE_FILE]
    if _sha256(state_raw) != rec.get("sha256") or len(state_raw) != rec.get("bytes"):
        raise ArtifactCorrupt(f"{ckpt / STATE_FILE} does not match the sha256/size in {INDEX_FILE}: the file was "
                              "modified or damaged")
    # Hash-checked against the index before any byte is parsed, then sniffed, then parsed from those bytes.
    blob = (ckpt / TENSORS_FILE).read_bytes()
    rec = files[TENSORS_FILE]
    if _sha256(blob) != rec.get("sha256") or len(blob) != rec.get("bytes"):
        raise ArtifactCorrupt(f"{ckpt / TENSORS_FILE} does not match the sha256/size in {INDEX_FILE}: the file was "
                              "modified or damaged")
    _refuse_non_safetensors(blob, ckpt / TENSORS_FILE)
    try:
        tensors = st_load(blob)
    except SafetensorError as exc:
        raise ArtifactCorrupt(f"{ckpt / TENSORS_FILE}: unreadable safetensors file: {exc}") from None
    try:
        state = json.loads(state_raw)
    except ValueError as exc:
        raise ArtifactCorrupt(f"{ckpt / STATE_FILE}: invalid JSON: {exc}") from None
    if state.get("step") != index.get("step"):
        raise ArtifactCorrupt(f"{ckpt}: index says step {index.get('step')}, state says {state.get('step')}")
    return state, tensors


def _same_names(kind: str, wanted: Mapping[str, Any], stored: Mapping[str, Any], where: Path) -> None:
    if set(wanted) != set(stored):
        raise ConfigError(f"{where}: checkpoint holds {kind} {sorted(stored)}, the caller has {sorted(wanted)}; "
                          "resume with the same algorithm configuration")


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    modules: Mapping[str, nn.Module] | None = None,
    optimizers: Mapping[str, Optimizer] | None = None,
    schedulers: Mapping[str, LRScheduler] | None = None,
    emas: Mapping[str, EMA] | None = None,
    restore_rng: bool = False,
) -> Checkpoint:
    """Verify and read a checkpoint, restoring the given objects in place (names must match exactly).

    Passing ``None`` for a group skips it (e.g. load only weights for inference); passing a
    mapping requires the checkpoint to hold exactly those names. ``restore_rng`` sets the global
    RNGs to the saved states (the loop does this last, after everything else is restored).
    """
    ckpt = Path(path)
    state, tensors = read_checkpoint_files(ckpt)
    if ckpt.is_file():
        ckpt = ckpt.parent
    try:
        if modules is not None:
            _same_names("modules", modules, state["modules"], ckpt)
            for name, module in modules.items():
                sd = {k: _tensor(tensors, key) for k, key in state["modules"][name].items()}
                module.load_state_dict(sd, strict=True)
        if optimizers is not None:
            _same_names("optimizers", optimizers, state["optimizers"], ckpt)
            for name, opt in optimizers.items():
                opt.load_state_dict(_decode(state["optimizers"][name], tensors))
        if schedulers is not None:
            _same_names("schedulers", schedulers, state["schedulers"], ckpt)
            for name, sched in schedulers.items():
                sched.load_state_dict(_decode(state["schedulers"][name], tensors))
        if emas is not None:
            _same_names("EMAs", emas, state["emas"], ckpt)
            for name, ema in emas.items():
                stored_cfg = state["emas"][name]["config"]
                if stored_cfg != ema.config.model_dump(mode="json"):
                    raise ConfigError(f"{ckpt}: EMA {name!r} was saved with {stored_cfg}, "
                                      f"the caller's is {ema.config.model_dump(mode='json')}")
                ema.load_state_dict({k: _tensor(tensors, key) for k, key in state["emas"][name]["state"].items()})
    except (RuntimeError, ValueError, KeyError) as exc:
        raise ConfigError(f"{ckpt}: checkpoint does not fit the given objects: {exc}") from None
    rng = _decode(state["rng"], tensors) if state.get("rng") is not None else None
    if restore_rng:
        if rng is None:
            raise ConfigError(f"{ckpt}: saved without RNG state (include_rng=False); cannot restore it")
        restore_rng_state(rng)
    return Checkpoint(
        path=ckpt,
        step=int(state["step"]),
        extra_state=_decode(state["extra"], tensors),
        tensors={k: _tensor(tensors, key) for k, key in state["tensors"].items()},
        rng_state=rng,
        module_names=tuple(state["modules"]),
        info={"torch_version": state.get("torch_version"), "code_version": state.get("code_version")},
    )
