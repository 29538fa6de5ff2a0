"""The numeric ego-state encoder (``data.ego_state = "embed"``; beyond the paper, which writes the ego state as text).

A small MLP reads the ego state as numbers and writes ``data.ego_slots`` (k) embedding vectors into the last k
positions of the instruction slot (sequences.py reserves them: attended condition tokens whose token embedding is
replaced here). Input: a float vector x [b, F] and its validity mask v [b, F] (1 = the value is real; a missing CAN
bus or a past pose before the scene start is 0, never a silent 0.0 that reads as "standing still"):

  h = gelu(W1 [x * v ; v] + b1)      W1 [2F, H]   logical axes ("ego_features", "ego_hidden")
  e = W2 h + b2 -> [b, k, d]         W2 [H, k d]  logical axes ("ego_hidden", "embed")

Its parameters live under ``ego_encoder`` (their own trainable group, mvlad_jax.train.optimizer.groups_filter) and are
saved and restored with the rest of the MVLAD checkpoint. What F holds is the data's business (sequences.ego_vector
for prepared keyframes; benchmarks/real_trajectories.py for LightEMMA): the encoder only sees already-scaled numbers.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.errors import DataError
from mvlad_jax.sharding import sharding_context

EGO_KEYS = ("ego_features", "ego_valid")  # batch entries: float32 [b, F] each


def _param(rngs: nnx.Rngs, std: float, shape: tuple[int, ...], axes: tuple[str, ...]) -> nnx.Param:
  value = std * jax.random.normal(rngs.params(), shape, jnp.float32) if std else jnp.zeros(shape, jnp.float32)
  with sharding_context():
    return nnx.Param(value, out_sharding=axes)


class EgoEncoder(nnx.Module):
  """[x * v; v] -> GELU MLP -> k vectors of d_model."""

  def __init__(self, num_features: int, hidden: int, slots: int, d_model: int, *, rngs: nnx.Rngs):
    if num_features < 1 or hidden < 1 or slots < 1:
      raise DataError(f"ego encoder: features {num_features}, hidden {hidden} and slots {slots} must all be >= 1")
    self.num_features, self.slots, self.d_model = num_features, slots, d_model
    self.w1 = _param(rngs, (2 * num_features) ** -0.5, (2 * num_features, hidden), ("ego_features", "ego_hidden"))
    self.b1 = _param(rngs, 0.0, (hidden,), ("ego_hidden",))
    # Output scale ~ the token embeddings' (N(0, 0.02) rows in the tiny models' init is smaller; 1/sqrt(H) keeps
    # the first steps' vectors O(1) so attention can find them).
    self.w2 = _param(rngs, hidden ** -0.5, (hidden, slots * d_model), ("ego_hidden", "embed"))
    self.b2 = _param(rngs, 0.0, (slots * d_model,), ("embed",))

  def __call__(self, features: jax.Array, valid: jax.Array) -> jax.Array:
    """features, valid float [b, F] -> float32 [b, k, d]."""
    if features.shape[-1] != self.num_features or valid.shape != features.shape:
      raise DataError(f"ego encoder: expected ego_features and ego_valid of shape [b, {self.num_features}], got "
                      f"{list(features.shape)} and {list(valid.shape)} (data.ego_features)")
    valid = valid.astype(jnp.float32)
    x = jnp.concatenate([features.astype(jnp.float32) * valid, valid], axis=-1)
    h = jax.nn.gelu(x @ self.w1[...] + self.b1[...], approximate=False)
    e = h @ self.w2[...] + self.b2[...]
    return e.reshape(features.shape[:-1] + (self.slots, self.d_model))


def ego_vectors(encoder: EgoEncoder | None, batch: Mapping[str, jax.Array]) -> jax.Array | None:
  """The encoder's k vectors for a batch, or None without an encoder; a batch lacking the inputs is an error."""
  if encoder is None:
    return None
  missing = [key for key in EGO_KEYS if key not in batch]
  if missing:
    raise DataError(f"batch has no {missing[0]!r} entry but data.ego_state is 'embed'")
  return encoder(batch["ego_features"], batch["ego_valid"])


def insert_ego(x: jax.Array, ego: jax.Array | None, condition_length: int) -> jax.Array:
  """Token embeddings x [b, T, d] with positions [I - k, I) replaced by the ego vectors ego [b, k, d] (no-op when
  ego is None). I = condition_length (the instruction slot)."""
  if ego is None:
    return x
  k = ego.shape[1]
  return jnp.concatenate([x[:, :condition_length - k], ego.astype(x.dtype), x[:, condition_length:]], axis=1)
