"""Infraction detectors on hand-made situations (a straight road with a signalled junction, a crosswalk with its
pedestrian, a slow zone, a parked car) and the driving-score arithmetic against hand-computed products."""

import numpy as np
import pytest

from mvlad_jax.data.synth import SIM_DT, DriverParams, EgoPath, Scene, Track, road
from mvlad_jax.drive import infractions as I

STEPS = 200  # 10 s


def _scene(*, signal=None, crosswalk_s=None, walker_lateral=None, zones=(), tracks=()):
  route = road.straight_route(np.zeros(2), 0.0, 400.0)  # along +x: route arc = x, lateral = y
  intersections = [road.junction(route, 150.0, "straight", 10.0, signal, 0.0)] if signal else []
  crosswalks, crossings, all_tracks = [], [], list(tracks)
  if crosswalk_s is not None:
    crosswalk = road.Crosswalk(s=crosswalk_s)
    walker = Track("pedestrian", "crossing_pedestrian", (0.6, 0.6, 1.7), (0, 0, 0),
                   np.tile([crosswalk_s, walker_lateral], (STEPS + 1, 1)), np.full(STEPS + 1, np.pi / 2),
                   np.zeros(STEPS + 1), np.zeros(STEPS + 1, bool))
    crosswalks, crossings = [crosswalk], [(crosswalk, walker)]
    all_tracks.append(walker)
  scene = Scene(theme="t", variant="v", route=route, strips=[road.Strip(route, (0.0, 400.0))],
                intersections=intersections, crosswalks=crosswalks, crossings=crossings, tracks=all_tracks,
                params=DriverParams(10.0, 1.0, 2.0, 1.0, 2.0, 1.0), steps=STEPS, zones=list(zones))
  x = 100.0 + 10.0 * np.arange(STEPS + 1) * SIM_DT  # the log: 10 m/s from x = 100 along the lane centre
  scene.ego = EgoPath(xy=np.stack([x, np.zeros_like(x)], -1), yaw=np.zeros(STEPS + 1), speed=np.full(STEPS + 1, 10.0),
                      accel=np.zeros(STEPS + 1), route_s=x, reason=["free"] * (STEPS + 1), lane_change_start=None)
  return scene


def _drive(scene, speed=10.0, lateral=0.0, stop_at=None):
  """The ego at constant ``speed`` along y = lateral from x = 100, optionally stopping (instantly) at x = stop_at."""
  x = 100.0 + speed * np.arange(STEPS + 1) * SIM_DT
  v = np.full(STEPS + 1, speed)
  if stop_at is not None:
    v[x > stop_at] = 0.0
    x = np.minimum(x, stop_at)
  xy = np.stack([x, np.full_like(x, lateral)], -1)
  return I.evaluate_drive(scene, xy, np.zeros(STEPS + 1), v, scene.ego.route_s)


def test_box_overlap_by_separating_axes():
  a = np.array([0.0, 0.0, 4.0, 2.0, 0.0])
  assert I.boxes_overlap(a, np.array([3.9, 0.0, 4.0, 2.0, 0.0]))  # bumpers 0.1 m into each other
  assert not I.boxes_overlap(a, np.array([4.1, 0.0, 4.0, 2.0, 0.0]))
  # A 45-degree box whose corner would reach the other box's bounding circle but not the box itself.
  assert not I.boxes_overlap(a, np.array([2.0 + np.sqrt(2) + 0.05, 1.0 + 0.05, 2.0, 2.0, np.pi / 4]))
  assert I.boxes_overlap(a, np.array([2.0 + np.sqrt(2) - 0.1, 0.9, 2.0, 2.0, np.pi / 4]))


def test_red_light_crossed_and_stopped_at():
  red = _scene(signal=[(0.0, "red")])
  # x(t) = 100 + 10 t: the front (3.6 m ahead) crosses the stop line at 150 m at t = 4.64 s.
  ran = _drive(red)
  assert ran["infractions"]["red_light"] == 1
  event = [e for e in ran["events"] if e["kind"] == "red_light"][0]
  assert event["time"] == pytest.approx((150.0 - 3.6 - 100.0) / 10.0, abs=SIM_DT)
  assert _drive(red, stop_at=150.0 - 3.6 - 1.0)["infractions"]["red_light"] == 0  # stopped 1 m before the line
  assert _drive(_scene(signal=[(0.0, "green")]))["infractions"]["red_light"] == 0
  # Red only from t = 6 s: crossed at 4.64 s on green.
  assert _drive(_scene(signal=[(0.0, "green"), (6.0, "red")]))["infractions"]["red_light"] == 0


def test_crosswalk_with_pedestrian_in_the_ego_half():
  occupied = _scene(crosswalk_s=160.0, walker_lateral=1.0)
  assert _drive(occupied)["infractions"]["crosswalk"] == 1
  assert _drive(occupied, stop_at=160.0 - 2.0 - 3.6 - 1.0)["infractions"]["crosswalk"] == 0  # yielded
  far_side = _scene(crosswalk_s=160.0, walker_lateral=road.LEFT_EDGE + 1.0)  # on the far kerb
  assert _drive(far_side)["infractions"]["crosswalk"] == 0
  # Driving through the pedestrian is also a collision with a pedestrian: penalty 0.8 x 0.5.
  result = _drive(occupied)
  assert result["infractions"]["collision_pedestrian"] == 1
  assert result["infraction_penalty"] == pytest.approx(0.8 * 0.5)


def test_collision_with_a_parked_car_names_its_kind():
  parked = Track("truck", "parked", (2.5, 7.5, 3.2), (0, 0, 0), np.tile([140.0, 0.0], (STEPS + 1, 1)),
                 np.zeros(STEPS + 1), np.zeros(STEPS + 1), np.zeros(STEPS + 1, bool))
  scene = _scene(tracks=[parked])
  hit = _drive(scene)
  [event] = [e for e in hit["events"] if e["kind"] == "collision_vehicle"]
  assert event["agent_kind"] == "truck" and event["agent_role"] == "parked"
  # Ego front 3.6 m ahead of the origin meets the truck's rear at 140 - 3.75 m.
  assert event["time"] == pytest.approx((140.0 - 3.75 - 3.6 - 100.0) / 10.0, abs=SIM_DT)
  assert _drive(scene, lateral=road.LANE_WIDTH)["infractions"]["collision_vehicle"] == 0  # passing in the next lane


def test_speeding_in_a_slow_zone_and_leaving_the_road():
  zone = _scene(zones=[(120.0, 180.0, 4.0)])
  fast = _drive(zone)
  assert fast["infractions"]["speeding"] == 1
  assert [e for e in fast["events"] if e["kind"] == "speeding"][0]["max_speed"] == 10.0
  assert _drive(zone, speed=4.8)["infractions"]["speeding"] == 0  # within the 1 m/s tolerance
  clear = _scene()
  assert _drive(clear, lateral=0.3)["infractions"]["off_road"] == 0
  # The right edge is at -1.75 m; the ego is 1.85 m wide: its centre at -1.0 puts its right side 0.175 m off.
  off = _drive(clear, lateral=-1.0)
  assert off["infractions"]["off_road"] == 1 and off["events"][0]["seconds"] == pytest.approx(10.05)


def test_driving_score_arithmetic_and_route_completion():
  events = [{"kind": "collision_vehicle"}, {"kind": "red_light"}, {"kind": "red_light"}, {"kind": "off_road"}]
  score, penalty = I.driving_score(0.8, events)
  assert penalty == pytest.approx(0.60 * 0.70 * 0.70 * 0.65)
  assert score == pytest.approx(100.0 * 0.8 * 0.60 * 0.70 * 0.70 * 0.65)
  assert I.driving_score(0.5, []) == (50.0, 1.0)
  assert I.PENALTIES == {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "red_light": 0.70,
                         "crosswalk": 0.80, "speeding": 0.80, "off_road": 0.65}
  # Half the expert's speed: half its progress, no infraction -> driving score 50.
  half = _drive(_scene(), speed=5.0)
  assert half["route_completion"] == pytest.approx(50.0, abs=0.01)
  assert half["driving_score"] == pytest.approx(half["route_completion"])
  assert half["comfort"]["max_abs_accel"] == pytest.approx(0.0)
