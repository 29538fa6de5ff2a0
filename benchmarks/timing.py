"""Interleaved best-of timing for the benchmarks (imported by the scripts in this folder, run as files)."""

from __future__ import annotations

import time
from typing import Any, Callable


def best_times(fns: dict[str, Callable[[], Any]], repeats: int) -> tuple[dict[str, float], dict[str, Any]]:
  """Best wall time of each function over ``repeats`` timed calls, run in turn (load from other work hits all of
  them alike) after an untimed warm-up (compilation); also the results of the warm-up calls."""
  results = {name: fn() for name, fn in fns.items()}
  best = {name: float("inf") for name in fns}
  for _ in range(repeats):
    for name, fn in fns.items():
      start = time.perf_counter()
      fn()
      best[name] = min(best[name], time.perf_counter() - start)
  return best, results
