"""JAX's persistent compilation cache (mvlad_jax/compile_cache.py): where it lives, the off switch, and that a second
`mvlad` process reads back what the first one wrote instead of compiling."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvlad_jax import compile_cache

REPO = Path(__file__).resolve().parents[1]

def test_cache_folder_and_off_switch(monkeypatch, tmp_path):
  monkeypatch.delenv("MVLAD_COMPILE_CACHE", raising=False)
  monkeypatch.setenv("MVLAD_CACHE", str(tmp_path / "cache"))
  assert compile_cache.cache_dir() == tmp_path / "cache" / "jax-compile" / compile_cache.host_tag()
  for off in ("off", "0", "False", ""):
    monkeypatch.setenv("MVLAD_COMPILE_CACHE", off)
    assert compile_cache.cache_dir() is None
  monkeypatch.setenv("MVLAD_COMPILE_CACHE", str(tmp_path / "mine"))
  assert compile_cache.cache_dir() == tmp_path / "mine"
  assert compile_cache.host_tag() == compile_cache.host_tag() and "-" in compile_cache.host_tag()


def _entries(folder):
  return sorted(p.name for p in folder.glob("*-cache")) if folder.exists() else []


def _read_times(folder):
  """JAX's LRU cache (on when a max size is set, as compile_cache does) stamps ``KEY-atime`` at every read."""
  return {p.name: p.read_bytes() for p in folder.glob("*-atime")}


def test_second_process_reads_the_cache_and_off_writes_nothing(tmp_path):
  points = tmp_path / "points.npy"
  np.save(points, np.random.default_rng(0).normal(size=(2000, 2)).astype(np.float32))
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR",
                                                          "JAX_ENABLE_COMPILATION_CACHE")}
  for key in [k for k in env if k.startswith("JAX_PERSISTENT_CACHE") or k == "JAX_COMPILATION_CACHE_MAX_SIZE"]:
    del env[key]  # set by this suite's own conftest for its process; the child must set them itself
  # Every program cached, however fast it compiles (the 0.1 s threshold would make the entries depend on the load).
  env.update(PYTHONPATH=str(REPO), MVLAD_COMPILE_CACHE=str(tmp_path / "cc"),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")

  def build(out):
    return subprocess.run([sys.executable, "-m", "mvlad_jax.cli", "codebook", "build", "--waypoints", str(points),
                           "--num-codes", "16", "--seed", "0", "--max-iter", "5", "--out", str(tmp_path / out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)

  cold = build(out="a.npz")
  assert cold.returncode == 0, cold.stderr
  written, stamps = _entries(tmp_path / "cc"), _read_times(tmp_path / "cc")
  assert written and len(stamps) == len(written), "the first process wrote no cache entry"
  warm = build(out="b.npz")
  assert warm.returncode == 0, warm.stderr
  assert _entries(tmp_path / "cc") == written  # nothing new compiled ...
  again = _read_times(tmp_path / "cc")
  assert all(again[name] != stamp for name, stamp in stamps.items())  # ... and every entry was read back
  np.testing.assert_array_equal(np.load(tmp_path / "a.npz")["centroids"], np.load(tmp_path / "b.npz")["centroids"])

  env.update(MVLAD_COMPILE_CACHE="off", MVLAD_CACHE=str(tmp_path / "default"))
  code = ("from mvlad_jax import compile_cache; assert compile_cache.enable() is None; import jax; "
          "jax.jit(lambda x: x * 3)(1.0); print(jax.config.jax_enable_compilation_cache)")
  off = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
  assert off.returncode == 0 and off.stdout.strip() == "False", off.stderr
  assert not (tmp_path / "default").exists() and _entries(tmp_path / "cc") == written


def test_the_suite_runs_with_the_cache():
  import jax

  if compile_cache.cache_dir() is None:
    pytest.skip("MVLAD_COMPILE_CACHE=off")
  assert jax.config.jax_compilation_cache_dir
