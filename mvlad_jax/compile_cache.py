"""JAX's persistent compilation cache for every `mvlad` process, the benchmarks and the tests.

Where: ``$MVLAD_COMPILE_CACHE`` if set to a path; else ``<$MVLAD_CACHE or ~/.cache/mvlad_jax>/jax-compile/<host>``,
the cache folder the synthetic worlds already use. ``MVLAD_COMPILE_CACHE=off`` (or 0 / false / no / none) turns it
off; a ``JAX_COMPILATION_CACHE_DIR`` the user set wins over both.

Why the ``<host>`` subfolder: JAX keys an entry by the program, the XLA flags, the backend's platform version and the
device kinds, not by the host CPU's instruction set, so an XLA:CPU executable compiled on a machine with AVX-512 and
read back on one without (a home folder shared over NFS) could crash; the tag is the machine type plus a hash of the
CPU's feature flags.

Multi-host: JAX itself writes entries from process 0 only (jax/_src/compiler.py ``_cache_write``) and the others
read; with ``jax_compilation_cache_max_size`` set (here 4 GiB, least recently used entries are evicted) JAX takes a
file lock around each read and write (a soft lock on non-local file systems), so processes that share the folder
never read a half-written entry. Programs with host callbacks are never cached (JAX's rule).

Set before jax is imported, the settings go through JAX's environment variables (so subprocesses inherit them);
after, through ``jax.config``; either way before the first compile of the process matters, since JAX opens the cache
once.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import sys
from pathlib import Path

OFF_VALUES = ("", "0", "off", "false", "no", "none")
MAX_SIZE_BYTES = 4 << 30
# Every compile is written (JAX's default threshold is 1 s). Measured on a quiet machine (2026-12-15, load < 1.3,
# benchmarks/bench_compile_cache.py): at 0.1 s the many small programs were compiled again on every start, so a warm
# tests/models/test_lora.py still spent 33% of its cold compile time compiling (evaluate 21%); at 0 it is 5% (6%).
MIN_COMPILE_SECONDS = 0.0


def default_cache_root() -> Path:
  """$MVLAD_CACHE or ~/.cache/mvlad_jax: the project's cache folder (compiled programs here; the synthetic worlds,
  data/synth/setup_data.py, unless data.synth_cache_dir names another)."""
  if os.environ.get("MVLAD_CACHE"):
    return Path(os.environ["MVLAD_CACHE"]).expanduser()
  return Path.home() / ".cache" / "mvlad_jax"


def host_tag() -> str:
  """The machine type and a short hash of the CPU's feature flags (Linux /proc/cpuinfo; the processor name else)."""
  flags = platform.processor()
  with contextlib.suppress(OSError):
    for line in Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("flags"):
        flags = " ".join(sorted(line.split(":", 1)[1].split()))
        break
  return f"{platform.machine() or 'unknown'}-{hashlib.sha256(flags.encode()).hexdigest()[:10]}"


def cache_dir() -> Path | None:
  """The folder the cache uses, or None when MVLAD_COMPILE_CACHE turns it off."""
  setting = os.environ.get("MVLAD_COMPILE_CACHE")
  if setting is not None and setting.strip().lower() in OFF_VALUES:
    return None
  if setting:
    return Path(setting).expanduser()
  return default_cache_root() / "jax-compile" / host_tag()


def enable() -> Path | None:
  """Turns the persistent cache on for this process (and, before jax is imported, its subprocesses); returns the
  folder, or None when it is off. Idempotent; an explicit JAX_COMPILATION_CACHE_DIR is left alone."""
  folder = cache_dir()
  if folder is None:
    if "jax" in sys.modules:
      sys.modules["jax"].config.update("jax_enable_compilation_cache", False)
    else:
      os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    return None
  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    folder = Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
  settings = {
      "jax_compilation_cache_dir": str(folder),
      "jax_compilation_cache_max_size": MAX_SIZE_BYTES,
      "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_SECONDS,
  }
  if "jax" in sys.modules:
    jax_config = sys.modules["jax"].config
    for name, value in settings.items():
      if os.environ.get(name.upper()) or (name == "jax_compilation_cache_dir" and jax_config.jax_compilation_cache_dir):
        continue  # the user's environment wins; JAX opens the cache only once (an earlier folder stays)
      jax_config.update(name, value)
  else:
    for name, value in settings.items():
      os.environ.setdefault(name.upper(), str(value))
  return folder
