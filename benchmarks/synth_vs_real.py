"""Compares the synthetic world's ego motion with real nuScenes driving (LightEMMA's 150 test scenes).

Both sides are measured the same way, LightEMMA's way, from 2 Hz keyframe poses: speed = |displacement| / 0.5 s,
curvature = change of the displacement heading / |displacement|, acceleration = change of speed / 0.5 s, and the 3 s
future in the current ego frame (x forward, y left). The synthetic side is read back through the nuscenes-devkit from
the written tables, not from the simulator. Prints a markdown table of quantiles and the two-sample KS statistic.

  .venv/bin/python benchmarks/synth_vs_real.py [--world ROOT] [--scenes 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import glob
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import ks_2samp

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
REAL_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared/data/LightEMMA/results/gpt-4o/output"


def motion_stats(past_xy: np.ndarray, future_ego: np.ndarray) -> dict[str, float]:
  """past_xy [>= 3, 2] positions up to now (any fixed frame), future_ego [6, 2] in the current ego frame."""
  step = np.diff(past_xy[-3:], axis=0)  # the last two 0.5 s displacements
  length = np.linalg.norm(step, axis=1)
  heading = np.arctan2(step[:, 1], step[:, 0])
  turn = np.angle(np.exp(1j * (heading[1] - heading[0])))
  return {"speed m/s": length[1] / 0.5, "accel m/s2": (length[1] - length[0]) / 0.5,
          "|curvature| 1/m": abs(turn / length[1]) if length[1] > 0.25 else 0.0,
          "3 s displacement m": float(np.linalg.norm(future_ego[5])), "|3 s lateral| m": abs(float(future_ego[5, 1]))}


def real_stats(directory: Path) -> list[dict]:
  rows = []
  for path in sorted(glob.glob(str(directory / "scene-*.json"))):
    for frame in json.loads(Path(path).read_text())["frames"]:
      ego = frame["ego_info"]
      future = np.asarray(ego["gt_positions"], np.float64)
      if future.shape == (6, 2):
        rows.append(motion_stats(np.asarray(ego["obs_positions"], np.float64), future))
  return rows


def synth_stats(root: Path, version: str) -> list[dict]:
  from nuscenes.nuscenes import NuScenes
  from pyquaternion import Quaternion

  nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
  rows = []
  for scene in nusc.scene:
    poses, token = [], scene["first_sample_token"]
    while token:
      sample = nusc.get("sample", token)
      pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
      poses.append((np.array(pose["translation"]), Quaternion(pose["rotation"])))
      token = sample["next"]
    xy = np.array([p[0][:2] for p in poses])
    for k in range(2, len(poses) - 6):
      t, q = poses[k]
      future = np.array([q.inverse.rotate(poses[k + j][0] - t)[:2] for j in range(1, 7)])
      rows.append(motion_stats(xy[:k + 1], future))
  return rows


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--real", type=Path, default=REAL_DEFAULT, help="LightEMMA output folder (scene-*.json)")
  parser.add_argument("--world", type=Path, default=None, help="an existing synthetic world (default: synthesise)")
  parser.add_argument("--version", default="v1.0-synth")
  parser.add_argument("--scenes", type=int, default=40)
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  real = real_stats(args.real)
  with tempfile.TemporaryDirectory() as tmp:
    root = args.world
    if root is None:
      from mvlad_jax.data.synth import synthesize
      start, cpu = time.perf_counter(), time.process_time()
      root = synthesize(Path(tmp) / "world", args.scenes, args.seed)
      print(f"synthesised {args.scenes} scenes x 40 keyframes: {time.perf_counter() - start:.1f} s wall, "
            f"{time.process_time() - cpu:.1f} s CPU (one process)\n")
    synth = synth_stats(root, args.version)
  print(f"real: {len(real)} keyframes (LightEMMA, 150 nuScenes scenes); synthetic: {len(synth)} keyframes\n")
  header = " | ".join(f"q{int(q * 100):02d}" for q in QUANTILES)
  print(f"| quantity | source | {header} | KS |")
  print("|---|---|" + "---|" * len(QUANTILES) + "---|")
  for key in real[0]:
    r = np.array([row[key] for row in real])
    s = np.array([row[key] for row in synth])
    ks = ks_2samp(r, s).statistic
    for name, values in (("real", r), ("synth", s)):
      cells = " | ".join(f"{v:.3f}" if "curvature" in key else f"{v:.2f}" for v in np.quantile(values, QUANTILES))
      print(f"| {key} | {name} | {cells} | {ks:.2f} |" if name == "synth" else f"| {key} | {name} | {cells} | |")
  stopped = lambda rows: np.mean([row["speed m/s"] < 0.5 for row in rows])  # noqa: E731
  print(f"\nshare of keyframes below 0.5 m/s: real {stopped(real):.2f}, synth {stopped(synth):.2f}")


if __name__ == "__main__":
  main()
