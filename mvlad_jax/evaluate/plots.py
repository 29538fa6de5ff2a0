"""Pictures of one plan: a bird's-eye view (GT and predicted waypoints, agent boxes) and the waypoints projected onto
the front camera image with the camera's calibration. Matplotlib with the Agg backend; files are written atomically.

Frames: waypoints are in the ego frame (x forward, y left, metres, ground at z = 0 as in nuScenes' ego frame), boxes
are (x, y, length, width, heading) in the same frame (mvlad_jax.evaluate.collision's layout). The camera calibration
is nuScenes' calibrated_sensor: camera -> ego rotation matrix and translation, and the 3x3 intrinsic matrix
(``front_camera`` reads a keyframe's CAM_FRONT image and calibration through the devkit).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.evaluate.collision import box_corners, pipeline_boxes
from mvlad_jax.fileio import atomic_file

PREDICTION_COLOR = "#e6194b"  # red
GROUND_TRUTH_COLOR = "#3cb44b"  # green
PAST_COLOR = "#4363d8"  # blue
AGENT_COLOR = "#808080"


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
  intrinsic: np.ndarray  # float [3, 3]
  rotation: np.ndarray  # float [3, 3], camera -> ego
  translation: np.ndarray  # float [3], camera position in the ego frame


def pyplot():
  """matplotlib.pyplot on the Agg backend (files only, no display), imported on first use."""
  import matplotlib
  matplotlib.use("Agg", force=True)
  import matplotlib.pyplot as plt
  return plt


def project_to_image(points: np.ndarray, camera: CameraCalibration, min_depth: float = 0.5
                     ) -> tuple[np.ndarray, np.ndarray]:
  """Ego-frame points float [n, 3] -> pixel coordinates float [n, 2] (u right, v down) and in_front bool [n]."""
  in_camera = (np.asarray(points, np.float64) - camera.translation) @ camera.rotation  # R^T (p - t), [n, 3]
  depth = in_camera[:, 2]
  in_front = depth > min_depth
  homogeneous = in_camera @ np.asarray(camera.intrinsic, np.float64).T
  pixels = homogeneous[:, :2] / np.where(in_front, depth, 1.0)[:, None]
  return pixels, in_front


def save_camera_plot(path: str | Path, image: np.ndarray, camera: CameraCalibration, predicted: np.ndarray,
                     ground_truth: Optional[np.ndarray] = None, title: str = "") -> dict[str, np.ndarray]:
  """Draws the trajectories onto ``image`` (uint8 [H, W, 3]) at its own resolution and saves a PNG.

  Returns the drawn pixel coordinates per trajectory ({"predicted": float [k, 2], "ground_truth": ...}), only the
  points in front of the camera and inside the image.
  """
  plt = pyplot()
  height, width = image.shape[:2]
  dpi = 100
  figure = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
  axes = figure.add_axes((0, 0, 1, 1))
  axes.imshow(image, extent=(-0.5, width - 0.5, height - 0.5, -0.5), interpolation="nearest")
  drawn = {}
  for name, waypoints, color in (("ground_truth", ground_truth, GROUND_TRUTH_COLOR),
                                 ("predicted", predicted, PREDICTION_COLOR)):
    if waypoints is None:
      continue
    ground = np.pad(np.asarray(waypoints, np.float64).reshape(-1, 2), ((1, 0), (0, 1)))  # [T + 1, 3] from the origin
    pixels, in_front = project_to_image(ground, camera)
    pixels = pixels[in_front]
    axes.plot(pixels[:, 0], pixels[:, 1], "-", color=color, linewidth=max(2.0, width / 400), label=name)
    axes.plot(pixels[1:, 0], pixels[1:, 1], "o", color=color, markersize=max(4.0, width / 200))
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    drawn[name] = pixels[inside]
  axes.set_xlim(-0.5, width - 0.5)
  axes.set_ylim(height - 0.5, -0.5)
  axes.axis("off")
  if title:
    axes.text(0.01, 0.98, title, transform=axes.transAxes, va="top", color="white",
              fontsize=float(np.clip(width / 100, 3, 10)))  # small images get small text
  save_png(figure, path, dpi)
  return drawn


def save_bev_plot(path: str | Path, predicted: np.ndarray, ground_truth: Optional[np.ndarray] = None,
                  past: Optional[np.ndarray] = None, agent_boxes: Optional[np.ndarray] = None,
                  extent: float = 30.0, title: str = "") -> None:
  """Bird's-eye view, forward up and left to the left: agents (boxes [m, 5]), the ego box, past, GT and prediction."""
  plt = pyplot()
  figure, axes = plt.subplots(figsize=(6, 6), dpi=100)

  def view(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, np.float64).reshape(-1, 2)
    return -points[:, 1], points[:, 0]  # screen x = right = -y, screen y = forward = x

  for box in np.asarray(agent_boxes if agent_boxes is not None else np.zeros((0, 5)), np.float64).reshape(-1, 5):
    corners = box_corners(box)
    axes.fill(*view(corners), facecolor=AGENT_COLOR, alpha=0.5, edgecolor="black", linewidth=0.5)
  axes.fill(*view(box_corners(np.array([0.5, 0.0, 4.084, 1.85, 0.0]))), facecolor="none", edgecolor="black")
  for label, waypoints, color in (("past", past, PAST_COLOR), ("ground truth", ground_truth, GROUND_TRUTH_COLOR),
                                  ("prediction", predicted, PREDICTION_COLOR)):
    if waypoints is None:
      continue
    waypoints = np.asarray(waypoints, np.float64).reshape(-1, 2)
    # Every line runs through the ego's current position: the past ends there, the futures start there.
    points = np.concatenate([waypoints, np.zeros((1, 2))] if label == "past" else [np.zeros((1, 2)), waypoints])
    axes.plot(*view(points), "-o", color=color, markersize=3, label=label)
  axes.set_xlim(-extent, extent)
  axes.set_ylim(-extent / 3, extent * 5 / 3)
  axes.set_aspect("equal")
  axes.set_xlabel("right (m)")
  axes.set_ylabel("forward (m)")
  axes.grid(alpha=0.3)
  axes.legend(loc="upper right", fontsize=8)
  if title:
    axes.set_title(title, fontsize=9)
  figure.tight_layout()
  save_png(figure, path, 100)


def front_camera(nuscenes_root: Path, version: str, token: str):
  """(image uint8 [H, W, 3], CameraCalibration) of the keyframe's CAM_FRONT."""
  from PIL import Image
  from pyquaternion import Quaternion

  from mvlad_jax.data.nuscenes import open_nuscenes

  nusc = open_nuscenes(nuscenes_root, version)
  try:
    sample_data = nusc.get("sample_data", nusc.get("sample", token)["data"]["CAM_FRONT"])
  except KeyError:
    raise DataError(f"{nuscenes_root / version}: sample {token} has no CAM_FRONT sample_data") from None
  sensor = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
  path = nuscenes_root / sample_data["filename"]
  try:
    with Image.open(path) as picture:
      image = np.asarray(picture.convert("RGB"))
  except (FileNotFoundError, OSError) as e:
    raise DataError(f"{path}: cannot read the CAM_FRONT image ({e})") from None
  calibration = CameraCalibration(intrinsic=np.asarray(sensor["camera_intrinsic"], np.float64),
                                  rotation=Quaternion(sensor["rotation"]).rotation_matrix,
                                  translation=np.asarray(sensor["translation"], np.float64))
  return image, calibration


def save_keyframe_plots(bev_path: Path, camera_path: Path, raw: dict, predicted: np.ndarray, ground_truth: np.ndarray,
                        nuscenes_root: Path, version: str, token: str, bev_title: str, camera_title: str = "") -> None:
  """The bird's-eye view (with the current agents and the past of ``raw``, the prepared keyframe ``token``) and the
  CAM_FRONT picture of one plan."""
  save_bev_plot(bev_path, predicted, ground_truth=ground_truth,
                past=np.asarray(raw["past_waypoints"])[np.asarray(raw["past_valid"], bool)],
                agent_boxes=pipeline_boxes(raw["boxes"][:1], raw["box_valid"][:1])[0], title=bev_title)
  image, calibration = front_camera(nuscenes_root, version, token)
  save_camera_plot(camera_path, image, calibration, predicted, ground_truth, title=camera_title)


def save_png(figure, path: str | Path, dpi: int) -> None:
  """Writes ``figure`` to ``path`` as a PNG (atomically) and closes it."""
  plt = pyplot()
  try:
    with atomic_file(path) as f:
      figure.savefig(f, format="png", dpi=dpi)
  finally:
    plt.close(figure)
