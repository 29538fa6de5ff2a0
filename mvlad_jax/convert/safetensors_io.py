"""The safetensors file format, read and written one tensor at a time (used for HF folders and our own checkpoints).

Layout: an unsigned little-endian 64-bit header length N, N bytes of JSON ({key: {dtype, shape, data_offsets:
[begin, end]}, "__metadata__": {...}}), then the raw little-endian data, offsets relative to its start.
Reads are positioned (os.preadv) into an array the caller may reuse, not a memory map: pages of tensors already
copied out do not stay resident. Data moves as its bits (``bits``: bfloat16 as uint16), so the converter never
imports ml_dtypes; ``numpy_dtype`` (the dtypes to compute with) imports it on first use. A transfer of >= 1 MiB moves
its 4 KiB-aligned middle with O_DIRECT when the array starts at its file position's offset within a page
(``phase``): ~0.1 kernel CPU s per 2 GB instead of 1-3 through the page cache, which the rest (and file systems
without O_DIRECT) use. A header is checked (its length against the file and a 100 MiB cap, every byte range
against its shape and the file size) before anything is allocated for it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import json
import math
import os
import struct
import threading
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from mvlad_jax.errors import CheckpointError

NUMPY_NAMES = {"BF16": "bfloat16", "F16": "float16", "F32": "float32", "F64": "float64", "I64": "int64",
               "I32": "int32", "I16": "int16", "I8": "int8", "U8": "uint8", "BOOL": "bool", "U16": "uint16",
               "U32": "uint32", "U64": "uint64"}  # safetensors dtype name -> numpy's name
_BY_NUMPY_NAME = {numpy: name for name, numpy in NUMPY_NAMES.items()}
MAX_HEADER_BYTES = 100 * 1024 * 1024
ALIGN = 4096  # O_DIRECT granularity: file offset, length and memory address of a direct transfer
DIRECT_BYTES = 1024 ** 2  # smaller transfers go through the page cache
Spec = tuple[str, tuple[int, ...], Any]  # (key, shape, dtype: numpy dtype, its name or the safetensors name)


@functools.cache
def numpy_dtype(name: str) -> np.dtype:
  """The numpy dtype to compute with of safetensors dtype ``name``; bfloat16 from ml_dtypes (imported on first use)."""
  if name == "BF16":
    import ml_dtypes
    return np.dtype(ml_dtypes.bfloat16)
  return np.dtype(NUMPY_NAMES[name])


def dtype_name(dtype) -> str:
  """The safetensors name ("BF16") of a numpy dtype, its name ("bfloat16") or a safetensors name."""
  name = dtype if isinstance(dtype, str) else np.dtype(dtype).name
  if name in NUMPY_NAMES:
    return name
  if name not in _BY_NUMPY_NAME:
    raise CheckpointError(f"dtype {name} has no safetensors name ({', '.join(NUMPY_NAMES)})")
  return _BY_NUMPY_NAME[name]


def bits(name: str) -> np.dtype:
  """The numpy dtype that moves safetensors dtype ``name``'s bytes: uint16 for BF16, else its own."""
  return np.dtype("uint16" if name == "BF16" else NUMPY_NAMES[name])


def as_values(array: np.ndarray, name: str) -> np.ndarray:
  """``array`` (of dtype ``name``, maybe as its ``bits``) as numbers to compute with."""
  return array.view(numpy_dtype(name)) if name == "BF16" and array.dtype == np.uint16 else array


def cast(array: np.ndarray, name: str, source: str | None = None) -> np.ndarray:
  """``array`` (of dtype ``source``, maybe as its bits; default: its own dtype) in dtype ``name``, as it is when
  it already has those bytes (no copy)."""
  if (source or dtype_name(array.dtype)) == name or source is None and array.dtype == bits(name):
    return array
  return as_values(array, source or "").astype(numpy_dtype(name))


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
    itemsize = bits(dtype).itemsize if dtype in NUMPY_NAMES else None
    if itemsize is not None and end - begin != math.prod(shape) * itemsize or not 0 <= begin <= end <= size - start:
      raise CheckpointError(f"{path}: tensor {key!r} has a byte range {begin}..{end} inconsistent with its "
                            f"shape {shape} or the file size")
    out[key] = TensorInfo(path, dtype, shape, start + begin, start + end)
  return out


def phase(offset: int) -> int:
  """Where in a 4 KiB page an array must start to move to or from file position ``offset`` with O_DIRECT."""
  return offset % ALIGN


def open_direct(path: Path, flags: int) -> int | None:
  """A second descriptor of ``path`` with O_DIRECT, or None where the file system (or OS) has none."""
  try:
    return os.open(path, flags | os.O_DIRECT)
  except (OSError, AttributeError):
    return None


def _pieces(buffer: memoryview, offset: int, direct: bool) -> list[tuple[memoryview, int, bool]]:
  """(bytes, file position, by O_DIRECT?) covering ``buffer`` placed at ``offset``: its 4 KiB-aligned middle direct
  when ``direct`` and the buffer is large and has the offset's phase; the rest through the page cache."""
  head = -offset % ALIGN
  body = (len(buffer) - head) // ALIGN * ALIGN
  if not direct or len(buffer) < DIRECT_BYTES or body <= 0 or \
      (np.frombuffer(buffer, np.uint8).ctypes.data - offset) % ALIGN:
    return [(buffer, offset, False)]
  return [p for p in ((buffer[:head], offset, False), (buffer[head:head + body], offset + head, True),
                      (buffer[head + body:], offset + head + body, False)) if len(p[0])]


def _transfer(move, fd: int, direct: int | None, buffer: memoryview, offset: int) -> int:
  """Moves ``buffer`` <-> the bytes at ``offset`` with ``move`` (os.preadv / os.pwritev), the aligned middle through
  ``direct`` when possible (one that refuses goes through ``fd``); returns the bytes moved (short at the file's end)."""
  total = 0
  for part, at, by_direct in _pieces(buffer, offset, direct is not None):
    done = 0
    while done < len(part):
      if by_direct:
        try:
          n = move(direct, [part[done:]], at + done)
        except OSError as e:
          if e.errno != errno.EINVAL:
            raise
          n = 0  # e.g. a device with larger sectors
        by_direct = n > 0 and n % ALIGN == 0  # refused or short: the rest through the page cache
        done += n
        continue
      n = move(fd, [part[done:]], at + done)
      if n == 0:
        return total + done
      done += n
    total += done
  return total


def read_tensor(info: TensorInfo, out: np.ndarray | None = None) -> np.ndarray:
  """The tensor's data, in ``out`` (C-contiguous, its shape and dtype or its ``bits``) when given, else in a fresh
  array of its dtype."""
  if info.dtype not in NUMPY_NAMES:
    raise CheckpointError(f"{info.file}: unsupported safetensors dtype {info.dtype}")
  out = np.empty(info.shape, numpy_dtype(info.dtype)) if out is None else out
  buffer = memoryview(out.reshape(-1).view(np.uint8))
  try:
    fd = os.open(info.file, os.O_RDONLY)
    direct = open_direct(info.file, os.O_RDONLY) if len(buffer) >= DIRECT_BYTES else None
    try:
      got = _transfer(os.preadv, fd, direct, buffer, info.begin)
    finally:
      os.close(fd)
      if direct is not None:
        os.close(direct)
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
    name = dtype_name(dtype)
    size = math.prod(shape) * bits(name).itemsize
    header[key] = {"dtype": name, "shape": list(shape), "data_offsets": [offset, offset + size]}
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
    nbytes = math.prod(spec[1]) * bits(dtype_name(spec[2])).itemsize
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


def pwrite_all(fd: int, array: np.ndarray, offset: int, direct: int | None = None) -> None:
  """Writes ``array``'s bytes (C order) at ``offset`` of file descriptor ``fd`` (the aligned middle through
  ``direct``, the same file opened with O_DIRECT, when possible)."""
  _transfer(os.pwritev, fd, direct, memoryview(np.ascontiguousarray(array).reshape(-1).view(np.uint8)), offset)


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
  with contextlib.suppress(OSError):
    os.posix_fadvise(fd, offset, size, os.POSIX_FADV_DONTNEED)


class Writer:
  """Safetensors files written by position: each file's header first (every shape is known up front), then each
  tensor, one layer (index on axis 0) of it, or a run of its rows, at its place, in any order and from any thread;
  nothing is held in memory. ``close()`` checks that every tensor was written in full and fsyncs. Files are created
  new (an existing path is an error); their sizes are reserved up front (``allocate``). A BF16 tensor may be given
  as its ``bits``."""

  def __init__(self, files: Sequence[tuple[Path, Sequence[Spec]]], metadata: dict[str, str] | None = None):
    self.files: list[tuple[int, Path]] = []  # (open file descriptor, its path)
    self.direct: dict[int, int | None] = {}  # file descriptor -> the same file opened with O_DIRECT, if possible
    self.where: dict[str, tuple[int, int, tuple[int, ...], str, Path]] = {}  # key -> (fd, offset, shape, dtype)
    self.done: dict[str, int] = {}
    self.lock = threading.Lock()
    for path, specs in files:
      path = Path(path)
      try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.files.append((fd, path))
        self.direct[fd] = open_direct(path, os.O_WRONLY)
        head, offsets = header_bytes(specs, metadata)
        end = offsets[-1] + math.prod(specs[-1][1]) * bits(dtype_name(specs[-1][2])).itemsize if specs else len(head)
        allocate(fd, end)
        pwrite_all(fd, np.frombuffer(head, np.uint8), 0)
      except OSError as e:
        self._close_fds()
        raise CheckpointError(f"{path}: write failed ({e.strerror or e})") from None
      for (key, shape, dtype), offset in zip(specs, offsets):
        self.where[key] = (fd, offset, tuple(shape), dtype_name(dtype), path)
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
    name = dtype if isinstance(dtype, str) else np.dtype(dtype).name
    if not ok or _BY_NUMPY_NAME.get(name, name) != want_dtype and (isinstance(dtype, str) or
                                                                    np.dtype(dtype) != bits(want_dtype)):
      where = "" if row is None else f" {'layer' if layer else 'row'} {row}"
      raise CheckpointError(f"{path.name}: tensor {key!r}{where} came out {tuple(shape)} {name}, "
                            f"expected {want} {NUMPY_NAMES[want_dtype]}")
    row_bytes = math.prod(want[1:]) * bits(want_dtype).itemsize if want else 0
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
    self._io(path, pwrite_all, fd, value, offset, self.direct[fd])
    start_writeback(fd, offset, value.nbytes)
    self._count(key, value.nbytes)

  def copy(self, key: str, source: TensorInfo, row: int | None = None, layer: bool = False) -> None:
    """Like ``write``, with the bytes of ``source`` (same shape and dtype) copied file to file (``copy_range``)."""
    if source.dtype not in NUMPY_NAMES:
      raise CheckpointError(f"{source.file}: unsupported safetensors dtype {source.dtype}")
    fd, offset, path = self._place(key, source.shape, source.dtype, row, layer)
    self._io(path, copy_range, source, fd, offset)
    start_writeback(fd, offset, source.end - source.begin)
    self._count(key, source.end - source.begin)

  def close(self) -> None:
    for key, (fd, _, shape, dtype, path) in self.where.items():
      if self.done[key] != math.prod(shape) * bits(dtype).itemsize:
        raise CheckpointError(f"{path}: tensor {key!r} was not written in full")
    for fd, path in self.files:
      self._io(path, os.fsync, fd)
    self._close_fds()

  def offset(self, key: str, row: int | None = None) -> int:
    """The file position of ``key``'s data (from its index ``row`` on axis 0): its ``phase`` is where an array to
    write there should start in its page."""
    _, offset, shape, dtype, _ = self.where[key]
    return offset + (row or 0) * math.prod(shape[1:]) * bits(dtype).itemsize

  def _close_fds(self) -> None:
    while self.files:
      fd = self.files.pop()[0]
      os.close(fd)
      if self.direct.get(fd) is not None:
        os.close(self.direct.pop(fd))

  def __enter__(self) -> "Writer":
    return self

  def __exit__(self, kind, *_) -> None:
    if kind is None:
      self.close()
    else:
      self._close_fds()
