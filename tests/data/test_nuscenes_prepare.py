"""`mvlad data prepare` on a hand-written nuScenes-format dataset, checked against raw-pose math done here in numpy."""

import json

import numpy as np
import pytest

from mvlad_jax import cli
from mvlad_jax.data.store import Store
from tests.helpers.nuscenes import CAMERAS, driving_scene, raw_lidar_poses, write_nuscenes

VERSION = "v1.0-fixture"
SPLITS = {"train": ["scene-0001", "scene-0003"], "val": ["scene-0002"]}


def _scenes():
  return [driving_scene("scene-0001", 10, 1_000_000, speed=5.0, yaw_rate=0.25),  # left arc
          driving_scene("scene-0002", 9, 50_000_000, speed=6.0, yaw_rate=-0.3, yaw0=-2.0, origin=(-40.0, 7.0)),
          driving_scene("scene-0003", 4, 90_000_000, speed=1.0, yaw_rate=0.0)]  # shorter than the 6-step horizon


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = write_nuscenes(tmp_path_factory.mktemp("nus"), VERSION, _scenes(), SPLITS)
  samples = json.loads((root / VERSION / "sample.json").read_text())
  nux = {s["token"]: {"narration": f"the ego drives {n}", "reasoning": "the road is clear"}
         for n, s in enumerate(samples[:12])}
  nux["not-a-sample-token"] = {"narration": "x", "reasoning": "y"}
  (root / "Nu_X_train.json").write_text(json.dumps(nux))
  questions = [{"question": "Are there any cars?", "answer": "Yes", "sample_token": s["token"], "num_hop": 0,
                "template_type": "exist"} for s in samples[:5]]
  questions.append({"question": "How many?", "answer": "2", "sample_token": "missing", "num_hop": 1,
                    "template_type": "count"})
  (root / "NuScenes_train_questions.json").write_text(json.dumps({"questions": questions}))
  out = root / "prepared"
  for split in ("train", "val"):
    args = ["data", "prepare", "--nuscenes-root", str(root), "--version", VERSION, "--split", split, "--out", str(out)]
    if split == "train":
      args += ["--nux-dir", str(root), "--qa-dir", str(root)]
    assert cli.main(args) == 0
  return root, out


def test_trajectories_match_independent_pose_math(dataset):
  root, out = dataset
  raw = raw_lidar_poses(root, VERSION)
  for split in ("train", "val"):
    records = [json.loads(line) for line in (out / f"{split}.jsonl").read_text().splitlines()]
    store = Store(out / f"{split}.store")
    assert [r["scene_name"] for r in records] == [s for s in SPLITS[split] for _ in raw[s]]
    for row, record in enumerate(records):
      poses = raw[record["scene_name"]]
      i = record["index_in_scene"]
      token, t0, r0 = poses[i]
      assert record["sample_token"] == token
      want = np.zeros((6, 2))
      valid = np.zeros(6, int)
      for k in range(6):
        if i + 1 + k < len(poses):
          want[k] = (r0.T @ (poses[i + 1 + k][1] - t0))[:2]
          valid[k] = 1
      np.testing.assert_allclose(record["future_waypoints"], want, atol=1e-4)
      np.testing.assert_allclose(store[row]["future_waypoints"], want, atol=1e-4)
      assert record["future_valid"] == valid.tolist()
      past_want = [(r0.T @ (poses[i - k][1] - t0))[:2] if i - k >= 0 else (0, 0) for k in range(4, 0, -1)]
      np.testing.assert_allclose(record["past_waypoints"], past_want, atol=1e-4)
      assert record["past_valid"] == [int(i - k >= 0) for k in range(4, 0, -1)]
      last = want[valid.astype(bool)][-1, 1] if valid.any() else 0.0
      assert record["command"] == (0 if last >= 2 else 1 if last <= -2 else 2)
      assert set(record["cameras"]) == set(CAMERAS) and all((root / p).is_file() for p in record["cameras"].values())
      if i >= 1:  # backward difference of the raw positions over the keyframe interval
        speed = np.linalg.norm((poses[i][1] - poses[i - 1][1])[:2]) / 0.5
        assert record["ego_speed"] == pytest.approx(speed, abs=1e-3)


def test_driving_convention_x_forward_y_left(dataset):
  _, out = dataset
  records = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
  left_arc = [r for r in records if r["scene_name"] == "scene-0001" and min(r["future_valid"])]
  assert all(r["future_waypoints"][0][0] > 2.0 for r in left_arc)  # ~5 m/s forward for 0.5 s
  assert all(r["future_waypoints"][-1][1] > 2.0 for r in left_arc)  # turning left: positive y
  assert all(r["command_name"] == "left" for r in left_arc)
  val = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
  assert any(r["command_name"] == "right" for r in val)


def test_boxes_are_other_agents_in_current_ego_frame(dataset):
  root, out = dataset
  store = Store(out / "train.store")
  row = store[0]
  assert row["boxes"].shape == (7, 64, 5) and row["box_valid"].shape == (7, 64)
  # Step 0: the pedestrian (6 m ahead, 5 m left: nearest) then the car 12 m ahead; the cone is ignored.
  assert row["box_valid"][0].sum() == 2
  np.testing.assert_allclose(row["boxes"][0, 0, :2], [6.0, 5.0], atol=0.05)  # small pitch/roll tilt
  np.testing.assert_allclose(row["boxes"][0, 1, :2], [12.0, 0.0], atol=0.05)
  np.testing.assert_allclose(row["boxes"][0, 1, 2:4], [1.9, 4.5])
  assert row["boxes"][0, 1, 4] == pytest.approx(0.1, abs=0.01)
  assert list(row["box_class"][0, :2]) == [1, 0]
  # At later steps the agents move with the ego, so the car is ~12 m ahead of where the ego will be.
  assert row["box_valid"][6].sum() == 2
  assert row["boxes"][6, 1, 0] > row["boxes"][0, 1, 0] + 10
  last = store[len(store) - 1]  # the short scene's last keyframe: no future at all
  assert not last["box_valid"][1:].any() and last["future_valid"].sum() == 0


def test_nux_and_qa_joined_and_unmatched_counted(dataset):
  _, out = dataset
  summary = json.loads((out / "train.summary.json").read_text())
  assert summary["keyframes"] == 14 and summary["full_future"] == 4
  assert summary["notes"]["scenes_shorter_than_horizon"] == 1
  # No CAN bus in this dataset; fewer than 4 past poses: scene-0001's first 4 keyframes and all 4 of scene-0003.
  assert summary["ego_incomplete"] == {"no_can_bus": 14, "no_ego_state": 0, "no_acceleration": 0, "short_past": 8}
  # The first 12 sample rows are scene-0001's 10 and 2 of scene-0002 (val); train matches 10 of 13 entries.
  assert summary["nux"] == {"file": summary["nux"]["file"], "entries": 13, "matched": 10, "unmatched_entries": 3,
                            "keyframes_without_nux": 4}
  assert summary["qa"]["matched"] == 5 and summary["qa"]["unmatched_questions"] == 1
  records = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
  assert records[3]["narration"] == "the ego drives 3" and records[3]["has_nux"]
  qa_rows = [json.loads(line) for line in (out / "train.qa.jsonl").read_text().splitlines()]
  assert [records[q["keyframe_row"]]["sample_token"] for q in qa_rows] == [q["sample_token"] for q in qa_rows]
  qa_store = Store(out / "train.qa.store")
  assert len(qa_store) == 5 and qa_store[0]["answer"] == "Yes" and int(qa_store[0]["keyframe_row"]) == 0


def test_can_bus_pose_messages_give_the_ego_state(tmp_path):
  from mvlad_jax.data.prepare import format_summary, prepare

  root = write_nuscenes(tmp_path / "nus", VERSION, [driving_scene("scene-0001", 5, 1_000_000, 4.0, 0.1),
                                                    driving_scene("scene-0002", 5, 9_000_000, 4.0, 0.1)],
                        {"train": ["scene-0001", "scene-0002"]})
  (root / "can_bus").mkdir()
  # 10 Hz pose messages for scene-0001 only; each keyframe must read the last one at or before its timestamp.
  messages = [{"utime": 1_000_000 + 100_000 * k - 1, "vel": [3.0 + 0.1 * k, 0.4, 0.0], "accel": [0.01 * k, 0.0, 9.8],
               "rotation_rate": [0.0, 0.0, 0.001 * k], "pos": [0, 0, 0], "orientation": [1, 0, 0, 0]}
              for k in range(30)]
  (root / "can_bus" / "scene-0001_pose.json").write_text(json.dumps(messages))
  summary = prepare(root, VERSION, "train", tmp_path / "out")
  records = [json.loads(line) for line in (tmp_path / "out" / "train.jsonl").read_text().splitlines()]
  for record in records[:5]:
    k = (record["timestamp"] - 1_000_000) // 100_000  # the message 1 us before the keyframe
    assert record["ego_state_source"] == "can_bus"
    assert record["ego_speed"] == pytest.approx(np.hypot(3.0 + 0.1 * k, 0.4), abs=1e-4)
    assert record["ego_acceleration"] == pytest.approx(0.01 * k, abs=1e-4)
    assert record["ego_yaw_rate"] == pytest.approx(0.001 * k, abs=1e-5)
  assert [r["ego_state_source"] for r in records[5:]] == ["ego_pose_forward"] * 2 + ["ego_pose"] * 3
  # The summary counts the incomplete ego states: scene-0002 has no CAN bus (5 keyframes); the first 4 keyframes
  # of each scene have fewer than 4 past poses.
  assert summary["ego_incomplete"] == {"no_can_bus": 5, "no_ego_state": 0, "no_acceleration": 0, "short_past": 8}
  written = json.loads((tmp_path / "out" / "train.summary.json").read_text())
  assert written["ego_incomplete"] == summary["ego_incomplete"]
  assert "incomplete ego state: no_can_bus 5, short_past 8" in format_summary(summary)


def test_unknown_ego_state_is_nan_and_masked_never_zero(tmp_path):
  """No CAN bus: a one-keyframe scene has no ego state at all, a two-keyframe scene no acceleration. They are unknown
  (NaN in the store, null in the index), not zeros that read as standing still; every consumer masks them."""
  from mvlad_jax.data.prepare import format_summary, prepare
  from mvlad_jax.data.sequences import ego_vector, instruction_text
  from mvlad_jax.drive import loop

  root = write_nuscenes(tmp_path / "nus", VERSION, [driving_scene("scene-0001", 1, 1_000_000, 4.0, 0.1),
                                                    driving_scene("scene-0002", 2, 9_000_000, 4.0, 0.1)],
                        {"train": ["scene-0001", "scene-0002"]})
  summary = prepare(root, VERSION, "train", tmp_path / "out")
  records = [json.loads(line) for line in (tmp_path / "out" / "train.jsonl").read_text().splitlines()]
  state = Store(tmp_path / "out" / "train.store").column("ego_state")
  assert [r["ego_state_source"] for r in records] == ["unavailable", "ego_pose_forward", "ego_pose_forward"]
  assert [records[0][k] for k in ("ego_speed", "ego_acceleration", "ego_yaw_rate")] == [None, None, None]
  assert [r["ego_acceleration"] for r in records[1:]] == [None, None]
  assert np.isnan(state[0]).all() and np.isnan(state[1:, 1]).all()
  speed = np.hypot(*np.subtract(*[root_pose[1][:2] for root_pose in raw_lidar_poses(root, VERSION)["scene-0002"]]))
  np.testing.assert_allclose(state[1:, 0], speed / 0.5, rtol=1e-4)  # the speed is known from the two poses
  assert summary["ego_incomplete"] == {"no_can_bus": 3, "no_ego_state": 1, "no_acceleration": 3, "short_past": 3}
  assert "no_acceleration 3" in format_summary(summary)
  past, valid = np.zeros((4, 2), np.float32), np.zeros(4, np.int32)
  for row in state:  # the consumers: ego encoder input, instruction text (text / digits), the closed loop's CV
    features, mask = ego_vector(2, row, past, valid)
    assert np.isfinite(features).all() and mask[:3].tolist() == np.isfinite(row).astype(np.float32).tolist()
    text = instruction_text(2, *(float(v) for v in row), past, valid)
    assert "nan" not in text.lower() and ("Acceleration: unknown" in text)
  xy, yaw = np.array([[0.0, 0.0], [2.0, 0.0]]), np.zeros(2)  # the closed loop's ego state and CV planner
  alone, second = loop.ego_state(xy[:1], yaw[:1], 4, xy[:1], yaw[:1]), loop.ego_state(xy, yaw, 4)
  assert np.isnan([alone.speed, alone.acceleration, alone.yaw_rate]).all() and np.isnan(second.acceleration)
  assert second.speed == pytest.approx(4.0)
  obs = loop.Observation(images=[None, None], ego=[alone, second], command=[2, 2], rng_index=0, xy=xy, yaw=yaw)
  plans = loop.constant_velocity_plans(obs, 6)
  assert np.isfinite(plans).all() and not plans[0].any() and plans[1, 0].tolist() == pytest.approx([2.0, 0.0])
