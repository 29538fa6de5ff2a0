"""Closed-loop driving score over training seeds: for each seed's (model, vision-blind twin) pair, `mvlad drive`'s
evaluation (mvlad_jax.drive.run.drive) on the same held-out scenes, then mean and spread over seeds per planner of
the driving score, route completion and red-light + crosswalk infractions per km. Constant velocity and the expert
do not depend on the seed (they are run once per seed all the same, as a check that they do not change).

Usage: .venv/bin/python benchmarks/closed_loop_seeds.py --pair MODEL_CK:BLIND_CK [--pair ...] --out DIR
       [--config configs/demo.py (default: each model's stored config)] [--scenes 20] [--seconds 0] [--config.x=y]
       or --from-json DIR_i/closed_loop.json (repeatable) to aggregate runs made one seed at a time.
The summary also says where the score is lost: each infraction kind's share of the summed log-penalties.
Writes DIR/seed<i>/closed_loop.json and DIR/summary.json, prints the Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def penalty_share(records: list[dict], planner: str) -> dict[str, float]:
  """Where the score is lost: each infraction kind's share of -sum(log penalty) over all scenes and seeds (the
  driving score is completion x prod(penalties), so the log splits it exactly)."""
  lost: dict[str, float] = {}
  for record in records:
    for scene in record["planners"][planner]["scenes"].values():
      for kind, count in scene["infractions"].items():
        lost[kind] = lost.get(kind, 0.0) - count * float(np.log(record["penalties"][kind]))
  total = sum(lost.values())
  return {kind: (value / total if total > 0 else 0.0) for kind, value in lost.items()}


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--pair", action="append", default=[], help="MODEL_CHECKPOINT:BLIND_CHECKPOINT")
  parser.add_argument("--from-json", action="append", default=[],
                      help="aggregate an earlier run's closed_loop.json instead (repeatable)")
  parser.add_argument("--config", default="", help="config file (default: each model's own stored config)")
  parser.add_argument("--scenes", type=int, default=20)
  parser.add_argument("--seconds", type=float, default=0.0)
  parser.add_argument("--out", required=True)
  args, overrides = parser.parse_known_args()
  overrides = [o[len("--config."):] for o in overrides if o.startswith("--config.")]

  from mvlad_jax.config import apply_overrides, load_config
  from mvlad_jax.drive.run import DriveSettings, drive
  from mvlad_jax.fileio import atomic_write_json
  from mvlad_jax.planner import stored_config
  from mvlad_jax.data.synth import ensure_data

  settings = DriveSettings(scenes=args.scenes, seconds=args.seconds)
  records = [json.loads(Path(f).read_text()) for f in args.from_json]
  for i, pair in enumerate(args.pair):
    model, blind = pair.split(":")
    config = load_config(args.config, overrides) if args.config else apply_overrides(stored_config(Path(model)),
                                                                                      overrides)
    config = ensure_data(config, quiet=True)  # a stored config gains new axis rules on reading (config_checks)
    result = drive(config, model, blind, settings, progress=lambda m, i=i: print(f"seed {i}: {m}", flush=True))
    atomic_write_json(Path(args.out) / f"seed{i}" / "closed_loop.json", result["closed_loop"])
    records.append(result["closed_loop"])
  per_seed = [{p: e["overall"] for p, e in record["planners"].items()} for record in records]
  keys = ("driving_score", "route_completion", "red_light_and_crosswalk_per_km")
  summary = {}
  for planner in per_seed[0]:
    summary[planner] = {key: {"mean": float(np.mean([s[planner][key] for s in per_seed])),
                              "std": float(np.std([s[planner][key] for s in per_seed])),
                              "per_seed": [s[planner][key] for s in per_seed]} for key in keys}
    summary[planner]["infractions"] = {k: [s[planner]["infractions"][k] for s in per_seed]
                                       for k in per_seed[0][planner]["infractions"]}
    summary[planner]["penalty_share"] = penalty_share(records, planner)
  atomic_write_json(Path(args.out) / "summary.json", {"pairs": args.pair, "settings": vars(args), **summary})
  print(f"| planner | driving score (mean ± std over {len(per_seed)} seeds) | per seed | route completion % | "
        "red light + crosswalk per km | share of the penalty by kind |")
  print("| --- | --- | --- | --- | --- | --- |")
  for planner, entry in summary.items():
    ds, rc, rl = entry["driving_score"], entry["route_completion"], entry["red_light_and_crosswalk_per_km"]
    print(f"| {planner} | {ds['mean']:.1f} ± {ds['std']:.1f} | {', '.join(f'{v:.1f}' for v in ds['per_seed'])} | "
          f"{rc['mean']:.1f} ± {rc['std']:.1f} | {rl['mean']:.2f} ± {rl['std']:.2f} | " +
          ", ".join(f"{k} {100 * v:.0f}%" for k, v in entry["penalty_share"].items() if v >= 0.005) + " |")


if __name__ == "__main__":
  main()
