"""The LightEMMA result-file reader: real files when present, malformed ones as DataErrors naming the file."""

import json

import numpy as np
import pytest

from mvlad_jax.actions.lightemma import load_lightemma_trajectories
from mvlad_jax.errors import DataError


def _frame(positions):
  return {"ego_info": {"gt_positions": positions}}


def test_reads_full_futures_and_skips_short_ones(tmp_path):
  full = [[float(i), 0.1 * i] for i in range(1, 7)]
  (tmp_path / "scene-0002.json").write_text(json.dumps({"frames": [_frame(full), _frame(full[:3])]}))
  (tmp_path / "scene-0001.json").write_text(json.dumps({"frames": [_frame([[0.0, 0.0]] * 6)]}))
  trajectories = load_lightemma_trajectories(tmp_path)
  assert trajectories.shape == (2, 6, 2) and trajectories.dtype == np.float32
  np.testing.assert_array_equal(trajectories[0], 0.0)  # sorted by file name
  np.testing.assert_allclose(trajectories[1], full)


def test_malformed_files_are_data_errors(tmp_path):
  with pytest.raises(DataError, match="no scene-"):
    load_lightemma_trajectories(tmp_path)
  (tmp_path / "scene-0001.json").write_text("{not json")
  with pytest.raises(DataError, match="scene-0001.json: not a LightEMMA result file"):
    load_lightemma_trajectories(tmp_path)
  (tmp_path / "scene-0001.json").write_text(json.dumps({"frames": [_frame([[0.0, float("nan")]] * 6)]}))
  with pytest.raises(DataError, match=r"scene-0001.json: frames\[0\].ego_info.gt_positions"):
    load_lightemma_trajectories(tmp_path)


def test_real_files(shared_data):
  trajectories = load_lightemma_trajectories(shared_data / "LightEMMA/results/gpt-4o/output")
  assert trajectories.shape == (3908, 6, 2)
  # ego frame, x forward: the 3 s waypoint is ahead of the 0.5 s one for a moving car in nearly every frame
  assert np.mean(trajectories[:, 5, 0] >= trajectories[:, 0, 0]) > 0.95
