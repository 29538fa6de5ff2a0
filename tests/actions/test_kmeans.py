"""K-Means against sklearn (same data, same initial centroids), brute force, and across device counts."""

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st
from sklearn.cluster import KMeans

from mvlad_jax.actions import kmeans
from mvlad_jax.actions.kmeans import fit_kmeans, kmeans_plus_plus, nearest_centroid
from mvlad_jax.errors import DataError


def _waypoint_cloud(n: int, seed: int) -> np.ndarray:
  """A driving-like cloud: dense near the ego, spreading forward, with a sparse tail (float32 [n, 2])."""
  rng = np.random.default_rng(seed)
  forward = rng.gamma(2.0, 6.0, n)
  lateral = rng.normal(0, 0.3 + 0.08 * forward, n) + 3 * np.sin(forward / 15) * rng.choice([-1, 0, 1], n)
  return np.stack([forward, lateral], 1).astype(np.float32)


def _inertia(points, centroids, weights=None):
  d2 = ((points[:, None, :].astype(np.float64) - centroids[None].astype(np.float64)) ** 2).sum(-1)
  w = np.ones(len(points)) if weights is None else weights
  return float((w * d2.min(1)).sum())


def test_matches_sklearn_lloyd_from_the_same_initial_centroids():
  points = _waypoint_cloud(4000, 0)
  init = points[np.random.default_rng(1).choice(len(points), 48, replace=False)]
  ours = fit_kmeans(points, 48, init=init, max_iter=20, tol=0.0, candidates=8)
  ref = KMeans(48, init=init, n_init=1, max_iter=20, tol=0.0, algorithm="lloyd").fit(points.astype(np.float64))
  assert ours.inertia <= ref.inertia_ * 1.005
  assert abs(ours.inertia - _inertia(points, ours.centroids)) <= 1e-4 * ours.inertia
  # The same fixed point: every sklearn centroid has one of ours next to it.
  gap = np.sqrt(((ref.cluster_centers_[:, None] - ours.centroids[None]) ** 2).sum(-1)).min(1)
  assert np.median(gap) < 1e-3


def test_sample_weights_equal_duplicated_points_and_match_sklearn():
  points = _waypoint_cloud(1500, 2)
  weights = np.random.default_rng(3).integers(1, 4, len(points)).astype(np.float32)
  init = points[:24]
  weighted = fit_kmeans(points, 24, weights=weights, init=init, max_iter=20, tol=0.0)
  repeated = fit_kmeans(np.repeat(points, weights.astype(int), axis=0), 24, init=init, max_iter=20, tol=0.0)
  ref = KMeans(24, init=init, n_init=1, max_iter=20, tol=0.0).fit(points.astype(np.float64), sample_weight=weights)
  np.testing.assert_allclose(weighted.centroids, repeated.centroids, atol=1e-4)
  assert weighted.inertia <= ref.inertia_ * 1.005
  assert abs(weighted.counts.sum() - weights.sum()) < 1e-2


def test_block_search_is_exact_even_when_most_blocks_fall_back():
  points = _waypoint_cloud(3000, 4)
  init = points[:40]
  dense = fit_kmeans(points, 40, init=init, max_iter=8, tol=0.0, candidates=40, block=64)  # compares all codes
  pruned = fit_kmeans(points, 40, init=init, max_iter=8, tol=0.0, candidates=3, block=64)
  np.testing.assert_array_equal(dense.centroids, pruned.centroids)
  assert dense.inertia == pruned.inertia


def test_nearest_centroid_equals_brute_force_up_to_exact_ties():
  rng = np.random.default_rng(5)
  points = np.concatenate([_waypoint_cloud(3000, 5), np.round(rng.normal(0, 3, (500, 2)))]).astype(np.float32)
  centroids = np.concatenate([points[:60], np.round(rng.normal(0, 3, (20, 2)))]).astype(np.float32)  # ties on a grid
  ids, d2 = nearest_centroid(points, centroids, chunk=1024)
  ids, d2 = np.asarray(ids), np.asarray(d2)
  exact = ((points[:, None, :].astype(np.float64) - centroids[None]) ** 2).sum(-1)
  brute = exact.argmin(1)
  chosen = exact[np.arange(len(points)), ids]
  assert np.all(chosen <= exact.min(1) * (1 + 1e-6) + 1e-9)
  assert np.mean(ids == brute) > 0.999
  np.testing.assert_allclose(d2, exact.min(1), rtol=1e-5, atol=1e-6)


def test_multi_device_equals_single_device():
  assert len(jax.devices()) >= 8
  points = _waypoint_cloud(4000, 6)
  single = fit_kmeans(points, 32, seed=3, max_iter=20, tol=0.0, mesh=kmeans.default_mesh(jax.devices()[:1]))
  eight = fit_kmeans(points, 32, seed=3, max_iter=20, tol=0.0, mesh=kmeans.default_mesh(jax.devices()[:8]))
  np.testing.assert_allclose(eight.centroids, single.centroids, atol=1e-4)
  assert eight.iterations == single.iterations
  assert abs(eight.inertia - single.inertia) <= 1e-5 * single.inertia


def test_kmeans_plus_plus_is_deterministic_per_seed_and_picks_distinct_data_points():
  points = _waypoint_cloud(3000, 7)
  weights = np.ones(len(points), np.float32)
  a = np.asarray(kmeans_plus_plus(points, weights, jax.random.key(0), 32))
  b = np.asarray(kmeans_plus_plus(points, weights, jax.random.key(0), 32))
  c = np.asarray(kmeans_plus_plus(points, weights, jax.random.key(1), 32))
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)
  assert len(np.unique(a, axis=0)) == 32
  assert all(np.any(np.all(points == centre, axis=1)) for centre in a)
  # k-means++ seeding beats uniform seeding on this skewed cloud (the point of D^2 sampling).
  uniform = points[np.random.default_rng(0).choice(len(points), 32, replace=False)]
  assert _inertia(points, a) < 0.7 * _inertia(points, uniform)


def test_seeding_on_a_sample_is_as_good_as_sklearn_seeding_on_all_points():
  # 60k points, 32 codes: k-means++ sees a uniform sample of 1024 x 32 = 32768 points (seeding_sample), Lloyd all
  # of them. Final inertia after 20 updates, mean over 4 seeds, against sklearn's own k-means++ on every point.
  points = _waypoint_cloud(60_000, 3)
  sample, _ = kmeans.seeding_sample(points, np.ones(len(points), np.float32), 32, seed=0)
  assert sample.shape == (32768, 2) and len(np.unique(sample, axis=0)) == 32768
  ours = [fit_kmeans(points, 32, seed=s, max_iter=20, tol=0.0).inertia for s in range(4)]
  ref = [KMeans(32, n_init=1, max_iter=20, tol=0.0, random_state=s).fit(points).inertia_ for s in range(4)]
  assert np.mean(ours) <= np.mean(ref) * 1.005, (ours, ref)


def test_empty_clusters_are_reseeded_from_the_worst_served_points():
  points = _waypoint_cloud(2000, 8)
  init = np.concatenate([points[:4], np.full((12, 2), 1e4, np.float32) + np.arange(12)[:, None]])  # 12 far away
  result = fit_kmeans(points, 16, init=init, max_iter=20, tol=0.0)
  assert np.all(result.counts > 0)
  assert np.all(np.abs(result.centroids) < 1e3)
  assert result.inertia < 0.5 * _inertia(points, init[:4])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(-3, 3), st.integers(-2, 2)), min_size=40, max_size=40), st.integers(0, 3))
def test_property_duplicates_and_tiny_inputs(grid_points, seed):
  points = np.asarray(grid_points, np.float32) * 0.5  # many exact duplicates
  distinct = len(np.unique(points, axis=0))
  assume(distinct >= 6)
  result = fit_kmeans(points, 6, seed=seed, max_iter=20, tol=0.0, block=16)
  assert result.centroids.shape == (6, 2) and np.all(np.isfinite(result.centroids))
  assert abs(result.counts.sum() - 40) < 1e-3
  assert result.inertia == pytest.approx(_inertia(points, result.centroids), rel=1e-4, abs=1e-5)
  if distinct == 6:  # as many distinct points as codes: every point is a centroid
    assert result.inertia == pytest.approx(0.0, abs=1e-6)
  # Empty clusters: six copies of one centre leave five clusters empty; reseeding must spread them over the data.
  collapsed = fit_kmeans(points, 6, init=np.repeat(points[:1], 6, axis=0), max_iter=20, tol=0.0, block=16)
  assert np.all(np.isfinite(collapsed.centroids)) and abs(collapsed.counts.sum() - 40) < 1e-3
  assert collapsed.inertia < _inertia(points, points[:1]) - 1e-6
  assert len(np.unique(collapsed.centroids, axis=0)) >= 2


@pytest.mark.parametrize("bad, message", [
    (np.array([[0.0, 1.0], [np.nan, 2.0], [1.0, 1.0]]), "waypoint 1 is not finite"),
    (np.array([[0.0, 1.0], [np.inf, 2.0], [1.0, 1.0]]), "waypoint 1 is not finite"),
    (np.zeros((10, 3)), "shape [M, 2]"),
    (np.zeros((0, 2)), "no waypoints"),
    (np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [-0.0, 0.0]]), "only 2 distinct"),
])
def test_bad_points_are_data_errors_naming_the_input(bad, message):
  with pytest.raises(DataError, match="train.npy") as error:
    fit_kmeans(bad, 3, where="train.npy")
  assert message in str(error.value)


def test_real_waypoints_against_sklearn(shared_data):
  from benchmarks.lightemma import load_lightemma

  points = load_lightemma(shared_data / "LightEMMA/results/gpt-4o/output").future_positions.reshape(-1, 2).astype(np.float32)
  assert points.shape == (3908 * 6, 2)
  init = points[np.random.default_rng(0).choice(len(points), 128, replace=False)]
  ours = fit_kmeans(points, 128, init=init, max_iter=20, tol=0.0)
  ref = KMeans(128, init=init, n_init=1, max_iter=20, tol=0.0, algorithm="lloyd").fit(points.astype(np.float64))
  assert ours.inertia <= ref.inertia_ * 1.005
