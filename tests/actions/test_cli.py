"""`mvlad codebook build | report | embed` end to end on small files, and bad input as one-line errors (exit 2)."""

import json

import numpy as np
import pytest

from mvlad_jax import cli
from mvlad_jax.actions.codebook import load_codebook
from mvlad_jax.actions.embeddings import load_action_embeddings


@pytest.fixture(scope="module")
def trajectories_file(tmp_path_factory):
  rng = np.random.default_rng(0)
  speed = rng.uniform(0, 10, (300, 1))
  curvature = rng.normal(0, 0.03, (300, 1))
  s = speed * np.arange(1, 7) * 0.5  # arc length [300, 6]
  heading = curvature * s
  trajectories = np.stack([s * np.cos(heading / 2), s * np.sin(heading / 2)], -1).astype(np.float32)
  path = tmp_path_factory.mktemp("cb") / "trajectories.npy"
  np.save(path, trajectories)
  return path


def test_build_report_embed(trajectories_file, tmp_path, capsys):
  out = tmp_path / "CODEBOOK.npz"
  assert cli.main(["codebook", "build", "--waypoints", str(trajectories_file), "--num-codes", "24", "--seed", "1",
                   "--max-iter", "30", "--out", str(out)]) == 0
  printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  codebook = load_codebook(out)
  assert codebook.num_codes == 24 and codebook.mode == "waypoint"
  assert codebook.metadata["num_points"] == 1800 and codebook.metadata["steps_per_trajectory"] == 6
  assert printed["inertia"] == pytest.approx(codebook.metadata["inertia"])

  report_dir = tmp_path / "report"
  assert cli.main(["codebook", "report", "--codebook", str(out), "--waypoints", str(trajectories_file),
                   "--out", str(report_dir)]) == 0
  report = json.loads((report_dir / "report.json").read_text())
  assert list(report["quantization_error"]) == ["0.5s", "1.0s", "1.5s", "2.0s", "2.5s", "3.0s", "all"]
  assert sum(report["usage"]) == 1800
  waypoints = np.load(trajectories_file)
  nearest = np.linalg.norm(waypoints[:, :, None] - codebook.centroids[None, None], axis=-1).min(-1)  # [300, 6]
  assert report["quantization_error"]["3.0s"]["mean_m"] == pytest.approx(nearest[:, 5].mean(), rel=1e-4)
  for name in ("centroids.png", "usage.png"):
    assert (report_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

  embed_out = tmp_path / "E.npz"
  assert cli.main(["codebook", "embed", "--codebook", str(out), "--waypoints", str(trajectories_file), "--dim", "8",
                   "--model-dim", "12", "--steps", "100", "--batch-size", "64", "--out", str(embed_out)]) == 0
  table = load_action_embeddings(embed_out, 12, num_codes=24)
  assert table.shape == (24, 12) and np.all(np.isfinite(table))
  with np.load(embed_out) as saved:
    assert saved["embeddings"].shape == (24, 8) and saved["projection"].shape == (8, 12)
    trained = json.loads(str(saved["metadata"]))["report"]
  # Even a short run makes latent distances follow physical ones; random rows do not.
  assert trained["spearman_latent_vs_physical"] > 0.8 and abs(trained["spearman_random_embeddings"]) < 0.3
  assert trained["reconstruction_error_m"] < 3 * trained["quantization_error_m"] + 0.5
  assert trained["history"][-1]["k"] == 1 and trained["history"][-1]["loss"] < trained["history"][0]["loss"]


def test_displacement_codebook(trajectories_file, tmp_path):
  out = tmp_path / "disp.npz"
  assert cli.main(["codebook", "build", "--waypoints", str(trajectories_file), "--num-codes", "16", "--mode",
                   "displacement", "--out", str(out)]) == 0
  codebook = load_codebook(out)
  assert codebook.mode == "displacement"
  steps = np.diff(np.load(trajectories_file), axis=1, prepend=0.0)
  assert np.abs(codebook.centroids).max() <= np.abs(steps).max() + 1e-4  # centroids are per-step displacements


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
  np.save(tmp_path / "nan.npy", np.array([[0.0, 1.0], [np.nan, 1.0]] * 10))
  np.save(tmp_path / "few.npy", np.array([[0.0, 1.0], [2.0, 1.0]] * 10))
  np.save(tmp_path / "flat.npy", np.zeros((5, 6)))
  (tmp_path / "empty.npy").write_bytes(b"")
  np.save(tmp_path / "points.npy", np.random.default_rng(0).normal(size=(50, 2)))
  cases = [
      (["build", "--waypoints", str(tmp_path / "nan.npy"), "--num-codes", "2"], "nan.npy: non-finite value"),
      (["build", "--waypoints", str(tmp_path / "few.npy"), "--num-codes", "4"], "few.npy: only 2 distinct"),
      (["build", "--waypoints", str(tmp_path / "flat.npy"), "--num-codes", "2"], "flat.npy: expected waypoints"),
      (["build", "--waypoints", str(tmp_path / "empty.npy"), "--num-codes", "2"], "empty.npy: not a readable"),
      (["build", "--waypoints", str(tmp_path / "points.npy"), "--num-codes", "2", "--mode", "displacement"],
       "displacement mode needs trajectories"),
      (["report", "--codebook", str(tmp_path / "absent.npz"), "--waypoints", str(tmp_path / "points.npy")],
       "file not found"),
  ]
  for arguments, message in cases:
    out = ["--out", str(tmp_path / "out.npz")] if arguments[0] == "build" else ["--out", str(tmp_path / "r")]
    assert cli.main(["codebook", *arguments, *out]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and message in error, error
  assert not (tmp_path / "out.npz").exists()


def test_build_mirror_gives_a_symmetric_codebook(tmp_path):
  """A world that turns right more often than left: K-Means pulls the codes nearest straight ahead sideways;
  `--mirror` fits the points and their mirror images and symmetrizes the codes: every code's mirror image is a code,
  and the codes nearest straight ahead lie on the axis."""
  rng = np.random.default_rng(3)
  speed = rng.uniform(2, 10, (600, 1))
  turn = rng.uniform(size=(600, 1))
  curvature = np.where(turn < 0.5, 0.0, np.where(turn < 0.85, -1, 1) * np.abs(rng.normal(0, 0.05, (600, 1))))
  s = speed * np.arange(1, 7) * 0.5
  heading = curvature * s
  trajectories = np.stack([s * np.cos(heading / 2), s * np.sin(heading / 2)], -1).astype(np.float32)
  path = tmp_path / "right_turns.npy"
  np.save(path, trajectories)
  straight = trajectories[turn[:, 0] < 0.5].reshape(-1, 2)  # y = 0
  sideways = {}
  for mirror in (False, True):
    out = tmp_path / f"cb-{mirror}.npz"
    assert cli.main(["codebook", "build", "--waypoints", str(path), "--num-codes", "32", "--max-iter", "100",
                     "--out", str(out)] + (["--mirror"] if mirror else [])) == 0
    codebook = load_codebook(out)
    assert codebook.metadata.get("mirror", False) is mirror
    mirrored = codebook.centroids * np.array([1, -1], np.float32)
    asymmetry = np.linalg.norm(mirrored[:, None] - codebook.centroids[None], axis=-1).min(1).max()
    assert bool(asymmetry < 1e-5) == mirror
    nearest = np.linalg.norm(straight[:, None] - codebook.centroids[None], axis=-1).argmin(1)
    sideways[mirror] = np.abs(codebook.centroids[nearest, 1]).mean()  # lateral offset of the straight codes, m
  assert sideways[True] < 1e-6 < 0.03 < sideways[False]
