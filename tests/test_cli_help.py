import subprocess
import sys


def test_help_lists_every_command():
  out = subprocess.run([sys.executable, "-m", "mvlad_jax.cli", "--help"], capture_output=True, text=True, check=True)
  for command in ["convert", "codebook", "data", "train", "plan-memory", "evaluate", "score", "plan", "demo"]:
    assert command in out.stdout
