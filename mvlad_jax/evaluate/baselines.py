"""The planning baseline every model is compared with: constant velocity."""

from __future__ import annotations

import numpy as np


def constant_velocity(past_positions: np.ndarray, num_future: int = 6) -> np.ndarray:
  """Extrapolates the last observed step: float [..., P, 2] past (last = current) -> float [..., num_future, 2]."""
  past_positions = np.asarray(past_positions, np.float64)
  step = past_positions[..., -1, :] - past_positions[..., -2, :]  # [..., 2], one 0.5 s step
  k = np.arange(1, num_future + 1, dtype=np.float64)[:, None]  # [T, 1]
  return past_positions[..., -1, None, :] + k * step[..., None, :]
