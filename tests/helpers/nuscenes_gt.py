"""Real nuScenes v1.0-mini val ground truth for the evaluation tests and benchmarks, built from the raw poses and boxes.

From ../shared/data/fastbev21 (see its README): keyframes are grouped by the log name in lidar_path and sorted by
timestamp; the future of a keyframe is the next 6 keyframes' ego2global translations expressed in the current ego
frame and rotated into lidar axes (x right, y forward) without subtracting the lidar offset (the convention behind
Agent-Driver's predictions). Agent boxes of a future keyframe are moved from its lidar frame into the current one.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from mvlad_jax.fileio import load_untrusted_pickle

FUTURE_STEPS = 6
# mmdet3d class names of the agents ST-P3 / VAD rasterise (vehicles and pedestrians).
AGENT_CLASSES = {"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle", "pedestrian"}


def quaternion_matrix(q) -> np.ndarray:
  """[w, x, y, z] unit quaternion -> 3x3 rotation matrix."""
  w, x, y, z = q
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ])


def lidar_to_global(info):
  rotation = quaternion_matrix(info["ego2global_rotation"]) @ quaternion_matrix(info["lidar2ego_rotation"])
  translation = (quaternion_matrix(info["ego2global_rotation"]) @ np.asarray(info["lidar2ego_translation"])
                 + np.asarray(info["ego2global_translation"]))
  return rotation, translation


def agent_boxes_in(info, reference) -> np.ndarray:
  """GT boxes of ``info`` in ``reference``'s lidar frame as (x, y, length, width, heading): float [m, 5]."""
  keep = np.array([str(name) in AGENT_CLASSES for name in info["gt_names"]], bool) & info["valid_flag"]
  boxes = info["gt_boxes"][keep]  # mmdet3d 0.x lidar boxes: x, y, z, w, l, h, yaw with heading = -yaw - pi / 2
  rotation, translation = lidar_to_global(info)
  ref_rotation, ref_translation = lidar_to_global(reference)
  to_reference = ref_rotation.T @ rotation
  centres = (boxes[:, :3] @ rotation.T + translation - ref_translation) @ ref_rotation  # [m, 3]
  heading = -boxes[:, 6] - np.pi / 2
  direction = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1) @ to_reference.T
  return np.stack([centres[:, 0], centres[:, 1], boxes[:, 4], boxes[:, 3],
                   np.arctan2(direction[:, 1], direction[:, 0])], -1)


def mini_val_future(shared_data: Path) -> dict:
  """sample_token -> {"waypoints" [6, 2] lidar axes, "valid" [6], "agent_boxes": 6 arrays [m, 5]} (81 keyframes)."""
  infos = load_untrusted_pickle(shared_data / "fastbev21/data/nuscenes/nuscenes_infos_val.pkl")["infos"]
  logs = collections.defaultdict(list)
  for info in infos:
    logs[Path(info["lidar_path"]).name.split("__")[0]].append(info)
  samples = {}
  for keyframes in logs.values():
    keyframes.sort(key=lambda info: info["timestamp"])
    for index, info in enumerate(keyframes):
      ego_rotation = quaternion_matrix(info["ego2global_rotation"])
      lidar_rotation = quaternion_matrix(info["lidar2ego_rotation"])
      future = keyframes[index + 1:index + 1 + FUTURE_STEPS]
      waypoints = np.zeros((FUTURE_STEPS, 2))
      valid = np.zeros(FUTURE_STEPS, np.int32)
      boxes = [np.zeros((0, 5))] * FUTURE_STEPS
      for step, later in enumerate(future):
        offset = np.asarray(later["ego2global_translation"]) - np.asarray(info["ego2global_translation"])
        waypoints[step] = (lidar_rotation.T @ (ego_rotation.T @ offset))[:2]
        valid[step] = 1
        boxes[step] = agent_boxes_in(later, info)
      samples[info["token"]] = {"waypoints": waypoints, "valid": valid, "agent_boxes": boxes}
  return samples


def agent_driver_predictions(shared_data: Path) -> dict:
  """Agent-Driver's predicted trajectories, sample_token -> float [6, 2] lidar axes (6,019 val tokens)."""
  raw = load_untrusted_pickle(shared_data / "Agent-Driver/experiments/pred_trajs_dict.pkl")
  return {token: np.asarray(value, np.float64) for token, value in raw.items()}
