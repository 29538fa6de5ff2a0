"""The navigation route as a planner input (``data.route_input``; beyond the paper, which gives only the command).

A route file, ROOT/VERSION/route.json = {scene_token: [[x, y], ...]}, holds each scene's planned route as a global
polyline (metres, the lane the car is to follow; `mvlad data synth` writes its world's). Closed-loop benchmarks
(CARLA's target points, NAVSIM's route) give the planner this; the command alone cannot say where the lane is once
the car has left it, so a planner that re-plans from its own pose has nothing to steer back by.

``route_ahead`` reads it as a planner sees it: the car's pose is projected onto the polyline (the nearest point), and
the points ROUTE_AHEAD_M metres further along it are given in the ego frame (x forward, y left), valid where the
polyline reaches that far. Prepared keyframes (data/nuscenes.py), the closed loop (drive/loop.py) and the Planner
API all use this one function. A dataset without a route file (nuScenes itself) stores every point as invalid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import read_json

ROUTE_FILE = "route.json"
ROUTE_AHEAD_M = (5.0, 10.0, 15.0, 20.0, 30.0, 40.0)  # arc distances ahead of the car's projection


def read_routes(table_root: str | Path) -> dict[str, np.ndarray]:
  """{scene_token: float64 [n, 2]} of TABLE_ROOT/route.json, or {} when the dataset has none."""
  path = Path(table_root) / ROUTE_FILE
  if not path.is_file():
    return {}
  routes = read_json(path, "route file")
  if not isinstance(routes, dict):
    raise DataError(f"{path}: expected {{scene_token: [[x, y], ...]}}, got {type(routes).__name__}")
  out = {}
  for token, points in routes.items():
    xy = np.asarray(points, np.float64) if isinstance(points, list) else np.zeros(0)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
      raise DataError(f"{path}: route of scene {token!r} must be at least two finite [x, y] points")
    out[token] = xy
  return out


def route_ahead(polyline: np.ndarray, xy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
  """(points float32 [R, 2] in the frame of the pose (xy, yaw), valid int32 [R]) at ROUTE_AHEAD_M along the
  polyline [n, 2] beyond the pose's nearest point on it; invalid points (past the polyline's end) are 0."""
  polyline = np.asarray(polyline, np.float64)
  start, seg = polyline[:-1], np.diff(polyline, axis=0)
  length = np.linalg.norm(seg, axis=1)
  keep = length > 1e-9
  start, seg, length = start[keep], seg[keep], length[keep]
  u = np.clip(np.einsum("ij,ij->i", np.asarray(xy, np.float64) - start, seg) / length ** 2, 0.0, 1.0)
  distance = np.linalg.norm(start + u[:, None] * seg - xy, axis=1)
  j = int(np.argmin(distance))
  arcs = np.concatenate([[0.0], np.cumsum(length)])
  want = arcs[j] + u[j] * length[j] + np.asarray(ROUTE_AHEAD_M)
  valid = want <= arcs[-1] + 1e-9
  knots = np.concatenate([start, start[-1:] + seg[-1:]])
  points = np.stack([np.interp(want, arcs, knots[:, 0]), np.interp(want, arcs, knots[:, 1])], axis=-1)
  rel = points - xy
  c, s = np.cos(yaw), np.sin(yaw)
  local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=-1)
  return np.where(valid[:, None], local, 0.0).astype(np.float32), valid.astype(np.int32)


def no_route() -> tuple[np.ndarray, np.ndarray]:
  """The route points of a sample without a route: zeros, all invalid."""
  return np.zeros((len(ROUTE_AHEAD_M), 2), np.float32), np.zeros(len(ROUTE_AHEAD_M), np.int32)
