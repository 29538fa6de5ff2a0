"""Conversion of a synthetic LLaDA-layout checkpoint of at least 1 GB: throughput and peak RSS, both directions.

Writes random bf16 tensors (original LLaDA key names, sharded with an index) to a scratch folder, then runs
`mvlad convert hf-to-jax` and `mvlad convert jax-to-hf` each in a fresh child process and reports wall time, MB/s and
the child's peak RSS (resource.getrusage(RUSAGE_CHILDREN).ru_maxrss). Usage:

  .venv/bin/python benchmarks/bench_convert.py [--scratch /tmp/bench_convert] [--keep]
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
from mvlad_jax.convert.jax_to_hf import shard
from mvlad_jax.convert.safetensors_io import write_safetensors

# ~0.65 G parameters = 1.29 GB in bf16.
CONFIG = LLaDAConfig(vocab_size=32000, d_model=2048, num_layers=10, num_heads=16, num_kv_heads=16,
                     mlp_hidden_size=5632, param_dtype="bfloat16")


def synthetic_folder(out: Path, config: LLaDAConfig, shard_bytes: int = 400 * 1024 ** 2) -> int:
  """Writes a random original-layout HF folder tensor by tensor; returns its tensor bytes."""
  out.mkdir(parents=True)
  d, m, v = config.d_model, config.mlp_hidden_size, config.vocab_size
  shapes = {"wte": (v, d), "ff_out": (v, d), "ln_f": (d,), "attn_norm": (d,), "ff_norm": (d,), "q_proj": (d, d),
            "k_proj": (d, d), "v_proj": (d, d), "attn_out": (d, d), "ff_proj": (m, d), "up_proj": (m, d),
            "ff_out_block": (d, m)}

  def shape_of(key: str) -> tuple[int, ...]:
    parts = key.split(".")
    name = parts[-2]
    if name == "ff_out" and "blocks" in parts:
      name = "ff_out_block"
    return shapes[name]

  keys = [key for table in mapping.LAYOUTS["llada"] for _, _, key in table.hf_keys(config.num_layers)]
  specs = [(key, shape_of(key), np.dtype(ml_dtypes.bfloat16)) for key in keys]
  rng = np.random.default_rng(0)
  groups = shard(specs, shard_bytes)
  weight_map = {}
  for i, group in enumerate(groups):
    name = f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors"
    write_safetensors(out / name, group, lambda key: (0.02 * rng.standard_normal(
        shape_of(key), np.float32)).astype(ml_dtypes.bfloat16))
    weight_map.update({spec[0]: name for spec in group})
  total = sum(math.prod(s[1]) * 2 for s in specs)
  (out / "model.safetensors.index.json").write_text(
      json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}))
  (out / "config.json").write_text(json.dumps(hf_config_from_llada(config, "bfloat16")))
  return total


CHILD = ("import resource, sys; from mvlad_jax import cli; rc = cli.main(sys.argv[1:]); "
         "print('peak_rss_kib', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")


def run_child(args: list[str]) -> tuple[float, float]:
  """Runs `mvlad ARGS` in a fresh process; returns (seconds, that process's peak RSS in MiB)."""
  start = time.perf_counter()
  done = subprocess.run([sys.executable, "-c", CHILD, *args, "--quiet"], check=True, capture_output=True, text=True,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})
  seconds = time.perf_counter() - start
  line = next(l for l in done.stdout.splitlines() if l.startswith("peak_rss_kib"))
  return seconds, int(line.split()[1]) / 1024


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--scratch", default="/tmp/bench_convert")
  parser.add_argument("--keep", action="store_true")
  args = parser.parse_args()
  scratch = Path(args.scratch)
  shutil.rmtree(scratch, ignore_errors=True)
  start = time.perf_counter()
  total = synthetic_folder(scratch / "hf", CONFIG)
  print(f"synthetic checkpoint: {total / 1e9:.2f} GB bf16, {CONFIG.num_layers} layers, d_model {CONFIG.d_model}, "
        f"written in {time.perf_counter() - start:.1f} s")
  seconds, rss = run_child(["convert", "hf-to-jax", "--hf-dir", str(scratch / "hf"), "--out", str(scratch / "ck")])
  print(f"hf-to-jax: {seconds:.1f} s, {total / 1e6 / seconds:.0f} MB/s, peak RSS {rss:.0f} MiB "
        f"({rss * 1024 ** 2 / total:.2f}x the checkpoint)")
  seconds, rss2 = run_child(["convert", "jax-to-hf", "--checkpoint", str(scratch / "ck"), "--out",
                             str(scratch / "back"), "--max-shard-mb", "400"])
  print(f"jax-to-hf: {seconds:.1f} s, {total / 1e6 / seconds:.0f} MB/s, peak RSS {rss2:.0f} MiB "
        f"({rss2 * 1024 ** 2 / total:.2f}x the checkpoint)")
  if not args.keep:
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
  main()
