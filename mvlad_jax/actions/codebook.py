"""The action codebook: N ego-frame (x, y) centroids, one shared by all horizons, and the trajectory <-> code maps.

Modes:
  waypoint      code t = nearest centroid of waypoint t (the paper).
  displacement  centroids are per-step displacements (the paper's ablation); decoding is the cumulative sum of the
                centroids. Encoding is closed-loop: step t quantises w_t minus the *decoded* position of step t-1,
                so quantisation errors do not accumulate along the horizon.

CODEBOOK.npz holds ``centroids`` float32 [N, 2], ``mode`` (string) and ``metadata`` (a JSON string: seed, inertia,
iterations, number of points, ...). Encode/decode take numpy or JAX arrays and return the same kind.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import zipfile
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mvlad_jax.actions.kmeans import KMeansResult, fit_kmeans, nearest_centroid
from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_file

MODES = ("waypoint", "displacement")


@dataclasses.dataclass(frozen=True)
class Codebook:
  centroids: np.ndarray  # float32 [N, 2]
  mode: str = "waypoint"
  metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    centroids = np.asarray(self.centroids, np.float32)
    if centroids.ndim != 2 or centroids.shape[1] != 2 or centroids.shape[0] < 1:
      raise DataError(f"codebook centroids: expected shape [N, 2], got {list(centroids.shape)}")
    if not np.all(np.isfinite(centroids)):
      raise DataError("codebook centroids: not all finite")
    if self.mode not in MODES:
      raise DataError(f"codebook mode {self.mode!r} is not one of {', '.join(MODES)}")
    object.__setattr__(self, "centroids", centroids)

  @property
  def num_codes(self) -> int:
    return int(self.centroids.shape[0])


def save_codebook(codebook: Codebook, path: str | Path) -> None:
  """Writes CODEBOOK.npz atomically."""
  with atomic_file(path) as f:
    np.savez(f, centroids=codebook.centroids, mode=np.asarray(codebook.mode),
             metadata=np.asarray(json.dumps(dict(codebook.metadata), sort_keys=True)))


def load_codebook(path: str | Path) -> Codebook:
  """Reads CODEBOOK.npz; a missing, truncated or malformed file is a DataError naming the file and key."""
  path = Path(path)
  arrays = read_npz(path, ("centroids", "mode"))
  mode = str(arrays["mode"])
  metadata = {}
  if "metadata" in arrays:
    try:
      metadata = json.loads(str(arrays["metadata"]))
    except json.JSONDecodeError as e:
      raise DataError(f"{path}: key 'metadata' is not JSON ({e})") from None
  try:
    return Codebook(centroids=arrays["centroids"], mode=mode, metadata=metadata)
  except DataError as e:
    raise DataError(f"{path}: {e}") from None


def read_npz(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
  """All arrays of an .npz we did not necessarily write (no pickles), checking that ``required`` keys exist."""
  if not path.is_file():
    raise DataError(f"file not found: {path}")
  try:
    with np.load(path, allow_pickle=False) as data:
      arrays = {key: data[key] for key in data.files}
  except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
    raise DataError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None
  for key in required:
    if key not in arrays:
      raise DataError(f"{path}: missing key {key!r} (has {', '.join(sorted(arrays)) or 'nothing'})")
  return arrays


def load_waypoints(path: str | Path) -> np.ndarray:
  """Reads FILE.npy: float [M, 2] waypoints or [T, S, 2] trajectories (S steps each) -> float32, checked finite."""
  path = Path(path)
  if not path.is_file():
    raise DataError(f"file not found: {path}")
  try:
    array = np.load(path, allow_pickle=False)
  except (ValueError, OSError, EOFError) as e:
    raise DataError(f"{path}: not a readable .npy array ({type(e).__name__}: {e})") from None
  if not isinstance(array, np.ndarray):
    raise DataError(f"{path}: expected one .npy array, got an archive of several")
  if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
    raise DataError(f"{path}: expected numbers, got dtype {array.dtype}")
  if array.ndim not in (2, 3) or array.shape[-1] != 2:
    raise DataError(f"{path}: expected waypoints [M, 2] or trajectories [T, S, 2], got shape {list(array.shape)}")
  if array.size == 0:
    raise DataError(f"{path}: empty array of shape {list(array.shape)}")
  array = array.astype(np.float32)
  finite = np.all(np.isfinite(array), axis=-1)
  if not np.all(finite):
    raise DataError(f"{path}: non-finite value at index {np.argwhere(~finite)[0].tolist()}")
  return array


def trajectory_steps(trajectories: np.ndarray, mode: str) -> np.ndarray:
  """What the codebook clusters: the waypoints themselves or per-step displacements (start at the ego origin)."""
  if mode == "waypoint":
    return trajectories
  if mode == "displacement":
    previous = np.concatenate([np.zeros_like(trajectories[..., :1, :]), trajectories[..., :-1, :]], axis=-2)
    return trajectories - previous
  raise DataError(f"codebook mode {mode!r} is not one of {', '.join(MODES)}")


def symmetrize(centroids: np.ndarray) -> np.ndarray:
  """A codebook fitted on mirrored points, made exactly symmetric about the heading: the closest (code, mirror
  image of a code) pairs are matched greedily; a code matched with its own image goes onto the axis (y = 0), a
  matched pair becomes c and its mirror image, c the pair's mean. K-Means on symmetric points is symmetric only up to
  its local optimum: most codes move by that small asymmetry, a code left without a close partner moves further
  (3.8 m at most on the demo's 64 codes)."""
  c = np.asarray(centroids, np.float64)
  flip = np.asarray([1.0, -1.0])
  distance = np.linalg.norm((c * flip)[:, None] - c[None], axis=-1)  # [i, j]: code i's mirror image to code j
  out, free = c.copy(), np.ones(len(c), bool)
  for flat in np.argsort(distance, axis=None, kind="stable"):
    i, j = divmod(int(flat), len(c))
    if free[i] and free[j]:
      if i == j:
        out[i, 1] = 0.0
      else:
        out[i] = (c[i] + c[j] * flip) / 2
        out[j] = out[i] * flip
      free[i] = free[j] = False
  return out.astype(np.asarray(centroids).dtype)


def fit_codebook(points: np.ndarray, num_codes: int, *, mirror: bool = False, **kmeans_args) -> KMeansResult:
  """fit_kmeans of the points [M, 2]; with ``mirror`` (action.codebook_mirror, `codebook build --mirror`; beyond the
  paper) of the points and their mirror images, the centroids then made symmetric (``symmetrize``; inertia, counts
  and iterations stay the fit's). A world that turns more one way than the other pulls K-Means' straight-ahead codes
  sideways, and a planner that re-plans from such a code drifts (docs/benchmarks.md "Closed loop")."""
  if not mirror:
    return fit_kmeans(points, num_codes, **kmeans_args)
  points = np.asarray(points)
  mirrored = np.concatenate([points, points * np.asarray([1.0, -1.0], points.dtype)])  # y -> -y appended
  result = fit_kmeans(mirrored, num_codes, **kmeans_args)
  return dataclasses.replace(result, centroids=symmetrize(result.centroids))


@jax.jit
def quantize(centroids: jax.Array, points: jax.Array) -> jax.Array:
  """Nearest centroid index of each point: float [..., 2] -> int32 [...] (ties to the lowest index)."""
  flat = points.reshape(-1, 2).astype(jnp.float32)
  ids, _ = nearest_centroid(flat, centroids.astype(jnp.float32))
  return ids.reshape(points.shape[:-1])


@jax.jit
def dequantize(centroids: jax.Array, codes: jax.Array) -> jax.Array:
  """Centroids of codes int [...] -> float32 [..., 2]; out-of-range codes are clipped into [0, N)."""
  return jnp.take(centroids.astype(jnp.float32), codes, axis=0, mode="clip")


@functools.partial(jax.jit, static_argnames=("mode",))
def _encode(centroids, waypoints, mode: str):
  if mode == "waypoint":
    return quantize(centroids, waypoints)
  position = jnp.zeros(waypoints.shape[:-2] + (2,), jnp.float32)
  codes = []
  for t in range(waypoints.shape[-2]):  # closed loop over the (short, static) horizon
    code = quantize(centroids, waypoints[..., t, :] - position)
    position = position + dequantize(centroids, code)
    codes.append(code)
  return jnp.stack(codes, axis=-1)


@functools.partial(jax.jit, static_argnames=("mode",))
def _decode(centroids, codes, mode: str):
  steps = dequantize(centroids, codes)
  return jnp.cumsum(steps, axis=-2) if mode == "displacement" else steps


def encode_trajectory(codebook: Codebook, waypoints):
  """Waypoints float [..., T, 2] (ego frame) -> codes int32 [..., T]; numpy in, numpy out."""
  if waypoints.ndim < 2 or waypoints.shape[-1] != 2:
    raise DataError(f"trajectory: expected waypoints [..., T, 2], got shape {list(waypoints.shape)}")
  codes = _encode(codebook.centroids, jnp.asarray(waypoints, jnp.float32), codebook.mode)
  return np.asarray(codes) if isinstance(waypoints, np.ndarray) else codes


def decode_trajectory(codebook: Codebook, codes):
  """Codes int [..., T] -> ego-frame waypoints float32 [..., T, 2]; numpy in, numpy out."""
  waypoints = _decode(codebook.centroids, jnp.asarray(codes, jnp.int32), codebook.mode)
  return np.asarray(waypoints) if isinstance(codes, np.ndarray) else waypoints


def read_trajectory(codebook: Codebook, codes: np.ndarray, probs: np.ndarray | None = None,
                    readout: str = "code") -> np.ndarray:
  """The ego-frame waypoints float32 [..., T, 2] of decoded actions: the one read from codes to metres.

  readout "code": the codes' centroids (decode_trajectory; the paper). "centroid" (beyond the paper): each step is
  the probability-weighted mean of the centroids, sum_j p_j c_j, under the code distribution ``probs`` [..., T, V]
  (V >= N; rows past N, extra vocabulary rows no code uses, are dropped and the rest renormalised) it was committed
  with; then summed along the horizon in displacement mode, as decode_trajectory does.
  """
  if readout == "code":
    return np.asarray(decode_trajectory(codebook, np.asarray(codes)), np.float32)
  if readout != "centroid":
    raise DataError(f"action readout {readout!r} is not one of code, centroid")
  if probs is None:
    raise DataError("action readout 'centroid' needs the decoder's action_probs")
  p = np.asarray(probs, np.float64)[..., :codebook.num_codes]
  p = p / np.maximum(p.sum(axis=-1, keepdims=True), 1e-12)
  steps = p @ codebook.centroids.astype(np.float64)  # [..., T, 2]
  if codebook.mode == "displacement":
    steps = np.cumsum(steps, axis=-2)
  return steps.astype(np.float32)
