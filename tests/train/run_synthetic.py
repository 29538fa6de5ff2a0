"""Runs mvlad_jax.train.loop.train on SyntheticBatches in a child process: run_synthetic.py WORKDIR OVERRIDE..."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository: tests.helpers

from tests.helpers.train import SyntheticBatches, tiny_config  # noqa: E402

from mvlad_jax.train.loop import train  # noqa: E402

if __name__ == "__main__":
  config = tiny_config(*sys.argv[2:])
  result = train(config, sys.argv[1], SyntheticBatches(config), progress=False)
  print(f"{'preempted' if result.preempted else 'finished'} at step {result.final_step}", flush=True)
