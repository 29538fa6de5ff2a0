"""Vision tower throughput, ours (JAX, jit) vs transformers' SiglipVisionModel (PyTorch) in one process, same weights;
and the token budget of the multi-camera encoder.

  .venv/bin/python benchmarks/bench_vision.py            # mid config: 224 px, patch 16, 384 wide, 6 layers
  .venv/bin/python benchmarks/bench_vision.py --batch 8 --repeats 10

Prints markdown for docs/benchmarks.md. Both sides run float32 on the CPU with the same thread count; the ratio is
what counts (absolute numbers depend on whatever else runs on the machine). Outputs are compared before timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# torch's OpenMP threads otherwise busy-wait after each op and take the cores from XLA's threads between calls (we
# measured torch at 2 threads 8x slower and ours 2x slower with the default spin policy on the shared 2-core machine).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def token_budget_table() -> str:
  from mvlad_jax.config import VisionConfig
  from mvlad_jax.models.vision import grid_size, tokens_per_camera

  rows = ["| image | patch | pool | grid | tokens / camera | 1 camera | 6 cameras |", "|---|---|---|---|---|---|---|"]
  for pool in (1, 2, 3):
    config = dataclasses.replace(VisionConfig(), pool=pool)
    n = tokens_per_camera(config)
    g = grid_size(config)
    p = -(-g // pool)
    rows.append(f"| {config.image_size} px | {config.patch_size} | {pool}x{pool} | {g}x{g} -> {p}x{p} | {n} | {n} | "
                f"{6 * n} |")
  return "\n".join(rows)


def time_interleaved(fns, repeats: int) -> list[float]:
  """Median seconds per call of each of ``fns``, called in turn ``repeats`` times after one warm-up call each, so
  that load from other processes on the machine falls on both sides alike."""
  for fn in fns:
    fn()
  times = [[] for _ in fns]
  for _ in range(repeats):
    for fn, bucket in zip(fns, times):
      start = time.perf_counter()
      fn()
      bucket.append(time.perf_counter() - start)
  return [statistics.median(t) for t in times]


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--image-size", type=int, default=224)
  parser.add_argument("--patch", type=int, default=16)
  parser.add_argument("--hidden", type=int, default=384)
  parser.add_argument("--mlp", type=int, default=1536)
  parser.add_argument("--layers", type=int, default=6)
  parser.add_argument("--heads", type=int, default=6)
  parser.add_argument("--batch", type=int, default=4)
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = all cores, as XLA uses)")
  args = parser.parse_args()

  import jax
  import numpy as np
  import torch
  from flax import nnx
  from transformers import SiglipVisionConfig, SiglipVisionModel

  from mvlad_jax.config import VisionConfig
  from mvlad_jax.convert import siglip
  from mvlad_jax.models.vision import SiglipVisionTower

  threads = args.threads or os.cpu_count() or 1
  torch.set_num_threads(threads)
  torch.manual_seed(0)
  hf = SiglipVisionModel(SiglipVisionConfig(
      hidden_size=args.hidden, intermediate_size=args.mlp, num_hidden_layers=args.layers,
      num_attention_heads=args.heads, image_size=args.image_size, patch_size=args.patch,
      vision_use_head=False)).eval()
  config = VisionConfig(image_size=args.image_size, patch_size=args.patch, hidden_size=args.hidden,
                        intermediate_size=args.mlp, num_layers=args.layers, num_heads=args.heads, feature_layer=-1,
                        param_dtype="float32", compute_dtype="float32", remat="none")
  tower = SiglipVisionTower(config, rngs=nnx.Rngs(0))
  siglip.load_hf_tensors(tower, {k: v.detach().numpy() for k, v in hf.state_dict().items()})

  pixels = np.random.default_rng(0).uniform(-1, 1, (args.batch, args.image_size, args.image_size, 3)).astype(
      np.float32)
  pixels_torch = torch.from_numpy(pixels).permute(0, 3, 1, 2).contiguous()
  graphdef, params = nnx.split(tower)
  forward = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
  pixels_jax = jax.device_put(pixels)
  with torch.no_grad():
    want = hf(pixels_torch).last_hidden_state.numpy()
  got = np.asarray(forward(params, pixels_jax))
  diff = float(np.abs(got - want).max())

  def run_torch():
    with torch.no_grad():
      hf(pixels_torch)

  ours_s, torch_s = time_interleaved([lambda: forward(params, pixels_jax).block_until_ready(), run_torch],
                                     args.repeats)
  tokens = (args.image_size // args.patch) ** 2
  print(f"### Vision tower throughput ({time.strftime('%Y-%m-%d')}, CPU with {os.cpu_count()} cores, torch threads {threads}, float32)\n")
  print(f"Config: {args.image_size} px, patch {args.patch} ({tokens} tokens), hidden {args.hidden}, mlp {args.mlp}, "
        f"{args.layers} layers, {args.heads} heads, batch {args.batch}; median of {args.repeats} interleaved calls. "
        f"Max abs difference of the outputs: {diff:.2e}.\n")
  print("| implementation | s / batch | images / s |")
  print("|---|---|---|")
  print(f"| mvlad_jax (jax.jit) | {ours_s:.4f} | {args.batch / ours_s:.1f} |")
  print(f"| transformers SiglipVisionModel (torch) | {torch_s:.4f} | {args.batch / torch_s:.1f} |")
  print(f"\nRatio ours / torch (images/s): **{torch_s / ours_s:.2f}x**\n")
  print("### Token budget (SigLIP-so400m, 384 px, patch 14)\n")
  print(token_budget_table())
  return 0


if __name__ == "__main__":
  sys.exit(main())
