"""The kinematic tracker: a feasible plan is followed (straight and on an arc), an infeasible one is clipped by the
car's limits, and unknown settings are rejected. Expected values are closed-form kinematics, not the tracker's."""

import numpy as np
import pytest

from mvlad_jax.data.synth.road import build_route, turn_segments
from mvlad_jax.drive.tracker import EgoKinematics, TrackerConfig, parse_tracker_settings, track
from mvlad_jax.errors import ConfigError


def _local(state, origin_xy, origin_yaw):
  c, s = np.cos(origin_yaw), np.sin(origin_yaw)
  rel = state.xy - origin_xy
  return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)


def test_straight_constant_speed_plan_is_followed_exactly():
  origin, yaw = np.array([[10.0, -3.0]]), 0.7
  plan = np.stack([8.0 * 0.5 * np.arange(1, 7), np.zeros(6)], -1)[None]  # 8 m/s straight ahead
  states = track(EgoKinematics.make(origin, [yaw], [8.0]), plan, 3.0, TrackerConfig())
  assert len(states) == 60
  for k in range(1, 7):  # every waypoint reached on time
    np.testing.assert_allclose(_local(states[10 * k - 1], origin, yaw)[0], plan[0, k - 1], atol=1e-6)
  assert states[-1].speed[0] == pytest.approx(8.0) and states[-1].yaw[0] == pytest.approx(yaw)


def test_accelerating_plan_and_arc_are_followed_closely():
  # From rest at 1.5 m/s^2: x = a t^2 / 2 at t = 0.5 k.
  t = 0.5 * np.arange(1, 7)
  plan = np.stack([0.75 * t ** 2, np.zeros(6)], -1)[None]
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [0.0]), plan, 3.0, TrackerConfig())
  reached = np.array([states[10 * k - 1].xy[0] for k in range(1, 7)])
  np.testing.assert_allclose(reached, plan[0], atol=0.1)
  # The plan is piecewise linear in time: the speed it asks for in its last 0.5 s is that segment's mean, 4.125 m/s.
  assert states[-1].speed[0] == pytest.approx(0.75 * (3.0 ** 2 - 2.5 ** 2) / 0.5, abs=0.15)
  # An arc of radius 30 m at 8 m/s (lateral acceleration 2.1 m/s^2, inside the limits).
  angle = 8.0 * t / 30.0
  arc = np.stack([30.0 * np.sin(angle), 30.0 * (1 - np.cos(angle))], -1)[None]
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [8.0]), arc, 3.0, TrackerConfig())
  assert np.linalg.norm(states[-1].xy[0] - arc[0, -1]) < 0.6  # steering-rate lag at the start only
  assert np.hypot(*states[-1].xy[0]) == pytest.approx(np.hypot(*arc[0, -1]), abs=0.6)


def _ego_frame(points, xy, yaw):
  c, s = np.cos(yaw), np.sin(yaw)
  rel = np.asarray(points) - xy
  return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)


@pytest.mark.parametrize("turn, radius", [("right", 9.0), ("left", 13.0)])
def test_junction_turn_is_followed_within_tolerance(turn, radius):
  # The world's own 90-degree junction turn (data/synth/road.py turn_segments: easing ramps, then the arc) between straights,
  # driven at 5 m/s (lateral acceleration 2.8 / 1.9 m/s^2: inside the car's limits, the expert's range). Every 0.5 s
  # the plan is the route's next 6 points at the reference's own timing in the ego's frame, as a planner that knows
  # the road would give it; the rear axle must stay within 0.25 m of the route and leave it heading along it.
  speed = 5.0
  route = build_route(np.zeros(2), 0.0, [(15.0, 0.0, 0.0)] + turn_segments(turn, radius) + [(40.0, 0.0, 0.0)])
  state = EgoKinematics.make([[0.0, 0.0]], [0.0], [speed])
  worst, s_guess = 0.0, 0.0
  for k in range(20):  # 10 s: through the turn (16 m + about radius x pi / 2) and 10+ m beyond
    future = route.point(speed * 0.5 * (k + np.arange(1, 7)))
    states = track(state, _ego_frame(future, state.xy[0], state.yaw[0])[None], 0.5, TrackerConfig())
    for moved in states:
      s_guess, lateral = route.project(moved.xy[0], s_guess, window=6.0)
      worst = max(worst, abs(lateral))
    state = states[-1]
  assert worst < 0.25
  assert s_guess > 15.0 + radius * np.pi / 2 + 5.0  # past the turn
  heading_error = np.angle(np.exp(1j * (state.yaw[0] - route.heading_at(s_guess))))
  assert abs(heading_error) < np.radians(2.0) and state.speed[0] == pytest.approx(speed, abs=0.05)
  # One plan through the turn tracked for its whole 3 s (no re-planning): within 0.4 m of the route's point at the
  # same time (the steering rate makes the wheel lag at the turn's entry).
  state = EgoKinematics.make(route.point(12.5)[None], [0.0], [speed])
  future = route.point(12.5 + speed * 0.5 * np.arange(1, 7))
  states = track(state, _ego_frame(future, state.xy[0], 0.0)[None], 3.0, TrackerConfig())
  reached = np.array([states[10 * k - 1].xy[0] for k in range(1, 7)])
  assert np.linalg.norm(reached - future, axis=1).max() < 0.4


def test_a_stop_plan_with_jitter_does_not_steer():
  # A stop as the codebook writes it: the waypoints within a few cm of each other, left and right of the line. Its
  # segments are shorter than MIN_SEGMENT, so they give the path no heading: the car stops straight.
  plan = np.array([[[0.20, 0.04], [0.24, -0.05], [0.22, 0.06], [0.25, -0.04], [0.23, 0.05], [0.24, -0.06]]])
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [1.0]), plan, 3.0, TrackerConfig())
  assert abs(states[-1].yaw[0]) < np.radians(0.5) and states[-1].speed[0] == 0.0
  assert abs(states[-1].xy[0, 1]) < 0.02


def test_infeasible_plans_are_clipped_by_the_limits():
  config = TrackerConfig(max_accel=3.0, max_decel=6.0, max_steer=0.6, steer_rate=0.8)
  # 40 m/s demanded from 5 m/s: the speed can rise by at most max_accel x 0.5 s.
  fast = np.stack([20.0 * np.arange(1, 7), np.zeros(6)], -1)[None]
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [5.0]), fast, 0.5, config)
  assert states[-1].speed[0] == pytest.approx(5.0 + 3.0 * 0.5)
  assert states[-1].xy[0, 0] == pytest.approx(5.0 * 0.5 + 0.5 * 3.0 * 0.5 ** 2, abs=1e-9)
  # A stop from 15 m/s within 1 m: braking is capped at max_decel, so the car overshoots.
  stop = np.tile([[1.0, 0.0]], (6, 1))[None]
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [15.0]), stop, 0.5, config)
  assert states[-1].speed[0] == pytest.approx(15.0 - 6.0 * 0.5)
  # A 90-degree swerve: the steering angle moves at most steer_rate x dt per step and stays within max_steer.
  swerve = np.stack([np.full(6, 2.0), 5.0 * np.arange(1, 7)], -1)[None]
  states = track(EgoKinematics.make([[0.0, 0.0]], [0.0], [8.0]), swerve, 3.0, config)
  steer = np.array([0.0] + [s.steer[0] for s in states])
  assert np.abs(np.diff(steer)).max() <= 0.8 * 0.05 + 1e-12 and np.abs(steer).max() <= 0.6 + 1e-12
  assert states[2].steer[0] == pytest.approx(3 * 0.8 * 0.05)  # the wheel turns at full rate at first
  assert np.hypot(*states[9].xy[0]) < np.hypot(*swerve[0, 0]) - 1.0  # so the first waypoint is not reached


def test_tracker_settings_parse_and_reject_unknown_keys():
  assert parse_tracker_settings(["max_accel=2.5"]).max_accel == 2.5
  with pytest.raises(ConfigError, match="unknown tracker setting 'max_acel'"):
    parse_tracker_settings(["max_acel=2"])
  with pytest.raises(ConfigError, match="positive"):
    parse_tracker_settings(["max_speed=-1"])
