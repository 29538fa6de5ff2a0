"""JAX's persistent compilation cache (mvlad_jax/compile_cache.py): cold vs warm, whole processes.

  .venv/bin/python benchmarks/bench_compile_cache.py [--only codebook,train,evaluate,tests] [--points 1000000]
      [--tests tests/train/test_step.py,...] [--out results.json]

Each job runs twice as a fresh process against one compile-cache folder made empty for it: cold (nothing cached,
every program compiled and written) and warm (every program read back). Reported per run: the process's wall time
and JAX's backend compile time (the ``/jax/core/compile/backend_compile_duration`` events: XLA compilation, or the
cache read when it hits), plus tracing + lowering (never cached). Jobs:
  codebook  `mvlad codebook build` on ``--points`` waypoints, 256 codes, 20 Lloyd iterations; and sklearn's
            KMeans().fit as a process on the same .npy (the same job as benchmarks/bench_kmeans.py's process row)
  train     `mvlad train` on configs/tiny.py for one step (the synthetic world is built first, uncounted)
  evaluate  `mvlad evaluate` on that step's checkpoint (no captions, no latency pass)
  tests     pytest on the compile-heavy test files ``--tests`` (this file is the pytest plugin that counts)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")
DEFAULT_TESTS = ("tests/train/test_step.py", "tests/diffusion/test_decode.py", "tests/models/test_mvlad.py")

# Runs `mvlad ARGS` in this process with a listener on JAX's compile events; writes them to $MVLAD_BENCH_STATS.
# Same order as the plain CLI: the cache settings, then the command's module (it may set XLA_FLAGS before jax loads:
# `mvlad codebook build` asks for one CPU device per core), then jax.
WRAPPER = """
import json, os, sys
from mvlad_jax import cli, compile_cache
compile_cache.enable()
cli.build_parser(sys.argv[1:])
import jax.monitoring
totals = {}
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: totals.__setitem__(name, totals.get(name, 0.0) + secs))
code = cli.main(sys.argv[1:])
json.dump(totals, open(os.environ["MVLAD_BENCH_STATS"], "w"))
sys.exit(code)
"""


# ---- pytest plugin side (`-p bench_compile_cache`): the same totals for a test session ----
_totals: dict[str, float] = {}


def pytest_configure(config):
  import jax.monitoring

  jax.monitoring.register_event_duration_secs_listener(
      lambda name, secs, **kw: _totals.__setitem__(name, _totals.get(name, 0.0) + secs))


def pytest_unconfigure(config):
  if os.environ.get("MVLAD_BENCH_STATS"):
    Path(os.environ["MVLAD_BENCH_STATS"]).write_text(json.dumps(_totals))


# ---- benchmark side ----
def run(cmd: list[str], cache: Path, stats: Path, env_extra: dict | None = None) -> dict:
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
  env.update({"MVLAD_COMPILE_CACHE": str(cache), "MVLAD_BENCH_STATS": str(stats),
              "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "benchmarks")])}, **(env_extra or {}))
  stats.unlink(missing_ok=True)
  start = time.perf_counter()
  done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
  wall = time.perf_counter() - start
  if done.returncode:
    raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}")
  totals = json.loads(stats.read_text()) if stats.exists() else {}
  return {"wall_s": round(wall, 2), "compile_s": round(totals.get(COMPILE_EVENT, 0.0), 2),
          "trace_lower_s": round(sum(totals.get(e, 0.0) for e in TRACE_EVENTS), 2)}


def cold_and_warm(name: str, cmd_for, cache: Path, stats: Path, results: dict, env_extra=None) -> None:
  shutil.rmtree(cache, ignore_errors=True)
  cold = run(cmd_for("cold"), cache, stats, env_extra)
  warm = run(cmd_for("warm"), cache, stats, env_extra)
  entries = sum(1 for p in cache.rglob("*-cache*")) if cache.exists() else 0
  results[name] = {"cold": cold, "warm": warm, "cache_entries": entries,
                   "warm_compile_share": round(warm["compile_s"] / max(cold["compile_s"], 1e-9), 3),
                   "warm_wall_share": round(warm["wall_s"] / cold["wall_s"], 3)}
  print(name, json.dumps(results[name]), flush=True)


def mvlad_cmd(*args: str) -> list[str]:
  return [sys.executable, "-c", WRAPPER, *args]


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--only", default="codebook,train,evaluate,tests")
  parser.add_argument("--points", type=int, default=1_000_000)
  parser.add_argument("--tests", default=",".join(DEFAULT_TESTS))
  parser.add_argument("--out", default="")
  args = parser.parse_args()
  jobs = args.only.split(",")
  load = os.getloadavg()
  results: dict = {"load_average_start": [round(x, 2) for x in load], "cpu_count": os.cpu_count()}
  with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    cache, stats = tmp / "compile-cache", tmp / "stats.json"
    if "codebook" in jobs:
      sys.path.insert(0, str(REPO / "benchmarks"))
      import numpy as np
      from bench_kmeans import benchmark_points, inertia

      data = tmp / "points.npy"
      points = benchmark_points(args.points)
      np.save(data, points)
      cold_and_warm("codebook", lambda tag: mvlad_cmd(
          "codebook", "build", "--waypoints", str(data), "--num-codes", "256", "--seed", "0", "--max-iter", "20",
          "--tol", "0", "--out", str(tmp / f"codebook-{tag}.npz")), cache, stats, results)
      sk_code = ("import numpy as np, sys; from sklearn.cluster import KMeans; x = np.load(sys.argv[1]); "
                 "km = KMeans(256, n_init=1, max_iter=20, tol=0.0, random_state=0).fit(x); "
                 "np.savez(sys.argv[2], centroids=km.cluster_centers_.astype(np.float32))")
      start = time.perf_counter()
      subprocess.run([sys.executable, "-c", sk_code, str(data), str(tmp / "sk.npz")], check=True)
      sk = time.perf_counter() - start
      results["codebook"]["sklearn_process_s"] = round(sk, 2)
      for tag in ("cold", "warm"):
        results["codebook"][f"speedup_vs_sklearn_{tag}"] = round(sk / results["codebook"][tag]["wall_s"], 2)
      # The same clustering quality: final inertia of the warm run's codebook against sklearn's (float64 numpy).
      ours_inertia, sk_inertia = (inertia(points, np.load(tmp / name)["centroids"])
                                  for name in ("codebook-warm.npz", "sk.npz"))
      results["codebook"]["inertia_vs_sklearn"] = round(ours_inertia / sk_inertia, 5)
      print("codebook", json.dumps(results["codebook"]), flush=True)
    world = [f"--config.data.synth_cache_dir={tmp / 'world'}", "--config.data.synth_scenes=4"]
    train_args = lambda workdir: ["train", "--config", "configs/tiny.py", "--workdir", str(workdir),  # noqa: E731
                                  "--no-progress", *world, "--config.train.steps=1",
                                  "--config.train.checkpoint_every=1", "--config.train.tensorboard=false"]
    if "train" in jobs or "evaluate" in jobs:
      run(mvlad_cmd(*train_args(tmp / "run-prep")), tmp / "prep-cache", stats)  # builds the world, uncounted
      shutil.rmtree(tmp / "prep-cache", ignore_errors=True)
    if "train" in jobs:
      cold_and_warm("train", lambda tag: mvlad_cmd(*train_args(tmp / f"run-{tag}")), cache, stats, results)
    if "evaluate" in jobs:
      # `mvlad evaluate` does not build the world: point it at what the training run's world holds.
      sys.path.insert(0, str(REPO))
      from mvlad_jax.config import load_config
      from mvlad_jax.data.synth import ensure_data

      built = ensure_data(load_config("configs/tiny.py", [w.removeprefix("--config.") for w in world]), quiet=True)
      world = world + [f"--config.data.prepared_dir={built.data.prepared_dir}",
                       f"--config.data.nuscenes_root={built.data.nuscenes_root}",
                       f"--config.data.tokenizer_dir={built.data.tokenizer_dir}",
                       f"--config.action.codebook_path={built.action.codebook_path}"]
      cold_and_warm("evaluate", lambda tag: mvlad_cmd(
          "evaluate", "--config", "configs/tiny.py", "--checkpoint", str(tmp / "run-prep"), *world,
          "--out", str(tmp / f"eval-{tag}" / "metrics.json"), "--no-captions", "--no-latency"), cache, stats, results)
    if "tests" in jobs:
      files = args.tests.split(",")
      results["tests_files"] = files
      cold_and_warm("tests", lambda tag: [sys.executable, "-m", "pytest", "-q", "-x", "-p", "bench_compile_cache",
                                          "-p", "no:cacheprovider", *files], cache, stats, results)
  results["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
  text = json.dumps(results, indent=1)
  print(text)
  if args.out:
    Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
  main()
