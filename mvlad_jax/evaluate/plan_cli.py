"""`mvlad plan --config FILE --checkpoint CKPT --sample-token T --out DIR`: plan one keyframe and show it.

Prints the decoded trajectory (ego frame: x forward, y left, 0.5 s apart) and, in stage 2, the explanation, with
the time to the trajectory and to the full output. Writes, each atomically:
  DIR/plan.json         sample_token, trajectory, ground truth + valid, explanation, codes (of the full and of the
                        plan-only decode), step counts, latency
  DIR/front_camera.png  predicted (red) and GT (green) waypoints projected onto the CAM_FRONT image with its
                        calibrated_sensor (read from the nuScenes tables through the devkit)
  DIR/bev.png           bird's-eye view: current agents, the ego box, past, GT and predicted waypoints
The keyframe is looked up in the prepared split (``--split``, default data.eval_split) by its sample token.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_write_json, check_output, mark_output


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.evaluate.model_loading import add_model_arguments

  add_model_arguments(parser)
  parser.add_argument("--sample-token", required=True, help="nuScenes sample token of the keyframe")
  parser.add_argument("--split", default="", help="prepared split holding it (default: data.eval_split)")
  parser.add_argument("--out", required=True, help="folder for plan.json and the pictures")


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.actions.codebook import decode_trajectory
  from mvlad_jax.config import load_config
  from mvlad_jax.data.pipeline import PreparedSource, SampleTransform, builder_from_config
  from mvlad_jax.data.sequences import TASK_DRIVE
  from mvlad_jax.evaluate import plots
  from mvlad_jax.evaluate.decoding import BatchDecoder
  from mvlad_jax.evaluate.model_loading import config_path, load_on_mesh

  check_output(args.out, "plan", inputs=(args.config,), roots=(args.checkpoint,), force=args.force)
  config = load_config(config_path(args.config, args.checkpoint), args.config_overrides)
  split = args.split or config.data.eval_split
  builder = builder_from_config(config)
  source = PreparedSource(config.data.prepared_dir, split, stage=config.train.stage, require_full_future=False,
                          use_qa=False)
  nuscenes_root = Path(source.store.info["nuscenes_root"])
  transform = SampleTransform(builder, nuscenes_root, tuple(config.vision.cameras), config.data.image_size,
                              config.data.use_images and config.vision.enabled, with_boxes=True)
  tokens = [source.store.text("sample_token", i) for i in range(len(source.store))]
  if args.sample_token not in tokens:
    raise DataError(f"{source.store.path}: no keyframe with sample_token {args.sample_token}")
  row = tokens.index(args.sample_token)
  mesh, model = load_on_mesh(args.checkpoint, config)
  copies = int(mesh.shape.get("data", 1))  # one sample, repeated over the data axis
  decoder = BatchDecoder(dataclasses.replace(config, decode=dataclasses.replace(config.decode, batch_size=copies)),
                         model, mesh)
  # The keyframe's drive sample as a batch of ``copies`` identical rows (to fill the mesh's data axis).
  raw = source.store[row]
  raw.update(task=TASK_DRIVE, qa_index=-1, sample_index=row)
  if config.train.stage == 2 and not raw.get("has_nux"):  # the reasoning slot is decoded, its reference unknown
    raw.update(has_nux=True, narration="", reasoning="")
  batch = {key: np.stack([np.asarray(value)] * copies) for key, value in transform.map(raw).items()}
  key = jax.random.key(config.train.seed)
  decoder(batch, key, plan_only=True)  # compile both, then time
  decoder(batch, key, plan_only=False)
  plan = decoder(batch, key, plan_only=True)
  full = decoder(batch, key, plan_only=False)
  codes = full.output["action_codes"][0]
  trajectory = np.asarray(decode_trajectory(builder.encode_actions.codebook, codes[None]))[0]  # [6, 2]
  explanation = builder.decode_reasoning(full.output["token_ids"][0]) if config.train.stage == 2 else ""
  ground_truth, valid = np.asarray(raw["future_waypoints"]), np.asarray(raw["future_valid"], bool)

  out = Path(args.out)
  record = {"sample_token": args.sample_token, "trajectory": trajectory.tolist(), "action_codes": codes.tolist(),
            "plan_only_action_codes": plan.output["action_codes"][0].tolist(),
            "ground_truth": ground_truth.tolist(), "ground_truth_valid": valid.astype(int).tolist(),
            "explanation": explanation, "steps_to_trajectory": int(full.output["steps_to_trajectory"][0]),
            "total_steps": int(full.output["total_steps"][0]), "time_to_trajectory_s": plan.seconds,
            "time_to_full_output_s": full.seconds}
  atomic_write_json(out / "plan.json", record)
  title = f"{args.sample_token}  L2@3s {np.linalg.norm(trajectory[-1] - ground_truth[-1]):.2f} m" if valid.all() \
      else args.sample_token
  plots.save_keyframe_plots(out / "bev.png", out / "front_camera.png", raw, trajectory, ground_truth[valid],
                            nuscenes_root, source.store.info.get("version", config.data.version), args.sample_token,
                            bev_title=title, camera_title=args.sample_token)
  mark_output(out, "plan")
  print("trajectory (x forward, y left; m; 0.5 s apart):")
  for step, (x, y) in enumerate(trajectory, start=1):
    print(f"  t={step * 0.5:.1f}s  x={x:7.2f}  y={y:7.2f}")
  if explanation:
    print(f"explanation: {explanation}")
  print(f"time to trajectory {plan.seconds * 1e3:.1f} ms, to full output {full.seconds * 1e3:.1f} ms "
        f"({record['steps_to_trajectory']} / {record['total_steps']} forward passes)")
  print(f"wrote {out}/plan.json, front_camera.png, bev.png")
  return 0
