"""What both towers (LLaDA, SigLIP) share: dtypes by name, remat policies and the stacked-layer axis they scan.

``remat`` names a ``jax.checkpoint`` policy for the scanned layer: "full" saves nothing (everything is recomputed
in the backward pass), "dots_saveable" / "dots_with_no_batch_dims_saveable" keep matmul outputs, "none" runs the
layer without checkpointing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.errors import ConfigError

# transform_metadata of nnx.vmap / nnx.scan over the layer stack: the leading axis' logical name.
LAYERS = {nnx.PARTITION_NAME: "layers"}

REMAT_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def dtype_of(name: str, key: str) -> jnp.dtype:
  """The dtype called ``name`` (e.g. "bfloat16"); a ConfigError naming the config ``key`` if there is none."""
  try:
    return jnp.dtype(name)
  except TypeError:
    raise ConfigError(f"{key}: unknown dtype {name!r}") from None

