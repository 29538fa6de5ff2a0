"""K-Means for 2-D waypoints in JAX: greedy k-means++ and Lloyd iterations, data-parallel over a mesh axis.

Where the time goes and how it is avoided (1M points, 256 codes): XLA's argmin over the dense [points, codes] distance
matrix is slow on the CPU (a variadic reduce that does not vectorise). Here the points are sorted once into spatially
compact blocks (x-quantile strips, sorted by y inside a strip). Every iteration each block keeps only the centroids
that can be nearest to some point inside its bounding box (lower bound of the box-to-centroid distance <= the smallest
upper bound over all centroids), so a point is compared with a few dozen candidates instead of all codes. The result
is exact: a block whose candidate set does not fit the static list falls back to the dense search. Nearest indices
break ties toward the lowest index like numpy's argmin.

Lloyd runs inside ``jax.lax.while_loop`` under ``jax.shard_map``: blocks are sharded over one mesh axis and the
per-cluster sums, counts and the inertia are ``psum``-reduced, so each device holds 1/n of the points. Empty clusters
are re-seeded from the worst-served points (largest distance to their centroid), as sklearn does.

The initial centroids are greedy k-means++ on a uniform sample of at most ``SEED_POINTS_PER_CODE`` (1024) points per
code (``seeding_sample``, as faiss trains on <= 256 points per centroid); Lloyd then runs on every point. On 1M
benchmark waypoints, 256 codes, 20 updates, the final inertia was 0.12 / 0.34 / 1.16% below sklearn's own
k-means++ + Lloyd for seeds 0 / 1 / 2 (with 256 points per code: 0.8-1.0% above), while seeding costs ~1/4.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from mvlad_jax.errors import DataError

DEFAULT_BLOCK = 256  # points per spatial block
DEFAULT_CANDIDATES = 32  # centroids compared per block in the fast path
DENSE_CHUNK = 4096  # points per chunk of the dense search (a [chunk, codes] tile)
SEED_POINTS_PER_CODE = 1024  # k-means++ seeds on a uniform sample of at most this many points per code
_BOUND_SLACK = 1e-4  # relative slack on the pruning bound, far above float32 rounding of the bounds


@dataclasses.dataclass(frozen=True)
class KMeansResult:
  centroids: np.ndarray  # float32 [K, 2]
  inertia: float  # sum of weight * squared distance to the nearest centroid
  iterations: int  # Lloyd updates done
  counts: np.ndarray  # float32 [K] total weight per cluster at the end


# ----------------------------------------------------------------------------------------------------------------------
# Validation


def validate_points(points, num_codes: int, weights=None, where: str = "points") -> tuple[np.ndarray, np.ndarray]:
  """Checks points float [M, 2] (finite) and weights [M] (finite, >= 0); at least ``num_codes`` distinct points."""
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] != 2:
    raise DataError(f"{where}: expected waypoints of shape [M, 2], got {list(points.shape)}")
  if points.shape[0] == 0:
    raise DataError(f"{where}: no waypoints")
  if not np.issubdtype(points.dtype, np.number):
    raise DataError(f"{where}: waypoints must be numbers, got dtype {points.dtype}")
  points = points.astype(np.float32)
  if not np.all(np.isfinite(points)):
    bad = int(np.argmax(~np.all(np.isfinite(points), axis=1)))
    raise DataError(f"{where}: waypoint {bad} is not finite ({points[bad].tolist()})")
  weights = np.ones(points.shape[0], np.float32) if weights is None else np.asarray(weights, np.float32)
  if weights.shape != (points.shape[0],):
    raise DataError(f"{where}: weights shape {list(weights.shape)} does not match {points.shape[0]} waypoints")
  if not np.all(np.isfinite(weights)) or np.any(weights < 0):
    raise DataError(f"{where}: weights must be finite and >= 0")
  if num_codes < 1:
    raise DataError(f"{where}: number of codes must be >= 1, got {num_codes}")
  distinct = count_distinct(points[weights > 0], stop_at=num_codes)
  if distinct < num_codes:
    raise DataError(f"{where}: only {distinct} distinct waypoints with weight > 0, fewer than {num_codes} codes")
  return points, weights


def count_distinct(points: np.ndarray, stop_at: int) -> int:
  """Number of distinct rows of float32 [M, 2] (exactly, or any number >= ``stop_at`` once that many are seen)."""
  keys = np.ascontiguousarray(points, np.float32).view(np.int64).ravel()  # one int64 per (x, y) bit pattern
  keys = np.where(points[:, 0] == 0, keys & ~np.int64(0xFFFFFFFF), keys)  # -0.0 == 0.0
  keys = np.where(points[:, 1] == 0, keys & np.int64(0xFFFFFFFF), keys)
  head = np.unique(keys[: 16 * stop_at])
  if head.size >= stop_at:
    return int(head.size)
  return int(np.unique(keys).size)


# ----------------------------------------------------------------------------------------------------------------------
# Nearest centroid


def _tile_nearest(xs: jax.Array, ys: jax.Array, centroids: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Points as x and y rows float32 [g, B] -> nearest ids int32 [g, B], squared distances [g, B] (all K compared)."""
  dx = xs[:, None, :] - centroids[None, :, 0, None]
  dy = ys[:, None, :] - centroids[None, :, 1, None]
  index = jnp.arange(centroids.shape[0], dtype=jnp.float32)[None, :, None]
  return _argmin_axis1(dx * dx + dy * dy, index)


@functools.partial(jax.jit, static_argnames=("chunk",))
def nearest_centroid(points: jax.Array, centroids: jax.Array, chunk: int = DENSE_CHUNK) -> tuple[jax.Array, jax.Array]:
  """Exact nearest centroid of every point, in [K, chunk] tiles: (int32 [M], squared distance float32 [M]).

  Ties go to the lowest index, like numpy's argmin.
  """
  m = points.shape[0]
  chunk = max(1, min(chunk, m))
  padded = -(-m // chunk) * chunk
  tiles = jnp.pad(points.astype(jnp.float32), ((0, padded - m), (0, 0))).reshape(-1, 1, chunk, 2)
  ids, d2 = jax.lax.map(lambda t: _tile_nearest(t[..., 0], t[..., 1], centroids.astype(jnp.float32)), tiles)
  return ids.reshape(-1)[:m], d2.reshape(-1)[:m]


def _block_nearest(blocks, lo, hi, centroids, candidates: int, group: int):
  """Exact nearest centroids of blocked points float32 [nb, 2, B] (x row, y row) with boxes lo/hi [nb, 2].

  Returns ids int32 [nb, B], squared distances [nb, B], and bool [nb] for blocks that needed the dense search.
  Works on groups of ``group`` blocks at a time so that the [group, L, B] distance tile stays in cache.
  """
  num_codes = centroids.shape[0]
  nb, _, block = blocks.shape
  cx, cy = centroids[:, 0], centroids[:, 1]

  def dense(pts):  # [g, 2, B] -> [g, B]
    return _tile_nearest(pts[:, 0], pts[:, 1], centroids)

  def one_group(args):
    pts, lo_g, hi_g = args  # [g, 2, B], [g, 2], [g, 2]
    if candidates >= num_codes:
      ids, best = dense(pts)
      return ids, best, jnp.zeros(pts.shape[:1], bool)
    gap_x = jnp.maximum(lo_g[:, 0:1] - cx[None], 0.0) + jnp.maximum(cx[None] - hi_g[:, 0:1], 0.0)
    gap_y = jnp.maximum(lo_g[:, 1:2] - cy[None], 0.0) + jnp.maximum(cy[None] - hi_g[:, 1:2], 0.0)
    lower = gap_x * gap_x + gap_y * gap_y  # [g, K] squared distance from the box to each centroid
    far_x = jnp.maximum(jnp.abs(cx[None] - lo_g[:, 0:1]), jnp.abs(cx[None] - hi_g[:, 0:1]))
    far_y = jnp.maximum(jnp.abs(cy[None] - lo_g[:, 1:2]), jnp.abs(cy[None] - hi_g[:, 1:2]))
    bound = jnp.min(far_x * far_x + far_y * far_y, axis=-1)  # [g] every point of the box is this close to some centroid
    needed = jnp.sum(lower <= bound[:, None] * (1 + _BOUND_SLACK) + 1e-12, axis=-1)  # [g] centroids that can win
    _, chosen = jax.lax.top_k(-lower, candidates)  # [g, L] nearest to the box
    dx = pts[:, 0, None, :] - cx[chosen][:, :, None]
    dy = pts[:, 1, None, :] - cy[chosen][:, :, None]
    ids, best = _argmin_axis1(dx * dx + dy * dy, chosen[:, :, None].astype(jnp.float32))  # over the [g, L, B] tile
    return ids, best, needed > candidates

  grouped = (blocks.reshape(nb // group, group, 2, block), lo.reshape(-1, group, 2), hi.reshape(-1, group, 2))
  ids, d2, overflow = jax.lax.map(one_group, grouped)
  ids, d2, overflow = ids.reshape(nb, block), d2.reshape(nb, block), overflow.reshape(nb)
  if candidates >= num_codes:
    return ids, d2, overflow

  # Blocks whose candidate set is larger than the list (sparse regions with wide boxes): dense search, one by one.
  order = jnp.nonzero(overflow, size=nb, fill_value=0)[0]

  def dense_block(i, carry):
    ids, d2 = carry
    b = order[i]
    block_ids, block_d2 = dense(blocks[b][None])
    return ids.at[b].set(block_ids[0]), d2.at[b].set(block_d2[0])

  ids, d2 = jax.lax.fori_loop(0, jnp.sum(overflow), dense_block, (ids, d2))
  return ids, d2, overflow


def _argmin_axis1(d2: jax.Array, index: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(lowest id with the smallest value, smallest value) over axis 1 of d2 [g, K, B]; index [1 | g, K, 1] float32.

  Two vectorised min-reductions with the points on the minor axis instead of XLA's argmin (a variadic reduce that
  does not vectorise on the CPU, ~6x slower). Ids are carried as float32, exact below 2**24.
  """
  best = jnp.min(d2, axis=1)
  ids = jnp.min(jnp.where(d2 <= best[:, None, :], index, jnp.float32(2**24)), axis=1)
  return ids.astype(jnp.int32), best


# ----------------------------------------------------------------------------------------------------------------------
# Initialisation


@functools.partial(jax.jit, static_argnames=("num_codes", "num_trials"))
def kmeans_plus_plus(points: jax.Array, weights: jax.Array, key: jax.Array, num_codes: int,
                     num_trials: int | None = None) -> jax.Array:
  """Greedy k-means++: each new centre is the best of ``num_trials`` D^2-weighted samples.

  points float32 [M, 2], weights float32 [M] -> centres float32 [num_codes, 2]. The points are laid out as
  [rows, DENSE_CHUNK] tiles; sampling picks a row from the row totals, then a point from that row's cumsum, so a
  step costs two passes over the points plus one tile pass for all trials (no cumsum over all M).
  Default trials 4 ln(N) (20 at N = 256), more than sklearn's 2 + ln(N): on 250k resampled real waypoints, N = 256,
  20 Lloyd updates, 7 trials ended 1.4% above sklearn's inertia on average over seeds, 20 trials within 0.6%.
  """
  trials = num_trials or max(2, 4 * int(math.log(num_codes)))
  m = points.shape[0]
  chunk = min(DENSE_CHUNK, m)
  padded = -(-m // chunk) * chunk
  xs = jnp.pad(points[:, 0], (0, padded - m)).reshape(-1, chunk)  # [R, C]
  ys = jnp.pad(points[:, 1], (0, padded - m)).reshape(-1, chunk)
  ws = jnp.pad(weights, (0, padded - m)).reshape(-1, chunk)  # padding has weight 0: never sampled
  padded_points = jnp.pad(points, ((0, padded - m), (0, 0)))  # indexed by the flat tile position

  def sample(key, potential, count):  # potential [R, C] >= 0 -> flat indices int32 [count]
    row_total = jnp.sum(potential, axis=1)
    row_cumulative = jnp.cumsum(row_total)
    target = jax.random.uniform(key, (count,), jnp.float32) * row_cumulative[-1]
    row = jnp.minimum(jnp.searchsorted(row_cumulative, target, side="right"), row_total.shape[0] - 1)
    within = target - (row_cumulative[row] - row_total[row])
    column = jax.vmap(lambda r, t: jnp.searchsorted(jnp.cumsum(potential[r]), t, side="right"))(row, within)
    return row * chunk + jnp.minimum(column, chunk - 1)

  def distances_to(centre):  # [2] -> [R, C]
    return (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2

  key, first_key = jax.random.split(key)
  first = padded_points[sample(first_key, ws, 1)[0]]
  closest = distances_to(first)  # [R, C] squared distance to the nearest centre so far
  centres = jnp.zeros((num_codes, 2), jnp.float32).at[0].set(first)

  def trial_potentials(closest, trial_points):  # -> [T] total weighted potential if each trial were added
    def row(args):
      x, y, w, c = args  # [C] each
      d2 = (x[None] - trial_points[:, 0, None]) ** 2 + (y[None] - trial_points[:, 1, None]) ** 2  # [T, C]
      return jnp.sum(w[None] * jnp.minimum(c[None], d2), axis=1)
    return jnp.sum(jax.lax.map(row, (xs, ys, ws, closest)), axis=0)

  def step(i, carry):
    centres, closest, key = carry
    key, trial_key = jax.random.split(key)
    trial_points = padded_points[sample(trial_key, ws * closest, trials)]  # [T, 2]
    best = trial_points[jnp.argmin(trial_potentials(closest, trial_points))]
    return centres.at[i].set(best), jnp.minimum(closest, distances_to(best)), key

  centres, _, _ = jax.lax.fori_loop(1, num_codes, step, (centres, closest, key))
  return centres


# ----------------------------------------------------------------------------------------------------------------------
# Spatial blocks and Lloyd


def block_layout(num_points: int, block: int, num_shards: int, group: int) -> tuple[int, int]:
  """(number of blocks, blocks per group): a whole number of groups per shard, groups no larger than needed."""
  per_shard = -(-(-(-num_points // block)) // num_shards)
  group = max(1, min(group, per_shard))
  per_shard = -(-per_shard // group) * group
  return per_shard * num_shards, group


def spatial_order(points: np.ndarray, block: int, num_blocks: int) -> np.ndarray:
  """A permutation (padded by repeating the last point) that makes each run of ``block`` points spatially compact.

  Points are cut into ~sqrt(#blocks) strips of equal count by x, each a whole number of blocks, and sorted by y
  within a strip. Returns int64 [num_blocks * block]. Host-side, done once per fit.
  """
  m = points.shape[0]
  strips = max(1, int(round(math.sqrt(num_blocks))))
  strip_points = -(-num_blocks // strips) * block
  rank_by_x = np.empty(m, np.int64)
  rank_by_x[np.argsort(points[:, 0], kind="stable")] = np.arange(m)
  order = np.lexsort((points[:, 1], rank_by_x // strip_points))
  return np.concatenate([order, np.full(num_blocks * block - m, order[-1])])


def _lloyd_shard(blocks, block_weights, init, tol_abs, *, max_iter, axis, candidates, group):
  """Lloyd on this device's blocks float32 [nb, 2, B] / weights [nb, B]; cluster statistics psum-ed over ``axis``."""
  num_codes = init.shape[0]
  xs, ys = blocks[:, 0].reshape(-1), blocks[:, 1].reshape(-1)
  weights = block_weights.reshape(-1)
  lo, hi = jnp.min(blocks, axis=2), jnp.max(blocks, axis=2)  # [nb, 2] bounding boxes, fixed for the whole run
  reduce = (lambda x: jax.lax.psum(x, axis)) if axis else (lambda x: x)

  def statistics(centroids):
    ids, d2, _ = _block_nearest(blocks, lo, hi, centroids, candidates, group)
    ids, d2 = ids.reshape(-1), d2.reshape(-1)
    sums = jax.ops.segment_sum(jnp.stack([weights * xs, weights * ys, weights], axis=1), ids, num_codes)  # [K, 3]
    inertia = jnp.sum(weights * d2)
    sums, inertia = reduce((sums, inertia))
    return sums[:, :2], sums[:, 2], inertia, d2

  def reseed(centroids, empty, d2):
    # The e-th empty cluster takes the e-th worst-served point (over all devices).
    k = min(num_codes, xs.shape[0])
    worst_d2, worst = jax.lax.top_k(jnp.where(weights > 0, d2, -1.0), k)
    worst_points = jnp.stack([xs[worst], ys[worst]], axis=1)
    if axis:
      worst_d2 = jax.lax.all_gather(worst_d2, axis, tiled=True)
      worst_points = jax.lax.all_gather(worst_points, axis, tiled=True)
      _, top = jax.lax.top_k(worst_d2, k)
      worst_points = worst_points[top]
    rank = jnp.clip(jnp.cumsum(empty) - 1, 0, k - 1)
    return jnp.where(empty[:, None], worst_points[rank], centroids)

  def body(state):
    centroids, iteration, _ = state
    sums, counts, _, d2 = statistics(centroids)
    empty = counts <= 0
    updated = jnp.where(empty[:, None], centroids, sums / jnp.maximum(counts, 1e-30)[:, None])
    updated = jax.lax.cond(jnp.any(empty), reseed, lambda c, e, d: c, updated, empty, d2)
    shift = jnp.sum((updated - centroids) ** 2)
    return updated, iteration + 1, shift

  def cond(state):
    _, iteration, shift = state
    return (iteration < max_iter) & (shift > tol_abs)

  state = (init, jnp.int32(0), jnp.float32(jnp.inf))
  centroids, iterations, _ = jax.lax.while_loop(cond, body, state)
  _, counts, inertia, _ = statistics(centroids)
  return centroids, iterations, inertia, counts


def default_mesh(devices=None, axis: str = "data") -> Mesh:
  """A 1-D mesh over ``devices`` (default: all) for data-parallel K-Means."""
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), (axis,), axis_types=(AxisType.Explicit,))


def seeding_sample(points: np.ndarray, weights: np.ndarray, num_codes: int, seed: int,
                   per_code: int = SEED_POINTS_PER_CODE) -> tuple[np.ndarray, np.ndarray]:
  """The points (and their weights) k-means++ seeds on: all of them up to ``per_code`` x ``num_codes``, else a
  uniform sample of that many without replacement (seeded by ``seed``), the whole set again if the sample holds
  fewer than ``num_codes`` distinct weighted points."""
  size = per_code * num_codes
  if size >= points.shape[0]:
    return points, weights
  pick = np.sort(np.random.default_rng(seed).choice(points.shape[0], size, replace=False))
  if count_distinct(points[pick][weights[pick] > 0], stop_at=num_codes) < num_codes:
    return points, weights
  return points[pick], weights[pick]


def fit_kmeans(points, num_codes: int, *, seed: int = 0, max_iter: int = 300, tol: float = 1e-4, weights=None,
               init=None, mesh: Mesh | None = None, axis: str = "data", block: int = DEFAULT_BLOCK,
               candidates: int = DEFAULT_CANDIDATES, group: int = 64, where: str = "points") -> KMeansResult:
  """K-Means of waypoints float [M, 2] into ``num_codes`` centroids.

  Args:
    tol: relative tolerance as in sklearn: stop once the summed squared centroid shift of an update is
      <= tol * mean per-axis (weighted) variance of the points. 0 runs ``max_iter`` updates unless nothing moves.
    init: float [num_codes, 2] initial centroids; None = greedy k-means++ with ``seed`` on at most
      SEED_POINTS_PER_CODE x ``num_codes`` of the points (``seeding_sample``); Lloyd then uses all of them.
    mesh / axis: points are sharded over this mesh axis (default: all devices).
    block / candidates: points per spatial block and centroids compared per block before the dense fallback.
    group: blocks searched together (one [group, candidates, block] distance tile).
  """
  points, weights = validate_points(points, num_codes, weights, where)
  mean = np.average(points.astype(np.float64), axis=0, weights=weights)
  variance = np.average((points - mean) ** 2, axis=0, weights=weights)
  tol_abs = float(tol * np.mean(variance))
  centred = (points - mean).astype(np.float32)  # centring keeps the float32 sums accurate
  if init is None:
    sample, sample_weights = seeding_sample(centred, weights, num_codes, seed)
    init_centroids = kmeans_plus_plus(jnp.asarray(sample), jnp.asarray(sample_weights), jax.random.key(seed),
                                      num_codes)
  else:
    init = np.asarray(init, np.float32)
    if init.shape != (num_codes, 2) or not np.all(np.isfinite(init)):
      raise DataError(f"{where}: initial centroids must be finite [{num_codes}, 2], got {list(init.shape)}")
    init_centroids = jnp.asarray(init - mean.astype(np.float32))

  mesh = mesh or default_mesh(axis=axis)
  shards = mesh.shape[axis]
  num_blocks, group = block_layout(points.shape[0], block, shards, group)
  order = spatial_order(centred, block, num_blocks)
  blocks = np.ascontiguousarray(centred[order].reshape(-1, block, 2).transpose(0, 2, 1))  # [nb, 2, B]
  block_weights = np.where(np.arange(order.size) < points.shape[0], weights[order], 0.0).astype(np.float32)
  sharding = NamedSharding(mesh, P(axis))
  blocks = jax.device_put(blocks, sharding)
  block_weights = jax.device_put(block_weights.reshape(-1, block), sharding)
  run = _lloyd_runner(mesh, axis, max_iter, candidates, group, shards > 1)
  centroids, iterations, inertia, counts = run(blocks, block_weights, init_centroids, jnp.float32(tol_abs))
  centroids = np.asarray(centroids, np.float64) + mean
  return KMeansResult(centroids=centroids.astype(np.float32), inertia=float(inertia), iterations=int(iterations),
                      counts=np.asarray(counts, np.float32))


@functools.lru_cache(maxsize=16)
def _lloyd_runner(mesh: Mesh, axis: str, max_iter: int, candidates: int, group: int, reduce: bool):
  shard = functools.partial(_lloyd_shard, max_iter=max_iter, axis=axis if reduce else None, candidates=candidates,
                            group=group)
  mapped = jax.shard_map(shard, mesh=mesh, in_specs=(P(axis), P(axis), P(), P()), out_specs=(P(), P(), P(), P()),
                         check_vma=False)
  return jax.jit(mapped)
