"""Ground-truth agent boxes for the collision metric, in the CURRENT ego frame, at the current and future keyframes.

ST-P3's box collision check needs the other agents where they are at each future time, in the frame the plan is
expressed in. For a keyframe and its N future keyframes this gives, per time step, the nearest ``max_boxes`` vehicle
and pedestrian annotations within +-``bev_range`` m (ST-P3's 100 m x 100 m BEV grid) as
(x, y, width, length, yaw) with x forward, y left, yaw relative to the current ego heading; plus a validity mask and a
class id (0 vehicle.*, 1 human.pedestrian.*). Future steps beyond the scene have no valid boxes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

BOX_FIELDS = ("x", "y", "width", "length", "yaw")


@dataclasses.dataclass(frozen=True)
class BoxOptions:
  max_boxes: int = 64
  bev_range: float = 50.0  # metres, |x| and |y|


def boxes_in_ego_frame(nusc, samples: list, translation: np.ndarray, rotation, options: BoxOptions
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
  """Boxes of each sample (None = beyond the scene) in the ego frame of (translation, rotation).

  Returns boxes float32 [steps, max_boxes, 5], valid bool [steps, max_boxes], class int8 [steps, max_boxes], and
  the number of boxes dropped because more than max_boxes were in range.
  """
  from pyquaternion import Quaternion

  steps, cap = len(samples), options.max_boxes
  boxes = np.zeros((steps, cap, len(BOX_FIELDS)), np.float32)
  valid = np.zeros((steps, cap), bool)
  classes = np.full((steps, cap), -1, np.int8)
  inverse = rotation.inverse
  truncated = 0
  for step, sample in enumerate(samples):
    if sample is None:
      continue
    rows = []
    for token in sample["anns"]:
      annotation = nusc.get("sample_annotation", token)
      name = annotation["category_name"]  # 0 vehicle, 1 pedestrian, -1 ignored (cones, barriers, animals...)
      box_class = 0 if name.startswith("vehicle.") else 1 if name.startswith("human.pedestrian.") else -1
      if box_class < 0:
        continue
      center = np.asarray(annotation["translation"], np.float64)
      if not np.all(np.isfinite(center)):
        continue
      local = (center - translation) @ rotation.rotation_matrix
      if abs(local[0]) > options.bev_range or abs(local[1]) > options.bev_range:
        continue
      relative = inverse * Quaternion(annotation["rotation"])
      width, length = float(annotation["size"][0]), float(annotation["size"][1])
      rows.append((float(np.hypot(local[0], local[1])), local[0], local[1], width, length,
                   float(relative.yaw_pitch_roll[0]), box_class))
    rows.sort(key=lambda r: r[0])
    truncated += max(0, len(rows) - cap)
    for n, row in enumerate(rows[:cap]):
      boxes[step, n] = row[1:6]
      valid[step, n] = True
      classes[step, n] = row[6]
  return boxes, valid, classes, truncated
