"""ST-P3 box collision: hand-computed geometry, a full-grid shapely raster as reference, and real nuScenes boxes."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from mvlad_jax.evaluate import collision

CONFIG = collision.CollisionConfig()


def _straight(direction, speed=1.0):
  """Six waypoints 0.5 s apart moving along ``direction`` at ``speed`` m per step."""
  return np.arange(1, 7)[:, None] * np.asarray(direction, np.float64) * speed


@pytest.mark.parametrize("agent, heading, expected", [
    # Ego at the origin heading +x: its box spans x in [0.5 - 2.042, 0.5 + 2.042], y in [-0.925, 0.925].
    ((3.0, 0.0, 2.0, 1.0, 0.0), 0.0, True),  # agent x in [2, 4] overlaps [-1.54, 2.54]
    ((4.0, 0.0, 2.0, 1.0, 0.0), 0.0, False),  # agent x in [3, 5]: a clear 0.46 m gap
    ((0.0, 2.0, 2.0, 1.0, 0.0), 0.0, False),  # agent y in [1.5, 2.5]: beside the ego
    ((0.0, 2.0, 2.0, 1.0, 0.0), np.pi / 2, True),  # ego heading +y now spans y in [-1.54, 2.54]
    ((0.0, 3.5, 4.0, 1.0, np.pi / 2), np.pi / 2, True),  # an agent rotated along y reaching down to y = 1.5
])
def test_single_step_hand_cases(agent, heading, expected):
  stay = np.zeros((1, 2))  # the ego does not move, so it keeps the initial heading
  got = collision.trajectory_collisions(stay, [np.array([agent])], initial_heading=heading, config=CONFIG)
  assert bool(got[0]) is expected


def test_heading_follows_motion_and_rotates_the_box():
  # Driving along +y from heading 0: after the first step the box is rotated and the car at (1.5, 3) beside the
  # path is missed, while an axis-aligned box (length along x) would have hit it.
  waypoints = _straight((0.0, 1.0), speed=3.0)[:1]  # (0, 3)
  agent = [np.array([[1.6, 3.0, 1.0, 1.0, 0.0]])]
  assert not collision.trajectory_collisions(waypoints, agent, initial_heading=0.0)[0]
  headings = collision.trajectory_headings(np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 1.01], [-1.0, 1.01]]), 0.3, 0.05)
  np.testing.assert_allclose(headings, [0.3, np.pi / 2, np.pi / 2, np.pi])


def _shapely_reference(waypoints, agent_boxes, initial_heading):
  """Independent rasters: every cell of the 200x200 grid, shapely polygons, ego heading from np.diff."""
  centres_1d = -50.0 + 0.5 * (np.arange(200) + 0.5)
  grid_x, grid_y = np.meshgrid(centres_1d, centres_1d, indexing="ij")
  points = np.concatenate([np.zeros((1, 2)), waypoints])
  steps = np.diff(points, axis=0)
  headings, heading = [], initial_heading
  for dx, dy in steps:
    heading = np.arctan2(dy, dx) if np.hypot(dx, dy) >= 0.05 else heading
    headings.append(heading)

  def polygon(x, y, length, width, yaw):
    corners = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2)]
    return shapely.Polygon([(x + a * np.cos(yaw) - b * np.sin(yaw), y + a * np.sin(yaw) + b * np.cos(yaw))
                            for a, b in corners])

  out = []
  for t, (x, y) in enumerate(waypoints):
    ego = polygon(x + 0.5 * np.cos(headings[t]), y + 0.5 * np.sin(headings[t]), 4.084, 1.85, headings[t])
    agents = shapely.union_all([polygon(*box) for box in agent_boxes[t]])
    shapely.prepare(ego)
    shapely.prepare(agents)
    # A cell is in a raster when its centre is in the polygon (a point on the edge counts).
    out.append(bool((shapely.intersects_xy(ego, grid_x, grid_y) & shapely.intersects_xy(agents, grid_x, grid_y)).any()))
  return np.array(out)


def test_matches_full_grid_shapely_raster_on_random_scenes():
  rng = np.random.default_rng(3)
  hits = 0
  for _ in range(40):
    waypoints = np.cumsum(rng.normal([0.0, 0.0], 1.5, size=(6, 2)), axis=0)
    boxes = [np.concatenate([rng.uniform(-8, 8, (5, 2)), rng.uniform(0.5, 5, (5, 2)),
                             rng.uniform(-np.pi, np.pi, (5, 1))], -1) for _ in range(6)]
    heading = rng.uniform(-np.pi, np.pi)
    got = collision.trajectory_collisions(waypoints, boxes, initial_heading=heading)
    np.testing.assert_array_equal(got, _shapely_reference(waypoints, boxes, heading))
    hits += int(got.sum())
  assert 20 < hits < 200  # both outcomes are exercised


def test_rates_exclude_steps_where_the_ground_truth_collides():
  gt = _straight((1.0, 0.0))
  boxes = [np.zeros((0, 5)) for _ in range(6)]
  boxes[1] = np.array([[2.0, 0.0, 1.0, 1.0, 0.0]])  # on the GT path at step 2: the GT collides, excluded
  boxes[3] = np.array([[4.0, 6.0, 1.0, 1.0, 0.0]])  # off the GT path, on the prediction's at step 4
  boxes[5] = np.array([[6.0, 6.0, 1.0, 1.0, 0.0]])  # same at step 6
  predicted = gt.copy()
  predicted[3:, 1] = 6.0
  metrics = collision.collision_metrics([predicted, gt], [gt, gt], [boxes, boxes])
  # Sample 1 collides at steps 4 and 6 only (step 2 excluded); sample 2 (= GT) never counts.
  assert metrics["collision_at_1s"] == 0.0 and metrics["collision_at_2s"] == 0.5 and metrics["collision_at_3s"] == 0.5
  assert metrics["collision_cumulative_1s"] == 0.0
  assert metrics["collision_cumulative_2s"] == pytest.approx(1 / 8)
  assert metrics["collision_cumulative_3s"] == pytest.approx(2 / 12)
  assert metrics["collision_cumulative_avg"] == pytest.approx((0 + 1 / 8 + 2 / 12) / 3)
  assert metrics["gt_collision_rate"] == pytest.approx(2 / 12)


def test_real_mini_val_boxes(mini_val_future, agent_driver_predictions):
  """On real v1.0-mini boxes (lidar axes, heading +y): the GT path is nearly collision free, a planner driving into
  the nearest agent collides at every step, and Agent-Driver's flags equal the full-grid shapely reference."""
  full = {t: s for t, s in mini_val_future.items() if s["valid"].all()}
  gt_steps, into_agent = [], []
  for token, sample in list(full.items())[::4]:
    boxes = sample["agent_boxes"]
    gt_steps.append(collision.trajectory_collisions(sample["waypoints"], boxes, initial_heading=np.pi / 2))
    # Drive to the centre of the agent nearest to each GT waypoint.
    targets = np.stack([b[np.argmin(np.linalg.norm(b[:, :2] - w, axis=1)), :2]
                        for b, w in zip(boxes, sample["waypoints"])])
    into_agent.append(collision.trajectory_collisions(targets, boxes, initial_heading=np.pi / 2))
    prediction = agent_driver_predictions[token]
    np.testing.assert_array_equal(
        collision.trajectory_collisions(prediction, boxes, initial_heading=np.pi / 2),
        _shapely_reference(prediction, boxes, np.pi / 2))
  assert np.mean(gt_steps) < 0.05
  assert np.mean(into_agent) > 0.9
