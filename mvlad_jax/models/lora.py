"""Projections with optional low-rank adapters (LoRA), the LoRA parameter type and merging.

A ``Projection`` is ``y = x @ kernel + (alpha / rank) * (x @ lora_a) @ lora_b`` with a kernel of shape
``[*in_shape, *out_shape]`` (e.g. q_proj ``[embed, heads, head_dim]``), contracted over the ``in_shape`` dims of x.
``lora_b`` starts at zero, so a fresh adapter leaves the output unchanged. LoRA factors are ``LoRAParam`` (an
``nnx.Param`` subclass), so optimiser masks and checkpoints can select them by type. Inside the layer-stacked backbone
every variable has an extra leading "layers" axis; ``merge`` handles any number of leading stack axes.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.sharding import constrain_batch, sharding_context

# Names a LoRAConfig.targets entry may take (the backbone's projections, LLaDA's own names).
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "attn_out", "ff_proj", "up_proj", "ff_out")

# Logical axes that MeshConfig shards over "fsdp" (the model width of the backbone and of the vision tower).
EMBED_AXES = ("embed", "vision_embed")


def rank_axis(other_names: Sequence[str]) -> str:
  """The logical name of a LoRA factor's rank dim, given the factor's other dims.

  A factor with a model-width dim ([embed, r] or [r, embed]) is sharded by that dim ("embed" -> "fsdp"): its rank
  is "lora" (replicated by default). One without ([r, heads, head_dim], [r, mlp], [heads, head_dim, r]) would be
  replicated whole on an FSDP mesh; its rank is "lora_rank", which MeshConfig maps to "fsdp". Two names because
  flax maps each logical name on its own: a single "lora" -> "fsdp" would give [embed, r] the spec (fsdp, fsdp).
  """
  return "lora" if any(name in EMBED_AXES for name in other_names) else "lora_rank"


class LoRAParam(nnx.Param):
  """A LoRA factor (``lora_a`` or ``lora_b``): trainable, stored in LoRAConfig.dtype."""


@jax.custom_vjp
def _low_rank(x: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
  """(x @ a) @ b for x [n, k], a [k, r], b [r, m]."""
  return (x @ a) @ b


def _low_rank_fwd(x, a, b):
  low = x @ a
  return low @ b, (x, a, b, low)


def _low_rank_bwd(residuals, g):
  # The same gradients autodiff gives, with the transposes written on the operands: XLA:CPU otherwise transposes the
  # [n, m] cotangent inside a slow strided loop fusion before the dB product (about a third of a LoRA train step on
  # the CPU, benchmarks/bench_train_step.py; docs/benchmarks.md "Training").
  x, a, b, low = residuals
  g_low = g @ b.T  # [n, r]
  return g_low @ a.T, x.T @ g_low, low.T @ g


_low_rank.defvjp(_low_rank_fwd, _low_rank_bwd)


def low_rank_delta(x: jax.Array, a: jax.Array, b: jax.Array, n_in: int) -> jax.Array:
  """(x @ a) @ b contracted over x's last ``n_in`` dims: x [..., *in], a [*in, r], b [r, *out] -> [..., *out]."""
  lead, inner = x.shape[:x.ndim - n_in], math.prod(x.shape[x.ndim - n_in:])
  out = b.shape[1:]
  flat = _low_rank(x.reshape(-1, inner), a.reshape(inner, -1), b.reshape(b.shape[0], -1))
  return flat.reshape(lead + out)


class Projection(nnx.Module):
  """A bias-free linear map over several input/output dims, with an optional LoRA adapter.

  Args:
    in_shape / out_shape: the contracted input dims and the produced output dims.
    in_names / out_names: their logical axis names (sharding metadata).
    lora_rank: 0 for no adapter.
  """

  def __init__(self, in_shape: Sequence[int], out_shape: Sequence[int], in_names: Sequence[str],
               out_names: Sequence[str], *, param_dtype, compute_dtype, lora_rank: int = 0,
               lora_alpha: float = 1.0, lora_dtype=jnp.float32, init_std: float = 0.02, rngs: nnx.Rngs):
    self.in_shape = tuple(in_shape)
    self.out_shape = tuple(out_shape)
    self.compute_dtype = compute_dtype
    self.lora_scale = float(lora_alpha) / lora_rank if lora_rank else 0.0
    with sharding_context():
      init = nnx.with_partitioning(nnx.initializers.normal(init_std), tuple(in_names) + tuple(out_names))
      self.kernel = nnx.Param(init(rngs.params(), self.in_shape + self.out_shape, param_dtype))
      if lora_rank:
        bound = 1.0 / math.sqrt(math.prod(self.in_shape))  # peft's kaiming-uniform bound for A
        a_uniform = lambda key, shape, dtype: jax.random.uniform(key, shape, dtype, -bound, bound)  # noqa: E731
        a_init = nnx.with_partitioning(a_uniform, tuple(in_names) + (rank_axis(in_names),))
        b_init = nnx.with_partitioning(nnx.initializers.zeros, (rank_axis(out_names),) + tuple(out_names))
        self.lora_a = LoRAParam(a_init(rngs.params(), self.in_shape + (lora_rank,), lora_dtype))
        self.lora_b = LoRAParam(b_init(rngs.params(), (lora_rank,) + self.out_shape, lora_dtype))
      else:
        self.lora_a = self.lora_b = None

  def __call__(self, x: jax.Array) -> jax.Array:
    """x [..., *in_shape] -> [..., *out_shape] in the compute dtype."""
    n_in = len(self.in_shape)
    x = constrain_batch(x.astype(self.compute_dtype))
    y = jnp.tensordot(x, self.kernel[...].astype(self.compute_dtype), axes=n_in)
    if self.lora_a is not None:
      delta = low_rank_delta(x, self.lora_a[...].astype(self.compute_dtype),
                             self.lora_b[...].astype(self.compute_dtype), n_in)
      y = y + (self.lora_scale * delta).astype(y.dtype)
    return y

  def merge(self) -> None:
    """Folds the adapter into the kernel (computed in fp32) and removes it; a no-op without an adapter."""
    if self.lora_a is None:
      return
    kernel = self.kernel[...]
    lead = kernel.shape[:kernel.ndim - len(self.in_shape) - len(self.out_shape)]  # stacked layer axes
    a = self.lora_a[...].astype(jnp.float32).reshape(lead + (math.prod(self.in_shape), -1))
    b = self.lora_b[...].astype(jnp.float32).reshape(lead + (a.shape[-1], math.prod(self.out_shape)))
    delta = jnp.matmul(a, b).reshape(kernel.shape)
    self.kernel[...] = (kernel.astype(jnp.float32) + self.lora_scale * delta).astype(kernel.dtype)
    self.lora_a = self.lora_b = None


def merge_lora(model: nnx.Module) -> nnx.Module:
  """Merges every adapter under ``model`` into plain weights, in place; returns ``model``."""
  for _, node in list(nnx.iter_graph(model)):
    if isinstance(node, Projection):
      node.merge()
  return model
