"""The one canonical byte layout for hashing named arrays (datasets, normalisation stats, sketches).

Why a layout of our own instead of hashing a file: the same content must give the same digest
whatever wrote it (h5py, numpy, safetensors, a different machine's endianness, a strided view),
and a digest must change when *anything* changes, including a dtype or a shape that leaves the
raw bytes equal (``zeros((2, 3))`` and ``zeros((3, 2))`` have the same bytes). So each array is
framed by its name, its explicit little-endian dtype string and its shape, and its data is hashed
as C-contiguous little-endian bytes. A leading tag (``modhub.dataset/1`` ...) keeps digests of
different kinds of object apart, and a canonical JSON header carries non-array fields.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from modhub.config import canonical_json


def little_endian(array: np.ndarray) -> np.ndarray:
    """``array`` as C-contiguous with a little-endian (or byte-order-free) dtype; no copy if already so."""
    dtype = array.dtype
    if dtype.byteorder == ">" or (dtype.byteorder == "=" and np.little_endian is False):
        dtype = dtype.newbyteorder("<")
    return np.ascontiguousarray(array, dtype=dtype)


def dtype_tag(array: np.ndarray) -> str:
    """Explicit dtype string: ``<f4``, ``|b1``, ``<i8``: never the platform-dependent ``=``."""
    return little_endian(array).dtype.str


def hash_arrays(tag: str, header: Mapping[str, Any], arrays: Iterable[tuple[str, np.ndarray]]) -> str:
    """sha256 hex digest of ``tag``, the canonical JSON ``header``, then each ``(name, array)`` in the given order.

    Callers pass arrays in a fixed order of their own (never dict iteration order of user input), so
    the layout is a property of the code, not of how the object happened to be built.
    """
    h = hashlib.sha256()
    h.update(tag.encode("ascii") + b"\n")
    h.update(canonical_json(dict(header)).encode("ascii") + b"\n")
    for name, array in arrays:
        arr = little_endian(np.asarray(array))
        frame = canonical_json({"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape)})
        h.update(frame.encode("ascii") + b"\n")
        # numpy's stub gives ndarray __buffer__ only on Python >= 3.12; it exports the buffer protocol on 3.11 too
        h.update(memoryview(arr).cast("B"))  # type: ignore[arg-type]
    return h.hexdigest()
