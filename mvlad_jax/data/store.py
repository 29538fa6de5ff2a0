"""A compact random-access column store: one memory-mapped .npy per numeric column, packed UTF-8 for text columns.

Layout of a store folder (written atomically, as a whole):
  meta.json                 {"format": "mvlad-store-1", "num_rows": n, "arrays": {name: [dtype, shape]},
                             "texts": [names], "info": {...}}
  NAME.npy                  numeric column, leading axis = row                  (np.load(mmap_mode="r"))
  NAME.utf8 + NAME.offsets.npy  text column: row i is utf8[offsets[i]:offsets[i + 1]]

Reading row i touches only that row's bytes, so a grain source over it is cheap to pickle into workers (it holds paths,
and opens the memory maps lazily in each process).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_directory, read_json

FORMAT = "mvlad-store-1"


def write_store(path: str | Path, arrays: Mapping[str, np.ndarray], texts: Mapping[str, Sequence[str]],
                info: Mapping[str, Any] | None = None) -> Path:
  """Writes the columns to the folder ``path`` (replacing it atomically). All columns must have the same length."""
  lengths = {name: len(a) for name, a in arrays.items()} | {name: len(t) for name, t in texts.items()}
  if len(set(lengths.values())) > 1:
    raise DataError(f"store {path}: columns differ in length: {lengths}")
  num_rows = next(iter(lengths.values())) if lengths else 0
  path = Path(path)
  meta = {"format": FORMAT, "num_rows": num_rows, "arrays": {}, "texts": list(texts), "info": dict(info or {})}
  with atomic_directory(path) as tmp:
    for name, array in arrays.items():
      array = np.ascontiguousarray(array)
      np.save(tmp / f"{name}.npy", array, allow_pickle=False)
      meta["arrays"][name] = [array.dtype.str, list(array.shape[1:])]
    for name, values in texts.items():
      encoded = [v.encode("utf-8") for v in values]
      offsets = np.zeros(len(encoded) + 1, np.int64)
      np.cumsum([len(e) for e in encoded], out=offsets[1:])
      (tmp / f"{name}.utf8").write_bytes(b"".join(encoded))
      np.save(tmp / f"{name}.offsets.npy", offsets, allow_pickle=False)
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
  return path


class Store:
  """Read side of write_store: ``len(store)``, ``store[i] -> dict`` (numpy rows and str), ``store.column(name)``."""

  def __init__(self, path: str | Path):
    self.path = Path(path)
    meta_path = self.path / "meta.json"
    self.meta = read_json(meta_path, missing=f"prepared store not found: {meta_path} (run `mvlad data prepare`)")
    if self.meta.get("format") != FORMAT:
      raise DataError(f"{meta_path}: format {self.meta.get('format')!r} is not {FORMAT!r}")
    self.num_rows = int(self.meta["num_rows"])
    self.array_names = tuple(self.meta["arrays"])
    self.text_names = tuple(self.meta["texts"])
    self.info = self.meta.get("info", {})
    self._arrays: dict[str, np.ndarray] | None = None
    self._texts: dict[str, tuple[np.ndarray, np.ndarray]] | None = None

  def _open(self) -> None:
    """Opens the columns' memory maps on first use (in each process: they are not pickled)."""
    if self._arrays is not None:
      return
    arrays, texts = {}, {}
    for name, (dtype, shape) in self.meta["arrays"].items():
      file = self.path / f"{name}.npy"
      try:
        array = np.load(file, mmap_mode="r", allow_pickle=False)
      except (FileNotFoundError, ValueError) as e:
        raise DataError(f"{file}: cannot open store column ({e})") from None
      if array.dtype.str != dtype or list(array.shape) != [self.num_rows, *shape]:
        raise DataError(f"{file}: {array.dtype.str} {list(array.shape)} != meta {dtype} {[self.num_rows, *shape]}")
      arrays[name] = array
    for name in self.text_names:
      offsets = np.load(self.path / f"{name}.offsets.npy", allow_pickle=False)
      blob = np.memmap(self.path / f"{name}.utf8", dtype=np.uint8, mode="r") if offsets[-1] > 0 else np.zeros(0, np.uint8)
      if len(offsets) != self.num_rows + 1 or offsets[-1] != len(blob):
        raise DataError(f"{self.path / name}.offsets.npy: does not match {name}.utf8")
      texts[name] = (offsets, blob)
    self._arrays, self._texts = arrays, texts

  def __getstate__(self) -> dict:  # pickled into grain workers without the memory maps
    return {**self.__dict__, "_arrays": None, "_texts": None}

  def __len__(self) -> int:
    return self.num_rows

  def column(self, name: str) -> np.ndarray:
    self._open()
    if name not in self._arrays:
      raise DataError(f"{self.path}: no column {name!r} (has {', '.join(self.array_names)})")
    return self._arrays[name]

  def text(self, name: str, index: int) -> str:
    self._open()
    offsets, blob = self._texts[name]
    return bytes(blob[offsets[index]:offsets[index + 1]]).decode("utf-8")

  def __getitem__(self, index: int) -> dict[str, Any]:
    if not 0 <= index < self.num_rows:
      raise IndexError(f"row {index} out of range for {self.num_rows} rows in {self.path}")
    self._open()
    return ({name: np.asarray(array[index]) for name, array in self._arrays.items()}
            | {name: self.text(name, index) for name in self.text_names})
