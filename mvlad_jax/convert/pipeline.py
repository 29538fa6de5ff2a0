"""The conversion's inner loop: tensor jobs run over two reused scratch arrays, with reads, transforms and writes
overlapping on two threads while the working set stays two tensors (used by mvlad_jax.convert.engine). Each array
is placed at the ``phase`` its file position asks for, so that safetensors_io moves it with O_DIRECT.

A ``Job`` moves one tensor: ``read`` it into a scratch array, then for each output ``transform`` it (into the other
array, or as a view of the input) and ``write`` the result where it belongs; or ``copy`` it file to file. The
writes go to positioned writers (safetensors_io.Writer), so the order in which they finish does not matter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

from mvlad_jax.convert.safetensors_io import ALIGN


class Scratch:
  """Two reusable arrays (slots 0 and 1) of ``nbytes`` each, the largest tensor: no fresh pages are faulted in per
  tensor, and the working set stays two tensors."""

  def __init__(self, nbytes: int):
    self.buffers = [np.empty(nbytes + ALIGN, np.uint8), np.empty(nbytes + ALIGN, np.uint8)]

  def array(self, slot: int, shape: tuple[int, ...], dtype, phase: int = 0) -> np.ndarray:
    """A ``shape`` array in slot ``slot``, starting ``phase`` bytes into a 4 KiB page."""
    nbytes = math.prod(shape) * np.dtype(dtype).itemsize
    start = (phase - self.buffers[slot].ctypes.data) % ALIGN
    if self.buffers[slot].nbytes < start + nbytes:  # not planned for: a fresh array
      return np.empty(shape, dtype)
    return self.buffers[slot][start:start + nbytes].view(dtype).reshape(shape)

  def slot_of(self, value: np.ndarray) -> int | None:
    """The slot whose memory ``value`` lives in, or None (a fresh array)."""
    return next((i for i, b in enumerate(self.buffers) if b.nbytes and np.may_share_memory(value, b)), None)


Buffer = Callable[..., np.ndarray]  # (shape, dtype, phase=0) -> a scratch array to fill


@dataclasses.dataclass
class Job:
  """One tensor's move. Either ``read(buffer)`` gives its value (read into ``buffer``, or elsewhere) and each of
  ``outputs`` is (transform(value, buffer) -> result, write(result)); or ``copy()`` moves it file to file."""

  read: Callable[[Buffer], np.ndarray] | None = None
  outputs: list[tuple[Callable[[np.ndarray, Buffer], np.ndarray], Callable[[np.ndarray], None]]] = \
      dataclasses.field(default_factory=list)
  copy: Callable[[], None] | None = None


def run_jobs(jobs: list[Job], scratch: Scratch, bar) -> None:
  """Runs ``jobs`` in order with two scratch arrays and one write in flight on a second thread: tensor i's result is
  written while tensor i+1 is read into the other array (large transposes are split over two threads themselves,
  mapping.transpose), so reading, transforming and writing overlap on two cores with the same working set: two
  tensors. File-to-file copies hold no array and run beside the next read."""
  with ThreadPoolExecutor(1, thread_name_prefix="mvlad-write") as writes:
    pending: list = []  # [(future, the slot its result lives in or None)], at most one

    def settle(slot: int | None = -1) -> None:  # waits for the write in flight if it holds ``slot`` (-1: any)
      if pending and (slot == -1 or pending[0][1] == slot):
        pending.pop()[0].result()

    for job in jobs:
      if job.copy is not None:
        settle()
        pending.append((writes.submit(job.copy), None))
        bar.update(1)
        continue
      slot = 1 if pending and pending[0][1] == 0 else 0  # an array no write is reading from
      value = job.read(functools.partial(scratch.array, slot))
      for transform, write in job.outputs:
        other = 1 - slot
        settle(other)
        result = transform(value, functools.partial(scratch.array, other))
        settle()
        pending.append((writes.submit(write, result), scratch.slot_of(result)))
      bar.update(1)
    settle()
