"""How good a planner is the vision warm-up on its own? Trains the warm-up model (tower + throwaway MLP head, as
`train.vision_warmup_steps` does, mvlad_jax/train/vision_warmup.py) and scores its head's plan on the held-out keyframes.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/warmup_heldout.py --out OUT.json [--config configs/demo.py]
        [--steps 3000] [--seed 0] [--config.KEY=VALUE ...]

The seed is the warm-up's (a demo run of train.seed s warms up with seed s). The score is the L2 (m) at 1 / 2 / 3 s
and over all steps on the keyframes of data.eval_split with a full future, the keyframes `mvlad evaluate` scores at
3 s; the demo's model and its vision-blind twin are the figures to read it against (docs/benchmarks.md "Demo",
twelfth round). Writes OUT atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax.config import load_config  # noqa: E402
from mvlad_jax.fileio import atomic_write_json  # noqa: E402

STEP_SECONDS = 0.5  # the waypoints' spacing (nuScenes keyframes at 2 Hz)


def heldout_errors(config, model) -> np.ndarray:
  """[n, N_a] Euclidean errors of the head's plan on the eval split's keyframes with a full future."""
  import jax
  from flax import nnx

  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  from mvlad_jax.train.vision_warmup import ego_arrays

  data_config = dataclasses.replace(config, data=dataclasses.replace(config.data, use_images=True))
  graphdef, state = nnx.split(model)
  predict = jax.jit(lambda state, *inputs: nnx.merge(graphdef, state)(*inputs))
  errors = []
  for batch in make_dataset(data_config, config.data.eval_split, builder_from_config(data_config), train=False,
                            batch_size=64):
    features, valid = ego_arrays(batch, config.data.route_input)
    plan = np.asarray(predict(state, batch["images"], features, valid))
    keep = batch["future_valid"].all(-1) & ~batch["is_padding"]
    errors.append(np.linalg.norm(plan - batch["future_waypoints"], axis=-1)[keep])
  return np.concatenate(errors)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", required=True)
  parser.add_argument("--config", default=str(REPO / "configs" / "demo.py"))
  parser.add_argument("--steps", type=int, default=3000)
  parser.add_argument("--seed", type=int, default=0)
  args, overrides = parser.parse_known_args()
  bad = [o for o in overrides if not o.startswith("--config.") or "=" not in o]
  if bad:
    parser.error(f"unknown arguments {bad} (overrides are --config.KEY=VALUE)")
  from mvlad_jax.data.synth import ensure_data
  from mvlad_jax.train.vision_warmup import fit_warmup_model

  config = ensure_data(load_config(args.config, [o.removeprefix("--config.") for o in overrides]))
  started = time.perf_counter()
  model, losses = fit_warmup_model(config, args.steps, seed=args.seed)
  errors = heldout_errors(config, model)
  result = {
      "config": args.config, "overrides": overrides, "steps": args.steps, "seed": args.seed,
      "keyframes": int(len(errors)),
      **{f"l2_at_{s}s": float(errors[:, round(s / STEP_SECONDS) - 1].mean()) for s in (1, 2, 3)},
      "l2_mean": float(errors.mean()),
      "train_loss_last_50": float(np.mean(losses[-50:])), "seconds": round(time.perf_counter() - started, 1),
  }
  atomic_write_json(Path(args.out), result)
  print(f"warm-up head, {args.steps} steps, seed {args.seed}: L2@3s {result['l2_at_3s']:.3f} m, mean "
        f"{result['l2_mean']:.3f} m on {result['keyframes']} held-out keyframes -> {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
