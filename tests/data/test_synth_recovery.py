"""The synthetic world's opt-in recovery samples (synthesize(recovery=N), data.synth_recovery; issue 17): off, the
world is byte-identical to the generator's before the option; on, train-only keyframes seen from an off-line ego whose
future returns to the expert's line, read by `mvlad data prepare` like any other keyframe."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from mvlad_jax.data.synth import synthesize

ARGS = dict(num_keyframes=14, image_scale=0.05, val_fraction=0.34, themes=("curve", "lane_change", "curve"))
# sha256 of every file but the JPEGs (their bytes depend on the Pillow build) of synthesize(ROOT, 3, 5, **ARGS),
# computed with the generator of main at 03e37b2, before the option existed.
BEFORE_THE_OPTION = "f3128174ef82c78c8fa92a03458bf674c00aaf19e01d64520108648da53ae21a"


def _digest(root: Path) -> str:
  h = hashlib.sha256()
  for path in sorted(root.rglob("*")):
    if path.is_file() and path.suffix != ".jpg":
      h.update(str(path.relative_to(root)).encode())
      h.update(path.read_bytes())
  return h.hexdigest()


@pytest.fixture(scope="module")
def worlds(tmp_path_factory) -> tuple[Path, Path]:
  folder = tmp_path_factory.mktemp("recovery")
  return synthesize(folder / "off", 3, 5, **ARGS), synthesize(folder / "on", 3, 5, recovery=2, **ARGS)


def test_option_off_is_the_world_of_before(worlds):
  assert _digest(worlds[0]) == BEFORE_THE_OPTION


def _prepared(world: Path, split: str, out: Path) -> list[dict]:
  from mvlad_jax.data.prepare import prepare
  summary = prepare(str(world), "v1.0-synth", split, str(out), nux_dir=str(world), qa_dir=str(world))
  records = [json.loads(line) for line in (out / f"{split}.jsonl").read_text().splitlines()]
  return summary, records


def _pose(nusc, name: str, keyframe: int) -> tuple[np.ndarray, Quaternion]:
  scene = next(s for s in nusc.scene if s["name"] == name)
  token = scene["first_sample_token"]
  for _ in range(keyframe):
    token = nusc.get("sample", token)["next"]
  pose = nusc.get("ego_pose", nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])["ego_pose_token"])
  return np.array(pose["translation"]), Quaternion(pose["rotation"])


def test_recovery_samples_are_train_only_and_steer_back(worlds, tmp_path):
  from nuscenes.nuscenes import NuScenes
  off, on = worlds
  facts = json.loads((on / "v1.0-synth" / "synth_facts.json").read_text())
  splits = json.loads((on / "v1.0-synth" / "splits.json").read_text())
  clips = facts["recovery"]
  assert len(clips) >= 2 and "recovery" not in json.loads((off / "v1.0-synth" / "synth_facts.json").read_text())
  names = {c["name"] for c in clips}
  assert names <= set(splits["train"]) and not names & set(splits["val"])
  assert {c["source"] for c in clips} <= set(splits["train"])
  # Val is untouched: the same prepared rows, byte for byte, with and without the option.
  for world in worlds:
    _prepared(world, "val", tmp_path / world.name)
  assert (tmp_path / "off" / "val.jsonl").read_bytes() == (tmp_path / "on" / "val.jsonl").read_bytes()
  summary, records = _prepared(on, "train", tmp_path / "on")
  # One keyframe per clip has cameras; its 10 pose-only neighbours are counted, not silently dropped.
  assert summary["skips"] == {"missing_camera_channel": 10 * len(clips)}
  by_token = {r["sample_token"]: r for r in records}
  nusc = NuScenes(version="v1.0-synth", dataroot=str(on), verbose=False)
  for clip in clips:
    record = by_token[clip["sample_token"]]
    assert record["scene_name"] == clip["name"] and record["index_in_scene"] == 4 and record["has_nux"]
    assert min(record["future_valid"]) == 1 and min(record["past_valid"]) == 1
    k0 = clip["keyframe"]
    expert = next(r for r in records if r["scene_name"] == clip["source"] and r["index_in_scene"] == k0)
    here_t, here_q = _pose(nusc, clip["name"], 4)
    line_t, line_q = _pose(nusc, clip["source"], k0)
    # At k0: off the line by the drawn offset (expert frame, y left) and turned by about the drawn heading.
    lateral = line_q.inverse.rotate(here_t - line_t)
    assert abs(lateral[1] - clip["offset"]) < 1e-3 and abs(lateral[0]) < 1e-3 and abs(clip["offset"]) >= 0.5
    turn = np.degrees(np.angle(np.exp(1j * (here_q.yaw_pitch_roll[0] - line_q.yaw_pitch_roll[0]))))
    assert abs(turn - clip["heading"]) < 1.5 and 2.0 <= abs(clip["heading"]) <= 10.0
    # The future ends on the expert's line: from return_time (<= 3 s) on, the waypoints are the expert's poses.
    assert 2.0 <= clip["return_time"] <= 3.0
    for step in [s for s in (4, 5, 6) if s * 0.5 >= clip["return_time"]]:
      end_t, _ = _pose(nusc, clip["source"], k0 + step)
      assert np.allclose(here_q.inverse.rotate(end_t - here_t)[:2], record["future_waypoints"][step - 1], atol=2e-3)
    # The past is one drive: headings follow the poses' chords, and the ego state is the expert's speed.
    poses = [_pose(nusc, clip["name"], k) for k in range(11)]
    for (a_t, a_q), (b_t, b_q) in zip(poses, poses[1:]):
      chord = np.arctan2(*(b_t - a_t)[1::-1])
      middle = a_q.yaw_pitch_roll[0] + 0.5 * np.angle(np.exp(1j * (b_q.yaw_pitch_roll[0] - a_q.yaw_pitch_roll[0])))
      assert abs(np.degrees(np.angle(np.exp(1j * (chord - middle))))) < 2.0
    assert record["ego_speed"] == pytest.approx(expert["ego_speed"], rel=0.05)
    assert np.linalg.norm(np.subtract(record["past_waypoints"], expert["past_waypoints"]), axis=1).max() > 0.1


def test_setting_names_its_own_cache_folder():
  import dataclasses

  from mvlad_jax.config import Config
  from mvlad_jax.data.synth import synth_folder
  base = Config()
  on = dataclasses.replace(base, data=dataclasses.replace(base.data, synth_recovery=10))
  assert synth_folder(base).name.endswith("-gen1") and synth_folder(on).name.endswith("-gen1-recovery10")
