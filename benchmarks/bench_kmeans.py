"""K-Means speed: ours vs sklearn on 1M waypoints, 256 codes, 20 Lloyd iterations, in one process and as processes.

  .venv/bin/python benchmarks/bench_kmeans.py [--points 1000000] [--codes 256] [--iters 20]

The points are real nuScenes waypoints (../shared/data/LightEMMA, 23k) resampled with 5 cm jitter to 1M (a synthetic
driving-like cloud when the shared data is absent). In process: both Lloyds start from the same k-means++ centroids
(sklearn.cluster.kmeans_plusplus), tol = 0, so both run exactly ``--iters`` updates; then each full fit with its own
init. As processes: `mvlad codebook build` (cold: an empty persistent compilation cache; warm: the
same command again) vs a python process running sklearn's KMeans().fit on the same .npy.
Inertia of every result is recomputed here in float64 numpy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")  # as the CLI

import jax  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.cluster import KMeans, kmeans_plusplus  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax.actions.kmeans import default_mesh, fit_kmeans  # noqa: E402

LIGHTEMMA = REPO.parent / "shared/data/LightEMMA/results/gpt-4o/output"


def benchmark_points(count: int, seed: int = 0) -> np.ndarray:
  rng = np.random.default_rng(seed)
  if LIGHTEMMA.is_dir():
    from benchmarks.lightemma import load_lightemma

    real = load_lightemma(LIGHTEMMA).future_positions.reshape(-1, 2).astype(np.float32)
  else:
    forward = rng.gamma(2.0, 6.0, 25_000)
    real = np.stack([forward, rng.normal(0, 0.3 + 0.08 * forward)], 1)
  return (real[rng.integers(0, len(real), count)] + rng.normal(0, 0.05, (count, 2))).astype(np.float32)


def inertia(points: np.ndarray, centroids: np.ndarray, chunk: int = 65536) -> float:
  total = 0.0
  c = centroids.astype(np.float64)
  for start in range(0, len(points), chunk):
    p = points[start:start + chunk].astype(np.float64)
    total += float((((p[:, None, :] - c[None]) ** 2).sum(-1)).min(1).sum())
  return total


def timed(fn):
  start = time.perf_counter()
  value = fn()
  return value, time.perf_counter() - start


def memory_plan(points: int, codes: int) -> dict:
  """Compiled per-device memory (GB) of the three kernels at ``points`` x ``codes``, without running them."""
  from jax.sharding import NamedSharding, PartitionSpec

  from mvlad_jax.actions import kmeans

  spec = jax.ShapeDtypeStruct
  num_blocks, group = kmeans.block_layout(points, kmeans.DEFAULT_BLOCK, 1, 64)
  mesh = default_mesh(jax.devices()[:1])
  sharded = NamedSharding(mesh, PartitionSpec("data"))
  lloyd = kmeans._lloyd_runner(mesh, "data", 300, kmeans.DEFAULT_CANDIDATES, group, False).lower(
      spec((num_blocks, 2, kmeans.DEFAULT_BLOCK), np.float32, sharding=sharded),
      spec((num_blocks, kmeans.DEFAULT_BLOCK), np.float32, sharding=sharded), spec((codes, 2), np.float32),
      spec((), np.float32))
  init = kmeans.kmeans_plus_plus.lower(spec((points, 2), np.float32), spec((points,), np.float32),
                                       jax.random.key(0), codes)
  nearest = kmeans.nearest_centroid.lower(spec((points, 2), np.float32), spec((codes, 2), np.float32))
  plan = {}
  for name, lowered in (("lloyd", lloyd), ("kmeans_plus_plus", init), ("nearest_centroid", nearest)):
    analysis = lowered.compile().memory_analysis()
    plan[name] = {"arguments_gb": analysis.argument_size_in_bytes / 1e9, "temp_gb": analysis.temp_size_in_bytes / 1e9}
  return plan


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--points", type=int, default=1_000_000)
  parser.add_argument("--codes", type=int, default=256)
  parser.add_argument("--iters", type=int, default=20)
  parser.add_argument("--skip-process", action="store_true")
  parser.add_argument("--memory-plan", action="store_true", help="only print compiled memory at --points x --codes")
  args = parser.parse_args()
  if args.memory_plan:
    print(json.dumps(memory_plan(args.points, args.codes), indent=1))
    return
  points = benchmark_points(args.points)
  n, iters = args.codes, args.iters
  results = {"points": len(points), "codes": n, "iterations": iters, "devices": len(jax.devices()),
             "cpu_count": os.cpu_count()}

  init, _ = kmeans_plusplus(points, n, random_state=0)
  fit = lambda **kw: fit_kmeans(points, n, max_iter=iters, tol=0.0, **kw)  # noqa: E731
  _, results["ours_lloyd_first_call_s"] = timed(lambda: fit(init=init))  # includes compilation
  for name, mesh in (("1dev", default_mesh(jax.devices()[:1])), ("alldev", default_mesh())):
    fit(init=init, mesh=mesh)
    ours, seconds = timed(lambda: fit(init=init, mesh=mesh))
    results[f"ours_lloyd_{name}_s"] = seconds
    results[f"ours_lloyd_{name}_inertia"] = inertia(points, ours.centroids)
  fit(init=init, candidates=n)  # every block compares all codes: the dense search, for the pruning's effect
  dense, results["ours_lloyd_dense_alldev_s"] = timed(lambda: fit(init=init, candidates=n))
  results["ours_lloyd_dense_alldev_inertia"] = inertia(points, dense.centroids)
  sk, results["sklearn_lloyd_s"] = timed(
      lambda: KMeans(n, init=init, n_init=1, max_iter=iters, tol=0.0, algorithm="lloyd").fit(points))
  results["sklearn_lloyd_inertia"] = inertia(points, sk.cluster_centers_)
  results["sklearn_lloyd_iterations"] = int(sk.n_iter_)
  best = min(results["ours_lloyd_1dev_s"], results["ours_lloyd_alldev_s"])
  results["speedup_lloyd_in_process"] = results["sklearn_lloyd_s"] / best

  ours_full, results["ours_full_s"] = timed(lambda: fit(seed=0))
  results["ours_full_inertia"] = inertia(points, ours_full.centroids)
  sk_full, results["sklearn_full_s"] = timed(lambda: KMeans(n, n_init=1, max_iter=iters, tol=0.0, random_state=0)
                                             .fit(points))
  results["sklearn_full_inertia"] = inertia(points, sk_full.cluster_centers_)
  results["speedup_full_in_process"] = results["sklearn_full_s"] / results["ours_full_s"]

  if not args.skip_process:
    with tempfile.TemporaryDirectory() as tmp:
      data = Path(tmp) / "points.npy"
      np.save(data, points)
      ours_cmd = [sys.executable, "-m", "mvlad_jax.cli", "codebook", "build", "--waypoints", str(data),
                  "--num-codes", str(n), "--seed", "0", "--max-iter", str(iters), "--tol", "0",
                  "--out", str(Path(tmp) / "ours.npz")]
      sk_code = ("import numpy as np, sys; from sklearn.cluster import KMeans; x = np.load(sys.argv[1]); "
                 f"km = KMeans({n}, n_init=1, max_iter={iters}, tol=0.0, random_state=0).fit(x); "
                 "np.savez(sys.argv[2], centroids=km.cluster_centers_.astype(np.float32))")
      sk_cmd = [sys.executable, "-c", sk_code, str(data), str(Path(tmp) / "sk.npz")]
      env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
      env["MVLAD_COMPILE_CACHE"] = str(Path(tmp) / "compile-cache")  # empty: the first run compiles (cold)
      _, results["ours_process_cold_s"] = timed(lambda: subprocess.run(ours_cmd, check=True, cwd=REPO, env=env,
                                                                       capture_output=True))
      _, results["ours_process_s"] = timed(lambda: subprocess.run(ours_cmd, check=True, cwd=REPO, env=env,
                                                                  capture_output=True))  # warm: from the cache
      _, results["sklearn_process_s"] = timed(lambda: subprocess.run(sk_cmd, check=True, capture_output=True))
      results["ours_process_inertia"] = inertia(points, np.load(Path(tmp) / "ours.npz")["centroids"])
      results["sklearn_process_inertia"] = inertia(points, np.load(Path(tmp) / "sk.npz")["centroids"])
      results["speedup_process"] = results["sklearn_process_s"] / results["ours_process_s"]
      results["speedup_process_cold"] = results["sklearn_process_s"] / results["ours_process_cold_s"]
  print(json.dumps(results, indent=1))


if __name__ == "__main__":
  main()
