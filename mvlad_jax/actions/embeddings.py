"""Geometry-aware action embeddings (paper, "Geometry-Aware Embedding Learning"): the model, its losses, E.npz.

Glossary (b = batch, K = neighbours kept, N = codes, D = embedding width):
  neighbour_ids / neighbour_dist  int32 / float32 [b, K]: the K nearest centroids of each waypoint w and the
                                  Euclidean distances ||w - c_j|| (not squared), nearest first.
  active_k                        how many of the K neighbours the curriculum uses now (16 -> 1).
  z                               the soft embedding sum_j softmax_j(-||w - c_j|| / tau) E_j over the active set.
  codes                           int32 [b], the nearest centroid (positives of the contrastive loss share it).

Losses (each a direct transcription of the paper's formula):
  L_recon  = mean_i ||D(z_i) - w_i||^2
  L_geom   = mean_{i<j} (||z_i - z_j|| / median_z - ||w_i - w_j|| / median_w)^2, medians over the batch's pairs
  L_contra = SupCon on z~ = z / ||z||, positives P(i) = others with the same code, A(i) = all others. The paper sums
             over the batch; here it is averaged over the anchors that have a positive, so that its weight does not
             depend on the batch size (anchors without a positive contribute nothing either way).

With ``projection`` (trained at D < d_model) every loss sees the projected rows E @ P, which are what the backbone's
action rows are initialised from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvlad_jax.actions.codebook import read_npz
from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_file
from mvlad_jax.sharding import sharding_context


def _param(value: jax.Array, axes: tuple[str | None, ...]) -> nnx.Param:
  return nnx.Param(value, out_sharding=axes)


class ActionEmbeddingModel(nnx.Module):
  """E [N, D] (+ optional projection P [D, d_model]) and the MLP decoder D_phi: R^{d_out} -> R^2."""

  def __init__(self, num_codes: int, dim: int, *, model_dim: int | None = None, hidden: int = 128,
               rngs: nnx.Rngs):
    with sharding_context():
      self.embeddings = _param(0.02 * jax.random.normal(rngs.params(), (num_codes, dim)), ("action_vocab", "embed"))
      out_dim = dim if model_dim is None else model_dim
      if out_dim != dim:
        scale = 1.0 / np.sqrt(dim)
        self.projection = _param(scale * jax.random.normal(rngs.params(), (dim, out_dim)), ("embed", "model_embed"))
      else:
        self.projection = nnx.data(None)
      init = nnx.initializers.lecun_normal()
      self.hidden_1 = _param(init(rngs.params(), (out_dim, hidden)), ("model_embed", "mlp"))
      self.bias_1 = _param(jnp.zeros((hidden,)), ("mlp",))
      self.hidden_2 = _param(init(rngs.params(), (hidden, hidden)), ("mlp", "mlp_out"))
      self.bias_2 = _param(jnp.zeros((hidden,)), ("mlp_out",))
      self.output = _param(init(rngs.params(), (hidden, 2)), ("mlp_out", None))
      self.output_bias = _param(jnp.zeros((2,)), (None,))

  def table(self) -> jax.Array:
    """The action rows the backbone gets: float32 [N, d_out]."""
    table = self.embeddings[...]
    return table @ self.projection[...] if self.projection is not None else table

  def decode(self, z: jax.Array) -> jax.Array:
    """z float32 [b, d_out] -> (x, y) float32 [b, 2]."""
    h = jax.nn.gelu(z @ self.hidden_1[...] + self.bias_1[...])
    h = jax.nn.gelu(h @ self.hidden_2[...] + self.bias_2[...])
    return h @ self.output[...] + self.output_bias[...]


# ----------------------------------------------------------------------------------------------------------------------
# Losses


def soft_assignment(neighbour_dist: jax.Array, active_k: jax.Array, tau: float) -> jax.Array:
  """Weights float32 [b, K]: softmax of -||w - c_j|| / tau over the first ``active_k`` neighbours, 0 beyond."""
  active = jnp.arange(neighbour_dist.shape[-1]) < active_k
  logits = jnp.where(active, -neighbour_dist / tau, -jnp.inf)
  return jax.nn.softmax(logits, axis=-1)


def soft_embedding(table: jax.Array, neighbour_ids: jax.Array, weights: jax.Array) -> jax.Array:
  """z = sum_j weights_j E_{ids_j}: float32 [b, d_out]."""
  return jnp.einsum("bk,bkd->bd", weights, table[neighbour_ids])


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  """||x|| with a zero (not NaN) gradient at x = 0 (identical hard embeddings of two waypoints)."""
  squared = jnp.sum(x * x, axis=axis)
  positive = squared > 0
  return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def reconstruction_loss(predicted: jax.Array, waypoints: jax.Array) -> jax.Array:
  return jnp.mean(jnp.sum((predicted - waypoints) ** 2, axis=-1))


def _pairwise_distances(x: jax.Array) -> jax.Array:
  """All pairwise distances of x [b, d] -> [b, b] through the Gram matrix (no [b, b, d] difference tensor)."""
  squared_norms = jnp.sum(x * x, axis=-1)
  total = squared_norms[:, None] + squared_norms[None, :]
  squared = jnp.maximum(total - 2.0 * (x @ x.T), 0.0)
  positive = squared > 1e-10 * total  # below float32 cancellation: the same point
  return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _kth_smallest(values: jax.Array, valid: jax.Array, ks: jax.Array) -> jax.Array:
  """For each row s of values [S, ...] (>= 0), its ks[s]-th smallest (1-based) valid entry, exactly: float32 [S].

  Bisection on the float bit patterns (their order is the numbers' order for x >= 0) in 32 counting passes, far
  cheaper than XLA's sort on the CPU. The gradient flows to the element(s) equal to the result.
  """
  flat_values = values.reshape(values.shape[0], -1)
  bits = jnp.where(valid.reshape(valid.shape[0], -1), jax.lax.bitcast_convert_type(flat_values, jnp.int32),
                   jnp.iinfo(jnp.int32).max)

  def halve(_, bounds):
    lo, hi = bounds
    mid = lo + (hi - lo) // 2
    enough = jnp.sum(bits <= mid[:, None], axis=1) >= ks
    return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

  start = (jnp.zeros(ks.shape, jnp.int32), jnp.full(ks.shape, jnp.iinfo(jnp.int32).max - 1, jnp.int32))
  found, _ = jax.lax.fori_loop(0, 32, halve, start)
  equal = bits == found[:, None]
  return jnp.sum(jnp.where(equal, flat_values, 0.0), axis=1) / jnp.maximum(jnp.sum(equal, axis=1), 1)


def _medians(values: jax.Array, valid: jax.Array, count: int) -> jax.Array:
  """Median of the ``count`` valid entries of each row of values [S, ...] (mean of the two middle ones if even)."""
  rows = values.shape[0]
  low, high = (count + 1) // 2, count // 2 + 1  # equal when count is odd
  both = _kth_smallest(jnp.concatenate([values, values]), jnp.concatenate([valid, valid]),
                       jnp.asarray([low] * rows + [high] * rows, jnp.int32))
  return 0.5 * (both[:rows] + both[rows:])


def geometry_loss(z: jax.Array, waypoints: jax.Array) -> jax.Array:
  b = z.shape[0]
  pairs = jnp.triu(jnp.ones((b, b), bool), k=1)  # i < j
  count = b * (b - 1) // 2
  latent = _pairwise_distances(z)
  physical = _safe_norm(waypoints[:, None, :] - waypoints[None, :, :])
  latent_median, physical_median = jnp.maximum(
      _medians(jnp.stack([latent, physical]), jnp.stack([pairs, pairs]), count), 1e-12)
  error = (latent / latent_median - physical / physical_median) ** 2
  return jnp.sum(jnp.where(pairs, error, 0.0)) / count


def contrastive_loss(z: jax.Array, codes: jax.Array, tau: float) -> jax.Array:
  unit = z / jnp.maximum(_safe_norm(z)[:, None], 1e-12)
  similarity = unit @ unit.T / tau  # [b, b]
  others = ~jnp.eye(z.shape[0], dtype=bool)
  log_denominator = jax.nn.logsumexp(jnp.where(others, similarity, -jnp.inf), axis=1)  # over A(i)
  positives = others & (codes[:, None] == codes[None, :])
  num_positives = jnp.sum(positives, axis=1)
  log_prob = similarity - log_denominator[:, None]
  per_anchor = -jnp.sum(jnp.where(positives, log_prob, 0.0), axis=1) / jnp.maximum(num_positives, 1)
  has_positive = num_positives > 0
  return jnp.sum(jnp.where(has_positive, per_anchor, 0.0)) / jnp.maximum(jnp.sum(has_positive), 1)


def embedding_losses(model: ActionEmbeddingModel, waypoints, neighbour_ids, neighbour_dist, active_k, *, tau: float,
                     contrastive_tau: float, loss_weights: tuple[float, float, float]) -> tuple[jax.Array, dict]:
  """The weighted sum w_r L_recon + w_g L_geom + w_c L_contra on one batch, and each term."""
  weights = soft_assignment(neighbour_dist, active_k, tau)
  z = soft_embedding(model.table(), neighbour_ids, weights)
  terms = {
      "recon": reconstruction_loss(model.decode(z), waypoints),
      "geom": geometry_loss(z, waypoints),
      "contra": contrastive_loss(z, neighbour_ids[:, 0], contrastive_tau),
  }
  total = loss_weights[0] * terms["recon"] + loss_weights[1] * terms["geom"] + loss_weights[2] * terms["contra"]
  return total, terms


# ----------------------------------------------------------------------------------------------------------------------
# E.npz


def save_action_embeddings(path: str | Path, embeddings: np.ndarray, projection: np.ndarray | None,
                           metadata: dict[str, Any]) -> None:
  arrays = {"embeddings": np.asarray(embeddings, np.float32),
            "metadata": np.asarray(json.dumps(metadata, sort_keys=True))}
  if projection is not None:
    arrays["projection"] = np.asarray(projection, np.float32)
  with atomic_file(path) as f:
    np.savez(f, **arrays)


def load_action_embeddings(path: str | Path, d_model: int, *, num_codes: int | None = None) -> np.ndarray:
  """float32 [N, d_model] from E.npz (``embeddings`` [N, D], and ``projection`` [D, d_model] when D != d_model)."""
  path = Path(path)
  arrays = read_npz(path, ("embeddings",))
  table = np.asarray(arrays["embeddings"], np.float32)
  if table.ndim != 2:
    raise DataError(f"{path}: key 'embeddings' must be [N, D], got {list(table.shape)}")
  if num_codes is not None and table.shape[0] != num_codes:
    raise DataError(f"{path}: {table.shape[0]} embeddings but the codebook has {num_codes} codes")
  if "projection" in arrays:
    projection = np.asarray(arrays["projection"], np.float32)
    if projection.shape != (table.shape[1], d_model):
      raise DataError(f"{path}: key 'projection' is {list(projection.shape)}, expected [{table.shape[1]}, {d_model}]")
    table = table @ projection
  elif table.shape[1] != d_model:
    raise DataError(f"{path}: embeddings are {table.shape[1]}-d, d_model is {d_model}, and there is no 'projection'")
  if not np.all(np.isfinite(table)):
    raise DataError(f"{path}: embeddings are not all finite")
  return table.astype(np.float32)


def match_statistics(rows: np.ndarray, mean: float, std: float) -> np.ndarray:
  """``rows`` shifted and scaled (one scalar each, so distances keep their ratios) to entries of this mean and std."""
  rows = np.asarray(rows, np.float64)
  return ((rows - rows.mean()) * (std / max(float(rows.std()), 1e-12)) + mean).astype(np.float32)


def initial_action_rows(action, d_model: int, text_stats: tuple[float, float] | None) -> np.ndarray:
  """The action rows float32 [num_codes, d_model] that E.npz (``action.embedding_path``) gives: as trained, or
  (``action.embedding_scale`` = text_rows) matched to ``text_stats`` = (mean, std) of the rows they sit beside."""
  rows = load_action_embeddings(action.embedding_path, d_model, num_codes=action.num_codes)
  if action.embedding_scale == "text_rows":
    if text_stats is None:
      raise DataError(f"{action.embedding_path}: action.embedding_scale=text_rows needs the text rows' statistics")
    rows = match_statistics(rows, *text_stats)
  return rows
