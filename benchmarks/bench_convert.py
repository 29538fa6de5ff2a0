"""Conversion of a synthetic LLaDA-layout checkpoint: throughput against the disk's raw read speed, and peak RSS.

Writes a random bf16 folder of about ``--size-gb`` GB (original LLaDA key names, d_model 2048, mlp 5632, vocab
32000, the number of layers that gives the size; 400 MB shards with an index), then for each direction:

1. drops the input files from the page cache (posix_fadvise DONTNEED) and times a raw read of them (positioned reads
   into one reused 64 MiB buffer, i.e. what `cat files > /dev/null` does): the disk's figure for these files;
2. drops them again and runs `mvlad convert hf-to-jax` (then `jax-to-hf` on its output) in a fresh child process,
   reporting wall time, MB/s of tensor bytes, the ratio to step 1, the child's CPU time (what a machine shared with
   other jobs still measures) and its peak RSS (getrusage) against the streaming bound 1 GB + 2 x the largest tensor.

  .venv/bin/python benchmarks/bench_convert.py [--size-gb 2] [--scratch /tmp/bench_convert] [--keep]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import ml_dtypes
import numpy as np

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.convert import mapping
from mvlad_jax.convert.hf_config import hf_config_from_llada
from mvlad_jax.convert.safetensors_io import Writer, group_by_size

D_MODEL, MLP, VOCAB = 2048, 5632, 32000
BF16 = np.dtype(ml_dtypes.bfloat16)


def config_for(size_gb: float) -> LLaDAConfig:
  per_layer = (4 * D_MODEL * D_MODEL + 3 * MLP * D_MODEL) * 2
  layers = max(1, round((size_gb * 1e9 - 2 * VOCAB * D_MODEL * 2) / per_layer))
  return LLaDAConfig(vocab_size=VOCAB, d_model=D_MODEL, num_layers=layers, num_heads=16, num_kv_heads=16,
                     mlp_hidden_size=MLP, param_dtype="bfloat16")


def synthetic_folder(out: Path, config: LLaDAConfig, shard_bytes: int = 400 * 1024 ** 2) -> tuple[int, int]:
  """Writes a random original-layout HF folder tensor by tensor; returns (tensor bytes, largest tensor bytes)."""
  out.mkdir(parents=True)
  d, m, v = config.d_model, config.mlp_hidden_size, config.vocab_size
  shapes = {"wte": (v, d), "ff_out": (v, d), "ln_f": (d,), "attn_norm": (d,), "ff_norm": (d,), "q_proj": (d, d),
            "k_proj": (d, d), "v_proj": (d, d), "attn_out": (d, d), "ff_proj": (m, d), "up_proj": (m, d),
            "ff_out_block": (d, m)}

  def shape_of(key: str) -> tuple[int, ...]:
    parts = key.split(".")
    return shapes["ff_out_block" if parts[-2] == "ff_out" and "blocks" in parts else parts[-2]]

  # Finite bf16 values of random sign and mantissa, magnitude ~1e-2, from one pool (generating fresh normals for
  # gigabytes would dominate the run).
  pool = ((np.random.default_rng(0).integers(0, 2 ** 16, v * d, dtype=np.uint16) & 0x807F) | 0x3C00).view(BF16)
  keys = [key for table in mapping.LAYOUTS["llada"] for _, _, key in table.hf_keys(config.num_layers)]
  specs = [(key, shape_of(key), BF16) for key in keys]
  groups = group_by_size(specs, shard_bytes)
  weight_map = {}
  for i, group in enumerate(groups):
    name = f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors"
    with Writer([(out / name, group)]) as writer:  # a new safetensors file, fsynced at close
      for key, shape, _ in group:
        writer.write(key, pool[:math.prod(shape)].reshape(shape))
    weight_map.update({spec[0]: name for spec in group})
  sizes = [math.prod(s[1]) * 2 for s in specs]
  (out / "model.safetensors.index.json").write_text(
      json.dumps({"metadata": {"total_size": sum(sizes)}, "weight_map": weight_map}))
  (out / "config.json").write_text(json.dumps(hf_config_from_llada(config, "bfloat16")))
  return sum(sizes), max(sizes)


def files_under(folder: Path) -> list[Path]:
  return sorted(p for p in folder.rglob("*") if p.is_file())


def drop_cache(folder: Path) -> None:
  """Asks the kernel to drop these files' clean pages from the page cache (no root needed)."""
  for path in files_under(folder):
    fd = os.open(path, os.O_RDONLY)
    try:
      os.fsync(fd)
      os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
      os.close(fd)


def raw_read(folder: Path) -> tuple[float, int]:
  """(seconds, bytes) to read every file under ``folder`` once, as cat would."""
  buffer = memoryview(np.empty(64 * 1024 ** 2, np.uint8))
  total, start = 0, time.perf_counter()
  for path in files_under(folder):
    fd = os.open(path, os.O_RDONLY)
    try:
      while n := os.readv(fd, [buffer]):
        total += n
    finally:
      os.close(fd)
  return time.perf_counter() - start, total


CHILD = ("import resource, sys; from mvlad_jax import cli; rc = cli.main(sys.argv[1:]); "
         "r = resource.getrusage(resource.RUSAGE_SELF); print('peak_rss_kib', r.ru_maxrss, r.ru_utime + r.ru_stime); "
         "sys.exit(rc)")


def run_child(args: list[str]) -> tuple[float, float, float]:
  """Runs `mvlad ARGS` in a fresh process; returns (seconds, its CPU seconds, its peak RSS in MiB)."""
  start = time.perf_counter()
  done = subprocess.run([sys.executable, "-c", CHILD, *args, "--quiet"], check=True, capture_output=True, text=True,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})
  seconds = time.perf_counter() - start
  _, rss, cpu = next(l for l in done.stdout.splitlines() if l.startswith("peak_rss_kib")).split()
  return seconds, float(cpu), int(rss) / 1024


def direction(name: str, source: Path, args: list[str], total: int, largest: int) -> None:
  load = os.getloadavg()[0]
  drop_cache(source)
  read_s, read_bytes = raw_read(source)
  drop_cache(source)
  seconds, cpu, rss = run_child(args)
  raw, ours = read_bytes / 1e6 / read_s, total / 1e6 / seconds
  bound = 1024 + 2 * largest / 1024 ** 2
  print(f"{name} (load average {load:.1f}{', under load' if load > 1.5 else ''}): {seconds:.1f} s, {ours:.0f} MB/s = "
        f"{ours / raw:.2f}x the raw read of its input "
        f"({raw:.0f} MB/s, {read_bytes / 1e9:.2f} GB in {read_s:.1f} s); the child's CPU time {cpu:.1f} s "
        f"({total / 1e6 / cpu:.0f} MB per CPU second, start-up included); peak RSS {rss:.0f} MiB "
        f"({rss * 1024 ** 2 / total:.2f}x the checkpoint; bound 1 GiB + 2 x largest = {bound:.0f} MiB)")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size-gb", type=float, default=2.0, help="tensor bytes of the synthetic checkpoint, GB")
  parser.add_argument("--scratch", default="/tmp/bench_convert")
  parser.add_argument("--keep", action="store_true")
  args = parser.parse_args()
  scratch = Path(args.scratch)
  shutil.rmtree(scratch, ignore_errors=True)
  config = config_for(args.size_gb)
  start = time.perf_counter()
  total, largest = synthetic_folder(scratch / "hf", config)
  print(f"synthetic checkpoint: {total / 1e9:.2f} GB bf16, {config.num_layers} layers, d_model {config.d_model}, "
        f"largest tensor {largest / 1e6:.0f} MB, written in {time.perf_counter() - start:.1f} s; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
  try:
    direction("hf-to-jax", scratch / "hf", ["convert", "hf-to-jax", "--hf-dir", str(scratch / "hf"), "--out",
                                           str(scratch / "ck")], total, largest)
    direction("jax-to-hf", scratch / "ck", ["convert", "jax-to-hf", "--checkpoint", str(scratch / "ck"), "--out",
                                           str(scratch / "back"), "--max-shard-mb", "400"], total, largest)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
  finally:
    if not args.keep:
      shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
  main()
