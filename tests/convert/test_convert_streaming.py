"""Conversion streams: peak RSS grows by about two of the largest tensor, not by the checkpoint's size.

A ~300 MB bf16 LLaDA folder whose largest tensor is 40 MiB (the embedding; our stacked ff_proj is 56 MiB) is
converted both ways in one child process, after a tiny folder went through the same code paths (imports, tracing);
each direction's peak RSS (VmHWM, reset through /proc/self/clear_refs) is compared with the RSS it started from,
and the child must not have imported jax, flax or ml_dtypes.
Loading everything, as the converter did before, would add ~300 MB.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.convert.hf_config import hf_config_from_llada

MIB = 1024 ** 2
BIG = LLaDAConfig(vocab_size=20480, d_model=1024, num_layers=7, num_heads=8, num_kv_heads=8, mlp_hidden_size=4096,
                  param_dtype="bfloat16")
TINY = LLaDAConfig(vocab_size=64, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=48,
                   param_dtype="bfloat16")
SLACK_MIB = 48  # allocator and interpreter noise beyond the two scratch arrays


def write_folder(out: Path, config: LLaDAConfig) -> int:
  """An original-layout folder, one shard per layer (the key names spelled out here); returns the largest bytes."""
  d, m, v = config.d_model, config.mlp_hidden_size, config.vocab_size
  rng = np.random.default_rng(0)

  def tensor(*shape):
    return ((rng.integers(0, 2 ** 16, shape, dtype=np.uint16) & 0x807F) | 0x3C00).view(ml_dtypes.bfloat16)

  shards = [{"model.transformer.wte.weight": tensor(v, d), "model.transformer.ln_f.weight": tensor(d)},
            {"model.transformer.ff_out.weight": tensor(v, d)}]
  for layer in range(config.num_layers):
    block = f"model.transformer.blocks.{layer}."
    shards.append({block + "attn_norm.weight": tensor(d), block + "ff_norm.weight": tensor(d),
                   **{block + f"{n}.weight": tensor(d, d) for n in ("q_proj", "k_proj", "v_proj", "attn_out")},
                   block + "ff_proj.weight": tensor(m, d), block + "up_proj.weight": tensor(m, d),
                   block + "ff_out.weight": tensor(d, m)})
  out.mkdir(parents=True)
  weight_map = {}
  for i, shard in enumerate(shards):
    name = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
    save_file(shard, str(out / name))
    weight_map.update({key: name for key in shard})
  (out / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
  (out / "config.json").write_text(json.dumps(hf_config_from_llada(config, "bfloat16")))
  return max(t.nbytes for shard in shards for t in shard.values())


CHILD = """
import sys
from mvlad_jax import cli

def kib(field):
  return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(field + ":"))

def run(*args):
  assert cli.main(["convert", *args, "--quiet"]) == 0

tiny, big, work = sys.argv[1:4]
run("hf-to-jax", "--hf-dir", tiny, "--out", f"{work}/tiny-ck")  # imports and traces everything once
run("jax-to-hf", "--checkpoint", f"{work}/tiny-ck", "--out", f"{work}/tiny-hf")
for name, args in (("hf-to-jax", ("--hf-dir", big, "--out", f"{work}/big-ck")),
                   ("jax-to-hf", ("--checkpoint", f"{work}/big-ck", "--out", f"{work}/big-hf",
                                  "--max-shard-mb", "100"))):
  open("/proc/self/clear_refs", "w").write("5")  # resets the peak (VmHWM) to the current RSS
  before = kib("VmRSS")
  run(name, *args)
  print("growth", name, (kib("VmHWM") - before) / 1024)
print("imported", *[m for m in ("jax", "flax", "ml_dtypes") if m in sys.modules])
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="needs Linux /proc peak-RSS reset")
def test_peak_rss_is_bounded_by_the_largest_tensor(tmp_path):
  largest = write_folder(tmp_path / "big", BIG)
  write_folder(tmp_path / "tiny", TINY)
  assert largest == 40 * MIB
  total = sum(p.stat().st_size for p in (tmp_path / "big").iterdir())
  assert total > 290e6
  done = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "tiny"), str(tmp_path / "big"), str(tmp_path)],
                        capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert done.returncode == 0, done.stderr[-2000:]
  growth = {line.split()[1]: float(line.split()[2]) for line in done.stdout.splitlines() if line.startswith("growth")}
  assert sorted(growth) == ["hf-to-jax", "jax-to-hf"], done.stdout
  # A "llada" conversion needs neither jax nor ml_dtypes (their imports were most of its start-up).
  assert "imported\n" in done.stdout, done.stdout
  for direction, mib in growth.items():  # each direction's peak above the RSS it started from
    assert mib <= 2 * largest / MIB + SLACK_MIB, (direction, growth)
  # What was bounded is the real conversion: the round trip is exact (two of the tensors checked).
  for key in ("model.transformer.wte.weight", "model.transformer.blocks.3.ff_proj.weight"):
    a, b = (read_one(tmp_path / folder, key) for folder in ("big", "big-hf"))
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), key


def read_one(folder: Path, key: str) -> np.ndarray:
  name = json.loads((folder / "model.safetensors.index.json").read_text())["weight_map"][key]
  with safe_open(str(folder / name), "np") as f:
    return f.get_tensor(key)
