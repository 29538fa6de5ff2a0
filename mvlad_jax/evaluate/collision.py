"""Collision rate by the ST-P3 box method with ground-truth agent boxes, the ego box rotated along its heading.

ST-P3 (metrics.py) and VAD (metric_stp3.py) rasterise the ego box (W 1.85 m, L 4.084 m, centre 0.5 m ahead of the
planned point) and the agents' GT boxes at each future timestep onto a BEV grid of 0.5 m cells over +-50 m, and count
a collision when the two share a cell. Timesteps where the GT trajectory itself collides are excluded (they count as
no collision), which removes annotation noise. Like BEV-Planner, the ego box here is rotated along the trajectory's
heading (direction of travel between consecutive waypoints; kept when the ego barely moves) instead of staying axis
aligned.

A cell belongs to a box when the cell's centre is inside the box. Two rasters intersect exactly when some cell centre
inside the ego box is also inside an agent box, so only the few cells under the ego box are enumerated (no full grid).

Frames: waypoints and boxes must share one planar frame. A box is (x, y, length, width, heading) with heading the
angle of its length axis from the frame's +x axis, counter-clockwise. ``initial_heading`` is the ego's heading at t = 0
in that frame: 0 for ego axes (x forward), pi / 2 for nuScenes lidar axes (x right, y forward).

Rates are fractions in [0, 1]: ``collision_at_{t}s`` is the rate at the step at t seconds, ``collision_cumulative_{t}s``
the mean over the steps up to t seconds (VAD's ``plan_obj_box_col_{t}s``), ``*_avg`` the mean over 1, 2 and 3 s.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np

from mvlad_jax.evaluate.planning import NUM_FUTURE_STEPS, horizon_means


@dataclasses.dataclass(frozen=True)
class CollisionConfig:
  ego_width: float = 1.85
  ego_length: float = 4.084
  ego_center_offset: float = 0.5  # box centre ahead of the planned point, along the heading (ST-P3)
  cell_size: float = 0.5
  grid_extent: float = 50.0  # the grid covers [-extent, extent) in x and y
  min_motion: float = 0.05  # metres: shorter steps keep the previous heading


def pipeline_boxes(gt_boxes: np.ndarray, gt_box_valid: np.ndarray) -> list[np.ndarray]:
  """The data pipeline's boxes [T, m, (x, y, width, length, yaw)] + valid [T, m] -> T arrays [k, 5] of the valid ones
  in this module's layout (x, y, length, width, heading)."""
  return [np.asarray(boxes, np.float64)[np.asarray(valid, bool)][:, [0, 1, 3, 2, 4]]
          for boxes, valid in zip(gt_boxes, gt_box_valid)]


def box_contains(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
  """Which points lie inside which boxes: points [p, 2], boxes [m, 5] -> bool [p, m] (edges count as inside)."""
  offsets = points[:, None, :] - boxes[None, :, :2]  # [p, m, 2]
  cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])  # [m]
  along = offsets[..., 0] * cos + offsets[..., 1] * sin
  across = -offsets[..., 0] * sin + offsets[..., 1] * cos
  return (np.abs(along) <= boxes[:, 2] / 2) & (np.abs(across) <= boxes[:, 3] / 2)


def box_corners(boxes: np.ndarray) -> np.ndarray:
  """(x, y, length, width, heading) [..., 5] -> corners [..., 4, 2] (counter-clockwise)."""
  boxes = np.asarray(boxes, np.float64)
  c, s = np.cos(boxes[..., 4]), np.sin(boxes[..., 4])
  signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64) * 0.5
  lx = signs[:, 0] * boxes[..., 2, None]  # [..., 4]
  ly = signs[:, 1] * boxes[..., 3, None]
  return np.stack([boxes[..., 0, None] + c[..., None] * lx - s[..., None] * ly,
                   boxes[..., 1, None] + s[..., None] * lx + c[..., None] * ly], axis=-1)


def cells_under_box(box: np.ndarray, config: CollisionConfig) -> np.ndarray:
  """Centres of the grid cells whose centre lies inside ``box``: float [k, 2] (cells off the grid are dropped)."""
  corners = box_corners(box)
  size, extent = config.cell_size, config.grid_extent
  num_cells = int(round(2 * extent / size))
  low = np.clip(np.floor((corners.min(0) + extent) / size - 0.5).astype(int), 0, num_cells - 1)
  high = np.clip(np.ceil((corners.max(0) + extent) / size - 0.5).astype(int), 0, num_cells - 1)
  xs = -extent + size * (np.arange(low[0], high[0] + 1) + 0.5)
  ys = -extent + size * (np.arange(low[1], high[1] + 1) + 0.5)
  centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
  return centres[box_contains(centres, box[None])[:, 0]]


def trajectory_headings(waypoints: np.ndarray, initial_heading: float, min_motion: float) -> np.ndarray:
  """Heading at each waypoint from the step that reaches it: float [T, 2] -> float [T]."""
  headings = np.empty(len(waypoints))
  previous_point, heading = np.zeros(2), float(initial_heading)
  for t, point in enumerate(np.asarray(waypoints, np.float64)):
    step = point - previous_point
    if np.hypot(step[0], step[1]) >= min_motion:
      heading = float(np.arctan2(step[1], step[0]))
    headings[t] = heading
    previous_point = point
  return headings


def ego_boxes(waypoints: np.ndarray, initial_heading: float, config: CollisionConfig) -> np.ndarray:
  """The ego box at each waypoint: float [T, 2] -> float [T, 5] (x, y, length, width, heading)."""
  headings = trajectory_headings(waypoints, initial_heading, config.min_motion)
  forward = np.stack([np.cos(headings), np.sin(headings)], -1) * config.ego_center_offset
  centres = np.asarray(waypoints, np.float64) + forward
  sizes = np.broadcast_to([config.ego_length, config.ego_width], (len(headings), 2))
  return np.concatenate([centres, sizes, headings[:, None]], -1)


def trajectory_collisions(waypoints: np.ndarray, agent_boxes: Sequence[np.ndarray], initial_heading: float = 0.0,
                          config: CollisionConfig = CollisionConfig()) -> np.ndarray:
  """Per-step collision of one trajectory: waypoints float [T, 2], agent_boxes T arrays [m_t, 5] -> bool [T]."""
  if len(agent_boxes) != len(waypoints):
    raise ValueError(f"{len(waypoints)} waypoints but agent boxes for {len(agent_boxes)} timesteps")
  collided = np.zeros(len(waypoints), bool)
  for t, ego_box in enumerate(ego_boxes(waypoints, initial_heading, config)):
    boxes = np.asarray(agent_boxes[t], np.float64).reshape(-1, 5)
    if len(boxes) == 0:
      continue
    cells = cells_under_box(ego_box, config)
    collided[t] = bool(len(cells)) and bool(box_contains(cells, boxes).any())
  return collided


def collision_metrics(predicted: Sequence[np.ndarray], ground_truth: Sequence[np.ndarray],
                      agent_boxes: Sequence[Sequence[np.ndarray]], initial_heading: float = 0.0,
                      config: CollisionConfig = CollisionConfig()) -> dict[str, Optional[float]]:
  """Collision rates over samples.

  Args:
    predicted, ground_truth: per sample float [T, 2] (T >= 6, 0.5 s apart), one frame per sample.
    agent_boxes: per sample, per future timestep, float [m, 5] GT agent boxes in that sample's frame.
  Returns:
    collision_at_{1,2,3}s, collision_at_avg, collision_cumulative_{1,2,3}s, collision_cumulative_avg, and
    gt_collision_rate (the fraction of GT steps that collide, excluded from the rates); None with no sample.
  """
  if len(predicted) == 0:
    return {**horizon_means(np.zeros((0, NUM_FUTURE_STEPS)), "collision"), "gt_collision_rate": None}
  rows, gt_rows = [], []
  for prediction, target, boxes in zip(predicted, ground_truth, agent_boxes, strict=True):
    gt_collided = trajectory_collisions(target, boxes, initial_heading, config)
    rows.append(trajectory_collisions(prediction, boxes, initial_heading, config) & ~gt_collided)
    gt_rows.append(gt_collided)
  collided = np.stack(rows).astype(np.float64)  # [n, T]
  return {**horizon_means(collided, "collision"), "gt_collision_rate": float(np.stack(gt_rows).mean())}
