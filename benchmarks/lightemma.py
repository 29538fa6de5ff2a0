"""Real nuScenes trajectories from LightEMMA result files (scene-*.json), for the benchmarks' codebooks, baselines and
experiments (codebook_quality.py, bench_kmeans.py, real_trajectories.py).

Each frame of a LightEMMA output file holds, in the ego frame of the CAM_FRONT sample (x forward, y left, metres,
0.5 s steps): 8 past positions ``obs_positions`` (the last is the current position, (0, 0)), 6 past actions
``obs_actions`` = (speed m/s, curvature 1/m), and 6 future positions ``gt_positions``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from mvlad_jax.errors import DataError


@dataclasses.dataclass(frozen=True)
class RealTrajectories:
  scene_names: np.ndarray  # str [M]
  sample_tokens: np.ndarray  # str [M]
  past_positions: np.ndarray  # float64 [M, 8, 2], last row (0, 0)
  past_actions: np.ndarray  # float64 [M, 6, 2] (speed, curvature)
  future_positions: np.ndarray  # float64 [M, 6, 2]

  def __len__(self) -> int:
    return len(self.sample_tokens)

  def select(self, mask: np.ndarray) -> "RealTrajectories":
    return RealTrajectories(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))


FIELDS = (("obs_positions", (8, 2)), ("obs_actions", (6, 2)), ("gt_positions", (6, 2)))  # ego_info's arrays


def load_lightemma(output_dir: str | Path) -> RealTrajectories:
  """Reads every ``scene-*.json`` in ``output_dir``; a frame with a missing or malformed field is an error."""
  output_dir = Path(output_dir)
  files = sorted(output_dir.glob("scene-*.json"))
  if not files:
    raise DataError(f"no scene-*.json files in {output_dir}")
  rows = []  # (scene name, sample token, past positions, past actions, future positions) per frame
  for path in files:
    try:
      doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
      raise DataError(f"{path}: malformed JSON ({e})") from None
    name = doc.get("scene_info", {}).get("name", path.stem)
    for i, frame in enumerate(doc.get("frames", [])):
      ego = frame.get("ego_info")
      where = f"{path}: frame {i}"
      if not isinstance(ego, dict):
        raise DataError(f"{where}: field ego_info missing or not an object")
      if missing := [field for field, _ in FIELDS if field not in ego]:
        raise DataError(f"{where}: field ego_info.{missing[0]} missing")
      arrays = [np.asarray(ego[field], np.float64) for field, _ in FIELDS]
      for (field, shape), arr in zip(FIELDS, arrays):
        if arr.shape != shape or not np.all(np.isfinite(arr)):
          raise DataError(f"{where}: ego_info.{field} has shape {arr.shape} or non-finite values, expected {shape}")
      rows.append((name, frame.get("sample_token", f"{name}:{i}"), *arrays))
  scenes, tokens, past, actions, future = zip(*rows)
  return RealTrajectories(np.asarray(scenes), np.asarray(tokens), np.stack(past), np.stack(actions), np.stack(future))


def scene_split(data: RealTrajectories, num_test_scenes: int, seed: int) -> tuple[RealTrajectories, RealTrajectories]:
  """Splits by scene: ``num_test_scenes`` scenes drawn with ``seed`` are held out; no scene is in both parts."""
  names = np.unique(data.scene_names)
  if not 0 < num_test_scenes < len(names):
    raise DataError(f"cannot hold out {num_test_scenes} of {len(names)} scenes")
  test_names = np.random.default_rng(seed).choice(names, size=num_test_scenes, replace=False)
  is_test = np.isin(data.scene_names, test_names)
  return data.select(~is_test), data.select(is_test)
