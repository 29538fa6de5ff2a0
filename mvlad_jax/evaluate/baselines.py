"""Planning baselines that every model is compared with: constant velocity, and ridge regression on the history."""

from __future__ import annotations

import numpy as np


def constant_velocity(past_positions: np.ndarray, num_future: int = 6) -> np.ndarray:
  """Extrapolates the last observed step: float [..., P, 2] past (last = current) -> float [..., num_future, 2]."""
  past_positions = np.asarray(past_positions, np.float64)
  step = past_positions[..., -1, :] - past_positions[..., -2, :]  # [..., 2], one 0.5 s step
  k = np.arange(1, num_future + 1, dtype=np.float64)[:, None]  # [T, 1]
  return past_positions[..., -1, None, :] + k * step[..., None, :]


class RidgeBaseline:
  """Ridge regression from flattened history features to the 12 future coordinates (closed form, standardised)."""

  def __init__(self, alpha: float = 1.0):
    self.alpha = alpha

  def fit(self, features: np.ndarray, future: np.ndarray) -> "RidgeBaseline":
    x = np.asarray(features, np.float64).reshape(len(features), -1)
    y = np.asarray(future, np.float64).reshape(len(future), -1)
    self.mean_, self.scale_ = x.mean(0), x.std(0) + 1e-8
    self.y_mean_ = y.mean(0)
    xs = (x - self.mean_) / self.scale_
    gram = xs.T @ xs + self.alpha * np.eye(xs.shape[1])
    self.coef_ = np.linalg.solve(gram, xs.T @ (y - self.y_mean_))
    self.future_shape_ = future.shape[1:]
    return self

  def predict(self, features: np.ndarray) -> np.ndarray:
    x = np.asarray(features, np.float64).reshape(len(features), -1)
    y = ((x - self.mean_) / self.scale_) @ self.coef_ + self.y_mean_
    return y.reshape((len(x),) + tuple(self.future_shape_))


def history_features(past_positions: np.ndarray, past_actions: np.ndarray | None, num_positions: int = 5):
  """The last ``num_positions`` past positions and (if given) the past (speed, curvature) actions, flattened."""
  parts = [np.asarray(past_positions)[:, -num_positions:].reshape(len(past_positions), -1)]
  if past_actions is not None:
    parts.append(np.asarray(past_actions).reshape(len(past_actions), -1))
  return np.concatenate(parts, axis=1)
