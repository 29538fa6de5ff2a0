import json

import numpy as np
import pytest

from benchmarks import lightemma
from mvlad_jax.errors import DataError


def test_real_files_load(shared_data):
  data = lightemma.load_lightemma(shared_data / "LightEMMA/results/gpt-4o/output")
  assert len(data) == 3908 and len(np.unique(data.scene_names)) == 150
  np.testing.assert_allclose(data.past_positions[:, -1], 0.0, atol=1e-9)
  # Ego frame, x forward: almost every car moves forward over 3 s, and the mean speed matches the displacement.
  assert np.mean(data.future_positions[:, -1, 0] > -0.5) > 0.97
  moving = data.past_actions[:, -1, 0] > 2.0
  step = np.linalg.norm(data.future_positions[moving, 0], axis=-1) / 0.5
  assert abs(np.median(step / data.past_actions[moving, -1, 0]) - 1.0) < 0.1
  train, test = lightemma.scene_split(data, 30, seed=0)
  assert len(np.unique(test.scene_names)) == 30
  assert not set(train.scene_names) & set(test.scene_names)
  assert len(train) + len(test) == len(data)


def test_malformed_frame_names_the_field(tmp_path):
  frame = {"sample_token": "t", "ego_info": {"obs_positions": [[0, 0]] * 8, "obs_actions": [[1, 0]] * 6,
                                             "gt_positions": [[1, 0]] * 5}}
  (tmp_path / "scene-0001.json").write_text(json.dumps({"scene_info": {"name": "scene-0001"}, "frames": [frame]}))
  with pytest.raises(DataError, match="gt_positions"):
    lightemma.load_lightemma(tmp_path)
  with pytest.raises(DataError, match="no scene"):
    lightemma.load_lightemma(tmp_path / "empty")
