"""Atomic writes (temp file + rename) and a restricted unpickler for files we did not write."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from mvlad_jax.errors import ConfigError, DataError, MvladError


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def require_local(value: str, what: str) -> None:
  """Raises ConfigError for a URL (gs://, s3://, hf://...): every path here is read and written with the local file
  system (atomic renames included), which would otherwise silently turn 'gs://b/x' into a local folder 'gs:/b/x'."""
  if isinstance(value, str) and _URL.match(value.strip()):
    raise ConfigError(f"{what}: {value!r} is a URL; mvlad_jax reads and writes local paths: mount the bucket on every "
                      "host (e.g. gcsfuse, or a shared filesystem) and pass the mounted path")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
  """Writes ``data`` to ``path`` so that a crash leaves either the old file or the new one, never a part."""
  with atomic_file(path, "wb") as f:
    f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
  atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 2) -> None:
  atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb") -> Iterator[io.IOBase]:
  """Yields a file object on a temp file next to ``path``; renamed onto ``path`` only if the block succeeds.

  For writers that want a file handle (numpy.savez, PIL, matplotlib).
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, mode) as f:
      yield f
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


@contextlib.contextmanager
def atomic_directory(path: str | Path) -> Iterator[Path]:
  """Yields a fresh temp directory beside ``path``; it replaces ``path`` only if the block succeeds.

  An existing ``path`` is kept until the new one is complete, then removed.
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
  try:
    yield tmp
    if path.exists():
      old = path.with_name(f".{path.name}.old.{os.getpid()}")
      os.replace(path, old)
      os.replace(tmp, path)
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.replace(tmp, path)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def read_json(path: str | Path, what: str = "file", error: type[MvladError] = DataError) -> Any:
  """Reads a JSON file; a missing or malformed file is a one-line ``error`` naming it (``what`` says what it is)."""
  path = Path(path)
  try:
    return json.loads(path.read_text())
  except FileNotFoundError:
    raise error(f"{what} not found: {path}") from None
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise error(f"{path}: malformed JSON ({e})") from None


class _NumpyOnlyUnpickler(pickle.Unpickler):
  """Allows numpy arrays, numpy scalars/dtypes and Python builtin containers; nothing else can be constructed."""

  _ALLOWED = {
      ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
      ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
      ("numpy._core.multiarray", "scalar"), ("numpy", "float64"), ("numpy", "float32"), ("numpy", "int64"),
      ("numpy", "int32"), ("numpy", "bool_"), ("numpy.dtypes", "Float64DType"), ("numpy.dtypes", "Float32DType"),
      ("numpy.dtypes", "Int64DType"), ("numpy.dtypes", "Int32DType"), ("numpy.dtypes", "BoolDType"),
      ("numpy.dtypes", "StrDType"), ("numpy.dtypes", "ObjectDType"), ("numpy.dtypes", "UInt8DType"),
      ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"), ("builtins", "complex"),
      ("collections", "OrderedDict"), ("_codecs", "encode"),
  }

  def find_class(self, module: str, name: str) -> Any:
    if (module, name) in self._ALLOWED:
      return super().find_class(module, name)
    raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays and builtins are allowed")


def load_untrusted_pickle(path: str | Path) -> Any:
  """Loads a pickle we did not write, allowing only numpy arrays and builtin containers."""
  path = Path(path)
  try:
    with open(path, "rb") as f:
      return _NumpyOnlyUnpickler(f).load()
  except FileNotFoundError:
    raise DataError(f"file not found: {path}") from None
  except (pickle.UnpicklingError, EOFError, ValueError) as e:
    raise DataError(f"{path}: cannot load as a numpy-only pickle ({e})") from None
