"""The safetensors file format, read and written one tensor at a time (used for HF folders and our own checkpoints).

Layout: an unsigned little-endian 64-bit header length N, N bytes of JSON ({key: {dtype, shape, data_offsets:
[begin, end]}, "__metadata__": {...}}), then the raw little-endian data, offsets relative to its start.
Reading uses positioned reads (os.preadv) into an array the caller may reuse, not a memory map, so the pages of
tensors already copied out do not stay resident in this process and no fresh pages are faulted in per tensor.
A header is checked (its length against the file and a 100 MiB cap, every byte range against its shape and the file
size) before anything is allocated for it.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import struct
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import ml_dtypes
import numpy as np

from mvlad_jax.errors import CheckpointError

DTYPES = {"BF16": np.dtype(ml_dtypes.bfloat16), "F16": np.dtype(np.float16), "F32": np.dtype(np.float32),
          "F64": np.dtype(np.float64), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
          "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(np.bool_),
          "U16": np.dtype(np.uint16), "U32": np.dtype(np.uint32), "U64": np.dtype(np.uint64)}
NAMES = {dtype: name for name, dtype in DTYPES.items()}
MAX_HEADER_BYTES = 100 * 1024 * 1024
Spec = tuple[str, tuple[int, ...], np.dtype]  # (key, shape, dtype) of a tensor to write


@dataclasses.dataclass(frozen=True)
class TensorInfo:
  """Where one tensor lives: its file, safetensors dtype name, shape, and byte range in the file."""

  file: Path
  dtype: str
  shape: tuple[int, ...]
  begin: int
  end: int

  def layer(self, index: int) -> "TensorInfo":
    """The ``index``-th slice along axis 0 (contiguous in C order): one layer of a stacked parameter."""
    step = (self.end - self.begin) // self.shape[0]
    return TensorInfo(self.file, self.dtype, self.shape[1:], self.begin + index * step, self.begin + (index + 1) * step)


def read_header(path: Path) -> dict[str, TensorInfo]:
  """Every tensor's dtype, shape and byte range; a malformed file is a CheckpointError naming it."""
  path = Path(path)
  try:
    size = path.stat().st_size
    with open(path, "rb") as f:
      (length,) = struct.unpack("<Q", f.read(8))
      if length > min(size - 8, MAX_HEADER_BYTES):
        raise ValueError(f"header length {length} exceeds the file")
      header = json.loads(f.read(length))
    if not isinstance(header, dict):
      raise ValueError("the header is not a JSON object")
  except (OSError, struct.error, ValueError) as e:
    raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
  start = 8 + length
  out = {}
  for key, entry in header.items():
    if key == "__metadata__":
      continue
    try:
      dtype, shape, (begin, end) = entry["dtype"], tuple(int(s) for s in entry["shape"]), entry["data_offsets"]
      begin, end = int(begin), int(end)
    except (KeyError, TypeError, ValueError):
      raise CheckpointError(f"{path}: malformed header entry for {key!r}") from None
    itemsize = DTYPES[dtype].itemsize if dtype in DTYPES else None
    if itemsize is not None and end - begin != math.prod(shape) * itemsize or not 0 <= begin <= end <= size - start:
      raise CheckpointError(f"{path}: tensor {key!r} has a byte range {begin}..{end} inconsistent with its "
                            f"shape {shape} or the file size")
    out[key] = TensorInfo(path, dtype, shape, start + begin, start + end)
  return out


def _bytes(array: np.ndarray) -> memoryview:
  return memoryview(array.reshape(-1).view(np.uint8))


def read_tensor(info: TensorInfo, out: np.ndarray | None = None) -> np.ndarray:
  """The tensor's data, in ``out`` (C-contiguous, its shape and dtype) when given, else in a fresh array."""
  if info.dtype not in DTYPES:
    raise CheckpointError(f"{info.file}: unsupported safetensors dtype {info.dtype}")
  dtype = DTYPES[info.dtype]
  out = np.empty(info.shape, dtype) if out is None else out
  buffer, got = _bytes(out), 0
  try:
    fd = os.open(info.file, os.O_RDONLY)
    try:
      while got < len(buffer):
        n = os.preadv(fd, [buffer[got:]], info.begin + got)
        if n == 0:
          break
        got += n
    finally:
      os.close(fd)
  except OSError as e:
    raise CheckpointError(f"{info.file}: read failed ({e.strerror or e})") from None
  if got != len(buffer):
    raise CheckpointError(f"{info.file}: truncated tensor data")
  return out


def header_bytes(specs: Sequence[Spec], metadata: dict[str, str] | None = None) -> tuple[bytes, list[int]]:
  """(the file's first bytes: length + JSON header, padded so data starts 8-byte aligned; each tensor's absolute
  data offset)."""
  header: dict[str, Any] = {"__metadata__": metadata or {"format": "pt"}}
  offset, offsets = 0, []
  for key, shape, dtype in specs:
    size = math.prod(shape) * np.dtype(dtype).itemsize
    header[key] = {"dtype": NAMES[np.dtype(dtype)], "shape": list(shape), "data_offsets": [offset, offset + size]}
    offsets.append(offset)
    offset += size
  blob = json.dumps(header, separators=(",", ":")).encode()
  blob += b" " * (-len(blob) % 8)
  return struct.pack("<Q", len(blob)) + blob, [8 + len(blob) + o for o in offsets]


def group_by_size(specs: Sequence[Spec], max_bytes: int) -> list[list[Spec]]:
  """Splits ``specs``, in order, into files of at most ``max_bytes`` of data (a bigger tensor gets its own)."""
  groups: list[list[Spec]] = [[]]
  size = 0
  for spec in specs:
    nbytes = math.prod(spec[1]) * np.dtype(spec[2]).itemsize
    if groups[-1] and size + nbytes > max_bytes:
      groups.append([])
      size = 0
    groups[-1].append(spec)
    size += nbytes
  return [group for group in groups if group]


def allocate(fd: int, size: int) -> None:
  """Reserves ``size`` bytes for the file up front: a full disk fails here, before any data is written, and the
  writes that follow cost the kernel ~3x less CPU (no block allocation per write). Skipped where unsupported."""
  try:
    os.posix_fallocate(fd, 0, size)
  except OSError as e:
    if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
      raise


def pwrite_all(fd: int, array: np.ndarray, offset: int) -> None:
  """Writes ``array``'s bytes (C order) at ``offset`` of file descriptor ``fd``."""
  buffer, done = _bytes(np.ascontiguousarray(array)), 0
  while done < len(buffer):
    done += os.pwrite(fd, buffer[done:], offset + done)


def write_safetensors(path: Path, specs: Sequence[Spec],
                      produce: Callable[[str], np.ndarray | Iterable[np.ndarray]],
                      metadata: dict[str, str] | None = None) -> None:
  """Writes tensors ``specs`` (key, shape, dtype) in order, then fsyncs. ``produce(key)`` gives the tensor, or its
  pieces along axis 0 one after another (each is written before the next is asked for, so a producer may reuse
  one scratch array); the pieces must add up to the spec's shape and have its dtype."""
  head, offsets = header_bytes(specs, metadata)
  try:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
      allocate(fd, offsets[-1] + math.prod(specs[-1][1]) * np.dtype(specs[-1][2]).itemsize if specs else len(head))
      pwrite_all(fd, np.frombuffer(head, np.uint8), 0)
      for (key, shape, dtype), offset in zip(specs, offsets):
        pieces = produce(key)
        whole = isinstance(pieces, np.ndarray)
        rows = 0
        for piece in [pieces] if whole else pieces:
          if (piece.shape != tuple(shape) if whole else piece.shape[1:] != tuple(shape[1:])
              or rows + len(piece) > shape[0]) or piece.dtype != np.dtype(dtype):
            raise CheckpointError(f"{path.name}: tensor {key!r} came out {piece.shape} {piece.dtype}, "
                                  f"expected {tuple(shape)} {np.dtype(dtype)}")
          pwrite_all(fd, piece, offset + (rows * piece[:1].nbytes if piece.ndim else 0))
          rows += len(piece) if piece.ndim else 1
        if rows != (shape[0] if shape else 1):
          raise CheckpointError(f"{path.name}: tensor {key!r} came out with {rows} rows, expected {tuple(shape)}")
      os.fsync(fd)
    finally:
      os.close(fd)
  except OSError as e:
    raise CheckpointError(f"{path}: write failed ({e.strerror or e})") from None
