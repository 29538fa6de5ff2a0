"""Plan pictures: camera projection against nuscenes-devkit's on a real CAM_FRONT calibration, and the PNGs."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mvlad_jax.evaluate import plots
from mvlad_jax.fileio import load_untrusted_pickle


@pytest.fixture(scope="module")
def front_camera(shared_data):
  """A real keyframe's CAM_FRONT calibration and its GT future in the ego frame (x forward, y left)."""
  from pyquaternion import Quaternion

  infos = load_untrusted_pickle(shared_data / "fastbev21/data/nuscenes/nuscenes_infos_val.pkl")["infos"]
  scene = sorted([i for i in infos if "n008-2018-08-01" in i["lidar_path"]], key=lambda i: i["timestamp"])
  info = scene[10]
  rotation = Quaternion(info["ego2global_rotation"]).rotation_matrix
  future = np.stack([rotation.T @ (np.asarray(later["ego2global_translation"]) - info["ego2global_translation"])
                     for later in scene[11:17]])[:, :2]
  camera = info["cams"]["CAM_FRONT"]
  calibration = plots.CameraCalibration(intrinsic=np.asarray(camera["cam_intrinsic"]),
                                        rotation=Quaternion(camera["sensor2ego_rotation"]).rotation_matrix,
                                        translation=np.asarray(camera["sensor2ego_translation"]))
  return calibration, camera, future


def test_projection_matches_nuscenes_devkit(front_camera):
  from nuscenes.utils.geometry_utils import view_points
  from pyquaternion import Quaternion

  calibration, camera, _ = front_camera
  rng = np.random.default_rng(0)
  points = np.concatenate([rng.uniform([3, -10, -1], [60, 10, 3], (50, 3)), [[-5.0, 0.0, 0.0]]])
  pixels, in_front = plots.project_to_image(points, calibration)
  in_camera = np.stack([Quaternion(camera["sensor2ego_rotation"]).inverse.rotate(p - camera["sensor2ego_translation"])
                        for p in points], 1)  # [3, n]
  expected = view_points(in_camera, np.asarray(camera["cam_intrinsic"]), normalize=True)[:2].T
  assert in_front[:-1].all() and not in_front[-1]  # the point behind the car is flagged
  np.testing.assert_allclose(pixels[:-1], expected[:-1], rtol=1e-9, atol=1e-6)


def test_camera_plot_draws_the_projected_waypoints(front_camera, tmp_path):
  calibration, _, future = front_camera
  image = np.zeros((450, 800, 3), np.uint8)  # half-resolution image: scale the intrinsics with it
  half = plots.CameraCalibration(intrinsic=np.diag([0.5, 0.5, 1.0]) @ calibration.intrinsic,
                                 rotation=calibration.rotation, translation=calibration.translation)
  path = tmp_path / "plan" / "front.png"
  drawn = plots.save_camera_plot(path, image, half, predicted=future + [0.0, 1.0], ground_truth=future)
  saved = np.asarray(Image.open(path).convert("RGB"))
  assert saved.shape == (450, 800, 3)
  assert len(drawn["predicted"]) >= 3 and len(drawn["ground_truth"]) >= 3
  red = np.array([0xe6, 0x19, 0x4b])
  for u, v in drawn["predicted"][1:]:  # each predicted waypoint's marker is where the projection put it
    assert np.abs(saved[int(round(v)), int(round(u))].astype(int) - red).max() < 40
  assert sorted(p.name for p in path.parent.iterdir()) == ["front.png"]  # no temp file left behind


def test_bev_plot_writes_a_png(tmp_path):
  boxes = np.array([[10.0, 3.0, 4.5, 1.9, 0.1], [20.0, -3.5, 4.0, 1.8, np.pi]])
  predicted = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], -1)
  path = tmp_path / "bev.png"
  plots.save_bev_plot(path, predicted, ground_truth=predicted + [0.0, 0.5], past=-predicted[:4][::-1],
                      agent_boxes=boxes, title="token")
  with Image.open(path) as picture:
    assert picture.size == (600, 600)
    pixels = np.asarray(picture.convert("RGB")).reshape(-1, 3).astype(int)
  for color in ("#e6194b", "#3cb44b", "#4363d8"):  # prediction, GT and past lines are all there
    rgb = np.array([int(color[i:i + 2], 16) for i in (1, 3, 5)])
    assert (np.abs(pixels - rgb).max(1) < 30).sum() > 50, color
