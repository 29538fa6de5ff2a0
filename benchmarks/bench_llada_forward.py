"""Forward throughput of a mid-size LLaDA: ours (jitted, XLA CPU) vs transformers' PyTorch Llama (zeros 4-D mask).

Same weights, same inputs, same process; also the achieved FLOP/s against a measured matmul peak (a jitted fp32
jnp.dot of two large square matrices). Usage:

  .venv/bin/python benchmarks/bench_llada_forward.py [--d-model 512 --layers 8 --seq 1024 --batch 1 --repeats 5]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.helpers

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from flax import nnx  # noqa: E402

from mvlad_jax.config import LLaDAConfig, LoRAConfig  # noqa: E402
from mvlad_jax.models.llada import LLaDA  # noqa: E402
from timing import best_times  # noqa: E402  (benchmarks/timing.py)


def forward_flops(c: LLaDAConfig, batch: int, seq: int) -> float:
  """Matmul FLOPs of one forward: projections, attention scores and mixing, output head."""
  tokens = batch * seq
  per_layer = 2 * tokens * (2 * c.d_model * c.d_model + 2 * c.d_model * c.num_kv_heads * c.head_dim
                            + 3 * c.d_model * c.mlp_hidden_size) + 4 * batch * seq * seq * c.d_model
  return c.num_layers * per_layer + 2 * tokens * c.d_model * c.vocab_size


def matmul(n: int = 2048):
  """A jitted fp32 n x n matmul (the peak reference) and its FLOPs."""
  a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
  dot = jax.jit(jnp.dot)
  return (lambda: dot(a, b).block_until_ready()), 2 * n ** 3


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--d-model", type=int, default=512)
  parser.add_argument("--layers", type=int, default=8)
  parser.add_argument("--heads", type=int, default=8)
  parser.add_argument("--mlp", type=int, default=1536)
  parser.add_argument("--vocab", type=int, default=32000)
  parser.add_argument("--seq", type=int, default=1024)
  parser.add_argument("--batch", type=int, default=1)
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  torch.set_num_threads(os.cpu_count() or 1)
  from tests.helpers.llama import copy_into, torch_llama  # the tests' independent weight copy

  config = LLaDAConfig(vocab_size=args.vocab, d_model=args.d_model, num_layers=args.layers, num_heads=args.heads,
                       num_kv_heads=args.heads, mlp_hidden_size=args.mlp, param_dtype="float32",
                       compute_dtype="float32", remat="none", max_sequence_length=args.seq)
  ref = torch_llama(config, std=args.d_model ** -0.5)
  model = LLaDA(config, LoRAConfig(enabled=False), rngs=nnx.Rngs(0))
  copy_into(model, ref)
  ids = np.random.default_rng(0).integers(0, args.vocab, size=(args.batch, args.seq)).astype(np.int32)
  graphdef, state = nnx.split(model)
  forward = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))
  jax_ids = jnp.asarray(ids)
  torch_ids = torch.from_numpy(ids).long()
  zeros = torch.zeros(args.batch, 1, args.seq, args.seq)

  def torch_forward():
    with torch.no_grad():
      return ref(input_ids=torch_ids, attention_mask=zeros).logits

  peak_fn, peak_flops = matmul()
  times, _ = best_times({"ours": lambda: forward(state, jax_ids).block_until_ready(),
                          "torch": torch_forward, "peak": peak_fn}, args.repeats)
  ours, theirs, peak = times["ours"], times["torch"], peak_flops / times["peak"]
  want = torch_forward().numpy()
  diff = float(np.abs(np.asarray(forward(state, jax_ids)) - want).max())
  flops = forward_flops(config, args.batch, args.seq)
  tokens = args.batch * args.seq
  print(f"config: d_model {args.d_model}, layers {args.layers}, heads {args.heads}, mlp {args.mlp}, vocab "
        f"{args.vocab}, batch {args.batch} x seq {args.seq}, fp32, {os.cpu_count()} CPU cores, jax "
        f"{jax.__version__}, torch {torch.__version__}")
  print(f"ours (jax jit):     {ours * 1e3:8.1f} ms  {tokens / ours:9.0f} tok/s  {flops / ours / 1e9:7.1f} GFLOP/s")
  print(f"transformers Llama: {theirs * 1e3:8.1f} ms  {tokens / theirs:9.0f} tok/s  {flops / theirs / 1e9:7.1f} GFLOP/s")
  print(f"speed ratio ours/torch: {theirs / ours:.2f}x; max |logit diff| {diff:.2e} (max |logit| {np.abs(want).max():.1f})")
  print(f"matmul peak (jnp.dot 2048^2 fp32): {peak / 1e9:.1f} GFLOP/s; ours reaches {flops / ours / peak:.0%}, "
        f"torch {flops / theirs / peak:.0%}")


if __name__ == "__main__":
  main()
