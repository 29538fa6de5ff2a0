"""Bad input to `mvlad data prepare`: one-line errors naming the file / split, or counted skips; never wrong samples."""

import json

import numpy as np
import pytest

from mvlad_jax import cli
from mvlad_jax.data.prepare import prepare
from mvlad_jax.errors import DataError
from tests.helpers.nuscenes import driving_scene, write_nuscenes

VERSION = "v1.0-bad"


@pytest.fixture()
def root(tmp_path):
  return write_nuscenes(tmp_path / "nus", VERSION, [driving_scene("scene-0001", 9, 1_000_000, 4.0, 0.1)],
                        {"train": ["scene-0001"]})


def _run(root, out, split="train"):
  return cli.main(["data", "prepare", "--nuscenes-root", str(root), "--version", VERSION, "--split", split,
                   "--out", str(out)])


def test_missing_table_is_a_one_line_error(root, tmp_path, capsys):
  (root / VERSION / "log.json").unlink()
  assert _run(root, tmp_path / "out") == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "log.json" in err and "missing" in err
  assert not (tmp_path / "out").exists()


def test_malformed_json_names_the_table(root, tmp_path):
  (root / VERSION / "sample_data.json").write_text('[{"token": ')
  with pytest.raises(DataError, match=r"sample_data\.json: malformed JSON"):
    prepare(root, VERSION, "train", tmp_path / "out")


def test_unknown_split_lists_known_ones(root, tmp_path):
  with pytest.raises(DataError, match=r"unknown split 'test'.*known in .*splits\.json: train"):
    prepare(root, VERSION, "test", tmp_path / "out")


def test_unofficial_version_without_splits_json(root, tmp_path):
  (root / VERSION / "splits.json").unlink()
  with pytest.raises(DataError, match="declares no splits"):
    prepare(root, VERSION, "train", tmp_path / "out")


def test_split_naming_absent_scene(root, tmp_path):
  (root / VERSION / "splits.json").write_text(json.dumps({"train": ["scene-0001", "scene-9999"]}))
  with pytest.raises(DataError, match="scene-9999"):
    prepare(root, VERSION, "train", tmp_path / "out")


def test_missing_image_is_a_counted_skip(root, tmp_path):
  samples = json.loads((root / VERSION / "sample_data.json").read_text())
  victim = next(d for d in samples if d["filename"].startswith("samples/CAM_BACK_LEFT/"))
  (root / victim["filename"]).unlink()
  summary = prepare(root, VERSION, "train", tmp_path / "out")
  assert summary["skips"] == {"missing_image_file": 1} and summary["keyframes"] == 8
  tokens = [json.loads(line)["sample_token"] for line in (tmp_path / "out" / "train.jsonl").read_text().splitlines()]
  assert victim["sample_token"] not in tokens


def test_nan_pose_is_skipped_and_cuts_neighbours_validity(root, tmp_path):
  tables = {n: json.loads((root / VERSION / f"{n}.json").read_text()) for n in ("sample", "sample_data", "ego_pose")}
  third = tables["sample"][3]["token"]
  lidar = next(d for d in tables["sample_data"] if d["sample_token"] == third and "LIDAR_TOP" in d["filename"])
  pose = next(p for p in tables["ego_pose"] if p["token"] == lidar["ego_pose_token"])
  pose["translation"][0] = float("nan")
  (root / VERSION / "ego_pose.json").write_text(json.dumps(tables["ego_pose"]))  # json writes NaN
  summary = prepare(root, VERSION, "train", tmp_path / "out")
  assert summary["skips"] == {"bad_or_missing_ego_pose": 1}
  records = {r["index_in_scene"]: r for r in map(json.loads, (tmp_path / "out" / "train.jsonl").read_text().splitlines())}
  assert 3 not in records
  assert records[1]["future_valid"] == [1, 0, 0, 0, 0, 0]  # steps at and beyond the bad pose are not valid
  assert records[5]["past_valid"] == [0, 0, 0, 1]
  assert np.isfinite(np.array([r["future_waypoints"] for r in records.values()])).all()


def test_official_version_uses_devkit_splits(tmp_path):
  root = write_nuscenes(tmp_path / "nus", "v1.0-mini", [driving_scene("scene-0103", 7, 1_000_000, 4.0, 0.0),
                                                        driving_scene("scene-0061", 7, 9_000_000, 4.0, 0.0)])
  assert prepare(root, "v1.0-mini", "mini_val", tmp_path / "out")["scenes"] == 1  # scene-0103 is mini_val
  assert prepare(root, "v1.0-mini", "val", tmp_path / "out")["scenes"] == 1  # official val, limited to present scenes
  assert prepare(root, "v1.0-mini", "mini_train", tmp_path / "out")["scenes"] == 1  # scene-0061
  with pytest.raises(DataError, match="unknown split 'nope'.*nuscenes.utils.splits"):
    prepare(root, "v1.0-mini", "nope", tmp_path / "out")
