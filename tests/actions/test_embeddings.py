"""Each embedding loss against a direct numpy transcription of the paper's formula; E.npz; a short training run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.actions import embeddings as E
from mvlad_jax.actions.embed_train import curriculum_k, nearest_k
from mvlad_jax.config import ActionConfig
from mvlad_jax.errors import DataError

RNG = np.random.default_rng(0)
B, D, K, N = 12, 5, 4, 9
TABLE = RNG.normal(size=(N, D)).astype(np.float32)
WAYPOINTS = RNG.normal(0, 4, (B, 2)).astype(np.float32)
IDS = np.stack([RNG.choice(N, K, replace=False) for _ in range(B)]).astype(np.int32)
DIST = np.sort(RNG.uniform(0.1, 3.0, (B, K)), axis=1).astype(np.float32)
CODES = np.array([0, 1, 0, 2, 1, 0, 3, 4, 4, 2, 5, 0], np.int32)  # 3, 5 alone: anchors without a positive


def _numpy_soft_weights(dist, k, tau):
  w = np.zeros_like(dist, dtype=np.float64)
  for i in range(len(dist)):
    e = np.exp(-dist[i, :k].astype(np.float64) / tau)
    w[i, :k] = e / e.sum()
  return w


def test_soft_assignment_and_embedding_match_the_formula():
  for k in (1, 3, 4):
    weights = np.asarray(jax.jit(E.soft_assignment, static_argnums=2)(jnp.asarray(DIST), jnp.int32(k), 0.5))
    expected = _numpy_soft_weights(DIST, k, 0.5)
    np.testing.assert_allclose(weights, expected, rtol=1e-5, atol=1e-7)
    z = np.asarray(jax.jit(E.soft_embedding)(jnp.asarray(TABLE), jnp.asarray(IDS), jnp.asarray(weights)))
    z_expected = np.stack([sum(expected[i, j] * TABLE[IDS[i, j]] for j in range(K)) for i in range(B)])
    np.testing.assert_allclose(z, z_expected, rtol=1e-5, atol=1e-6)


def test_reconstruction_loss_matches_the_formula():
  predicted = WAYPOINTS + RNG.normal(size=WAYPOINTS.shape).astype(np.float32)
  expected = np.mean([np.linalg.norm(predicted[i] - WAYPOINTS[i]) ** 2 for i in range(B)])
  assert float(E.reconstruction_loss(jnp.asarray(predicted), jnp.asarray(WAYPOINTS))) == pytest.approx(expected, 1e-5)


@pytest.mark.parametrize("batch", [12, 11])  # even and odd pair counts (66 and 55 pairs)
def test_geometry_loss_matches_the_formula(batch):
  z, w = TABLE[IDS[:batch, 0]] + 0.1 * RNG.normal(size=(batch, D)).astype(np.float32), WAYPOINTS[:batch]
  pairs = [(i, j) for i in range(batch) for j in range(i + 1, batch)]
  dz = np.array([np.linalg.norm(z[i].astype(np.float64) - z[j]) for i, j in pairs])
  dw = np.array([np.linalg.norm(w[i].astype(np.float64) - w[j]) for i, j in pairs])
  expected = np.mean((dz / np.median(dz) - dw / np.median(dw)) ** 2)
  assert float(jax.jit(E.geometry_loss)(jnp.asarray(z), jnp.asarray(w))) == pytest.approx(expected, rel=1e-4)


def test_contrastive_loss_matches_the_formula():
  z = RNG.normal(size=(B, D)).astype(np.float32)
  tau = 0.1
  unit = z / np.linalg.norm(z, axis=1, keepdims=True)
  per_anchor = []
  for i in range(B):
    positives = [p for p in range(B) if p != i and CODES[p] == CODES[i]]
    if not positives:
      continue
    denominator = sum(np.exp(unit[i] @ unit[a] / tau) for a in range(B) if a != i)
    per_anchor.append(-np.mean([np.log(np.exp(unit[i] @ unit[p] / tau) / denominator) for p in positives]))
  expected = np.mean(per_anchor)
  got = float(jax.jit(E.contrastive_loss, static_argnums=2)(jnp.asarray(z), jnp.asarray(CODES), tau))
  assert got == pytest.approx(expected, rel=1e-4)


def test_weighted_sum_and_gradients_stay_finite_with_identical_hard_embeddings():
  model = E.ActionEmbeddingModel(N, D, rngs=nnx.Rngs(0))
  ids = jnp.asarray(np.repeat(IDS[:2], B // 2, axis=0))  # many waypoints share their nearest code
  dist = jnp.asarray(DIST)
  weights = (1.0, 2.0, 0.5)

  def loss(model):
    return E.embedding_losses(model, jnp.asarray(WAYPOINTS), ids, dist, jnp.int32(1), tau=0.5, contrastive_tau=0.1,
                              loss_weights=weights)

  (total, terms), grads = nnx.jit(nnx.value_and_grad(loss, has_aux=True))(model)
  assert float(total) == pytest.approx(sum(w * float(terms[n]) for w, n in zip(weights, ("recon", "geom", "contra"))),
                                       rel=1e-6)
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
  z = np.asarray(model.table())[np.asarray(ids[:, 0])]
  assert float(terms["geom"]) == pytest.approx(
      float(jax.jit(E.geometry_loss)(jnp.asarray(z), jnp.asarray(WAYPOINTS))), 1e-5)


def test_curriculum_decays_from_16_to_1_and_holds():
  settings = ActionConfig(embed_steps=1000)
  ks = [int(curriculum_k(s, settings)) for s in range(1000)]
  assert ks[0] == 16 and ks[-1] == 1 and ks[800] == 1
  assert all(a >= b for a, b in zip(ks, ks[1:]))
  assert len(set(ks)) == 16


def test_nearest_k_matches_numpy():
  points = RNG.normal(0, 5, (300, 2)).astype(np.float32)
  centroids = RNG.normal(0, 5, (40, 2)).astype(np.float32)
  ids, dist = nearest_k(jnp.asarray(points), jnp.asarray(centroids), 6)
  exact = np.linalg.norm(points[:, None] - centroids[None], axis=-1)
  np.testing.assert_allclose(np.asarray(dist), np.sort(exact, axis=1)[:, :6], rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(ids)[:, 0], exact.argmin(1))


def test_load_action_embeddings_with_and_without_projection(tmp_path):
  table, projection = RNG.normal(size=(8, 4)).astype(np.float32), RNG.normal(size=(4, 16)).astype(np.float32)
  E.save_action_embeddings(tmp_path / "p.npz", table, projection, {"note": 1})
  np.testing.assert_allclose(E.load_action_embeddings(tmp_path / "p.npz", 16), table @ projection, rtol=1e-6)
  scaled = E.match_statistics(E.load_action_embeddings(tmp_path / "p.npz", 16), 0.0, 0.02)  # initial_action_rows
  assert scaled.std() == pytest.approx(0.02, rel=1e-4)
  E.save_action_embeddings(tmp_path / "e.npz", table, None, {})
  np.testing.assert_array_equal(E.load_action_embeddings(tmp_path / "e.npz", 4, num_codes=8), table)
  with pytest.raises(DataError, match="e.npz.*4-d, d_model is 16.*no 'projection'"):
    E.load_action_embeddings(tmp_path / "e.npz", 16)
  with pytest.raises(DataError, match="p.npz.*'projection' is \\[4, 16\\], expected \\[4, 32\\]"):
    E.load_action_embeddings(tmp_path / "p.npz", 32)
  with pytest.raises(DataError, match="e.npz: 8 embeddings but the codebook has 9"):
    E.load_action_embeddings(tmp_path / "e.npz", 4, num_codes=9)
  np.savez(tmp_path / "none.npz", other=np.zeros(3))
  with pytest.raises(DataError, match="none.npz: missing key 'embeddings'"):
    E.load_action_embeddings(tmp_path / "none.npz", 4)
