"""The paper's ablation table at small scale, on real nuScenes trajectories (issue 12 item 4).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/real_ablations.py --shared ../shared --out DIR [--seeds 0,1]
        [--rows default,codes128,...] [-- extra real_trajectories.py flags, e.g. --steps 1500]

Every row is one benchmarks/real_trajectories.py run at the same budget (its defaults, plus the extra flags given
after ``--``), on the same held-out scenes (--split-seed), changing one thing against the `default` row (N = 256,
geometry-aware action embeddings, waypoint tokens, action-priority decoding with three action tokens a step, soft
targets tau = 0.5 m, mirrored training frames):
  codes128, codes384   N = 128 / 384 codes
  random_embeddings    the action rows start from random init instead of the geometry-aware embeddings
  displacement         displacement tokens instead of waypoint tokens
  global_confidence    global-confidence decoding instead of action-priority. In this stage-1 benchmark there are no
                       reasoning targets, so it differs from the default only in fixing one action token a step
  one_action_a_step    action-priority with one action token a step (--action-steps 0), the default before issue
                       12's tenth round
  one_hot              one-hot action targets instead of the geometry-aware soft targets (beyond the paper)
  no_mirror            the training frames only, without their left-right mirror images (--no-mirror)
Each (row, seed) run writes DIR/<row>/seed<s>/ (metrics.json and the run folders); DIR/ablations.json (rewritten
after every run) holds one entry per row: its settings, and per planner (model, model_centroid, constant_velocity,
ridge, codebook_oracle) the `mvlad score` L2 keys of every seed plus the mean and spread of L2@3s.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax.fileio import atomic_write_json  # noqa: E402

ROWS = {
    "default": [],
    "codes128": ["--num-codes", "128"],
    "codes384": ["--num-codes", "384"],
    "random_embeddings": ["--action-embeddings", "random"],
    "displacement": ["--codebook-mode", "displacement"],
    "global_confidence": ["--policy", "global_confidence"],
    "one_action_a_step": ["--action-steps", "0"],
    "one_hot": ["--soft-tau", "0"],
    "no_mirror": ["--no-mirror"],
}
PLANNERS = ("model", "model_centroid", "constant_velocity", "ridge", "codebook_oracle")


def row_entry(row: str, flags: list[str], runs: dict[int, dict]) -> dict:
  entry = {"row": row, "flags": flags, "seeds": sorted(runs)}
  for planner in PLANNERS:
    per_seed = {str(s): m[planner] for s, m in sorted(runs.items()) if planner in m}
    values = [v["l2_at_3s"] for v in per_seed.values()]
    entry[planner] = {"per_seed": per_seed, "l2_at_3s_mean": float(np.mean(values)) if values else None,
                      "l2_at_3s_std": float(np.std(values)) if values else None}
  return entry


def markdown(entries: list[dict]) -> str:
  lines = ["| row | seeds | model L2@3s (code) | model L2@3s (centroid) | ridge | constant velocity | oracle |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
  for e in entries:
    cell = lambda p: (f"{e[p]['l2_at_3s_mean']:.2f} ± {e[p]['l2_at_3s_std']:.2f}"  # noqa: E731
                      if e[p]["l2_at_3s_mean"] is not None else "-")
    lines.append(f"| {e['row']} | {len(e['seeds'])} | {cell('model')} | {cell('model_centroid')} | {cell('ridge')} | "
                 f"{cell('constant_velocity')} | {cell('codebook_oracle')} |")
  return "\n".join(lines)


def main() -> int:
  argv = sys.argv[1:]
  extra = argv[argv.index("--") + 1:] if "--" in argv else []
  argv = argv[:argv.index("--")] if "--" in argv else argv
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--shared", required=True)
  parser.add_argument("--out", required=True)
  parser.add_argument("--seeds", default="0", help="training seeds (comma-separated)")
  parser.add_argument("--split-seed", type=int, default=0)
  parser.add_argument("--rows", default=",".join(ROWS), help=f"subset of {', '.join(ROWS)}")
  args = parser.parse_args(argv)
  rows = [r for r in args.rows.split(",") if r]
  unknown = [r for r in rows if r not in ROWS]
  if unknown:
    parser.error(f"unknown row {unknown[0]!r} (known: {', '.join(ROWS)})")
  seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  entries = []
  for row in rows:
    runs = {}
    for seed in seeds:
      run_dir = out / row / f"seed{seed}"
      if not (run_dir / "metrics.json").is_file():  # a finished run is reused (the benchmark is deterministic)
        command = [sys.executable, str(REPO / "benchmarks" / "real_trajectories.py"), "--shared", args.shared,
                   "--out", str(run_dir), "--seed", str(seed), "--split-seed", str(args.split_seed),
                   *ROWS[row], *extra]
        print("running", " ".join(command), flush=True)
        subprocess.run(command, check=True)
      runs[seed] = json.loads((run_dir / "metrics.json").read_text())
    entries.append(row_entry(row, ROWS[row] + extra, runs))
    atomic_write_json(out / "ablations.json", {"split_seed": args.split_seed, "extra_flags": extra, "rows": entries})
  print(markdown(entries))
  return 0


if __name__ == "__main__":
  sys.exit(main())
