"""Pre-training the geometry-aware action embeddings, and the report that says whether they are geometry-aware.

The waypoints are split once into train / held-out. Each waypoint's 16 nearest centroids are computed once; jitted
chunks of steps (a ``fori_loop``) sample a batch per step, applies the curriculum's active K (16 -> 1 linearly over the first ``decay_fraction`` of the
steps, then hard assignment) and takes an Adam step on the weighted loss. The report, on held-out waypoints:
reconstruction error in metres of D(E[code(w)]) (hard lookup, as the backbone sees the rows), and the Spearman rank
correlation between latent distances ||E[code(w_i)] - E[code(w_j)]|| and physical distances ||w_i - w_j||, next to
the same correlation for random embeddings of the same shape.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from scipy.stats import spearmanr
from tqdm import tqdm

from mvlad_jax.actions.codebook import Codebook
from mvlad_jax.actions.embeddings import ActionEmbeddingModel, embedding_losses
from mvlad_jax.actions.kmeans import DENSE_CHUNK
from mvlad_jax.config import ActionConfig
from mvlad_jax.errors import DataError


# The settings are ActionConfig's embed_* / soft_* / contrastive_tau / loss_weights fields; these stay fixed.
DECAY_FRACTION = 0.8  # the curriculum's K reaches soft_topk_end after this fraction of the steps
HOLDOUT_FRACTION = 0.1  # waypoints held out for the report
REPORT_POINTS = 1000  # held-out points in the Spearman correlation


@dataclasses.dataclass(frozen=True)
class EmbedResult:
  embeddings: np.ndarray  # float32 [N, D]
  projection: np.ndarray | None  # float32 [D, d_model]
  report: dict


def curriculum_k(step, action: ActionConfig) -> jax.Array:
  """Active neighbours at ``step`` (int32; a Python int or the jitted steps' traced one, in the same float32
  arithmetic): linear from soft_topk_start to soft_topk_end over DECAY_FRACTION of the embed_steps, then
  soft_topk_end."""
  frac = jnp.minimum(1.0, jnp.asarray(step, jnp.int32) / max(1, int(DECAY_FRACTION * action.embed_steps)))
  start, end = action.soft_topk_start, action.soft_topk_end
  return jnp.round(start + (end - start) * frac).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("k",))
def nearest_k(points: jax.Array, centroids: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
  """The k nearest centroids of each point, nearest first: ids int32 [M, k], Euclidean distances float32 [M, k]."""
  m = points.shape[0]
  chunk = min(DENSE_CHUNK, m)
  padded = -(-m // chunk) * chunk
  tiles = jnp.pad(points, ((0, padded - m), (0, 0))).reshape(-1, chunk, 2)

  def tile(p):
    d2 = jnp.sum((p[:, None, :] - centroids[None]) ** 2, axis=-1)
    neg, ids = jax.lax.top_k(-d2, k)
    return ids, jnp.sqrt(jnp.maximum(-neg, 0.0))

  ids, dist = jax.lax.map(tile, tiles)
  return ids.reshape(padded, k)[:m], dist.reshape(padded, k)[:m]


def train_action_embeddings(codebook: Codebook, waypoints: np.ndarray, action: ActionConfig, dim: int,
                            model_dim: int | None = None, seed: int = 0, progress: bool = True) -> EmbedResult:
  """Trains E [num_codes, dim] (and a projection [dim, model_dim] when model_dim != dim) for ``codebook`` on float
  [M, 2] points in the codebook's space (waypoints or per-step displacements), with ``action``'s embed_* settings."""
  waypoints = np.asarray(waypoints, np.float32).reshape(-1, 2)
  num_codes = codebook.num_codes
  k_max = min(action.soft_topk_start, num_codes)
  if action.soft_topk_end < 1 or action.soft_topk_end > k_max:
    raise DataError(f"embedding curriculum: topk_end {action.soft_topk_end} must be in [1, {k_max}]")
  rng = np.random.default_rng(seed)
  order = rng.permutation(len(waypoints))
  num_held_out = int(round(HOLDOUT_FRACTION * len(waypoints)))
  held_out, train = waypoints[order[:num_held_out]], waypoints[order[num_held_out:]]
  if len(train) < 2 or len(held_out) < 2:
    raise DataError(f"embedding: {len(waypoints)} waypoints are too few for a train / held-out split")
  batch_size = min(action.embed_batch_size, len(train))

  centroids = jnp.asarray(codebook.centroids)
  train_points = jnp.asarray(train)
  train_ids, train_dist = nearest_k(train_points, centroids, k_max)
  model = ActionEmbeddingModel(num_codes, dim, model_dim=model_dim, rngs=nnx.Rngs(seed))
  optimizer = nnx.Optimizer(model, optax.adam(action.embed_lr), wrt=nnx.Param)
  loss_kwargs = dict(tau=action.soft_tau, contrastive_tau=action.contrastive_tau,
                     loss_weights=tuple(action.loss_weights))

  graphdef, state = nnx.split((model, optimizer))
  base_key = jax.random.key(seed)

  @functools.partial(jax.jit, static_argnames=("count",), donate_argnums=(0,))
  def run_steps(state, first_step, count: int):
    """``count`` optimiser steps from ``first_step`` in one call; returns the state and the last step's losses."""

    def one_step(step, carry):
      state, _ = carry
      model, optimizer = nnx.merge(graphdef, state)
      active_k = curriculum_k(step, action)
      batch = jax.random.randint(jax.random.fold_in(base_key, step), (batch_size,), 0, train_points.shape[0])

      def loss_fn(model):
        return embedding_losses(model, train_points[batch], train_ids[batch], train_dist[batch], active_k,
                                **loss_kwargs)

      (loss, terms), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
      optimizer.update(model, grads)
      return nnx.split((model, optimizer))[1], (loss, terms)

    zeros = (jnp.float32(0), {name: jnp.float32(0) for name in ("recon", "geom", "contra")})
    return jax.lax.fori_loop(first_step, first_step + count, one_step, (state, zeros))

  history = []
  chunk = max(1, min(100, action.embed_steps // 10))  # steps per jitted call (one history record each)
  with tqdm(total=action.embed_steps, desc="embed", disable=not progress, mininterval=1.0) as bar:
    for first in range(0, action.embed_steps, chunk):
      count = min(chunk, action.embed_steps - first)
      state, (loss, terms) = run_steps(state, jnp.int32(first), count)
      last = first + count - 1
      record = {"step": last, "k": int(curriculum_k(last, action)), "loss": float(loss),
                **{name: float(value) for name, value in terms.items()}}
      history.append(record)
      bar.update(count)
      bar.set_postfix(loss=f"{record['loss']:.4f}", k=record["k"])
  if not all(math.isfinite(r["loss"]) for r in history):
    raise DataError("embedding training diverged (non-finite loss); lower the learning rate")
  model, _ = nnx.merge(graphdef, state)

  embeddings = np.asarray(model.embeddings[...], np.float32)
  projection = None if model.projection is None else np.asarray(model.projection[...], np.float32)
  report = {**evaluate_embeddings(model, codebook, held_out, seed), "history": history,
            "train_points": int(len(train))}
  return EmbedResult(embeddings=embeddings, projection=projection, report=report)


def evaluate_embeddings(model: ActionEmbeddingModel, codebook: Codebook, held_out: np.ndarray, seed: int = 0) -> dict:
  """Held-out reconstruction error (m) and latent-vs-physical Spearman, next to random embeddings'."""
  centroids = jnp.asarray(codebook.centroids)
  ids, dist = nearest_k(jnp.asarray(held_out), centroids, 1)
  codes = np.asarray(ids[:, 0])
  table = np.asarray(model.table(), np.float32)
  decoded = np.asarray(model.decode(jnp.asarray(table[codes])))
  recon = np.linalg.norm(decoded - held_out, axis=-1)
  rng = np.random.default_rng(seed + 1)
  sample = rng.choice(len(held_out), size=min(REPORT_POINTS, len(held_out)), replace=False)
  random_table = rng.normal(size=table.shape).astype(np.float32)
  return {
      "held_out_points": int(len(held_out)),
      "reconstruction_error_m": float(recon.mean()),
      "reconstruction_error_p95_m": float(np.percentile(recon, 95)),
      "quantization_error_m": float(np.asarray(dist[:, 0]).mean()),  # what an exact decoder of the code would get
      "spearman_latent_vs_physical": latent_physical_spearman(table, codes[sample], held_out[sample]),
      "spearman_random_embeddings": latent_physical_spearman(random_table, codes[sample], held_out[sample]),
  }


def latent_physical_spearman(table: np.ndarray, codes: np.ndarray, points: np.ndarray) -> float:
  """Spearman correlation over all i < j pairs of ||table[c_i] - table[c_j]|| vs ||p_i - p_j||."""
  i, j = np.triu_indices(len(points), k=1)
  latent = np.linalg.norm(table[codes[i]] - table[codes[j]], axis=-1)
  physical = np.linalg.norm(points[i] - points[j], axis=-1)
  return float(spearmanr(latent, physical).statistic)
