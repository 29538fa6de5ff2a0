"""benchmarks/real_trajectories.py's training-data mirror (--mirror): every frame plus its left-right mirror image,
checked against the reflection written out here (y -> -y of every position, curvature -> -curvature)."""

import importlib.util
from pathlib import Path

import numpy as np

from benchmarks.lightemma import RealTrajectories

REPO = Path(__file__).resolve().parents[1]


def _bench():
  spec = importlib.util.spec_from_file_location("real_trajectories", REPO / "benchmarks" / "real_trajectories.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_mirror_reflects_positions_and_curvature_and_keeps_the_originals():
  rng = np.random.default_rng(0)
  m = 5
  part = RealTrajectories(np.array([f"scene-{i // 2}" for i in range(m)]), np.array([f"tok{i}" for i in range(m)]),
                          rng.normal(size=(m, 8, 2)), np.stack([rng.uniform(0, 10, (m, 6)), rng.normal(0, 0.05, (m, 6))],
                                                               axis=-1), rng.normal(size=(m, 6, 2)))
  both = _bench().with_mirrored(part)
  assert len(both) == 2 * m
  for name in ("past_positions", "future_positions"):
    got = getattr(both, name)
    np.testing.assert_array_equal(got[:m], getattr(part, name))
    np.testing.assert_array_equal(got[m:, ..., 0], getattr(part, name)[..., 0])
    np.testing.assert_array_equal(got[m:, ..., 1], -getattr(part, name)[..., 1])
  np.testing.assert_array_equal(both.past_actions[m:, :, 0], part.past_actions[:, :, 0])  # speed unchanged
  np.testing.assert_array_equal(both.past_actions[m:, :, 1], -part.past_actions[:, :, 1])  # curvature mirrored
  assert both.scene_names.tolist() == part.scene_names.tolist() * 2  # a mirror stays in its scene (the split)
  assert both.sample_tokens[m:].tolist() == [f"tok{i}:mirrored" for i in range(m)]
  assert len(set(both.sample_tokens.tolist())) == 2 * m
