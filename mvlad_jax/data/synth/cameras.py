"""The nuScenes sensor rig: six cameras and the top lidar with their nominal calibration, scaled intrinsics, and the
rigid transforms between the global, ego and sensor frames.

The numbers are the standard published nuScenes calibration (log n015-2018-07-18-11-07-57+0800, as printed in the
nuScenes devkit tutorial): translation (metres) and rotation (w, x, y, z; sensor -> ego) of each sensor, and the
camera intrinsics of the 1600x900 images. Camera frames are x right, y down, z forward; the ego frame is x forward,
y left, z up, its origin at the rear axle on the ground.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from mvlad_jax.data.images import NUSCENES_CAMERAS

FULL_WIDTH, FULL_HEIGHT = 1600, 900

# channel: (translation, rotation wxyz, (fx, cx, cy)) at 1600x900.
_NOMINAL = {
    "CAM_FRONT": ((1.70079118954, 0.0159456324149, 1.51095763913),
                  (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
                  (1266.417203046554, 816.2670197447984, 491.50706579294757)),
    "CAM_FRONT_RIGHT": ((1.5508477543, -0.493404796419, 1.49574800619),
                        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
                        (1260.8474446004698, 807.968244525554, 495.3344268742088)),
    "CAM_FRONT_LEFT": ((1.52387798135, 0.494631336551, 1.50932822144),
                       (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
                       (1272.5979470598488, 826.6154927353808, 479.75165386361925)),
    "CAM_BACK": ((0.0283260309358, 0.00345136761476, 1.57910346144),
                 (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
                 (809.2209905677063, 829.2196003259838, 481.77842384512485)),
    "CAM_BACK_LEFT": ((1.03569100218, 0.484795032713, 1.59097014818),
                      (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
                      (1256.7414812095406, 792.1125740759628, 492.7757465151356)),
    "CAM_BACK_RIGHT": ((1.0148780988, -0.480568219723, 1.56239545128),
                       (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
                       (1259.5137405846733, 807.2529053838625, 501.19579884916527)),
}
LIDAR_TRANSLATION = (0.985793, 0.0, 1.84019)
LIDAR_ROTATION = (0.706749235646644, -0.015300993788500868, 0.01739745181256607, -0.7070846669051719)


def quaternion_matrix(q) -> np.ndarray:
  """Rotation matrix [3, 3] of a unit quaternion (w, x, y, z)."""
  w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def yaw_quaternion(yaw: float) -> list[float]:
  """(w, x, y, z) of a rotation by ``yaw`` about +z."""
  return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


@dataclasses.dataclass(frozen=True)
class Camera:
  channel: str
  translation: tuple[float, float, float]  # sensor -> ego
  rotation: tuple[float, float, float, float]  # wxyz, sensor -> ego
  intrinsic: np.ndarray  # float64 [3, 3], scaled to (width, height)
  width: int
  height: int

  @functools.cached_property
  def rotation_matrix(self) -> np.ndarray:
    return quaternion_matrix(self.rotation)

  def ego_to_camera(self, points_ego: np.ndarray) -> np.ndarray:
    """[..., 3] ego-frame points -> camera frame (x right, y down, z forward)."""
    return (np.asarray(points_ego) - np.asarray(self.translation)) @ self.rotation_matrix


def image_size(scale: float) -> tuple[int, int]:
  return int(FULL_WIDTH * scale + 0.5), int(FULL_HEIGHT * scale + 0.5)


def rig(scale: float) -> list[Camera]:
  """The six cameras with intrinsics scaled by ``scale`` (0.125: 1600x900 -> 200x113)."""
  width, height = image_size(scale)
  cameras = []
  for channel in NUSCENES_CAMERAS:  # the order of VisionConfig.cameras
    translation, rotation, (f, cx, cy) = _NOMINAL[channel]
    intrinsic = np.array([[f * scale, 0.0, cx * scale], [0.0, f * scale, cy * scale], [0.0, 0.0, 1.0]])
    cameras.append(Camera(channel, translation, rotation, intrinsic, width, height))
  return cameras


def global_to_ego(points: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
  """[..., 3] global points -> the ego frame of a pose on the ground (z of the pose is 0)."""
  c, s = np.cos(ego_yaw), np.sin(ego_yaw)
  rel = np.asarray(points, dtype=np.float64) - np.array([ego_xy[0], ego_xy[1], 0.0])
  return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], axis=-1)

