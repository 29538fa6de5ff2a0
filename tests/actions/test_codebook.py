"""Codebook file format, trajectory encode/decode in both modes (against numpy transcriptions), bad files."""

import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from mvlad_jax.actions.codebook import (Codebook, decode_trajectory, dequantize, encode_trajectory,
                                        load_codebook, load_waypoints, quantize, save_codebook,
                                        trajectory_steps)
from mvlad_jax.errors import DataError


def _trajectories(n: int, seed: int) -> np.ndarray:
  rng = np.random.default_rng(seed)
  speed = rng.uniform(0, 12, (n, 1))
  yaw_rate = rng.normal(0, 0.1, (n, 1))
  t = np.arange(1, 7) * 0.5
  heading = yaw_rate * t
  return np.stack([speed * t * np.cos(heading), speed * t * np.sin(heading)], -1).astype(np.float32)  # [n, 6, 2]


def _brute_codes(centroids, points):
  return ((points[..., None, :].astype(np.float64) - centroids.astype(np.float64)) ** 2).sum(-1).argmin(-1)


def test_save_load_round_trip(tmp_path):
  codebook = Codebook(np.random.default_rng(0).normal(size=(16, 2)), "displacement", {"seed": 3, "inertia": 1.5})
  save_codebook(codebook, tmp_path / "cb.npz")
  loaded = load_codebook(tmp_path / "cb.npz")
  np.testing.assert_array_equal(loaded.centroids, codebook.centroids)
  assert loaded.mode == "displacement" and loaded.metadata == {"seed": 3, "inertia": 1.5} and loaded.num_codes == 16


def test_waypoint_mode_encodes_to_the_nearest_centroid_and_decodes_to_it():
  trajectories = _trajectories(200, 1)
  codebook = Codebook(trajectories.reshape(-1, 2)[::7][:64], "waypoint")
  codes = encode_trajectory(codebook, trajectories)
  assert isinstance(codes, np.ndarray) and codes.dtype == np.int32 and codes.shape == (200, 6)
  np.testing.assert_array_equal(codes, _brute_codes(codebook.centroids, trajectories))
  np.testing.assert_array_equal(decode_trajectory(codebook, codes), codebook.centroids[codes])
  jax_codes = encode_trajectory(codebook, jnp.asarray(trajectories))
  assert not isinstance(jax_codes, np.ndarray)
  np.testing.assert_array_equal(np.asarray(jax_codes), codes)


def test_displacement_mode_is_closed_loop_and_decodes_by_cumulative_sum():
  trajectories = _trajectories(150, 2)
  steps = trajectory_steps(trajectories, "displacement")
  np.testing.assert_allclose(np.cumsum(steps, axis=1), trajectories, atol=1e-5)
  codebook = Codebook(steps.reshape(-1, 2)[::5][:48], "displacement")
  codes = encode_trajectory(codebook, trajectories)
  # numpy transcription: quantise the step from the decoded previous position
  expected = np.zeros((150, 6), np.int64)
  position = np.zeros((150, 2), np.float32)
  for t in range(6):
    expected[:, t] = _brute_codes(codebook.centroids, trajectories[:, t] - position)
    position = position + codebook.centroids[expected[:, t]]
  np.testing.assert_array_equal(codes, expected)
  decoded = decode_trajectory(codebook, codes)
  np.testing.assert_allclose(decoded, np.cumsum(codebook.centroids[codes], axis=1), atol=1e-5)
  # closed loop keeps the last-step error near the per-step error instead of letting it add up
  open_loop = np.cumsum(codebook.centroids[_brute_codes(codebook.centroids, steps)], axis=1)
  closed_error = np.linalg.norm(decoded[:, -1] - trajectories[:, -1], axis=-1).mean()
  open_error = np.linalg.norm(open_loop[:, -1] - trajectories[:, -1], axis=-1).mean()
  assert closed_error < open_error


def test_quantize_dequantize_any_leading_shape():
  centroids = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], np.float32)
  points = np.array([[[1.0, 1.0], [9.0, -1.0]], [[-1.0, 6.0], [5.0, 4.0]]], np.float32)  # (5, 4): 41 vs 41 vs 61
  codes = np.asarray(quantize(centroids, points))
  np.testing.assert_array_equal(codes, [[0, 1], [2, 0]])  # the tie goes to the lowest id
  np.testing.assert_array_equal(np.asarray(dequantize(centroids, codes)), centroids[codes])
  np.testing.assert_array_equal(np.asarray(quantize(centroids, np.array([[5.0, 0.0]]))), [0])  # exact tie: lowest id


@pytest.mark.parametrize("content, message", [
    (b"", "not a readable .npz"),
    (b"not a zip file at all", "not a readable .npz"),
])
def test_unreadable_codebook_files_name_the_file(tmp_path, content, message):
  path = tmp_path / "broken.npz"
  path.write_bytes(content)
  with pytest.raises(DataError, match="broken.npz") as error:
    load_codebook(path)
  assert message in str(error.value)


def test_codebook_with_missing_key_or_bad_centroids(tmp_path):
  np.savez(tmp_path / "nokey.npz", mode=np.asarray("waypoint"))
  with pytest.raises(DataError, match="nokey.npz.*missing key 'centroids'"):
    load_codebook(tmp_path / "nokey.npz")
  np.savez(tmp_path / "shape.npz", centroids=np.zeros((4, 3)), mode=np.asarray("waypoint"))
  with pytest.raises(DataError, match=r"shape.npz.*\[N, 2\]"):
    load_codebook(tmp_path / "shape.npz")
  np.savez(tmp_path / "mode.npz", centroids=np.zeros((4, 2)), mode=np.asarray("polar"))
  with pytest.raises(DataError, match="mode.npz.*'polar'"):
    load_codebook(tmp_path / "mode.npz")
  with zipfile.ZipFile(tmp_path / "truncated.npz", "w") as z:
    z.writestr("centroids.npy", b"\x93NUMPY garbage")
  with pytest.raises(DataError, match="truncated.npz"):
    load_codebook(tmp_path / "truncated.npz")
  with pytest.raises(DataError, match="file not found"):
    load_codebook(tmp_path / "absent.npz")


def test_load_waypoints_checks_shape_values_and_content(tmp_path):
  np.save(tmp_path / "ok.npy", _trajectories(3, 0))
  assert load_waypoints(tmp_path / "ok.npy").shape == (3, 6, 2)
  cases = {
      "nan.npy": (np.array([[0.0, 1.0], [np.nan, 0.0]]), r"non-finite value at index \[1\]"),
      "inf.npy": (np.array([[[0.0, np.inf]]]), r"non-finite value at index \[0, 0\]"),
      "shape.npy": (np.zeros((4, 3)), r"got shape \[4, 3\]"),
      "flat.npy": (np.zeros(8), r"got shape \[8\]"),
      "empty.npy": (np.zeros((0, 2)), "empty array"),
      "text.npy": (np.array(["a", "b"]), "expected numbers"),
  }
  for name, (array, message) in cases.items():
    np.save(tmp_path / name, array)
    with pytest.raises(DataError, match=name) as error:
      load_waypoints(tmp_path / name)
    assert error.match(message)
  (tmp_path / "zero.npy").write_bytes(b"")
  with pytest.raises(DataError, match="zero.npy.*not a readable .npy"):
    load_waypoints(tmp_path / "zero.npy")
