"""Real nuScenes future trajectories from LightEMMA's result files (scene-*.json), for codebook tests and benchmarks.

Each frame's ``ego_info.gt_positions`` holds the 6 future waypoints (0.5 s apart) in the ego frame, x forward, y left.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mvlad_jax.errors import DataError

FUTURE_STEPS = 6


def load_lightemma_trajectories(folder: str | Path) -> np.ndarray:
  """Reads every ``scene-*.json`` in ``folder`` (sorted by name) -> float32 [frames, 6, 2].

  Frames without a full 6-step future are skipped; a file that is not such a result file is a DataError.
  """
  folder = Path(folder)
  files = sorted(folder.glob("scene-*.json"))
  if not files:
    raise DataError(f"{folder}: no scene-*.json files")
  trajectories = []
  for path in files:
    try:
      frames = json.loads(path.read_text())["frames"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
      raise DataError(f"{path}: not a LightEMMA result file ({type(e).__name__}: {e})") from None
    for index, frame in enumerate(frames):
      positions = (frame.get("ego_info") or {}).get("gt_positions")
      if positions is None or len(positions) != FUTURE_STEPS:
        continue
      array = np.asarray(positions, dtype=np.float64)
      if array.shape != (FUTURE_STEPS, 2) or not np.all(np.isfinite(array)):
        raise DataError(f"{path}: frames[{index}].ego_info.gt_positions is not 6 finite (x, y) pairs")
      trajectories.append(array)
  if not trajectories:
    raise DataError(f"{folder}: no frame has a 6-step gt_positions")
  return np.stack(trajectories).astype(np.float32)
