"""`mvlad codebook report`: quantisation error per horizon, code usage, and pictures of the codebook over the data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvlad_jax.actions.codebook import Codebook, decode_trajectory, encode_trajectory, quantize, trajectory_steps
from mvlad_jax.errors import DataError
from mvlad_jax.evaluate.plots import pyplot, save_png
from mvlad_jax.fileio import atomic_directory, atomic_write_json

STEP_SECONDS = 0.5


def quantization_errors(codebook: Codebook, data: np.ndarray) -> dict:
  """Euclidean error (m) of decode(encode(.)) per horizon for trajectories [T, S, 2], or overall for points [M, 2].

  Returns mean / median / p95 per horizon (key "0.5s", "1.0s", ...) and "all"; displacement mode needs trajectories.
  """
  if data.ndim == 3:
    decoded = decode_trajectory(codebook, encode_trajectory(codebook, data))
    errors = np.linalg.norm(decoded - data, axis=-1)  # [T, S]
    per_horizon = {f"{(s + 1) * STEP_SECONDS:.1f}s": _summary(errors[:, s]) for s in range(errors.shape[1])}
    return {**per_horizon, "all": _summary(errors.reshape(-1))}
  if codebook.mode != "waypoint":
    raise DataError(f"codebook report: a {codebook.mode} codebook needs trajectories [T, S, 2], not waypoints [M, 2]")
  codes = np.asarray(quantize(codebook.centroids, data))
  return {"all": _summary(np.linalg.norm(codebook.centroids[codes] - data, axis=-1))}


def _summary(errors: np.ndarray) -> dict:
  return {"mean_m": float(errors.mean()), "median_m": float(np.median(errors)),
          "p95_m": float(np.percentile(errors, 95)), "max_m": float(errors.max())}


def build_report(codebook: Codebook, data: np.ndarray) -> dict:
  # How many of the data's steps each code takes, int64 [N] (codes as encode_trajectory assigns them).
  codes = encode_trajectory(codebook, data) if data.ndim == 3 else np.asarray(quantize(codebook.centroids, data))
  usage = np.bincount(np.asarray(codes).reshape(-1), minlength=codebook.num_codes)
  share = usage / max(usage.sum(), 1)
  entropy = -float(np.sum(share[share > 0] * np.log(share[share > 0])))
  return {
      "mode": codebook.mode,
      "num_codes": codebook.num_codes,
      "num_trajectories": int(data.shape[0]) if data.ndim == 3 else None,
      "num_steps": int(np.prod(data.shape[:-1])),
      "quantization_error": quantization_errors(codebook, data),
      "unused_codes": int(np.sum(usage == 0)),
      "usage_perplexity": float(np.exp(entropy)),  # = N when every code is used equally
      "usage": usage.tolist(),
      "metadata": dict(codebook.metadata),
  }


def _centroid_figure(path: Path, codebook: Codebook, data: np.ndarray) -> None:
  points = trajectory_steps(data, codebook.mode).reshape(-1, 2) if data.ndim == 3 else data
  if len(points) > 50_000:
    points = points[np.random.default_rng(0).choice(len(points), 50_000, replace=False)]
  figure, axis = pyplot().subplots(figsize=(7, 7))
  # Ego frame: x forward drawn up, y left drawn left (BEV convention).
  axis.scatter(-points[:, 1], points[:, 0], s=1, c="0.7", label="data", rasterized=True)
  axis.scatter(-codebook.centroids[:, 1], codebook.centroids[:, 0], s=8, c="tab:red", label="centroids")
  axis.set_xlabel("-y (m, right)")
  axis.set_ylabel("x (m, forward)")
  axis.set_title(f"{codebook.num_codes} {codebook.mode} centroids over {len(points)} points")
  axis.set_aspect("equal", adjustable="datalim")
  axis.legend(loc="lower right")
  figure.tight_layout()
  save_png(figure, path, 110)


def _usage_figure(path: Path, usage: np.ndarray) -> None:
  figure, axis = pyplot().subplots(figsize=(8, 3))
  axis.bar(np.arange(len(usage)), usage, width=1.0, color="tab:blue")
  axis.set_xlabel("code")
  axis.set_ylabel("steps")
  axis.set_title(f"code usage ({int(np.sum(usage == 0))} unused)")
  figure.tight_layout()
  save_png(figure, path, 110)


def write_report(codebook: Codebook, data: np.ndarray, out_dir: str | Path) -> dict:
  """Writes DIR/report.json, DIR/centroids.png and DIR/usage.png (the folder appears complete or not at all)."""
  report = build_report(codebook, data)
  with atomic_directory(out_dir) as tmp:
    atomic_write_json(tmp / "report.json", report)
    _centroid_figure(tmp / "centroids.png", codebook, data)
    _usage_figure(tmp / "usage.png", np.asarray(report["usage"]))
  return report
