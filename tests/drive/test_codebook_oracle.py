"""drive/loop.py codebook_plans: the closed loop's codebook oracle, a plan snapped to the model's action codes."""

import numpy as np

from mvlad_jax.actions.codebook import Codebook
from mvlad_jax.drive.loop import codebook_plans

# A turn's first 3 s at 5 m/s on a 12 m radius: the near waypoints are only a little to the side.
_ARC = 2.5 * np.arange(1, 7) / 12.0
TURN = np.stack([12.0 * np.sin(_ARC), 12.0 * (1 - np.cos(_ARC))], axis=1)[None]


def test_waypoint_codes_snap_each_waypoint_to_its_nearest_code():
  rng = np.random.default_rng(0)
  centroids = np.concatenate([np.stack([np.arange(0.0, 20.0, 1.0), np.zeros(20)], 1),  # straight ahead
                              rng.uniform([5, -6], [20, 6], (40, 2))]).astype(np.float32)
  plan = codebook_plans(lambda obs: TURN, Codebook(centroids))(None)
  nearest = np.linalg.norm(TURN[0][:, None] - centroids[None], axis=-1).argmin(1)
  np.testing.assert_allclose(plan[0], centroids[nearest], atol=1e-6)
  assert plan.dtype == np.float64 and plan.shape == TURN.shape


def test_displacement_codes_keep_a_turns_start_that_straight_near_codes_lose():
  """The demo's finding (docs/benchmarks.md "Closed loop"): with only straight codes near the car a waypoint
  codebook snaps a turn's start straight (re-planned every 0.5 s, the turn never starts); a displacement codebook
  (0.25 m steps) keeps it."""
  straight_near = np.concatenate([np.stack([np.arange(0.0, 8.0, 0.5), np.zeros(16)], 1),
                                  np.stack(np.meshgrid(np.arange(8.0, 16.0, 1.0), np.arange(-6.0, 6.1, 1.0)), -1)
                                  .reshape(-1, 2)]).astype(np.float32)
  snapped = codebook_plans(lambda obs: TURN, Codebook(straight_near))(None)[0]
  assert np.all(snapped[:2, 1] == 0.0) and TURN[0, 1, 1] > 0.9
  steps = np.stack(np.meshgrid(np.arange(0.0, 5.01, 0.25), np.arange(-3.0, 3.01, 0.25)), -1).reshape(-1, 2)
  kept = codebook_plans(lambda obs: TURN, Codebook(steps.astype(np.float32), "displacement"))(None)[0]
  np.testing.assert_allclose(kept, TURN[0], atol=0.13)
