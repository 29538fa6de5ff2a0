"""The safetensors file format, read and written one tensor at a time.

Layout: an unsigned little-endian 64-bit header length N, N bytes of JSON ({key: {dtype, shape, data_offsets:
[begin, end]}, "__metadata__": {...}}), then the raw little-endian data, offsets relative to its start.
Reading uses plain positioned reads (np.fromfile) rather than a memory map, so the pages of tensors already copied
out do not stay resident in this process: converting holds one tensor beyond its output arrays.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from pathlib import Path
from typing import Any, Callable, Sequence

import ml_dtypes
import numpy as np

from mvlad_jax.errors import CheckpointError

DTYPES = {"BF16": np.dtype(ml_dtypes.bfloat16), "F16": np.dtype(np.float16), "F32": np.dtype(np.float32),
          "F64": np.dtype(np.float64), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
          "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(np.bool_)}
NAMES = {dtype: name for name, dtype in DTYPES.items()}
MAX_HEADER_BYTES = 100 * 1024 * 1024


@dataclasses.dataclass(frozen=True)
class TensorInfo:
  """Where one tensor lives: its file, safetensors dtype name, shape, and byte range in the file."""

  file: Path
  dtype: str
  shape: tuple[int, ...]
  begin: int
  end: int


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
  except (OSError, struct.error, ValueError) as e:
    raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
  start = 8 + length
  out = {}
  for key, entry in header.items():
    if key == "__metadata__":
      continue
    try:
      dtype, shape, (begin, end) = entry["dtype"], tuple(int(s) for s in entry["shape"]), entry["data_offsets"]
    except (KeyError, TypeError, ValueError):
      raise CheckpointError(f"{path}: malformed header entry for {key!r}") from None
    itemsize = DTYPES[dtype].itemsize if dtype in DTYPES else None
    if itemsize is not None and end - begin != math.prod(shape) * itemsize or not 0 <= begin <= end <= size - start:
      raise CheckpointError(f"{path}: tensor {key!r} has a byte range {begin}..{end} inconsistent with its "
                            f"shape {shape} or the file size")
    out[key] = TensorInfo(path, dtype, shape, start + begin, start + end)
  return out


def read_tensor(info: TensorInfo) -> np.ndarray:
  """The tensor's data as a fresh numpy array."""
  if info.dtype not in DTYPES:
    raise CheckpointError(f"{info.file}: unsupported safetensors dtype {info.dtype}")
  dtype = DTYPES[info.dtype].newbyteorder("<")
  count = math.prod(info.shape)
  with open(info.file, "rb") as f:
    data = np.fromfile(f, dtype=dtype, count=count, offset=info.begin)
  if data.size != count:
    raise CheckpointError(f"{info.file}: truncated tensor data")
  return data.astype(DTYPES[info.dtype], copy=False).reshape(info.shape)


def write_safetensors(path: Path, specs: Sequence[tuple[str, tuple[int, ...], np.dtype]],
                      produce: Callable[[str], np.ndarray], metadata: dict[str, str] | None = None) -> None:
  """Writes tensors ``specs`` (key, shape, dtype) in order, calling ``produce(key)`` for each one's data."""
  header: dict[str, Any] = {"__metadata__": metadata or {"format": "pt"}}
  offset = 0
  for key, shape, dtype in specs:
    size = math.prod(shape) * np.dtype(dtype).itemsize
    header[key] = {"dtype": NAMES[np.dtype(dtype)], "shape": list(shape), "data_offsets": [offset, offset + size]}
    offset += size
  blob = json.dumps(header, separators=(",", ":")).encode()
  blob += b" " * (-len(blob) % 8)  # the data starts 8-byte aligned
  with open(path, "wb") as f:
    f.write(struct.pack("<Q", len(blob)))
    f.write(blob)
    for key, shape, dtype in specs:
      array = np.ascontiguousarray(produce(key))
      if array.shape != tuple(shape) or array.dtype != np.dtype(dtype):
        raise CheckpointError(f"{path.name}: tensor {key!r} came out {array.shape} {array.dtype}, "
                              f"expected {tuple(shape)} {np.dtype(dtype)}")
      array.astype(array.dtype.newbyteorder("<"), copy=False).tofile(f)
