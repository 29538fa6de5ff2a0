"""Asks the kernel to read file ranges into the page cache ahead of use (posix_fadvise WILLNEED): the disk works
while this process does something else. Standard library only, so `mvlad convert` can start it before the heavy
imports (jax, flax, ml_dtypes: about 1.5 CPU seconds) and overlap the first reads with them."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Iterable

START_BYTES = 512 * 1024 ** 2  # read ahead at start-up (the first files), while the converter imports


def advise(path: str | Path, offset: int, size: int) -> None:
  """Starts reading ``size`` bytes of ``path`` from ``offset`` into the page cache; never fails."""
  try:
    fd = os.open(path, os.O_RDONLY)
  except OSError:
    return
  try:
    os.posix_fadvise(fd, offset, size, os.POSIX_FADV_WILLNEED)
  except OSError:
    pass
  finally:
    os.close(fd)


def start(paths: Iterable[Path], limit: int = START_BYTES) -> None:
  """Reads ahead the first ``limit`` bytes of ``paths`` (in order) on a background thread."""
  def run():
    left = limit
    for path in paths:
      try:
        size = min(Path(path).stat().st_size, left)
      except OSError:
        continue
      advise(path, 0, size)
      left -= size
      if left <= 0:
        return

  threading.Thread(target=run, name="mvlad-readahead", daemon=True).start()


def convert_inputs(direction: str, source: str | Path) -> list[Path]:
  """The safetensors files `mvlad convert DIRECTION` reads first from ``source``, in name order."""
  folder = Path(source) / ("state" if direction == "jax-to-hf" else "")
  try:
    return sorted(folder.glob("*.safetensors"))
  except OSError:
    return []
