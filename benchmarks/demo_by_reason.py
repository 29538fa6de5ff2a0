"""Where does the camera help? L2@3s of the demo's planners per explanation category of the synthetic world.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/demo_by_reason.py DIR [DIR ...] [--out OUT.json]

Each DIR is a finished `mvlad demo` folder (or benchmarks/demo_seeds.py's DIR/seed{s}). A val keyframe's category is
the reasoning of its Nu-X explanation in the world the demo trained on ("Because the traffic light ahead is red.",
"Because the road ahead is clear.", ...), read from the world folder its stage-2 config names. Per category: the
number of keyframes with a fully valid future, and the mean over the folders of each planner's L2 at 3 s (the
`mvlad score` l2_at_3s, restricted to the category), and model / vision-blind - 1. The rows' counts times their
means add up to each folder's overall l2_at_3s. Prints a table; writes OUT (optional) atomically.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax.config import read_config_json  # noqa: E402
from mvlad_jax.fileio import atomic_write_json  # noqa: E402

PLANNERS = ("model", "vision_blind", "constant_velocity")


def errors_by_reason(folder: Path) -> dict[str, dict[str, list[float]]]:
  """category -> planner -> the 3 s L2 error of each of its keyframes, for one demo folder."""
  config = read_config_json(folder / "runs" / "model" / "stage2" / "config.json")
  nux = json.loads((Path(config.data.nuscenes_root) / "Nu_X_val.json").read_text())
  truth = json.loads((folder / "predictions" / "ground_truth.json").read_text())
  predicted = {p: json.loads((folder / "predictions" / f"{p}.json").read_text()) for p in PLANNERS}
  rows: dict = collections.defaultdict(lambda: collections.defaultdict(list))
  for token, gt in truth.items():
    if min(gt["valid"]) == 0:
      continue
    reason = nux.get(token, {}).get("reasoning", "(no explanation)")
    for planner, plans in predicted.items():
      rows[reason][planner].append(float(np.linalg.norm(np.subtract(plans[token][5], gt["waypoints"][5]))))
  return rows


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("folders", nargs="+", type=Path)
  parser.add_argument("--out", type=Path, default=None)
  args = parser.parse_args()
  per_folder = [errors_by_reason(folder) for folder in args.folders]
  reasons = sorted({r for rows in per_folder for r in rows}, key=lambda r: -len(per_folder[0][r]["model"]))
  table = {}
  for reason in reasons:
    means = {p: float(np.mean([np.mean(rows[reason][p]) for rows in per_folder])) for p in PLANNERS}
    table[reason] = {"keyframes": len(per_folder[0][reason]["model"]), **means,
                     "model_vs_vision_blind": means["model"] / means["vision_blind"] - 1}
  print(f"{'category':64s} {'n':>4s} {'model':>6s} {'blind':>6s} {'CV':>6s} model/blind-1")
  for reason, row in table.items():
    print(f"{reason[:64]:64s} {row['keyframes']:4d} {row['model']:6.2f} {row['vision_blind']:6.2f} "
          f"{row['constant_velocity']:6.2f} {row['model_vs_vision_blind']:+.1%}")
  if args.out:
    atomic_write_json(args.out, {"folders": [str(f) for f in args.folders], "categories": table})
  return 0


if __name__ == "__main__":
  sys.exit(main())
