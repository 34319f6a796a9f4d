"""The content-addressed blob store: ``<home>/blobs/sha256/ab/cdef...``, read-only files.

Correctness comes from unique temporary names, fsync, atomic rename and hashes, not from
file locks (which silently do nothing on several network filesystems). Every blob is written
to a unique file under ``<home>/tmp`` (same filesystem as ``blobs/``), fsynced, made
read-only, then renamed into place; the database row is inserted only after that. A crash
therefore leaves at worst a stale temp file or an unreferenced blob, both removed by gc after
a grace period, never a row without its blob.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from modhub.artifacts.safefile import CHUNK
from modhub.errors import ArtifactCorrupt

_HEX64 = re.compile(r"[0-9a-f]{64}")
CRASHPOINT_ENV = "MODHUB_CRASHPOINT"


def crashpoint(name: str) -> None:
    """Test hook: die abruptly here when ``MODHUB_CRASHPOINT`` names this point.

    Used by the crash tests to kill a real process between the blob write and the row insert;
    ``os._exit`` skips every cleanup handler, exactly like a SIGKILL would.
    """
    if os.environ.get(CRASHPOINT_ENV) == name:
        os._exit(137)


@dataclass(frozen=True)
class StoredBlob:
    """A blob in the store: its sha256 (its name), size in bytes and path."""

    sha256: str
    size: int
    path: Path


class BlobStore:
    """Blobs named by their sha256, plus the temporary area they are staged in."""

    def __init__(self, blob_root: Path, tmp_root: Path) -> None:
        self.root = blob_root / "sha256"
        self.tmp = tmp_root

    def path_for(self, sha256: str) -> Path:
        if not _HEX64.fullmatch(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256[2:]

    def exists(self, sha256: str) -> bool:
        return self.path_for(sha256).is_file()

    def new_tmp(self) -> Path:
        """A fresh, unique temp file name under ``tmp/`` (not created): where bytes are staged.

        A hub server streams an upload here; whatever happens to the process, a partial upload
        is never anywhere but ``tmp/``, and gc removes it after its grace period.
        """
        self.tmp.mkdir(parents=True, exist_ok=True)
        return self.tmp / f"{os.getpid()}-{uuid.uuid4().hex}.partial"

    def commit(self, tmp: Path, sha256: str) -> Path:
        """Move a fully written, fsynced temp file whose bytes hash to ``sha256`` into place."""
        os.chmod(tmp, stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
        dest = self.path_for(sha256)
        dest.parent.mkdir(parents=True, exist_ok=True)
        # Replacing an existing blob is harmless (same bytes) and heals one that was damaged.
        os.replace(tmp, dest)
        _fsync_dir(dest.parent)
        return dest

    def put(self, write: Callable[[IO[bytes]], tuple[str, int]], expected_sha256: str | None = None) -> StoredBlob:
        """Stage bytes produced by ``write(f) -> (sha256, size)`` and move them into place.

        If ``expected_sha256`` is given and the bytes hash differently, nothing is stored and
        :class:`ArtifactCorrupt` is raised.
        """
        tmp = self.new_tmp()
        try:
            with open(tmp, "xb") as f:
                sha, size = write(f)
                f.flush()
                os.fsync(f.fileno())
            crashpoint("blob-written")
            if expected_sha256 is not None and sha != expected_sha256:
                raise ArtifactCorrupt(f"content hashes to {sha}, expected {expected_sha256}")
            dest = self.commit(tmp, sha)
        finally:
            tmp.unlink(missing_ok=True)
        crashpoint("blob-stored")
        return StoredBlob(sha256=sha, size=size, path=dest)

    def put_file(self, src: Path, expected_sha256: str | None = None) -> StoredBlob:
        """Copy a file in, hashing while copying."""

        def copy(f: IO[bytes]) -> tuple[str, int]:
            return copy_hashed(src, f)

        return self.put(copy, expected_sha256)

    def put_stream(self, src: IO[bytes], expected_sha256: str | None = None) -> StoredBlob:
        def copy(f: IO[bytes]) -> tuple[str, int]:
            h = hashlib.sha256()
            size = 0
            while chunk := src.read(CHUNK):
                h.update(chunk)
                f.write(chunk)
                size += len(chunk)
            return h.hexdigest(), size

        return self.put(copy, expected_sha256)

    def remove(self, sha256: str) -> None:
        self.path_for(sha256).unlink(missing_ok=True)

    def iter_blobs(self) -> Iterator[tuple[str, Path]]:
        """Every file under the blob root: (sha256 it is named for, or '' if misnamed; path)."""
        if not self.root.exists():
            return
        for sub in sorted(self.root.iterdir()):
            if not sub.is_dir():
                yield "", sub
                continue
            for p in sorted(sub.iterdir()):
                name = sub.name + p.name
                yield (name if _HEX64.fullmatch(name) and len(sub.name) == 2 else ""), p

    def iter_tmp(self) -> Iterator[Path]:
        if self.tmp.exists():
            yield from sorted(p for p in self.tmp.iterdir() if p.is_file())


def copy_hashed(src: Path, f: IO[bytes]) -> tuple[str, int]:
    """Copy ``src`` into open file ``f``: (sha256, size) of exactly the bytes copied."""
    h = hashlib.sha256()
    size = 0
    with open(src, "rb") as s:
        while chunk := s.read(CHUNK):
            h.update(chunk)
            f.write(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def age_seconds(p: Path) -> float:
    try:
        return time.time() - p.stat().st_mtime
    except FileNotFoundError:
        return 0.0


def copy_out(src: Path, dest: Path, expected_sha256: str) -> None:
    """Copy a blob out to ``dest`` atomically, verifying its hash on the way (user-writable copy)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex}.partial")
    try:
        with open(tmp, "xb") as f:
            sha, _ = copy_hashed(src, f)
            f.flush()
            os.fsync(f.fileno())
        if sha != expected_sha256:
            raise ArtifactCorrupt(f"blob {src} is corrupt or was modified: its sha256 is {sha}, "
                                  f"expected {expected_sha256}; nothing was written to {dest}")
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


__all__ = ["BlobStore", "StoredBlob", "age_seconds", "copy_hashed", "copy_out", "crashpoint"]
