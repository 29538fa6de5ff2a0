"""The demo over several training seeds (issue 12 item 5): is the planner better than its baselines on every seed?

    PYTHONPATH=$PWD .venv/bin/python benchmarks/demo_seeds.py --seeds 0,1,2 --out DIR [--stage1-steps N ...]
        [--config.KEY=VALUE ...]

Per seed s: `mvlad demo --out DIR/seed{s} --config.train.seed=s` (mvlad_jax.demo.run_demo: the same world, codebook
and held-out val keyframes for every seed; the seed draws the initialisation, the batches' order and the masks), then
the stage-1 checkpoints of both variants evaluated on the same keyframes (is stage 2 keeping stage 1's plan?).
Writes DIR/seeds.json atomically, rewritten after every seed: per seed `model`, `vision_blind`, `constant_velocity`
(stage-2 models, the `mvlad score` L2 keys), `model_stage1`, `vision_blind_stage1`; and `summary` (the L2@3s of each,
mean and spread over the seeds done, and the improvements). The checkpoints stay in
DIR/seed{s}/runs/<variant>/stage{1,2}.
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
from mvlad_jax.config import apply_overrides, load_config, read_config_json  # noqa: E402
from mvlad_jax.fileio import atomic_write_json  # noqa: E402

PLANNERS = ("model", "vision_blind", "constant_velocity", "model_stage1", "vision_blind_stage1")


def stage1_entries(out: Path) -> dict[str, dict]:
  """The stage-1 checkpoints of both variants in a finished demo folder, scored on its own ground truth."""
  import json

  from mvlad_jax.evaluate.planning import json_safe, score

  truth = json.loads((out / "predictions" / "ground_truth.json").read_text())
  entries = {}
  for variant in demo.VARIANTS:
    workdir = out / "runs" / variant / "stage1"
    config = read_config_json(workdir / "config.json")
    _, outputs = demo.evaluate_variant(config, workdir)
    predicted = {t: np.asarray(w) for t, w in outputs.trajectories.items()}
    entries[f"{variant}_stage1"] = json_safe(score(predicted, truth))
  return entries


def summary(per_seed: dict[str, dict]) -> dict:
  out = {}
  for planner in PLANNERS:
    values = [entry[planner]["l2_at_3s"] for entry in per_seed.values() if planner in entry]
    if values:
      out[planner] = {"l2_at_3s": values, "mean": float(np.mean(values)), "std": float(np.std(values))}
  gains = {}
  for seed, entry in per_seed.items():
    m, b, cv = (entry[k]["l2_at_3s"] for k in ("model", "vision_blind", "constant_velocity"))
    gains[seed] = {"vs_constant_velocity": 1 - m / cv, "vs_vision_blind": 1 - m / b}
    if "model_stage1" in entry:
      gains[seed]["stage2_vs_stage1"] = m / entry["model_stage1"]["l2_at_3s"] - 1
  out["improvement_at_3s"] = gains
  return out


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
  parser.add_argument("--out", required=True)
  parser.add_argument("--config", default=str(demo.DEFAULT_CONFIG))
  parser.add_argument("--stage1-steps", type=int, default=None)
  parser.add_argument("--stage2-steps", type=int, default=None)
  parser.add_argument("--stage2-lr-scale", type=float, default=None, help="DemoSettings.stage2_lr_scale")
  args, overrides = parser.parse_known_args()  # the rest: --config.KEY=VALUE overrides, as `mvlad demo` takes
  bad = [o for o in overrides if not o.startswith("--config.") or "=" not in o]
  if bad:
    parser.error(f"unrecognised argument {bad[0]!r} (config overrides are --config.KEY=VALUE)")
  args.overrides = overrides
  seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  settings = demo.DemoSettings()
  for name in ("stage1_steps", "stage2_steps", "stage2_lr_scale"):
    if getattr(args, name) is not None:
      settings = dataclasses.replace(settings, **{name: getattr(args, name)})
  base = apply_overrides(load_config(args.config), [o.removeprefix("--config.") for o in args.overrides])
  per_seed: dict[str, dict] = {}
  for seed in seeds:
    started = time.time()
    config = dataclasses.replace(base, train=dataclasses.replace(base.train, seed=seed))
    folder = out / f"seed{seed}"
    metrics = demo.run_demo(folder, config, settings, progress=False)
    entry = {k: metrics[k] for k in ("model", "vision_blind", "constant_velocity")}
    entry.update(stage1_entries(folder))
    entry["seconds"] = round(time.time() - started, 1)
    per_seed[str(seed)] = entry
    result = {"seeds": per_seed, "summary": summary(per_seed), "settings": dataclasses.asdict(settings),
              "overrides": args.overrides, "config": args.config}
    atomic_write_json(out / "seeds.json", result)
    gains = result["summary"]["improvement_at_3s"][str(seed)]
    print(f"seed {seed}: L2@3s model {entry['model']['l2_at_3s']:.3f} (stage 1 "
          f"{entry['model_stage1']['l2_at_3s']:.3f}) / vision-blind {entry['vision_blind']['l2_at_3s']:.3f} / "
          f"constant velocity {entry['constant_velocity']['l2_at_3s']:.3f}; {gains} ({entry['seconds']:.0f} s)",
          flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
