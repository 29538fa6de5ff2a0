"""Codebook quality on real nuScenes waypoints (../shared/data/LightEMMA, 3,908 frames x 6 future steps).

  .venv/bin/python benchmarks/codebook_quality.py [--codes 128 256 384] [--embed-codes 256] [--embed-dim 64]

For each N: our K-Means (greedy k-means++ seed 0, tol 1e-4, <= 300 iterations) and sklearn's KMeans (n_init=1, same
tolerance) on all 23,448 waypoints, then the mean per-step quantisation error (m) per horizon of decode(encode(.)).
Then geometry-aware embeddings for one N: held-out reconstruction error and latent-vs-physical Spearman next to
random embeddings. Prints JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from sklearn.cluster import KMeans

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax.actions.codebook import Codebook  # noqa: E402
from mvlad_jax.actions.embed_train import train_action_embeddings  # noqa: E402
from mvlad_jax.config import ActionConfig  # noqa: E402
from mvlad_jax.actions.kmeans import fit_kmeans  # noqa: E402
from benchmarks.lightemma import load_lightemma  # noqa: E402
from mvlad_jax.actions.report import quantization_errors  # noqa: E402

LIGHTEMMA = REPO.parent / "shared/data/LightEMMA/results/gpt-4o/output"


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--codes", type=int, nargs="+", default=[128, 256, 384])
  parser.add_argument("--embed-codes", type=int, default=256)
  parser.add_argument("--embed-dim", type=int, default=64)
  parser.add_argument("--embed-steps", type=int, default=2000)
  args = parser.parse_args()
  trajectories = load_lightemma(LIGHTEMMA).future_positions.astype(np.float32)  # [3908, 6, 2]
  points = trajectories.reshape(-1, 2)
  results = {"frames": int(trajectories.shape[0]), "waypoints": int(points.shape[0]), "codebooks": {}}
  codebooks = {}
  for n in args.codes:
    start = time.perf_counter()
    ours = fit_kmeans(points, n, seed=0, max_iter=300, tol=1e-4)
    ours_seconds = time.perf_counter() - start
    start = time.perf_counter()
    sk = KMeans(n, n_init=1, max_iter=300, tol=1e-4, random_state=0).fit(points)
    sk_seconds = time.perf_counter() - start
    codebooks[n] = Codebook(ours.centroids, "waypoint")
    results["codebooks"][n] = {
        "ours": {"inertia": ours.inertia, "iterations": ours.iterations, "seconds": ours_seconds,
                 "error_m": {k: v["mean_m"] for k, v in quantization_errors(codebooks[n], trajectories).items()}},
        "sklearn": {"inertia": float(sk.inertia_), "iterations": int(sk.n_iter_), "seconds": sk_seconds,
                    "error_m": {k: v["mean_m"] for k, v in
                                quantization_errors(Codebook(sk.cluster_centers_), trajectories).items()}},
    }
  if args.embed_codes:
    codebook = codebooks.get(args.embed_codes) or Codebook(fit_kmeans(points, args.embed_codes, seed=0).centroids)
    start = time.perf_counter()
    embedded = train_action_embeddings(codebook, points, ActionConfig(embed_steps=args.embed_steps), args.embed_dim,
                                       seed=0, progress=False)
    report = {k: v for k, v in embedded.report.items() if k != "history"}
    results["embedding"] = {"codes": args.embed_codes, "dim": args.embed_dim, "steps": args.embed_steps,
                            "seconds": time.perf_counter() - start, **report,
                            "final_losses": embedded.report["history"][-1]}
  print(json.dumps(results, indent=1))
  print("\n| N | solver | " + " | ".join(f"{h}" for h in ("0.5s", "1.0s", "1.5s", "2.0s", "2.5s", "3.0s", "all"))
        + " | inertia |")
  print("|---|---|" + "---|" * 8)
  for n, entry in results["codebooks"].items():
    for solver in ("ours", "sklearn"):
      e = entry[solver]
      print(f"| {n} | {solver} | " + " | ".join(f"{e['error_m'][h]:.3f}" for h in e["error_m"])
            + f" | {e['inertia']:.1f} |")


if __name__ == "__main__":
  main()
