"""Interleaved best-of timing for the benchmarks (imported by the scripts in this folder, run as files).

Importing it turns on JAX's persistent compilation cache (mvlad_jax/compile_cache.py; MVLAD_COMPILE_CACHE=off turns
it off): the timed calls always follow an untimed warm-up, so the cache changes only a script's start-up; cold vs
warm compilation is measured by benchmarks/bench_compile_cache.py.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mvlad_jax import compile_cache  # noqa: E402

compile_cache.enable()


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
