"""The nuScenes tables of the synthetic world (schema: nuscenes-devkit's README / v1.0 tables), the lidar files and
the map mask.

One log, scene, 7 calibrated sensors and a chain of keyframe samples per scene; every keyframe has one LIDAR_TOP and
six camera sample_data, each with its own ego_pose (all at the keyframe's timestamp). Agents within ANNOTATION_RANGE
of the ego get a sample_annotation, linked per instance across keyframes. Tokens are md5 digests of
(seed, kind, indices), so the tables are byte-identical for a seed.
"""

from __future__ import annotations

import hashlib
import io

import numpy as np
from PIL import Image, ImageDraw

from mvlad_jax.data.synth.cameras import (LIDAR_ROTATION, LIDAR_TRANSLATION, Camera, global_to_ego, quaternion_matrix,
                                          yaw_quaternion)

ANNOTATION_RANGE = 50.0  # metres; nuScenes annotates objects within about 50 m
MAP_RESOLUTION = 0.1  # metres per pixel (the devkit's default map_resolution)
CATEGORY_NAMES = {"car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
                  "pedestrian": "human.pedestrian.adult"}
ATTRIBUTE_NAMES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "pedestrian.moving", "pedestrian.standing")
VISIBILITY_LEVELS = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def make_token(seed: int, *parts) -> str:
  return hashlib.md5("/".join(str(p) for p in (seed,) + parts).encode()).hexdigest()


def static_tables(seed: int, cameras: list[Camera]) -> dict[str, list[dict]]:
  """category, attribute, visibility and sensor tables (the same for every scene)."""
  return {
      "category": [{"token": make_token(seed, "category", name), "name": name, "description": f"synthetic {short}"}
                   for short, name in CATEGORY_NAMES.items()],
      "attribute": [{"token": make_token(seed, "attribute", name), "name": name, "description": name.split(".")[1]}
                    for name in ATTRIBUTE_NAMES],
      "visibility": [{"token": token, "level": level, "description": f"visibility of whole object is {level[1:]} %"}
                     for token, level in VISIBILITY_LEVELS],
      "sensor": [{"token": make_token(seed, "sensor", c.channel), "channel": c.channel, "modality": "camera"}
                 for c in cameras] + [{"token": make_token(seed, "sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP",
                                       "modality": "lidar"}],
  }


def status_of(track, step: int) -> str:
  if track.kind == "pedestrian":
    return "moving" if track.speed[step] > 0.2 else "standing"
  if track.role == "parked":
    return "parked"
  return "moving" if track.speed[step] > 0.2 else "stopped"


def visibility_token(distance: float) -> str:
  return "4" if distance < 20 else "3" if distance < 30 else "2" if distance < 40 else "1"


def num_lidar_points(size: tuple[float, float, float], distance: float) -> int:
  """Points a 32-beam lidar would put on a box of this size at this distance (roughly nuScenes' density)."""
  w, l, h = size
  return int(np.clip(round(4000.0 * max(w, l) * h / max(distance, 2.0) ** 2), 1, 400))


def lidar_file(rng: np.random.Generator, boxes: list[tuple[np.ndarray, float, tuple, int]], ego_xy, ego_yaw) -> bytes:
  """A nuScenes .pcd.bin (float32 x, y, z, intensity, ring [n, 5] in the LIDAR_TOP frame): a ring of ground returns
  plus ``count`` points inside each annotated box, so num_lidar_pts matches the file."""
  rotation = quaternion_matrix(LIDAR_ROTATION)
  parts = []
  angles = np.linspace(-np.pi, np.pi, 256, endpoint=False)
  ground_ego = np.stack([6.0 * np.cos(angles), 6.0 * np.sin(angles), np.full_like(angles, -0.05)], axis=-1)
  parts.append(ground_ego)
  for centre, yaw, size, count in boxes:
    w, l, h = size
    local = (rng.random((count, 3)) - 0.5) * np.array([l, w, h]) * 0.9
    c, s = np.cos(yaw), np.sin(yaw)
    world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + centre
    parts.append(global_to_ego(world, ego_xy, ego_yaw))
  points_ego = np.concatenate(parts)
  points_lidar = (points_ego - np.asarray(LIDAR_TRANSLATION)) @ rotation
  intensity = rng.uniform(0.0, 100.0, (len(points_lidar), 1))
  ring = rng.integers(0, 32, (len(points_lidar), 1)).astype(np.float64)
  return np.concatenate([points_lidar, intensity, ring], axis=1).astype(np.float32).tobytes()


def map_png(road_quads: list[np.ndarray], extent: tuple[float, float]) -> bytes:
  """The semantic prior (drivable surface 255, else 0) at MAP_RESOLUTION, origin at the image's bottom-left corner
  (the devkit's MapMask convention)."""
  width, height = int(np.ceil(extent[0] / MAP_RESOLUTION)), int(np.ceil(extent[1] / MAP_RESOLUTION))
  image = Image.new("L", (width, height), 0)
  draw = ImageDraw.Draw(image)
  for quads in road_quads:
    px = quads[..., 0] / MAP_RESOLUTION
    py = height - quads[..., 1] / MAP_RESOLUTION
    for x, y in zip(px, py):
      draw.polygon(np.stack([x, y], axis=-1).ravel().tolist(), fill=255)
  buffer = io.BytesIO()
  image.save(buffer, format="PNG", compress_level=1)
  return buffer.getvalue()


def calibrated_sensor_rows(seed: int, scene_index: int, cameras: list[Camera]) -> dict[str, dict]:
  """channel -> calibrated_sensor record of one scene's rig (the six cameras, then the lidar)."""
  sensors = [(c.channel, c.translation, c.rotation, c.intrinsic.tolist()) for c in cameras]
  rows = {}
  for channel, translation, rotation, intrinsic in sensors + [("LIDAR_TOP", LIDAR_TRANSLATION, LIDAR_ROTATION, [])]:
    rows[channel] = {"token": make_token(seed, "calibrated_sensor", scene_index, channel),
                     "sensor_token": make_token(seed, "sensor", channel), "translation": list(translation),
                     "rotation": list(rotation), "camera_intrinsic": intrinsic}
  return rows


def ego_pose_row(token: str, timestamp: int, xy, yaw: float) -> dict:
  return {"token": token, "timestamp": timestamp, "rotation": yaw_quaternion(float(yaw)),
          "translation": [float(xy[0]), float(xy[1]), 0.0]}


def link(rows: list[dict]) -> None:
  """Sets prev/next of a chain of records in order."""
  for i, row in enumerate(rows):
    row["prev"] = rows[i - 1]["token"] if i > 0 else ""
    row["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""
