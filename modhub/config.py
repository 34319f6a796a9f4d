"""Foundation for every typed configuration, plus run-level reproducibility helpers.

d3rlpy's rule, taken here: config -> create -> object, and the config is saved with the
weights, so a component is rebuilt from its own manifest, never from code defaults that may
change. All configs derive from :class:`FrozenConfig` (immutable, unknown keys rejected).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import os
import random
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, TypeAdapter, ValidationError

from modhub.errors import ConfigError

_T = TypeVar("_T")


class FrozenConfig(BaseModel):
    """Immutable, strict pydantic base for configs and manifests."""

    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=())

    def digest(self) -> str:
        """sha256 of the canonical JSON form: equal configs give equal digests."""
        return canonical_digest(self.model_dump(mode="json"))


def parse_config(adapter: TypeAdapter[_T], config: Any, what: str) -> _T:
    """A config of a tagged union from its dict form (a manifest, a checkpoint) or the config itself.

    The one parser behind ``parse_schedule_config``, ``parse_sampler_config`` and
    ``parse_inference_config``: an existing config comes back as it is, a dict is validated, and a
    bad one is a :class:`ConfigError` naming ``what`` it should have been.
    """
    try:
        return adapter.validate_python(config)
    except ValidationError as exc:
        raise ConfigError(f"invalid {what} config {config!r}: {exc}") from None


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the one canonical text form of a value."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def canonical_digest(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def hash_file(path: str | Path, chunk: int = 1 << 20) -> tuple[str, int]:
    """Streaming sha256 (hex) and size of a file: the one file hash every layer uses."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            size += len(block)
    return h.hexdigest(), size


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes."""
    return hash_file(path)[0]


@dataclass(frozen=True)
class CheckpointLayout:
    """How a kind of run names its checkpoint folders, and which file, written last, marks one complete.

    A checkpoint is a folder ``<prefix><step>`` (the step zero-padded to 9 digits) built elsewhere
    and renamed into place; it counts once its ``marker`` file exists. The offline training loop
    (:mod:`modhub.training.checkpoint`) and the online behaviour trainer (:mod:`modhub.behaviour.trainer`)
    keep different files in their folders, so each declares its layout, and both find and prune
    their checkpoints with the one :func:`list_checkpoints` / :func:`latest_checkpoint`.
    """

    prefix: str
    marker: str

    def path(self, directory: str | os.PathLike[str], step: int) -> Path:
        """Where the checkpoint of ``step`` lives under ``directory`` (whether or not it exists)."""
        return Path(directory) / f"{self.prefix}{step:09d}"

    def step_of(self, name: str) -> int | None:
        """The step a folder name stands for, or ``None`` when it is not one of this layout's folders."""
        m = re.fullmatch(re.escape(self.prefix) + r"(\d{9,})", name)
        return int(m.group(1)) if m else None


def list_checkpoints(directory: str | os.PathLike[str], layout: CheckpointLayout) -> list[Path]:
    """The complete checkpoints of ``layout`` in ``directory``, oldest first (temp and half-written ones skipped)."""
    root = Path(directory)
    if not root.is_dir():
        return []
    found = [(step, p) for p in root.iterdir()
             if (step := layout.step_of(p.name)) is not None and p.is_dir() and (p / layout.marker).is_file()]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike[str], layout: CheckpointLayout) -> Path | None:
    """The newest complete checkpoint of ``layout`` in ``directory``, or ``None`` when there is none yet."""
    found = list_checkpoints(directory, layout)
    return found[-1] if found else None


def latest_step(directory: str | os.PathLike[str], layout: CheckpointLayout) -> int | None:
    """The step of the newest complete checkpoint in ``directory``, or ``None`` when there is none yet."""
    last = latest_checkpoint(directory, layout)
    return layout.step_of(last.name) if last is not None else None


@functools.cache
def code_version() -> str:
    """Package version plus git commit (and ``+dirty``) when run from a checkout.

    Recorded in every artifact so a result can be traced to the code that made it.
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("modhub")
    except PackageNotFoundError:
        pkg = "0+unknown"
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return pkg
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return pkg
    return f"{pkg}+g{sha}{'.dirty' if dirty else ''}"


def set_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads (default from ``MODHUB_THREADS``, itself default 1)."""
    import torch

    from modhub.settings import get_settings

    n = threads if threads is not None else get_settings().threads
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


#: What ``--device`` accepts: ``auto`` (CUDA when torch sees a GPU, else the CPU), ``cpu``, ``cuda``, ``cuda:N``.
DEVICE_CHOICES: tuple[str, ...] = ("auto", "cpu", "cuda")


def resolve_device(spec: str | None = "auto") -> str:
    """The device a run uses, as torch names it (``"cpu"``, ``"cuda"``, ``"cuda:1"``); ``auto`` picks CUDA if present.

    Why one function: training, evaluation and ``bench speed`` must agree on what ``auto``
    means, and asking for CUDA where torch has none must fail before any work, with the reason.
    """
    import torch

    from modhub.errors import ConfigError

    name = (spec or "auto").strip().lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {spec!r} asked for, but this torch ({torch.__version__}) sees no CUDA GPU; "
                              "use --device cpu (or auto)")
        index = int(name[5:]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise ConfigError(f"device {spec!r}: torch sees {torch.cuda.device_count()} CUDA device(s)")
        return name
    raise ConfigError(f"unknown device {spec!r}; expected auto, cpu, cuda or cuda:N")


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy and torch; return a NumPy generator for explicit use.

    Prefer passing the returned generator (or a ``torch.Generator``) around over relying on
    global state; the global seeding is there so third-party code is reproducible too.
    """
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for a package whose public names live in heavy submodules.

    ``exports`` maps each public name to the submodule (relative to ``package``) defining it. The
    submodule is imported on first access (PEP 562), so ``import modhub.data.scores`` or a registry
    command does not import torch through ``modhub/data/__init__.py``; an import error in the
    submodule is raised at that access, unchanged. Packages list the same names under
    ``TYPE_CHECKING`` so type checkers and readers see where each comes from.
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        sys.modules[package].__dict__[name] = value  # later lookups skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted({*sys.modules[package].__dict__, *exports})

    return __getattr__, __dir__
