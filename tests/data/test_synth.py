"""The synthetic world, checked through the official nuscenes-devkit (tables, links, geometry, lidar), the data
engineer's `prepare`, and an independent reading of the poses (pyquaternion) for the causal structure we promise:
every reaction of the ego comes after its cause is visible in CAM_FRONT."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pyquaternion import Quaternion

from mvlad_jax.cli import main as cli_main
from mvlad_jax.data.synth import TABLES, synthesize

THEMES = ("light/turns_red", "lead", "pedestrian", "lane_change")
NUM_KEYFRAMES = 40


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
  return synthesize(tmp_path_factory.mktemp("synth") / "world", 4, seed=3, num_keyframes=NUM_KEYFRAMES, themes=THEMES)


@pytest.fixture(scope="module")
def nusc(world):
  from nuscenes.nuscenes import NuScenes
  return NuScenes(version="v1.0-synth", dataroot=str(world), verbose=False)


def _pose(nusc, sample_data_token: str) -> tuple[np.ndarray, Quaternion]:
  pose = nusc.get("ego_pose", nusc.get("sample_data", sample_data_token)["ego_pose_token"])
  return np.array(pose["translation"]), Quaternion(pose["rotation"])


def _scene_samples(nusc, scene: dict) -> list[dict]:
  samples, token = [], scene["first_sample_token"]
  while token:
    samples.append(nusc.get("sample", token))
    token = samples[-1]["next"]
  return samples


def test_devkit_loads_linked_tables(nusc, world):
  assert len(nusc.scene) == 4 and len(nusc.sample) == 4 * NUM_KEYFRAMES
  for scene in nusc.scene:
    samples = _scene_samples(nusc, scene)
    assert len(samples) == scene["nbr_samples"] == NUM_KEYFRAMES
    assert samples[-1]["token"] == scene["last_sample_token"] and samples[0]["prev"] == ""
    assert all(b["prev"] == a["token"] for a, b in zip(samples, samples[1:]))
    assert np.all(np.diff([s["timestamp"] for s in samples]) == 500_000)  # 2 Hz keyframes
    for s in samples:
      assert sorted(s["data"]) == sorted(["LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK",
                                          "CAM_BACK_LEFT", "CAM_BACK_RIGHT"])
      for channel, token in s["data"].items():
        data = nusc.get("sample_data", token)
        assert data["timestamp"] == s["timestamp"] and data["is_key_frame"]
        if data["next"]:  # the channel's own chain follows the samples
          assert nusc.get("sample_data", data["next"])["sample_token"] == s["next"]
  for instance in nusc.instance:
    chain, token = [], instance["first_annotation_token"]
    while token:
      chain.append(nusc.get("sample_annotation", token))
      token = chain[-1]["next"]
    assert len(chain) == instance["nbr_annotations"] and chain[-1]["token"] == instance["last_annotation_token"]
    assert len({a["instance_token"] for a in chain}) == 1
    assert all(a["num_lidar_pts"] > 0 for a in chain)
    assert np.all(np.diff([nusc.get("sample", a["sample_token"])["timestamp"] for a in chain]) > 0)
  assert {a["category_name"] for a in nusc.sample_annotation} <= {
      "vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult"}
  assert (world / nusc.map[0]["filename"]).is_file()
  assert nusc.map[0]["mask"].mask().max() == 255  # the drivable surface is drawn


def test_ego_poses_are_physical(nusc):
  """One pose per keyframe shared by all sensors; speed, acceleration and heading consistent with the motion."""
  speeds = []
  for scene in nusc.scene:
    samples = _scene_samples(nusc, scene)
    poses = []
    for s in samples:
      xyz = [tuple(_pose(nusc, t)[0]) for t in s["data"].values()]
      assert len(set(xyz)) == 1
      poses.append(_pose(nusc, s["data"]["LIDAR_TOP"]))
    xy = np.array([p[0][:2] for p in poses])
    step = np.diff(xy, axis=0)
    speed = np.linalg.norm(step, axis=1) / 0.5
    speeds.append(speed)
    assert speed.max() < 16.0 and np.abs(np.diff(speed)).max() / 0.5 < 6.0
    yaw = np.array([p[1].yaw_pitch_roll[0] for p in poses])
    moving = speed > 2.0
    heading = np.arctan2(step[:, 1], step[:, 0])
    mid_yaw = yaw[:-1] + 0.5 * np.angle(np.exp(1j * (yaw[1:] - yaw[:-1])))
    assert np.abs(np.angle(np.exp(1j * (heading - mid_yaw))))[moving].max() < np.radians(5)
  assert 2.0 < np.median(np.concatenate(speeds)) < 12.0


def test_images_and_calibration(nusc, world):
  spread = []
  for s in nusc.sample[::13]:
    for channel, token in s["data"].items():
      data = nusc.get("sample_data", token)
      if channel == "LIDAR_TOP":
        continue
      with Image.open(world / data["filename"]) as image:
        assert image.format == "JPEG" and image.size == (data["width"], data["height"]) == (200, 113)
        pixels = np.asarray(image.convert("RGB"))
      spread.append(pixels.std())
      intrinsic = np.array(nusc.get("calibrated_sensor", data["calibrated_sensor_token"])["camera_intrinsic"])
      assert intrinsic[2, 2] == 1 and 0 < intrinsic[0, 2] < 200 and 0 < intrinsic[1, 2] < 113
  # Not blank frames (a truck passing right beside a side camera can fill one legitimately).
  assert np.mean(np.array(spread) > 10) > 0.9


def test_rig_matches_real_nuscenes_calibration(nusc, shared_data):
  """Our typed-in nominal rig agrees with a real nuScenes calibration (mini val, via fastbev21's info file)."""
  from mvlad_jax.fileio import load_untrusted_pickle
  info = load_untrusted_pickle(shared_data / "fastbev21/data/nuscenes/nuscenes_infos_val.pkl")["infos"][0]
  sample = nusc.sample[0]
  for channel, real in info["cams"].items():
    calib = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"][channel])["calibrated_sensor_token"])
    assert np.allclose(calib["translation"], real["sensor2ego_translation"], atol=0.08)
    angle = (Quaternion(calib["rotation"]).inverse * Quaternion(real["sensor2ego_rotation"])).degrees
    assert abs(angle) < 3.0, channel
    focal_scaled = np.array(calib["camera_intrinsic"])[0, 0] / 0.125
    assert abs(focal_scaled / np.asarray(real["cam_intrinsic"])[0, 0] - 1) < 0.05


def test_lidar_points_match_num_lidar_pts(nusc):
  from nuscenes.utils.data_classes import LidarPointCloud
  from nuscenes.utils.geometry_utils import points_in_box
  for s in nusc.sample[5::37]:
    path, boxes, _ = nusc.get_sample_data(s["data"]["LIDAR_TOP"])
    cloud = LidarPointCloud.from_file(path)
    assert cloud.points.shape[0] == 4 and cloud.points.shape[1] >= 256
    for box in boxes:
      expected = nusc.get("sample_annotation", box.token)["num_lidar_pts"]
      assert points_in_box(box, cloud.points[:3]).sum() == expected


def test_splits_disjoint_and_complete(world, nusc):
  splits = json.loads((world / "v1.0-synth" / "splits.json").read_text())
  assert set(splits) == {"train", "val"} and not set(splits["train"]) & set(splits["val"])
  assert sorted(splits["train"] + splits["val"]) == sorted(s["name"] for s in nusc.scene) and splits["val"]
  nux_val = json.loads((world / "Nu_X_val.json").read_text())
  val_samples = {s["token"] for scene in nusc.scene if scene["name"] in splits["val"]
                 for s in _scene_samples(nusc, scene)}
  assert set(nux_val) == val_samples


def test_deterministic_for_a_seed(tmp_path):
  a = synthesize(tmp_path / "a", 2, seed=11, num_keyframes=6)
  b = synthesize(tmp_path / "b", 2, seed=11, num_keyframes=6)
  c = synthesize(tmp_path / "c", 2, seed=12, num_keyframes=6)
  files = [f"v1.0-synth/{t}.json" for t in TABLES] + ["v1.0-synth/splits.json", "Nu_X_train.json",
                                                       "NuScenes_train_questions.json"]
  for name in files:
    assert (a / name).read_bytes() == (b / name).read_bytes(), name
  assert (a / "v1.0-synth/ego_pose.json").read_bytes() != (c / "v1.0-synth/ego_pose.json").read_bytes()
  images = sorted(p.relative_to(a) for p in (a / "samples").rglob("*.jpg"))
  assert len(images) == 2 * 6 * 6
  assert all((a / p).read_bytes() == (b / p).read_bytes() for p in images[::7])


def _visible_in_front_camera(nusc, sample, point) -> bool:
  from nuscenes.utils.geometry_utils import view_points
  data = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
  calib = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
  translation, rotation = _pose(nusc, data["token"])
  p = rotation.inverse.rotate(np.asarray(point) - translation)
  p = Quaternion(calib["rotation"]).inverse.rotate(p - np.asarray(calib["translation"]))
  if p[2] < 1.0:
    return False
  u, v, _ = view_points(p[:, None], np.array(calib["camera_intrinsic"]), normalize=True)[:, 0]
  return 0 <= u < data["width"] and 0 <= v < data["height"]


def test_reactions_come_after_causes_visible_in_front_camera(nusc, world):
  facts = json.loads((world / "v1.0-synth" / "synth_facts.json").read_text())
  kinds = set()
  for scene_facts in facts["scenes"]:
    scene = next(s for s in nusc.scene if s["token"] == scene_facts["token"])
    samples = _scene_samples(nusc, scene)
    t0 = samples[0]["timestamp"]
    times = np.array([(s["timestamp"] - t0) / 1e6 for s in samples])
    xy = np.array([_pose(nusc, s["data"]["LIDAR_TOP"])[0][:2] for s in samples])
    speed = np.concatenate([[np.nan], np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.5])
    for event in scene_facts["events"]:
      if event["reaction_time"] is None:
        continue
      kinds.add(event["kind"])
      # Perceived causes act only after the driver's reaction delay; static ones (a slow zone's gate, a blocked lane
      # seen from far) are anticipated but never before they are in view.
      perceived = event["kind"] in ("light_red", "light_green", "lead_brake", "pedestrian_crossing")
      delay = scene_facts["reaction_delay"] if perceived else 0.0
      assert event["reaction_time"] >= event["cause_time"] + delay - 1e-6, event
      k = int(np.searchsorted(times, event["cause_time"] - 1e-9))  # first keyframe showing the cause
      assert times[k] <= event["reaction_time"] + 0.5
      assert _visible_in_front_camera(nusc, samples[k], event["object_position"]), event
      if event["kind"] in ("light_red", "pedestrian_crossing", "lead_brake"):
        # Steady before the cause (history gives no hint), clearly slower within 6 s of it.
        before = speed[max(1, k - 3):k + 1]
        assert np.ptp(before) < 0.8, (event, before)
        later = speed[k + 1:k + 13]
        assert later.min() < speed[k] - 1.0, (event, speed[k], later)
  assert {"light_red", "lead_brake", "pedestrian_crossing", "blocked_lane"} <= kinds


def test_text_is_consistent_with_motion_and_annotations(nusc, world):
  nux = {**json.loads((world / "Nu_X_train.json").read_text()), **json.loads((world / "Nu_X_val.json").read_text())}
  assert len(nux) == len(nusc.sample)
  for scene in nusc.scene:
    samples = _scene_samples(nusc, scene)
    xy = np.array([_pose(nusc, s["data"]["LIDAR_TOP"])[0][:2] for s in samples])
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.5
    for k, s in enumerate(samples[1:-7], start=1):
      narration = nux[s["token"]]["narration"]
      future = speed[k:k + 6]
      if "slows down to a stop" in narration:
        assert future.min() < 1.0
      if "keeps a steady speed" in narration:
        assert np.ptp(np.concatenate([[speed[k - 1]], future])) < 2.5
      if "remains stationary" in narration:
        assert future.max() < 1.0
  questions = json.loads((world / "NuScenes_train_questions.json").read_text())["questions"]
  short = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus",
           "human.pedestrian.adult": "pedestrian"}
  checked = 0
  for q in questions:
    words = q["question"].split()
    if q["template_type"] == "count" and q["num_hop"] == 0:
      category = {"cars": "car", "trucks": "truck", "buses": "bus", "pedestrians": "pedestrian"}[words[2]]
      anns = [nusc.get("sample_annotation", t) for t in nusc.get("sample", q["sample_token"])["anns"]]
      assert q["answer"] == str(min(10, sum(short[a["category_name"]] == category for a in anns)))
      checked += 1
  assert checked > 10
  vocabulary = set(json.loads((world / "answer_dict.json").read_text()))
  assert {q["answer"] for q in questions} <= vocabulary and {q["template_type"] for q in questions} == {
      "exist", "count", "object", "status", "comparison"}
  assert {q["num_hop"] for q in questions} == {0, 1}


def test_prepare_reads_world_unchanged(world, nusc, tmp_path):
  from mvlad_jax.data.prepare import prepare
  splits = json.loads((world / "v1.0-synth" / "splits.json").read_text())
  prepare(str(world), "v1.0-synth", "train", str(tmp_path / "prepared"), nux_dir=str(world), qa_dir=str(world))
  records = [json.loads(line) for line in (tmp_path / "prepared" / "train.jsonl").read_text().splitlines()]
  assert len(records) == NUM_KEYFRAMES * len(splits["train"])
  assert {r["scene_name"] for r in records} == set(splits["train"])
  record = next(r for r in records if r["index_in_scene"] == 10)
  sample = nusc.get("sample", record["sample_token"])
  here_t, here_q = _pose(nusc, sample["data"]["LIDAR_TOP"])
  token = sample["token"]
  for step in range(6):  # future waypoints = later ego poses in the current ego frame, x forward, y left
    token = nusc.get("sample", token)["next"]
    later = here_q.inverse.rotate(_pose(nusc, nusc.get("sample", token)["data"]["LIDAR_TOP"])[0] - here_t)
    assert np.allclose(record["future_waypoints"][step], later[:2], atol=1e-3)
  assert all(r["has_nux"] for r in records)


def test_cli_synth_and_bad_input(tmp_path, capsys):
  assert cli_main(["data", "synth", "--out", str(tmp_path / "w"), "--scenes", "2", "--seed", "1", "--keyframes",
                   "4", "--themes", "turn/left,curve"]) == 0
  assert "2 scenes x 4 keyframes" in capsys.readouterr().out
  facts = json.loads((tmp_path / "w" / "v1.0-synth" / "synth_facts.json").read_text())
  assert [(s["theme"], s["variant"]) for s in facts["scenes"]] == [("turn", "left"), ("curve", "curve")]
  # Re-synthesising over an earlier world is allowed; over anything else it is refused, and nothing is touched.
  assert cli_main(["data", "synth", "--out", str(tmp_path / "w"), "--scenes", "1", "--keyframes", "3"]) == 0
  (tmp_path / "other").mkdir()
  (tmp_path / "other" / "keep.txt").write_text("mine")
  assert cli_main(["data", "synth", "--out", str(tmp_path / "other"), "--scenes", "1"]) == 2
  assert (tmp_path / "other" / "keep.txt").read_text() == "mine"
  assert cli_main(["data", "synth", "--out", str(tmp_path / "x"), "--scenes", "0"]) == 2
  assert cli_main(["data", "synth", "--out", str(tmp_path / "x"), "--scenes", "1", "--themes", "rain"]) == 2
  assert "unknown synth theme 'rain'" in capsys.readouterr().err


# sha256 of every file but the JPEGs (their bytes depend on the Pillow build) of synthesize(ROOT, 3, 5, **PINNED),
# computed with the generator of main at 03e37b2, and again when route.json was added (generator 2; every other file
# kept its bytes: the digest without route.json is still f3128174...). A change to the generator that changes this must bump
# GENERATOR_VERSION (caches are keyed on it) and the digest together.
PINNED = dict(num_keyframes=14, image_scale=0.05, val_fraction=0.34, themes=("curve", "lane_change", "curve"))
PINNED_DIGEST = "1e161c55a3c89108eba2a06476a5787960e0d1c4778d1619a5acb44a07a216bc"


def test_the_world_of_a_seed_is_pinned(tmp_path):
  import hashlib

  from mvlad_jax.data.synth import GENERATOR_VERSION
  root = synthesize(tmp_path / "world", 3, 5, **PINNED)
  h = hashlib.sha256()
  for path in sorted(root.rglob("*")):
    if path.is_file() and path.suffix != ".jpg":
      h.update(str(path.relative_to(root)).encode())
      h.update(path.read_bytes())
  assert (GENERATOR_VERSION, h.hexdigest()) == (2, PINNED_DIGEST)
