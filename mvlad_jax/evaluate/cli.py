"""`mvlad evaluate --config FILE --checkpoint CKPT --split SPLIT --out metrics.json`.

Decodes every sample of the prepared split (config.data.prepared_dir) with jitted batch decoding sharded over the
mesh's data axis, then writes, each atomically:
  metrics.json                planning L2 (both conventions), failure rate, collision rate, Nu-X caption metrics and
                              nuScenes-QA accuracy (stage 2), latency and throughput (mvlad_jax.evaluate.runner)
  metrics.predictions.json    sample_token -> [[x, y] x 6], the `mvlad score` P.json format (ego frame, x forward)
  metrics.ground_truth.json   sample_token -> {"waypoints", "valid"}, the G.json format
  metrics.explanations.json   sample_token -> generated "Narration: ... Reasoning: ..." (stage 2)
so `mvlad score --predictions metrics.predictions.json --ground-truth metrics.ground_truth.json` re-scores the run.

Multi-host: start one process per host with the same arguments (Cloud TPU and SLURM are detected; elsewhere
--coordinator-address/--num-processes/--process-id); each decodes its shard and process 0 writes the files.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mvlad_jax.fileio import atomic_write_files, mark_output


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.evaluate.model_loading import add_model_arguments

  add_model_arguments(parser)
  parser.add_argument("--split", default="", help="prepared split to evaluate (default: data.eval_split)")
  parser.add_argument("--out", required=True, help="metrics JSON to write; the decoded outputs go beside it")
  parser.add_argument("--no-latency", action="store_true", help="skip the plan-only timing pass")
  parser.add_argument("--no-captions", action="store_true", help="skip the caption metrics (they need Java)")
  parser.add_argument("--bad-images", choices=("stop", "skip"), default="stop",
                      help="an unreadable camera image: stop with one line (default), or leave its sample out and "
                      "count it (metrics.json skipped_bad_images)")
  from mvlad_jax.train.distributed import add_distributed_arguments
  add_distributed_arguments(parser)


def side_path(out: Path, what: str) -> Path:
  """metrics.json -> metrics.<what>.json beside it."""
  return out.with_name(f"{out.stem}.{what}.json")


SIDES = ("predictions", "ground_truth", "explanations")


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.fileio import check_output
  out = Path(args.out)
  for path in (out, *(side_path(out, what) for what in SIDES)):  # before any work: nothing foreign is replaced
    check_output(path, "evaluate", inputs=(args.config,), roots=(args.checkpoint,), force=args.force, kind="file")

  from mvlad_jax.train.distributed import initialize_from_args
  initialize_from_args(args)  # before anything touches a JAX backend
  from mvlad_jax.errors import raise_on_sigterm
  raise_on_sigterm()  # again: jax.distributed's preemption service takes SIGTERM over when it starts

  import jax

  from mvlad_jax.config import load_config
  from mvlad_jax.evaluate.model_loading import config_path, load_on_mesh
  from mvlad_jax.evaluate.runner import evaluate_split

  config = load_config(config_path(args.config, args.checkpoint), args.config_overrides)
  split = args.split or config.data.eval_split
  mesh, model = load_on_mesh(args.checkpoint, config)
  metrics, outputs = evaluate_split(config, model, mesh, split, measure_latency=not args.no_latency,
                                    score_captions=not args.no_captions, skip_bad_images=args.bad_images == "skip")
  metrics["checkpoint"] = str(args.checkpoint)
  if jax.process_index() != 0:  # every process holds every sample (gathered); one writes
    return 0
  # All files or none (a full disk or a SIGTERM while writing leaves the earlier output as it was).
  files = {side_path(out, "predictions"): outputs.trajectories, side_path(out, "ground_truth"): outputs.ground_truth,
           out: metrics}
  if outputs.explanations:
    files[side_path(out, "explanations")] = outputs.explanations
  stale = side_path(out, "explanations")
  atomic_write_files({path: (json.dumps(obj, indent=2) + "\n").encode() for path, obj in files.items()})
  if stale not in files and stale.exists():  # an earlier stage-2 run's explanations do not describe this run
    stale.unlink()
  for path in files:
    mark_output(path, "evaluate")
  print(json.dumps({k: v for k, v in metrics.items() if k != "decode"}, indent=2))
  return 0
