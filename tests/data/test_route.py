"""The route input (data/route.py): points ahead along a route polyline in the ego frame, against hand geometry;
the route file's bad input; and a prepared synthetic world's route columns against its route.json."""

import json

import numpy as np
import pytest

from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.route import ROUTE_AHEAD_M, ROUTE_FILE, read_routes, route_ahead
from mvlad_jax.data.store import Store
from mvlad_jax.data.synth import synthesize
from mvlad_jax.errors import DataError

AHEAD = np.asarray(ROUTE_AHEAD_M)


def test_points_ahead_on_a_straight_route_from_an_offset_turned_pose():
  line = np.stack([np.linspace(0.0, 100.0, 11), np.full(11, 2.0)], -1)  # y = 2, along +x, a knot every 10 m
  points, valid = route_ahead(line, np.array([30.0, 1.0]), 0.0)
  assert valid.all()
  np.testing.assert_allclose(points, np.stack([AHEAD, np.full(len(AHEAD), 1.0)], -1), atol=1e-5)  # 1 m to the left
  # The same pose turned 90 degrees left: the route ahead lies to its right (x forward = global y).
  points, _ = route_ahead(line, np.array([30.0, 1.0]), np.pi / 2)
  np.testing.assert_allclose(points, np.stack([np.full(len(AHEAD), 1.0), -AHEAD], -1), atol=1e-5)


def test_points_follow_a_bend_and_end_with_the_route():
  # 20 m east, then 50 m north: from (10, 0) heading east the route turns left at 10 m ahead.
  route = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 50.0]])
  points, valid = route_ahead(route, np.array([10.0, 0.0]), 0.0)
  np.testing.assert_allclose(points[0], [5.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(points[1], [10.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(points[2], [10.0, 5.0], atol=1e-6)
  np.testing.assert_allclose(points[4], [10.0, 20.0], atol=1e-6)
  np.testing.assert_array_equal(valid, [1, 1, 1, 1, 1, 1])  # 40 m ahead = 30 m up the 50 m leg
  _, valid = route_ahead(route, np.array([20.0, 25.0]), np.pi / 2)  # 25 m left on the route
  np.testing.assert_array_equal(valid, [1, 1, 1, 1, 0, 0])
  points, _ = route_ahead(route, np.array([20.0, 25.0]), np.pi / 2)
  np.testing.assert_array_equal(points[4:], 0.0)  # past the end: 0, and marked


def test_route_file_bad_input(tmp_path):
  assert read_routes(tmp_path) == {}  # no file: a dataset without routes
  (tmp_path / ROUTE_FILE).write_text(json.dumps({"scene-a": [[0, 0]]}))
  with pytest.raises(DataError, match=r"route\.json: route of scene 'scene-a'"):
    read_routes(tmp_path)
  (tmp_path / ROUTE_FILE).write_text(json.dumps([[0, 0], [1, 1]]))
  with pytest.raises(DataError, match=r"route\.json: expected"):
    read_routes(tmp_path)


def test_prepared_synthetic_world_has_its_route_ahead_of_every_keyframe(tmp_path):
  root = synthesize(tmp_path / "world", 2, 4, num_keyframes=6, image_scale=0.05, val_fraction=0.5,
                    themes=("turn/left", "lane_change"))
  summary = prepare(root, "v1.0-synth", "train", tmp_path / "prepared")
  assert "no_route" not in summary["notes"]
  routes = json.loads((root / "v1.0-synth" / ROUTE_FILE).read_text())
  store = Store(tmp_path / "prepared" / "train.store")
  points, valid = store.column("route_points"), store.column("route_valid")
  assert points.shape == (len(store), len(AHEAD), 2) and valid.all()
  first = np.asarray(next(iter(routes.values())))
  # The ego starts on its route, heading along it: the first keyframe's route ahead is nearly straight ahead.
  np.testing.assert_allclose(points[0, :, 0], AHEAD, atol=0.5)
  assert np.abs(points[0, :2, 1]).max() < 0.5
  # route.json is the lane sampled every metre of arc (chords of a bend are a little shorter).
  np.testing.assert_allclose(np.linalg.norm(np.diff(first, axis=0), axis=1), 1.0, atol=0.01)
  (root / "v1.0-synth" / ROUTE_FILE).unlink()  # a dataset without routes: every point unknown, counted
  summary = prepare(root, "v1.0-synth", "train", tmp_path / "without")
  assert summary["notes"]["no_route"] == summary["keyframes"]
  assert not Store(tmp_path / "without" / "train.store").column("route_valid").any()
