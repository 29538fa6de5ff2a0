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
import threading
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


def copy_range(source: TensorInfo, fd: int, offset: int) -> None:
  """Copies ``source``'s bytes into file descriptor ``fd`` at ``offset`` inside the kernel (copy_file_range: no
  user-space buffer, one copy instead of a read and a write); falls back to a read and a write where unsupported."""
  size, done = source.end - source.begin, 0
  src = os.open(source.file, os.O_RDONLY)
  try:
    while done < size:
      try:
        n = os.copy_file_range(src, fd, size - done, source.begin + done, offset + done)
      except OSError as e:
        if e.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL):
          raise
        n = 0
      if n == 0:  # unsupported here, or the source is shorter than its header says: the plain way checks
        rest = TensorInfo(source.file, "U8", (size - done,), source.begin + done, source.end)
        pwrite_all(fd, read_tensor(rest), offset + done)
        return
      done += n
  finally:
    os.close(src)


def start_writeback(fd: int, offset: int, size: int) -> None:
  """Starts writing a finished range back to the disk now (asynchronously), so that the closing fsync does not wait
  for the whole file; the pages stay cached until written."""
  try:
    os.posix_fadvise(fd, offset, size, os.POSIX_FADV_DONTNEED)
  except OSError:
    pass


class Writer:
  """Safetensors files written by position: each file's header first (every shape is known up front), then each
  tensor, one layer (index on axis 0) of it, or a run of its rows, at its place, in any order and from any thread;
  nothing is held in memory. ``close()`` checks that every tensor was written in full and fsyncs. Files are created
  new (an existing path is an error); their sizes are reserved up front (``allocate``)."""

  def __init__(self, files: Sequence[tuple[Path, Sequence[Spec]]], metadata: dict[str, str] | None = None):
    self.files: list[tuple[int, Path]] = []  # (open file descriptor, its path)
    self.where: dict[str, tuple[int, int, tuple[int, ...], np.dtype, Path]] = {}
    self.done: dict[str, int] = {}
    self.lock = threading.Lock()
    for path, specs in files:
      path = Path(path)
      try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.files.append((fd, path))
        head, offsets = header_bytes(specs, metadata)
        end = offsets[-1] + math.prod(specs[-1][1]) * np.dtype(specs[-1][2]).itemsize if specs else len(head)
        allocate(fd, end)
        pwrite_all(fd, np.frombuffer(head, np.uint8), 0)
      except OSError as e:
        self._close_fds()
        raise CheckpointError(f"{path}: write failed ({e.strerror or e})") from None
      for (key, shape, dtype), offset in zip(specs, offsets):
        self.where[key] = (fd, offset, tuple(shape), np.dtype(dtype), path)
        self.done[key] = 0

  def _place(self, key: str, shape: tuple[int, ...], dtype, row: int | None, layer: bool) -> tuple[int, int, Path]:
    """(fd, byte offset) of ``shape``-shaped data of ``key`` at row ``row`` (None: the whole tensor; ``layer``: the
    data is one index of axis 0, else a run of rows), after checking it fits."""
    fd, offset, want, want_dtype, path = self.where[key]
    if row is None:
      ok, rows = tuple(shape) == want, 0
    elif layer:
      ok, rows = tuple(shape) == want[1:] and 0 <= row < want[0], row
    else:
      ok, rows = tuple(shape[1:]) == want[1:] and 0 <= row and row + shape[0] <= want[0], row
    if not ok or np.dtype(dtype) != want_dtype:
      where = "" if row is None else f" {'layer' if layer else 'row'} {row}"
      raise CheckpointError(f"{path.name}: tensor {key!r}{where} came out {tuple(shape)} {np.dtype(dtype)}, "
                            f"expected {want} {want_dtype}")
    row_bytes = math.prod(want[1:]) * want_dtype.itemsize if want else 0
    return fd, offset + rows * row_bytes, path

  def _io(self, path: Path, fn, *args) -> None:
    try:
      fn(*args)
    except OSError as e:
      raise CheckpointError(f"{path}: write failed ({e.strerror or e})") from None

  def _count(self, key: str, nbytes: int) -> None:
    with self.lock:
      self.done[key] += nbytes

  def write(self, key: str, value: np.ndarray, row: int | None = None, layer: bool = False) -> None:
    """Writes ``value`` as tensor ``key`` (``row`` None), as its index ``row`` on axis 0 (``layer``), or as its rows
    from ``row`` on."""
    fd, offset, path = self._place(key, value.shape, value.dtype, row, layer)
    self._io(path, pwrite_all, fd, value, offset)
    start_writeback(fd, offset, value.nbytes)
    self._count(key, value.nbytes)

  def copy(self, key: str, source: TensorInfo, row: int | None = None, layer: bool = False) -> None:
    """Like ``write``, with the bytes of ``source`` (same shape and dtype) copied file to file (``copy_range``)."""
    if source.dtype not in DTYPES:
      raise CheckpointError(f"{source.file}: unsupported safetensors dtype {source.dtype}")
    fd, offset, path = self._place(key, source.shape, DTYPES[source.dtype], row, layer)
    self._io(path, copy_range, source, fd, offset)
    start_writeback(fd, offset, source.end - source.begin)
    self._count(key, source.end - source.begin)

  def close(self) -> None:
    for key, (fd, _, shape, dtype, path) in self.where.items():
      if self.done[key] != math.prod(shape) * dtype.itemsize:
        raise CheckpointError(f"{path}: tensor {key!r} was not written in full")
    for fd, path in self.files:
      self._io(path, os.fsync, fd)
    self._close_fds()

  def _close_fds(self) -> None:
    while self.files:
      os.close(self.files.pop()[0])

  def __enter__(self) -> "Writer":
    return self

  def __exit__(self, kind, *_) -> None:
    if kind is None:
      self.close()
    else:
      self._close_fds()


def write_safetensors(path: Path, specs: Sequence[Spec],
                      produce: Callable[[str], np.ndarray | Iterable[np.ndarray]],
                      metadata: dict[str, str] | None = None) -> None:
  """Writes a new safetensors file of tensors ``specs`` (key, shape, dtype), then fsyncs. ``produce(key)`` gives
  the tensor, or its pieces along axis 0 one after another (each is written before the next is asked for, so a
  producer may reuse one scratch array)."""
  with Writer([(Path(path), specs)], metadata) as writer:
    for key, shape, _ in specs:
      pieces = produce(key)
      if isinstance(pieces, np.ndarray):
        writer.write(key, pieces)
        continue
      rows = 0
      for piece in pieces:
        writer.write(key, piece, rows)
        rows += len(piece)
