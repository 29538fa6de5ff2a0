"""Extraction on real nuScenes poses: the v1.0-mini val keyframes of ../shared/data/fastbev21 written out in nuScenes
format (81 keyframes, scene-0103 and scene-0916), and LightEMMA's gt_positions convention (x forward, y left)."""

import json

import numpy as np
import pytest
from pyquaternion import Quaternion

from mvlad_jax.data import nuscenes as nus
from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.store import Store
from mvlad_jax.fileio import load_untrusted_pickle
from tests.helpers.nuscenes import Agent, Keyframe, Scene, rotation_matrix, write_nuscenes

CATEGORY = {"car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid", "trailer": "vehicle.trailer",
            "construction_vehicle": "vehicle.construction", "motorcycle": "vehicle.motorcycle",
            "bicycle": "vehicle.bicycle", "pedestrian": "human.pedestrian.adult",
            "traffic_cone": "movable_object.trafficcone", "barrier": "movable_object.barrier"}


def _mini_val_scenes(shared_data):
  infos = load_untrusted_pickle(shared_data / "fastbev21/data/nuscenes/nuscenes_infos_val.pkl")["infos"]
  logs = {}
  for info in infos:
    logs.setdefault(info["lidar_path"].split("/")[-1].split("__")[0], []).append(info)
  scenes = []
  for frames in logs.values():
    frames.sort(key=lambda f: f["timestamp"])
    keyframes = []
    for f in frames:
      l2e_r, l2e_t = rotation_matrix(f["lidar2ego_rotation"]), np.array(f["lidar2ego_translation"])
      e2g_r, e2g_t = rotation_matrix(f["ego2global_rotation"]), np.array(f["ego2global_translation"])
      agents = []
      for box, name in zip(f["gt_boxes"], f["gt_names"]):
        if str(name) not in CATEGORY:
          continue
        center = e2g_r @ (l2e_r @ box[:3] + l2e_t) + e2g_t
        agents.append(Agent(CATEGORY[str(name)], center.tolist(), [float(box[3]), float(box[4]), float(box[5])], 0.0))
      keyframes.append(Keyframe(int(f["timestamp"]), list(f["ego2global_translation"]),
                                list(f["ego2global_rotation"]), agents))
    scenes.append(keyframes)
  # README: scene-0103 has 40 keyframes, scene-0916 41.
  return [Scene("scene-0103" if len(k) == 40 else "scene-0916", k) for k in scenes], infos


@pytest.fixture(scope="module")
def mini_val(shared_data, tmp_path_factory):
  scenes, infos = _mini_val_scenes(shared_data)
  root = write_nuscenes(tmp_path_factory.mktemp("mini"), "v1.0-mini", scenes, image_size=(8, 8))
  out = root / "prepared"
  summary = prepare(root, "v1.0-mini", "val", out, nus.ExtractOptions(check_images=True))
  records = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
  return summary, records, Store(out / "val.store"), infos


def test_real_poses_extract_like_independent_math(mini_val):
  summary, records, store, infos = mini_val
  assert summary["keyframes"] == 81 and summary["scenes"] == 2 and not summary["skips"]
  assert summary["full_future"] == 81 - 2 * 6  # the last six keyframes of each scene lack part of the 3 s future
  by_time = {int(i["timestamp"]): i for i in infos}
  for scene in ("scene-0103", "scene-0916"):
    rows = [r for r in records if r["scene_name"] == scene]
    frames = [by_time[r["timestamp"]] for r in rows]
    for i, (row, frame) in enumerate(zip(rows, frames)):
      r0, t0 = rotation_matrix(frame["ego2global_rotation"]), np.array(frame["ego2global_translation"])
      want = [(r0.T @ (np.array(f["ego2global_translation"]) - t0))[:2] for f in frames[i + 1:i + 7]]
      np.testing.assert_allclose(np.array(row["future_waypoints"])[:len(want)], np.array(want).reshape(-1, 2),
                                 atol=1e-4)
      assert sum(row["future_valid"]) == len(want)


def test_real_boxes_land_where_lidar_calibration_puts_them(mini_val):
  _, records, store, infos = mini_val
  by_time = {int(i["timestamp"]): i for i in infos}
  for row in (0, 40, 60):
    frame = by_time[records[row]["timestamp"]]
    l2e_r, l2e_t = rotation_matrix(frame["lidar2ego_rotation"]), np.array(frame["lidar2ego_translation"])
    keep = [n for n, name in enumerate(frame["gt_names"]) if CATEGORY.get(str(name), "").startswith(("vehicle.",
                                                                                                   "human."))]
    centers = np.array([(l2e_r @ frame["gt_boxes"][n][:3] + l2e_t)[:2] for n in keep])
    centers = centers[(np.abs(centers) <= 50).all(axis=1)]
    got = store[row]["boxes"][0][store[row]["box_valid"][0]][:, :2]
    assert len(got) == len(centers) > 0
    for center in centers:  # every expected box is present (order is by distance)
      assert np.min(np.linalg.norm(got - center, axis=1)) < 1e-3


def test_real_trajectories_follow_the_lightemma_convention(mini_val, shared_data):
  _, records, _, _ = mini_val
  full = [r for r in records if min(r["future_valid"])]
  future = np.array([r["future_waypoints"] for r in full])
  speed = np.array([r["ego_speed"] for r in full])
  lightemma = []
  for path in sorted((shared_data / "LightEMMA/results/gpt-4o/output").glob("scene-*.json"))[:40]:
    lightemma += [f["ego_info"]["gt_positions"] for f in json.loads(path.read_text())["frames"]]
  lightemma = np.array([g for g in lightemma if len(g) == 6])
  # Both: x forward (the car rarely ends up behind itself), lateral offsets much smaller than forward ones.
  for trajectories in (future, lightemma):
    assert np.mean(trajectories[:, -1, 0] > -0.5) > 0.95
    assert np.median(np.abs(trajectories[:, -1, 1])) < 0.5 * np.median(np.abs(trajectories[:, -1, 0]))
  moving = speed > 2.0
  step_speed = np.linalg.norm(future[moving, 0], axis=-1) / 0.5
  assert abs(np.median(step_speed / speed[moving]) - 1.0) < 0.15


def test_global_to_ego_reproduces_lightemma_gt_positions(shared_data):
  frames = json.loads((shared_data / "LightEMMA/results/gpt-4o/output/scene-0077.json").read_text())["frames"]
  for i in range(0, len(frames) - 6, 5):
    ego = frames[i]["ego_info"]
    rotation = Quaternion(axis=[0, 0, 1], angle=ego["heading"])
    points = np.array([f["ego_info"]["position"] + [0.0] for f in frames[i + 1:i + 7]])
    local = nus.global_to_ego(points, np.array(ego["position"] + [0.0]), rotation)[:, :2]
    np.testing.assert_allclose(local, ego["gt_positions"], atol=1e-6)
