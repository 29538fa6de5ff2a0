"""Evaluation of a model on a prepared split: decode every sample, then planning, collision, caption, QA and latency.

Samples come from the eval pipeline (mvlad_jax.data.pipeline.make_dataset(train=False): every keyframe in order,
padded to whole batches, with GT boxes). Planning metrics count the drive samples whose 6 future steps are all
valid; in stage 2 the pipeline's drive samples are the keyframes with Nu-X text (its rule), and the QA samples add
nuScenes-QA answers. Collision uses the GT boxes of the future keyframes in the current ego frame (x forward, y
left; the plan's origin is the ego frame origin, the rear axle), so the ego box centre sits 0.5 m + the 0.986 m
lidar offset ahead of the planned point (ST-P3's 0.5 m is measured from the lidar; BEV-Planner adds the offset).

Latency, per batch of decode.batch_size samples after one warm-up (compile) pass on the first batch:
time-to-trajectory = a plan-only decode (stops when every action is unmasked), time-to-full-output = the full
decode; median and p90 over batches, and samples/s of the full decode. Step counts are the decoder's own.

Multi-host (jax.distributed started by the CLI): every process decodes its own shard of the split (the eval
pipeline's, padded so every process has the same number of batches), and after each batch the decoded rows and the
host fields the metrics read are gathered from every process (mvlad_jax.evaluate.decoding.gather_rows), so every
process holds all samples; latency is each process's own wall clock. Caption metrics run on process 0 only.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterable, Optional

import jax
import numpy as np
from tqdm import tqdm

from mvlad_jax.config import Config, to_dict
from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA
from mvlad_jax.evaluate import collision, planning
from mvlad_jax.evaluate.decoding import BatchDecoder, gather_rows, latency_summary

LIDAR_FORWARD_OFFSET = 0.985793  # nuScenes LIDAR_TOP ahead of the ego origin (eval-conventions.md, BEV-Planner)
EGO_FRAME_COLLISION = collision.CollisionConfig(ego_center_offset=0.5 + LIDAR_FORWARD_OFFSET)
# The host fields of a batch that the metrics read (gathered from every process with the decoded rows).
HOST_KEYS = ("is_padding", "task", "sample_index", "qa_index", "future_waypoints", "future_valid", "gt_boxes",
             "gt_box_valid", "skipped_bad_image")


@dataclasses.dataclass
class EvalOutputs:
  """Everything decoded, keyed for the metric functions."""

  trajectories: dict[str, list] = dataclasses.field(default_factory=dict)  # token -> [[x, y] x 6]
  ground_truth: dict[str, dict] = dataclasses.field(default_factory=dict)  # token -> {"waypoints", "valid"}
  agent_boxes: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)  # token -> 6 x [m, 5]
  explanations: dict[str, str] = dataclasses.field(default_factory=dict)  # token -> generated text
  references: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)  # token -> Nu-X text
  qa_answers: dict[int, str] = dataclasses.field(default_factory=dict)  # qa row -> generated answer
  steps_to_trajectory: list[int] = dataclasses.field(default_factory=list)
  total_steps: list[int] = dataclasses.field(default_factory=list)
  trajectory_seconds: list[float] = dataclasses.field(default_factory=list)  # per batch
  full_seconds: list[float] = dataclasses.field(default_factory=list)  # per batch
  skipped_bad_images: int = 0  # samples left out because an image could not be read (--bad-images skip)
  samples_timed: int = 0


def decode_split(config: Config, decoder: BatchDecoder, batches: Iterable[dict], store, builder, *,
                 measure_latency: bool = True) -> EvalOutputs:
  """Runs the decoder over every batch and gathers its outputs (see the module docstring)."""
  from mvlad_jax.actions.codebook import read_trajectory

  outputs = EvalOutputs()
  rng = jax.random.key(config.train.seed)
  for index, batch in enumerate(tqdm(batches, desc="evaluate", unit="batch")):
    key = jax.random.fold_in(rng, index)
    if index == 0:  # compile both decoders outside the timings
      decoder(batch, key, plan_only=False)
      if measure_latency:
        decoder(batch, key, plan_only=True)
    full = decoder(batch, key, plan_only=False)
    outputs.full_seconds.append(full.seconds)
    if measure_latency:
      outputs.trajectory_seconds.append(decoder(batch, key, plan_only=True).seconds)
    batch, decoded = gather_rows(({k: np.asarray(batch[k]) for k in HOST_KEYS if k in batch}, full.output))
    real = ~np.asarray(batch["is_padding"], bool)
    outputs.skipped_bad_images += int(np.asarray(batch.get("skipped_bad_image", False), bool).sum())
    outputs.samples_timed += int(real.sum())
    waypoints = read_trajectory(builder.encode_actions.codebook, decoded["action_codes"], decoded.get("action_probs"),
                                config.decode.action_readout)  # float32 [b, 6, 2]
    for row in np.flatnonzero(real):
      task, keyframe = int(batch["task"][row]), int(batch["sample_index"][row])
      token_ids = decoded["token_ids"][row]
      if task == TASK_QA:
        outputs.qa_answers[int(batch["qa_index"][row])] = builder.decode_reasoning(token_ids)
        continue
      if task != TASK_DRIVE:
        continue
      token = store.text("sample_token", keyframe)
      outputs.trajectories[token] = np.asarray(waypoints[row], np.float64).tolist()
      outputs.ground_truth[token] = {"waypoints": np.asarray(batch["future_waypoints"][row], np.float64).tolist(),
                                     "valid": np.asarray(batch["future_valid"][row]).astype(int).tolist()}
      if "gt_boxes" in batch:
        outputs.agent_boxes[token] = collision.pipeline_boxes(batch["gt_boxes"][row], batch["gt_box_valid"][row])[1:]
      outputs.steps_to_trajectory.append(int(decoded["steps_to_trajectory"][row]))
      outputs.total_steps.append(int(decoded["total_steps"][row]))
      if config.train.stage == 2:
        outputs.explanations[token] = builder.decode_reasoning(token_ids)
        outputs.references[token] = {"narration": store.text("narration", keyframe),
                                     "reasoning": store.text("reasoning", keyframe)}
  return outputs


def compute_metrics(outputs: EvalOutputs, *, qa_questions: Optional[dict[int, dict]] = None,
                    caption_scorer=None) -> dict[str, Any]:
  """All metrics from the decoded outputs; captions only with a scorer, QA only with the questions (qa row ->
  {"answer", "num_hop", "template_type"}) of the answered rows."""
  predictions = {t: np.asarray(w) for t, w in outputs.trajectories.items()}
  ground_truth = {t: {"waypoints": np.asarray(g["waypoints"]), "valid": np.asarray(g["valid"])}
                  for t, g in outputs.ground_truth.items()}
  metrics: dict[str, Any] = planning.score(predictions, ground_truth)
  counted = [t for t, g in ground_truth.items() if np.all(g["valid"] != 0) and t in outputs.agent_boxes]
  metrics.update(collision.collision_metrics(
      [predictions[t] for t in counted], [ground_truth[t]["waypoints"] for t in counted],
      [outputs.agent_boxes[t] for t in counted], initial_heading=0.0, config=EGO_FRAME_COLLISION))
  if caption_scorer is not None and outputs.references:
    metrics.update(caption_scorer.score_nux(outputs.references, outputs.explanations))
  if qa_questions:
    from mvlad_jax.evaluate.qa import qa_accuracy
    rows = sorted(qa_questions)
    metrics.update(qa_accuracy([qa_questions[r] for r in rows],
                               {i: outputs.qa_answers.get(r) for i, r in enumerate(rows)}))
  metrics.update(latency_summary(outputs.trajectory_seconds, "time_to_trajectory"))
  metrics.update(latency_summary(outputs.full_seconds, "time_to_full_output"))
  total = float(np.sum(outputs.full_seconds))
  metrics["samples_per_second"] = outputs.samples_timed / total if total > 0 else None
  metrics["mean_steps_to_trajectory"] = float(np.mean(outputs.steps_to_trajectory)) if outputs.steps_to_trajectory \
      else None
  metrics["mean_total_steps"] = float(np.mean(outputs.total_steps)) if outputs.total_steps else None
  return metrics


def evaluate_split(config: Config, model, mesh, split: str, *, measure_latency: bool = True,
                   score_captions: bool = True, skip_bad_images: bool = False) -> tuple[dict[str, Any], EvalOutputs]:
  """Decodes ``split`` of config.data.prepared_dir with ``model`` and computes every metric."""
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  from mvlad_jax.data.store import Store

  builder = builder_from_config(config)  # refuses an empty data.tokenizer_dir or action.codebook_path
  prepared = Path(config.data.prepared_dir)
  store = Store(prepared / f"{split}.store")
  dataset = make_dataset(config, split, builder, train=False, with_boxes=True, skip_bad_images=skip_bad_images)
  decoder = BatchDecoder(config, model, mesh)
  outputs = decode_split(config, decoder, dataset, store, builder, measure_latency=measure_latency)
  qa_questions = None
  if outputs.qa_answers:  # the questions the pipeline produced (their keyframe qualified)
    qa_store = Store(prepared / f"{split}.qa.store")
    hops = qa_store.column("num_hop")
    qa_questions = {row: {"answer": qa_store.text("answer", row), "num_hop": int(hops[row]),
                          "template_type": qa_store.text("template_type", row)} for row in outputs.qa_answers}
  scorer = None
  if score_captions and outputs.references and jax.process_index() == 0:
    from mvlad_jax.evaluate.captions import CaptionScorer
    scorer = CaptionScorer()
  metrics = compute_metrics(outputs, qa_questions=qa_questions, caption_scorer=scorer)
  metrics = {"split": split, "stage": config.train.stage, **metrics, "decode": to_dict(config.decode),
             "num_devices": int(np.prod(list(mesh.shape.values()))), "num_processes": jax.process_count(),
             "skipped_bad_images": outputs.skipped_bad_images}
  return metrics, outputs
