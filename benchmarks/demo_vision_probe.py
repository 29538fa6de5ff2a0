"""Does a trained demo model read its camera? Scores a demo folder's checkpoints on the held-out val keyframes with
the images as given, with every image replaced by mid-grey, and with each image swapped for another keyframe's (rolled
by half a decoding batch: in the val split's order mostly the same scene, ~4 s away).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/demo_vision_probe.py DIR [--stage stage1|stage2] [--out OUT.json]

DIR: a finished `mvlad demo` (or benchmarks/demo_seeds.py DIR/seed{s}) folder. If L2@3s does not move when the
images are grey or swapped, the model ignores them; the vision-blind twin is scored once for reference. Prints one
line per case and writes OUT (default DIR/vision_probe_<stage>.json) atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mvlad_jax import demo  # noqa: E402
from mvlad_jax.config import read_config_json  # noqa: E402
from mvlad_jax.fileio import atomic_write_json  # noqa: E402

CASES = ("as_given", "grey", "swapped")


def probe(folder: Path, stage: str) -> dict[str, float]:
  import jax.numpy as jnp

  import mvlad_jax.diffusion.forward as forward
  from mvlad_jax.evaluate.planning import score
  from mvlad_jax.models.mvlad import vision_tokens

  truth = json.loads((folder / "predictions" / "ground_truth.json").read_text())

  def l2_at_3s(variant: str) -> float:
    workdir = folder / "runs" / variant / stage
    _, outputs = demo.evaluate_variant(read_config_json(workdir / "config.json"), workdir)
    return float(score({t: np.asarray(w) for t, w in outputs.trajectories.items()}, truth)["l2_at_3s"])

  result = {}
  try:
    for case in CASES:
      def patched(model, batch, case=case):
        images = batch.get("images")
        if model.vision is None or case == "as_given":
          return vision_tokens(model, batch)
        images = (jnp.full_like(images, 128) if case == "grey" else jnp.roll(images, images.shape[0] // 2, axis=0))
        return vision_tokens(model, dict(batch, images=images))

      forward.vision_tokens = patched  # the decoder's forward gets its vision tokens through this name
      result[f"model_{case}"] = l2_at_3s("model")
      print(f"{folder} {stage} model, images {case}: L2@3s {result[f'model_{case}']:.4f}", flush=True)
  finally:
    forward.vision_tokens = vision_tokens
  result["vision_blind"] = l2_at_3s("vision_blind")
  print(f"{folder} {stage} vision-blind: L2@3s {result['vision_blind']:.4f}", flush=True)
  return result


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("folder")
  parser.add_argument("--stage", default="stage2", choices=("stage1", "stage2"))
  parser.add_argument("--out", default="")
  args = parser.parse_args()
  folder = Path(args.folder)
  if not (folder / "predictions" / "ground_truth.json").is_file():
    parser.error(f"{folder} is not a finished demo folder (no predictions/ground_truth.json)")
  result = probe(folder, args.stage)
  atomic_write_json(Path(args.out) if args.out else folder / f"vision_probe_{args.stage}.json",
                    {"folder": str(folder), "stage": args.stage, **result})
  return 0


if __name__ == "__main__":
  sys.exit(main())
