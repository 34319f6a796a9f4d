"""A strict, streaming reader and writer of the safetensors container.

Why our own instead of ``safetensors.torch.save/load``: (1) we must refuse pickles, zips and
damaged files *before* any parser sees them, with a message that names the file; (2) hashes
are computed while the bytes stream, so a 100 MB dataset is never held twice just to hash it;
(3) the bytes are deterministic (sorted header keys, fixed tensor order), so identical content
always has the identical sha256 and dedup works. The files are plain safetensors: the
``safetensors`` library reads ours and we read its (tests check both directions).

Layout: 8-byte little-endian header length N, N bytes of JSON (space-padded to a multiple of
8), then the tensor bytes, contiguous, with no holes and nothing after the last tensor.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from modhub.errors import ArtifactCorrupt, UnsafeFormat

#: safetensors caps the header at 100 MB; anything larger is not a safetensors file.
MAX_HEADER = 100 * 1024 * 1024
CHUNK = 1 << 20

# safetensors dtype -> (numpy dtype used for the bytes, item size). BF16 has no numpy dtype:
# its bytes travel as little-endian int16 and become torch.bfloat16 on the torch side.
_DTYPES: dict[str, np.dtype[Any]] = {
    "F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "F16": np.dtype("<f2"), "BF16": np.dtype("<i2"),
    "I64": np.dtype("<i8"), "I32": np.dtype("<i4"), "I16": np.dtype("<i2"), "I8": np.dtype("i1"),
    "U8": np.dtype("u1"), "BOOL": np.dtype("?"),
}
_NP_TO_ST: dict[str, str] = {
    "float64": "F64", "float32": "F32", "float16": "F16", "int64": "I64", "int32": "I32",
    "int16": "I16", "int8": "I8", "uint8": "U8", "bool": "BOOL",
}


@dataclass(frozen=True)
class TensorInfo:
    """One tensor's entry in the header."""

    dtype: str
    shape: tuple[int, ...]
    begin: int
    end: int


@dataclass(frozen=True)
class Header:
    """A validated safetensors header."""

    header_len: int
    tensors: dict[str, TensorInfo]
    metadata: dict[str, str]

    @property
    def data_start(self) -> int:
        return 8 + self.header_len

    @property
    def data_len(self) -> int:
        return max((t.end for t in self.tensors.values()), default=0)


def sniff(prefix: bytes | bytearray, source: str) -> None:
    r"""Refuse well-known non-safetensors formats by their magic bytes, before any parsing.

    Give at least the first 9 bytes when the file has them. A pickle starts ``\x80 <protocol 0-5>``,
    but so does a valid safetensors file whose header length is 128, 384, 640 ... 1408 bytes (the
    length is little-endian: 128 = ``80 00 ...``, 384 = ``80 01 ...``); byte 8, the first header
    byte, tells them apart: ``{`` is the JSON header, never a pickle opcode after a protocol byte.
    """
    if (prefix[:1] == b"\x80" and len(prefix) > 1 and prefix[1] <= 5) and prefix[8:9] != b"{":
        raise UnsafeFormat(f"{source} is a Python pickle stream, not safetensors; modhub never unpickles "
                           "(convert the weights to safetensors with code you trust)")
    if prefix[:4] == b"PK\x03\x04":
        raise UnsafeFormat(f"{source} is a zip archive (a torch.save .pt/.pth checkpoint?), not safetensors; "
                           "modhub never unpickles (convert it to safetensors with code you trust)")
    if prefix[:6] == b"\x93NUMPY":
        raise UnsafeFormat(f"{source} is a NumPy .npy file, not safetensors")
    if prefix[:4] == b"\x89HDF":
        raise UnsafeFormat(f"{source} is an HDF5 file, not safetensors (datasets are converted by `modhub data`)")


def parse_header(raw: bytes | bytearray, file_size: int, source: str) -> Header:
    """Validate the first ``8 + N`` bytes of a file of ``file_size`` bytes.

    ``raw`` must hold at least the 8 length bytes; if it holds fewer than ``8 + N`` the file is
    truncated. Every structural rule of the format is checked here, so a file that passes can
    be sliced into tensors without further checks.
    """
    sniff(raw[:9], source)
    if file_size < 8 or len(raw) < 8:
        raise ArtifactCorrupt(f"{source} is truncated or empty ({file_size} bytes): not a safetensors file")
    (n,) = struct.unpack("<Q", raw[:8])
    first = raw[8:9]
    if n < 2 or n > MAX_HEADER or (first and first != b"{"):
        raise UnsafeFormat(f"{source} is not a safetensors file (implausible header length {n} or no JSON header)")
    if 8 + n > file_size or len(raw) < 8 + n:
        raise ArtifactCorrupt(f"{source} is truncated: its header needs {8 + n} bytes, the file has {file_size}")
    try:
        obj = json.loads(raw[8 : 8 + n].decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, ValueError) as exc:
        raise UnsafeFormat(f"{source} is not a safetensors file: its header is not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise UnsafeFormat(f"{source} is not a safetensors file: its header is not a JSON object")
    metadata = obj.pop("__metadata__", {})
    if not isinstance(metadata, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                 for k, v in metadata.items()):
        raise ArtifactCorrupt(f"{source}: safetensors __metadata__ must map strings to strings")
    tensors: dict[str, TensorInfo] = {}
    for name, entry in obj.items():
        tensors[name] = _tensor_info(name, entry, source)
    spans = sorted((t.begin, t.end, name) for name, t in tensors.items())
    pos = 0
    for begin, end, name in spans:
        if begin != pos:
            raise ArtifactCorrupt(f"{source}: tensor {name!r} starts at byte {begin}, expected {pos} (hole or overlap)")
        pos = end
    data_len = file_size - 8 - n
    if pos > data_len:
        raise ArtifactCorrupt(f"{source} is truncated: tensor data needs {pos} bytes after the header, "
                              f"the file has {data_len}")
    if pos < data_len:
        raise ArtifactCorrupt(f"{source} has {data_len - pos} unexpected bytes after the last tensor")
    return Header(header_len=n, tensors=tensors, metadata=dict(metadata))


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def _tensor_info(name: str, entry: Any, source: str) -> TensorInfo:
    if not name:
        raise ArtifactCorrupt(f"{source}: a tensor has an empty name")
    if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
        raise ArtifactCorrupt(f"{source}: tensor {name!r} needs exactly dtype, shape and data_offsets")
    dtype, shape, offs = entry["dtype"], entry["shape"], entry["data_offsets"]
    if dtype not in _DTYPES:
        raise ArtifactCorrupt(f"{source}: tensor {name!r} has unsupported dtype {dtype!r}; "
                              f"supported: {sorted(_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                                              for d in shape):
        raise ArtifactCorrupt(f"{source}: tensor {name!r} has an invalid shape {shape!r}")
    if (not isinstance(offs, list) or len(offs) != 2
            or not all(isinstance(o, int) and not isinstance(o, bool) for o in offs) or not 0 <= offs[0] <= offs[1]):
        raise ArtifactCorrupt(f"{source}: tensor {name!r} has invalid data_offsets {offs!r}")
    count = 1
    for d in shape:
        count *= d
    if count * _DTYPES[dtype].itemsize != offs[1] - offs[0]:
        raise ArtifactCorrupt(f"{source}: tensor {name!r} declares shape {shape} {dtype} "
                              f"but spans {offs[1] - offs[0]} bytes")
    return TensorInfo(dtype=dtype, shape=tuple(shape), begin=offs[0], end=offs[1])


# --------------------------------------------------------------------------------------- reading


def read_header_hashed(path: Path, source: str | None = None) -> tuple[Header, str, int]:
    """Parse the header and hash the whole file in one streaming pass (tensors never loaded)."""
    src = source or str(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, on every path
    except FileNotFoundError:
        raise ArtifactCorrupt(f"{src} does not exist") from None
    with f:
        return read_stream_header_hashed(f, os.fstat(f.fileno()).st_size, src)


def read_stream_header_hashed(f: IO[bytes], size: int, source: str) -> tuple[Header, str, int]:
    """:func:`read_header_hashed` for an open stream of ``size`` bytes (e.g. a bundle's tar member).

    Reads to the end: the sha256 covers every byte, and a stream longer or shorter than ``size``
    is reported as truncated or trailing bytes.
    """
    h = hashlib.sha256()
    head = f.read(8)
    h.update(head)
    if len(head) == 8:
        (n,) = struct.unpack("<Q", head)
        if 2 <= n <= MAX_HEADER:
            rest = f.read(n)
            h.update(rest)
            head += rest
    header = parse_header(head, size, source)  # sniffs the first 9 bytes before parsing anything
    read = len(head)
    while chunk := f.read(CHUNK):
        h.update(chunk)
        read += len(chunk)
    if read != size:
        raise ArtifactCorrupt(f"{source} is {read} bytes long, {size} were expected (truncated or changed while read)")
    return header, h.hexdigest(), size


def read_file_bytes(path: Path, source: str | None = None) -> tuple[bytearray, str]:
    """The whole file and its sha256, read once (the hash covers exactly the bytes we parse).

    A ``bytearray`` filled in place: the decoded arrays are views of it (writable, no second
    copy), so loading a 100 MB dataset artifact holds 100 MB, not twice that at its peak.
    """
    try:
        with path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = bytearray(size)
            got = f.readinto(data)
    except FileNotFoundError:
        raise ArtifactCorrupt(f"{source or path} does not exist") from None
    if got != size:
        raise ArtifactCorrupt(f"{source or path} is {got} bytes long, {size} were expected (changed while read)")
    return data, hashlib.sha256(data).hexdigest()


def decode_numpy(data: bytes | bytearray, header: Header) -> dict[str, np.ndarray]:
    """Slice validated bytes into writable NumPy arrays (BF16 comes back as int16 bits).

    From a ``bytearray`` (what :func:`read_file_bytes` returns) the arrays are views sharing it;
    from immutable ``bytes`` they are copies.
    """
    out: dict[str, np.ndarray] = {}
    base = header.data_start
    shared = isinstance(data, bytearray)
    for name, t in header.tensors.items():
        dt = _DTYPES[t.dtype]
        count = (t.end - t.begin) // dt.itemsize
        arr = np.frombuffer(data, dtype=dt, count=count, offset=base + t.begin).reshape(t.shape)
        if not shared:
            arr = arr.copy()
        out[name] = arr.astype(dt.newbyteorder("="), copy=False)
    return out


def decode_torch(data: bytes | bytearray, header: Header) -> dict[str, Any]:
    """Slice validated bytes into torch tensors."""
    import torch

    arrays = decode_numpy(data, header)
    out: dict[str, Any] = {}
    for name, arr in arrays.items():
        t = torch.from_numpy(arr)
        out[name] = t.view(torch.bfloat16) if header.tensors[name].dtype == "BF16" else t
    return out


# --------------------------------------------------------------------------------------- writing


def _as_numpy(name: str, value: Any) -> tuple[str, np.ndarray]:
    """(safetensors dtype, contiguous little-endian array) for a torch tensor or NumPy array."""
    if isinstance(value, np.ndarray):
        arr = value
        st = _NP_TO_ST.get(arr.dtype.name)
        if st is None:
            raise UnsafeFormat(f"tensor {name!r} has dtype {arr.dtype}, which safetensors cannot store; "
                               f"use one of {sorted(_NP_TO_ST)}")
    else:
        try:
            import torch
        except ImportError:  # pragma: no cover - torch is a hard dependency
            torch = None  # type: ignore[assignment]
        if torch is None or not isinstance(value, torch.Tensor):
            raise UnsafeFormat(f"tensor {name!r} is a {type(value).__name__}; expected a torch.Tensor or numpy array")
        t = value.detach().cpu().contiguous()
        if t.dtype == torch.bfloat16:
            return "BF16", _c_order(t.view(torch.int16).numpy()).astype("<i2", copy=False)
        arr = t.numpy()
        st = _NP_TO_ST.get(arr.dtype.name)
        if st is None:
            raise UnsafeFormat(f"tensor {name!r} has dtype {t.dtype}, which safetensors cannot store")
    return st, _c_order(arr).astype(_DTYPES[st], copy=False)


def _c_order(arr: np.ndarray) -> np.ndarray:
    """C-contiguous, same shape.

    Not ``np.ascontiguousarray``: it returns ndim >= 1, so a scalar (shape ``()``, e.g. a step counter
    or a temperature) would come back as shape ``[1]``.
    """
    return arr if arr.flags.c_contiguous else np.array(arr, order="C", copy=True)


def build_header(tensors: Mapping[str, Any], metadata: Mapping[str, str]) -> tuple[bytes, list[np.ndarray]]:
    """The padded header bytes and the arrays in file order (largest items first, then by name)."""
    prepared: dict[str, tuple[str, np.ndarray]] = {}
    for name, value in tensors.items():
        if not isinstance(name, str) or not name or name == "__metadata__":
            raise UnsafeFormat(f"invalid tensor name {name!r}")
        prepared[name] = _as_numpy(name, value)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
        raise UnsafeFormat("safetensors metadata must map strings to strings")
    order = sorted(prepared, key=lambda n: (-_DTYPES[prepared[n][0]].itemsize, n))
    entries: dict[str, Any] = {}
    pos = 0
    for name in order:
        st, arr = prepared[name]
        entries[name] = {"dtype": st, "shape": list(arr.shape), "data_offsets": [pos, pos + arr.nbytes]}
        pos += arr.nbytes
    if metadata:
        entries["__metadata__"] = dict(metadata)
    text = json.dumps(entries, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text, [prepared[n][1] for n in order]


def _chunks(arr: np.ndarray) -> Iterator[memoryview]:
    # bytes of a C-contiguous array; numpy's stubs do not declare ndarray a Buffer
    flat = memoryview(arr.reshape(-1).view(np.uint8).data) if arr.size else memoryview(b"")
    for i in range(0, len(flat), CHUNK):
        yield flat[i : i + CHUNK]


def write_stream(f: IO[bytes], tensors: Mapping[str, Any], metadata: Mapping[str, str]) -> tuple[str, int]:
    """Write a safetensors file to an open binary file, hashing as it goes: (sha256, size)."""
    head, arrays = build_header(tensors, metadata)
    h = hashlib.sha256(head)
    f.write(head)
    size = len(head)
    for arr in arrays:
        for chunk in _chunks(arr):
            h.update(chunk)
            f.write(chunk)
            size += len(chunk)
    return h.hexdigest(), size
