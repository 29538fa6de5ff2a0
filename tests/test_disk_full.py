"""A full disk (RLIMIT_FSIZE in a child process: every write past the limit fails with EFBIG, as ENOSPC would): one
line, a non-zero exit, and the earlier output of the same command byte for byte intact. The checkpoint-save case is
in tests/train/test_faults.py, the evaluate case in tests/evaluate/test_evaluate_cli.py."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvlad_jax import cli
from tests.helpers.hf import torch_reference, write_hf_folder
from tests.helpers.nuscenes import driving_scene, write_nuscenes

REPO = Path(__file__).resolve().parents[1]
CHILD = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) instead of killing the process
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
from mvlad_jax import cli
sys.exit(cli.main(sys.argv[2:]))
"""


def run_full(limit: int, argv: list[str]) -> subprocess.CompletedProcess:
  # Not our messages: XLA's C++ log lines (its slow-compilation alarm on a loaded machine), import-time warnings.
  env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu", PYTHONDONTWRITEBYTECODE="1",
             TF_CPP_MIN_LOG_LEVEL="3", PYTHONWARNINGS="ignore")
  return subprocess.run([sys.executable, "-c", CHILD, str(limit), *argv], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=600)


def snapshot(path: Path) -> dict[str, bytes]:
  if path.is_file():
    return {path.name: path.read_bytes()}
  return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _convert(tmp):
  hf = write_hf_folder(torch_reference(seed=1), tmp / "hf", "llada", "float32")
  return ["convert", "hf-to-jax", "--hf-dir", str(hf), "--out", str(tmp / "out"), "--quiet"], 64 * 1024


def _prepare(tmp):
  root = write_nuscenes(tmp / "nus", "v1.0-full", [driving_scene("scene-0001", 9, 1_000_000, 4.0, 0.1)],
                        {"train": ["scene-0001"]})
  return ["data", "prepare", "--nuscenes-root", str(root), "--version", "v1.0-full", "--split", "train", "--out",
          str(tmp / "out")], 300


def _codebook(tmp):
  np.save(tmp / "w.npy", np.random.default_rng(0).normal(size=(200, 2)).astype(np.float32))
  return ["codebook", "build", "--waypoints", str(tmp / "w.npy"), "--num-codes", "8", "--out",
          str(tmp / "out.npz")], 300


def _score(tmp):
  gt = {t: {"waypoints": [[float(i), 0.0] for i in range(6)], "valid": [1] * 6} for t in "abcdefgh"}
  (tmp / "G.json").write_text(json.dumps(gt))
  (tmp / "P.json").write_text(json.dumps({t: [[float(i), 1.0] for i in range(6)] for t in gt}))
  return ["score", "--predictions", str(tmp / "P.json"), "--ground-truth", str(tmp / "G.json"), "--out",
          str(tmp / "out.json")], 200


@pytest.mark.parametrize("make", [_convert, _prepare, _codebook, _score], ids=["convert", "data prepare",
                                                                                "codebook build", "score"])
def test_full_disk_keeps_the_earlier_output(make, tmp_path, capsys):
  argv, limit = make(tmp_path)
  assert cli.main(argv) == 0  # the earlier output
  out = Path(argv[argv.index("--out") + 1])
  before = snapshot(out)
  done = run_full(limit, argv + ["--force"])
  errors = [line for line in done.stderr.splitlines() if line.strip() and not re.search(r"\[\d+:\d+", line)]  # no bars
  assert done.returncode != 0 and len(errors) == 1, done.stderr[-3000:]
  assert "error" in errors[0] and ("disk full" in errors[0] or "File too large" in errors[0]), errors[0]
  assert snapshot(out) == before
  assert not [p for p in out.parent.iterdir() if p.name.endswith(".tmp")]  # no temporary left beside it
