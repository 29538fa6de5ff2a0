"""Road geometry of the synthetic world: a route (the ego's lane centreline) built from curvature segments, the road
strips around it, intersections with their crossing road, stop lines, crosswalks and signal gantries.

Frames: global x/y metres (z up), headings in radians counter-clockwise from +x. A strip's lateral offset is metres to
the LEFT of its reference line. Right-hand traffic: the route runs along the right lane (offset 0) of a four-lane road.
"""

from __future__ import annotations

import dataclasses

import numpy as np

LANE_WIDTH = 3.5
ROUTE_DS = 0.5  # metres between route samples
# Cross-section relative to the reference line (the right lane's centre): two lanes each way, yellow centre line.
RIGHT_EDGE = -0.5 * LANE_WIDTH  # -1.75
LEFT_EDGE = 3.5 * LANE_WIDTH  # 12.25
CENTRE_LINE = 1.5 * LANE_WIDTH  # 5.25, between the two directions
SAME_DIRECTION_DASH = 0.5 * LANE_WIDTH  # 1.75, between the ego's two lanes
ONCOMING_DASH = 2.5 * LANE_WIDTH  # 8.75
SIDEWALK_WIDTH = 3.0
# (offset, kind) of the painted lines: kind is "solid" (white), "dashed" (white) or "centre" (yellow).
MARKINGS = ((RIGHT_EDGE + 0.15, "solid"), (SAME_DIRECTION_DASH, "dashed"), (CENTRE_LINE, "centre"),
            (ONCOMING_DASH, "dashed"), (LEFT_EDGE - 0.15, "solid"))


@dataclasses.dataclass(frozen=True)
class Route:
  """A centreline sampled every ROUTE_DS metres: positions, headings and curvature as functions of arc length."""

  xy: np.ndarray  # float64 [n, 2]
  heading: np.ndarray  # float64 [n]
  curvature: np.ndarray  # float64 [n], 1/m, positive = turning left

  @property
  def length(self) -> float:
    return (len(self.xy) - 1) * ROUTE_DS

  def _interp(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = np.clip(np.asarray(s, dtype=np.float64) / ROUTE_DS, 0.0, len(self.xy) - 1.000001)
    i = np.floor(u).astype(np.int64)
    f = u - i
    return i, f, u

  def point(self, s, offset=0.0) -> np.ndarray:
    """Global [..., 2] of arc length ``s`` at lateral ``offset`` (left positive)."""
    i, f, _ = self._interp(s)
    base = self.xy[i] * (1 - f)[..., None] + self.xy[i + 1] * f[..., None]
    h = self.heading_at(s)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
    return base + np.asarray(offset, dtype=np.float64)[..., None] * normal

  def heading_at(self, s) -> np.ndarray:
    i, f, _ = self._interp(s)
    return self.heading[i] + f * _wrap(self.heading[i + 1] - self.heading[i])

  def curvature_at(self, s) -> np.ndarray:
    i, f, _ = self._interp(s)
    return self.curvature[i] * (1 - f) + self.curvature[i + 1] * f

  def project(self, xy: np.ndarray, s_guess: float, window: float = 15.0) -> tuple[float, float]:
    """(arc length, signed lateral offset) of a point near ``s_guess``."""
    lo = max(0, int((s_guess - window) / ROUTE_DS))
    hi = min(len(self.xy), int((s_guess + window) / ROUTE_DS) + 2)
    d = self.xy[lo:hi] - xy
    k = int(np.argmin(np.einsum("ij,ij->i", d, d)))
    j = lo + k
    h = self.heading[j]
    rel = xy - self.xy[j]
    along = rel[0] * np.cos(h) + rel[1] * np.sin(h)
    lateral = -rel[0] * np.sin(h) + rel[1] * np.cos(h)
    return j * ROUTE_DS + along, lateral


def _wrap(angle):
  return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def build_route(start_xy: np.ndarray, start_heading: float, segments: list[tuple[float, float, float]]) -> Route:
  """Integrates piecewise-linear curvature segments [(length, curvature_start, curvature_end)] into a Route."""
  ks = [np.zeros(1)]
  for length, k0, k1 in segments:
    n = max(1, int(round(length / ROUTE_DS)))
    ks.append(np.linspace(k0, k1, n + 1)[1:])
  curvature = np.concatenate(ks)
  curvature[0] = curvature[1] if len(curvature) > 1 else 0.0
  # Heading by the trapezoid rule, positions by the midpoint heading of each step.
  dheading = 0.5 * (curvature[1:] + curvature[:-1]) * ROUTE_DS
  heading = start_heading + np.concatenate([[0.0], np.cumsum(dheading)])
  mid = 0.5 * (heading[1:] + heading[:-1])
  steps = ROUTE_DS * np.stack([np.cos(mid), np.sin(mid)], axis=-1)
  xy = np.asarray(start_xy, dtype=np.float64) + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
  return Route(xy=xy, heading=heading, curvature=curvature)


def straight_route(start_xy: np.ndarray, heading: float, length: float) -> Route:
  return build_route(start_xy, heading, [(length, 0.0, 0.0)])


@dataclasses.dataclass(frozen=True)
class Strip:
  """A road: a reference line with the standard cross-section (no markings inside a junction box, render.py)."""

  line: Route
  s_range: tuple[float, float]  # the drawn arc-length interval


@dataclasses.dataclass(frozen=True)
class Box2D:
  """An oriented rectangle on the ground: centre, heading, (length along heading, width across)."""

  centre: tuple[float, float]
  heading: float
  length: float
  width: float

  def contains(self, xy: np.ndarray) -> np.ndarray:
    rel = np.asarray(xy, dtype=np.float64) - np.asarray(self.centre)
    c, s = np.cos(self.heading), np.sin(self.heading)
    along = rel[..., 0] * c + rel[..., 1] * s
    across = -rel[..., 0] * s + rel[..., 1] * c
    return (np.abs(along) <= 0.5 * self.length) & (np.abs(across) <= 0.5 * self.width)

  def corners(self) -> np.ndarray:
    c, s = np.cos(self.heading), np.sin(self.heading)
    fwd, left = np.array([c, s]) * 0.5 * self.length, np.array([-s, c]) * 0.5 * self.width
    ctr = np.asarray(self.centre)
    return np.stack([ctr + fwd + left, ctr - fwd + left, ctr - fwd - left, ctr + fwd - left])


@dataclasses.dataclass(frozen=True)
class Intersection:
  """A junction on the route: the ego stops at ``s_stop`` (route arc) when its signal is red."""

  s_stop: float
  turn: str  # straight | left | right
  s_exit: float  # route arc where the ego has left the junction box
  box: Box2D  # the junction area (no lane markings)
  crossing: Strip  # the crossing road
  signal: tuple[tuple[float, str], ...] | None  # ((time_from, "red"|"green"), ...) for the ego's approach, or None
  signal_position: tuple[float, float, float] | None  # centre of the gantry's light bar (global x, y, z)
  signal_heading: float  # the direction the lights face (towards the approaching ego)

  def signal_state(self, t: float) -> str | None:
    """The signal's state at time ``t``: that of its last phase begun by then (the first before any)."""
    if self.signal is None:
      return None
    return next((state for t_from, state in reversed(self.signal) if t >= t_from), self.signal[0][1])


@dataclasses.dataclass(frozen=True)
class Crosswalk:
  s: float  # route arc of the crosswalk's centre
  width: float = 4.0  # along the route


def junction(route: Route, s_stop: float, turn: str, radius: float, signal, approach_heading: float) -> Intersection:
  """The crossing road and junction box of a junction whose stop line is at route arc ``s_stop``.

  For a turn the route itself continues along the crossing road (the exit leg is the crossing road's right lane);
  for a straight crossing the crossing road is perpendicular, its near edge 2 m past the stop line.
  """
  start = route.point(s_stop)
  fwd = np.array([np.cos(approach_heading), np.sin(approach_heading)])
  left = np.array([-fwd[1], fwd[0]])
  if turn == "straight":
    cross_heading = approach_heading - np.pi / 2  # the crossing road's reference line runs to the ego's right
    near, far = 2.0, 2.0 + (LEFT_EDGE - RIGHT_EDGE)
    ref_point = start + fwd * (near - RIGHT_EDGE)
    s_exit = s_stop + far + 1.0
  else:
    sign = 1.0 if turn == "left" else -1.0
    # The exit leg starts where the turn's segments end; the crossing road's reference line is that leg.
    s_end = s_stop + sum(length for length, _, _ in turn_segments(turn, radius))
    ref_point = route.point(s_end)
    cross_heading = float(route.heading_at(s_end))
    forward_ref = float((ref_point - start) @ fwd)
    edges = [forward_ref - sign * o for o in (RIGHT_EDGE, LEFT_EDGE)]  # forward positions of its two edges
    near, far = min(edges), max(edges)
    s_exit = s_end + 2.0
  span = LEFT_EDGE - RIGHT_EDGE
  box_centre = start + fwd * 0.5 * (max(near, 0.5) + far) + left * 0.5 * (LEFT_EDGE + RIGHT_EDGE)
  box = Box2D((float(box_centre[0]), float(box_centre[1])), float(approach_heading), float(far - max(near, 0.5)),
              float(span))
  line_start = ref_point - 70.0 * np.array([np.cos(cross_heading), np.sin(cross_heading)])
  crossing = Strip(straight_route(line_start, cross_heading, 140.0), (0.0, 140.0))
  signal_position = None
  if signal is not None:
    bar = start + fwd * (far + 1.5) + left * 0.5 * (RIGHT_EDGE + CENTRE_LINE)
    signal_position = (float(bar[0]), float(bar[1]), 5.2)
  return Intersection(
      s_stop=float(s_stop), turn=turn, s_exit=float(s_exit), box=box, crossing=crossing,
      signal=tuple(signal) if signal is not None else None, signal_position=signal_position,
      signal_heading=float(approach_heading + np.pi))


def turn_segments(turn: str, radius: float) -> list[tuple[float, float, float]]:
  """Curvature segments of a 90-degree junction turn starting 1 m past the stop line (with short easing ramps)."""
  if turn == "straight":
    return []
  k = (1.0 if turn == "left" else -1.0) / radius
  ramp = min(3.0, 0.2 * radius)
  arc = radius * np.pi / 2 - ramp  # the two half-ramps together turn as much as one ramp at full curvature
  return [(1.0, 0.0, 0.0), (ramp, 0.0, k), (arc, k, k), (ramp, k, 0.0)]
