"""What both towers (LLaDA, SigLIP) share: remat policies and the stacked-layer axis they scan.

``remat`` names a ``jax.checkpoint`` policy for the scanned layer: "full" saves nothing (everything is recomputed
in the backward pass), "dots_saveable" / "dots_with_no_batch_dims_saveable" keep matmul outputs, "none" runs the
layer without checkpointing.
"""

from __future__ import annotations

import jax
from flax import nnx

# transform_metadata of nnx.vmap / nnx.scan over the layer stack: the leading axis' logical name.
LAYERS = {nnx.PARTITION_NAME: "layers"}

REMAT_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}

