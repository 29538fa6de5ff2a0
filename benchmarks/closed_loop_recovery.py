"""Recovery training (issue 17): the demo's model recipe on the world with data.synth_recovery recovery samples.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/closed_loop_recovery.py --out DIR [--recovery 10] [--seed 0]
        [--stage1-steps 2000] [--stage2-steps 250]

The same steps as mvlad_jax.demo.run_demo for the "model" variant only (the vision-blind twin is not retrained):
ensure_data (a separate cache folder, ...-recovery<N>), the action embeddings, stage 1, stage 2 at
DemoSettings.stage2_lr_scale, then evaluate_split on the val keyframes next to constant velocity. Writes
DIR/runs/model/stage{1,2}/ and DIR/open_loop.json (the `mvlad score` L2 keys). Drive the stage-2 checkpoint with
benchmarks/closed_loop_seeds.py --pair DIR/runs/model/stage2:BLIND and benchmarks/closed_loop_drift.py.

`--targets-only` trains nothing: it prints what a perfect learner of the recovery targets would show, the
least-squares slope of each future waypoint's bearing (ego frame, degrees) on the drawn heading offset psi, over the
world's recovery samples (closed_loop_drift.py's slope is the first waypoint's).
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

from mvlad_jax import demo  # noqa: E402
from mvlad_jax.config import load_config  # noqa: E402
from mvlad_jax.fileio import atomic_write_json  # noqa: E402


def target_slopes(config) -> list[float]:
  """Per future waypoint, the slope of the recovery samples' target bearing (degrees) on their heading offset psi."""
  import json

  world = Path(config.data.nuscenes_root)
  facts = json.loads((world / config.data.version / "synth_facts.json").read_text()).get("recovery", [])
  lines = (Path(config.data.prepared_dir) / f"{config.data.train_split}.jsonl").read_text().splitlines()
  records = {r["sample_token"]: r for r in map(json.loads, lines)}
  if len(facts) < 2:
    return []
  psi = np.array([f["heading"] for f in facts])
  future = np.array([records[f["sample_token"]]["future_waypoints"] for f in facts])
  bearing = np.degrees(np.arctan2(future[..., 1], future[..., 0]))
  return [round(float(np.polyfit(psi, bearing[:, j], 1)[0]), 3) for j in range(future.shape[1])]


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", required=True)
  parser.add_argument("--recovery", type=int, default=10, help="data.synth_recovery: recovery samples per train scene")
  parser.add_argument("--seed", type=int, default=0, help="train.seed")
  parser.add_argument("--stage1-steps", type=int, default=demo.DemoSettings.stage1_steps)
  parser.add_argument("--stage2-steps", type=int, default=demo.DemoSettings.stage2_steps)
  parser.add_argument("--targets-only", action="store_true", help="only the recovery targets' bearing slopes")
  args = parser.parse_args()
  from mvlad_jax.data.synth import ensure_data
  from mvlad_jax.evaluate.planning import json_safe, score

  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  config = load_config(demo.DEFAULT_CONFIG)
  config = dataclasses.replace(config, data=dataclasses.replace(config.data, synth_recovery=args.recovery),
                               train=dataclasses.replace(config.train, seed=args.seed))
  started = time.perf_counter()
  config = ensure_data(config)
  timings = {"data": time.perf_counter() - started}
  slopes = target_slopes(config)
  print("recovery targets: bearing-on-heading-offset slope per waypoint", slopes)
  if args.targets_only:
    return 0
  demo.action_embeddings(config, out / "action_embeddings.npz", demo.DemoSettings.embed_steps)
  config = dataclasses.replace(config, action=dataclasses.replace(
      config.action, embedding_path=str(out / "action_embeddings.npz")))
  stage1 = demo.variant_config(config, "model", 1, args.stage1_steps)
  tick = time.perf_counter()
  demo._train_run(stage1, out / "runs" / "model" / "stage1", True)
  timings["stage1"] = time.perf_counter() - tick
  stage2 = demo.variant_config(config, "model", 2, args.stage2_steps, init=str(out / "runs" / "model" / "stage1"),
                               learning_rate=config.train.learning_rate * demo.DemoSettings.stage2_lr_scale)
  tick = time.perf_counter()
  demo._train_run(stage2, out / "runs" / "model" / "stage2", True)
  timings["stage2"] = time.perf_counter() - tick
  metrics, outputs = demo.evaluate_variant(stage2, out / "runs" / "model" / "stage2")
  truth = outputs.ground_truth
  cv = demo.constant_velocity_predictions(config, config.data.eval_split)
  result = {"recovery": args.recovery, "seed": args.seed, "prepared_dir": config.data.prepared_dir,
            "model": json_safe(score({t: np.asarray(w) for t, w in outputs.trajectories.items()}, truth)),
            "constant_velocity": json_safe(score({t: cv[t] for t in truth}, truth)),
            "keyframes": len(truth), "target_bearing_slopes": slopes,
            "seconds": {k: round(v, 1) for k, v in timings.items()},
            "load_average": list(os.getloadavg())}
  atomic_write_json(out / "open_loop.json", result)
  print({k: result[k]["l2_at_3s"] for k in ("model", "constant_velocity")}, result["seconds"])
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
