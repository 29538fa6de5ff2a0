"""Attention alone: mvlad_jax.models.attention against the formulation it replaced and against torch SDPA.

Peers, all fp32 on the same inputs with a key padding mask, timed in turn in one process (benchmarks/timing.py):
  ours          mvlad_jax.models.attention.attention (heads-major, additive mask, late normalisation, query blocks of
                256 when there are more queries)
  ours, no blocks  the same with query_chunk=0
  einsum+select  the formulation used before 2026-12-12 (5-D grouped einsum, jnp.where over the scores,
                jax.nn.softmax), kept here as the reference it is measured against
  torch sdpa    torch.nn.functional.scaled_dot_product_attention with a boolean mask (PyTorch's CPU kernel)
Shapes: the tiny decoder's (4 heads x 16, 182 tokens) at batch 4 / 16 / 64 and 8 heads x 64 at 1,024 tokens.

Usage: .venv/bin/python benchmarks/bench_attention.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mvlad_jax.models.attention import attention  # noqa: E402
from timing import best_times  # noqa: E402  (benchmarks/timing.py)

SHAPES = [(4, 182, 4, 16), (16, 182, 4, 16), (64, 182, 4, 16), (1, 1024, 8, 64), (2, 1024, 8, 64)]


def einsum_select(q, k, v, key_mask):
  """The pre-rewrite attention: grouped 5-D einsum, a select over the scores, jax.nn.softmax."""
  b, lq, h, d = q.shape
  kv_h = k.shape[2]
  q = q.reshape(b, lq, kv_h, h // kv_h, d)
  scores = jnp.einsum("bqhgd,bkhd->bhgqk", q, k, preferred_element_type=jnp.float32) * (d ** -0.5)
  scores = jnp.where(key_mask[:, None, None, None, :], scores, jnp.finfo(jnp.float32).min)
  probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
  return jnp.einsum("bhgqk,bkhd->bqhgd", probs, v).reshape(b, lq, h, d)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--repeats", type=int, default=10)
  args = parser.parse_args()
  torch.set_num_threads(os.cpu_count() or 1)
  print(f"{os.cpu_count()} CPU cores, jax {jax.__version__}, torch {torch.__version__}; best of {args.repeats}, ms")
  print("| batch x tokens x heads x dim | ours | ours, no blocks | einsum+select | torch sdpa | max abs diff |")
  print("| --- | ---: | ---: | ---: | ---: | ---: |")
  ours = jax.jit(attention)
  unblocked = jax.jit(lambda q, k, v, m: attention(q, k, v, m, query_chunk=0))
  old = jax.jit(einsum_select)
  for b, t, h, d in SHAPES:
    rng = np.random.default_rng(0)
    q, k, v = (rng.standard_normal((b, t, h, d)).astype(np.float32) for _ in range(3))
    mask = np.ones((b, t), bool)
    mask[0, -t // 8:] = False  # one row with padding keys
    jq, jk, jv, jm = map(jnp.asarray, (q, k, v, mask))
    tq, tk, tv = (torch.from_numpy(x).transpose(1, 2) for x in (q, k, v))  # [b, h, t, d]
    tm = torch.from_numpy(mask)[:, None, None, :]

    def torch_sdpa():
      with torch.no_grad():
        return torch.nn.functional.scaled_dot_product_attention(tq, tk, tv, attn_mask=tm).transpose(1, 2).numpy()

    fns = {"ours": lambda: jax.block_until_ready(ours(jq, jk, jv, jm)),
           "unblocked": lambda: jax.block_until_ready(unblocked(jq, jk, jv, jm)),
           "old": lambda: jax.block_until_ready(old(jq, jk, jv, jm)), "torch": torch_sdpa}
    times, results = best_times(fns, args.repeats)
    diff = max(float(np.abs(np.asarray(results[name]) - results["torch"]).max())
               for name in ("ours", "unblocked", "old"))
    print(f"| {b} x {t} x {h} x {d} | {times['ours'] * 1e3:.2f} | {times['unblocked'] * 1e3:.2f} | "
          f"{times['old'] * 1e3:.2f} | {times['torch'] * 1e3:.2f} | {diff:.1e} |")


if __name__ == "__main__":
  main()
