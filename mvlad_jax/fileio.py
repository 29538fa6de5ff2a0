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


def atomic_write_text(path: str | Path, text: str) -> None:
  """Writes ``text`` to ``path`` so that a crash leaves either the old file or the new one, never a part."""
  with atomic_file(path, "wb") as f:
    f.write(text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
  atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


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
    old = path.with_name(f".{path.name}.old.{os.getpid()}")
    if path.exists():
      os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def remove_stray_temporaries(folder: str | Path, recursive: bool = False) -> list[Path]:
  """Removes what a killed atomic write left in ``folder`` (``.NAME.*.tmp`` files and folders, ``.NAME.old.PID``).

  Only for a folder no live writer uses (a training workdir under its lock). Returns what was removed."""
  folder = Path(folder)
  if not folder.is_dir():
    return []
  candidates = folder.rglob(".*") if recursive else folder.glob(".*")
  removed = []
  for path in list(candidates):
    if path.name.endswith(".tmp") or re.fullmatch(r"\..+\.old\.\d+", path.name):
      if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
      else:
        with contextlib.suppress(FileNotFoundError):
          path.unlink()
      removed.append(path)
  return removed


def atomic_write_files(contents: dict[str | Path, bytes]) -> None:
  """Writes several files so that none is replaced unless all were written (temp files first, then the renames)."""
  with contextlib.ExitStack() as stack:
    for path, data in contents.items():
      stack.enter_context(atomic_file(path, "wb")).write(data)


def read_json(path: str | Path, what: str = "file", error: type[MvladError] = DataError,
              unique_keys: bool = False, missing: str = "") -> Any:
  """Reads a JSON file; a missing or malformed file is a one-line ``error`` naming it (``what`` says what it is).

  ``unique_keys``: an object with the same key twice is an error too (json keeps the last one silently).
  ``missing``: the message for a missing file, when it should say more than "WHAT not found: PATH"."""
  path = Path(path)

  def pairs(items):
    seen = set()
    for key, _ in items:
      if key in seen:
        raise error(f"{path}: key {key!r} appears twice")
      seen.add(key)
    return dict(items)

  try:
    return json.loads(path.read_text(), object_pairs_hook=pairs if unique_keys else None)
  except FileNotFoundError:
    raise error(missing or f"{what} not found: {path}") from None
  except IsADirectoryError:
    raise error(f"{path}: is a folder, expected a {what}") from None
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


# ----------------------------------------------------------------------------------------------------------------------
# Outputs: never replace what the user did not ask to replace

OUTPUT_MARKER = ".mvlad-output"  # inside a folder a command wrote: {"command": "convert hf-to-jax"}
FILE_MARKERS = ".mvlad-outputs.json"  # beside the files commands wrote: {"metrics.json": "evaluate", ...}


def add_force_argument(parser) -> None:
  """--force, the one spelling for every command with --out."""
  parser.add_argument("--force", action="store_true",
                      help="replace an earlier output of this same command at --out (never anything else)")


def _marks(path: Path) -> dict:
  """The output record at ``path`` (a marker or a registry): {} when it is missing, unreadable or not an object."""
  try:
    record = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError, UnicodeDecodeError):
    return {}
  return record if isinstance(record, dict) else {}


def check_output(out: str | Path, command: str, *, inputs: tuple = (), force: bool = False, kind: str = "dir",
                 adds: tuple[str, ...] | None = None, roots: tuple = ()) -> Path:
  """Refuses (ConfigError, one line) an --out that would destroy something the user did not ask to replace.

  Refused: ``out`` equal to one of ``inputs``, inside one or holding one; for ``kind="dir"`` an existing file or a
  non-empty folder, and for ``kind="file"`` an existing file or folder, that no earlier ``mvlad COMMAND`` marked;
  an earlier output of ``command`` unless ``force``. ``adds``: names a folder output adds to a folder it may share
  with earlier runs of the same command (data prepare's SPLIT.*): only these are replaced, so --force is needed
  only when one of them exists. ``roots``: input folders an output may lie inside (a nuScenes root, a training
  workdir), refused only when ``out`` is one or holds one. Call it before any work; ``mark_output`` after success.
  """
  out = Path(out)
  target = out.resolve()
  for given, strict in [(g, True) for g in inputs] + [(g, False) for g in roots]:
    if given in (None, ""):
      continue
    source = Path(given).resolve()
    if target == source or (strict and source in target.parents):
      raise ConfigError(f"--out {out} is the input {given}" + (" or lies inside it" if strict else "")
                        + ": choose another place")
    if target in source.parents:
      raise ConfigError(f"--out {out} holds the input {given}, which replacing it would delete: choose another place")
  if not out.exists() and not out.is_symlink():
    return out
  if kind == "dir":
    if not out.is_dir():
      raise ConfigError(f"refusing to replace {out}: it is a file, and `mvlad {command}` writes a folder there")
    if not any(out.iterdir()):
      return out
  elif out.is_dir():
    raise ConfigError(f"refusing to replace {out}: it is a folder, and `mvlad {command}` writes a file there")
  # The command that wrote ``out`` (None: no command of ours marked it).
  marker, key = (out / OUTPUT_MARKER, "command") if out.is_dir() else (out.parent / FILE_MARKERS, out.name)
  previous = _marks(marker).get(key)
  if previous != command:
    was = f" (it was written by `mvlad {previous}`)" if previous else ""
    raise ConfigError(f"refusing to replace {out}: it is not an earlier output of `mvlad {command}`{was}; "
                      "remove it or choose another --out")
  if not force and (adds is None or any((out / name).exists() for name in adds)):
    raise ConfigError(f"{out} holds an earlier output of `mvlad {command}`: pass --force to replace it")
  return out


def mark_output(out: str | Path, command: str) -> None:
  """Records that ``mvlad COMMAND`` wrote ``out`` (so a later run may replace it with --force)."""
  out = Path(out)
  if out.is_dir():
    atomic_write_json(out / OUTPUT_MARKER, {"command": command})
    return
  registry = out.parent / FILE_MARKERS
  atomic_write_json(registry, {**_marks(registry), out.name: command})
