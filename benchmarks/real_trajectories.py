"""The real-trajectory experiment (issue 8): an ego-history-conditioned MVLAD on real nuScenes trajectories.

    .venv/bin/python benchmarks/real_trajectories.py --shared ../shared --out bench_out/real_trajectories

Data: the 3,908 frames of SHARED/data/LightEMMA (150 nuScenes scenes), split by scene (--test-scenes held out, none
seen in training). No images: the instruction carries the past waypoints and the past (speed, curvature) actions as
text. The pipeline is the project's own: a K-Means codebook of the training futures (mvlad_jax.actions.kmeans),
geometry-aware action embeddings (mvlad_jax.actions.embed_train), an in-process tokenizer, stage-1 sequences
(mvlad_jax.data.sequences), the training loop (mvlad_jax.train.loop), action-priority decoding
(mvlad_jax.evaluate.decoding) and the planning scorer (mvlad_jax.evaluate.planning). Baselines on the same held-out
frames: constant velocity, and a ridge regression from the same inputs (last 5 positions, 6 actions) to the 12
future coordinates. Writes OUT/metrics.json with `test_scenes`, `model` (the paper's readout: each code's centroid),
`model_centroid` (decode.action_readout="centroid", beyond the paper), `constant_velocity`, `ridge` (each in the L2
keys of `mvlad score`), and the run folders (tokenizer, codebook, embeddings, workdir) beside it.

--ego-state text: the history as decimal text in the instruction (issue 8's setting). --ego-state embed (the
default, beyond the paper): the same 22 numbers ridge reads, standardised with the training frames' mean and spread,
through the ego encoder (mvlad_jax/models/ego_encoder.py) into 4 instruction positions; the instruction text is
empty. --soft-tau: geometry-aware soft targets over the codes (train.action_soft_tau, metres; 0 = one-hot; 0.5 since
issue 12's tenth round, 1 before). --action-steps: the action-priority decoder's steps for the six action tokens
(decode.action_steps): 2, three tokens a step, the most confident first (the paper leaves the subset size open; one
token a step, 0 or 6, was the default before the tenth round; docs/benchmarks.md "Real trajectories").
--mirror (the default since issue 12's last round; --no-mirror: off; beyond the paper): the model trains on the
training frames and their left-right mirror images (y -> -y, curvature -> -curvature; codebook and embeddings too);
the ridge peer fits the frames as they are. --ema-decay (train.ema_decay, beyond the paper; 0.999 since issue 12's
eleventh round, 0 = off): the model evaluated is the moving average of the trained weights, not the last ones.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import lightemma  # noqa: E402
from mvlad_jax import config as C  # noqa: E402
from mvlad_jax.evaluate import baselines, planning  # noqa: E402
from mvlad_jax.fileio import atomic_file, atomic_write_json  # noqa: E402


def instruction_text(past_positions: np.ndarray, past_actions: np.ndarray) -> str:
  """The history as text: the 4 past waypoints before the current one and the 6 past (speed, curvature) actions."""
  points = " ".join(f"({x:.2f}, {y:.2f})" for x, y in past_positions[-5:-1])
  actions = " ".join(f"({v:.2f}, {k:.3f})" for v, k in past_actions)
  return f"Past waypoints: {points}. Past actions (speed, curvature): {actions}."


EGO_SLOTS = 4


class RidgeBaseline:
  """Ridge regression from flattened history features to the 12 future coordinates (closed form, standardised)."""

  def __init__(self, alpha: float = 1.0):
    self.alpha = alpha

  def fit(self, features: np.ndarray, future: np.ndarray) -> "RidgeBaseline":
    x = np.asarray(features, np.float64).reshape(len(features), -1)
    y = np.asarray(future, np.float64).reshape(len(future), -1)
    self.mean_, self.scale_ = x.mean(0), x.std(0) + 1e-8
    self.y_mean_ = y.mean(0)
    xs = (x - self.mean_) / self.scale_
    gram = xs.T @ xs + self.alpha * np.eye(xs.shape[1])
    self.coef_ = np.linalg.solve(gram, xs.T @ (y - self.y_mean_))
    self.future_shape_ = future.shape[1:]
    return self

  def predict(self, features: np.ndarray) -> np.ndarray:
    x = np.asarray(features, np.float64).reshape(len(features), -1)
    y = ((x - self.mean_) / self.scale_) @ self.coef_ + self.y_mean_
    return y.reshape((len(x),) + tuple(self.future_shape_))


def history_features(past_positions: np.ndarray, past_actions: np.ndarray | None, num_positions: int = 5):
  """The last ``num_positions`` past positions and (if given) the past (speed, curvature) actions, flattened."""
  parts = [np.asarray(past_positions)[:, -num_positions:].reshape(len(past_positions), -1)]
  if past_actions is not None:
    parts.append(np.asarray(past_actions).reshape(len(past_actions), -1))
  return np.concatenate(parts, axis=1)


def experiment_config(args, tokenizer_dir: Path, codebook_path: Path, embedding_path: Path,
                      instruction_tokens: int, ego_features: int = 0) -> C.Config:
  base = C.load_config(REPO / "configs" / "tiny.py")
  return dataclasses.replace(
      base, name="real_trajectories",
      model=dataclasses.replace(base.model, d_model=args.d_model, num_layers=args.layers, num_heads=4, num_kv_heads=4,
                                mlp_hidden_size=3 * args.d_model, extra_vocab_size=args.num_codes),
      lora=dataclasses.replace(base.lora, enabled=False),
      vision=dataclasses.replace(base.vision, enabled=False),
      action=dataclasses.replace(base.action, embedding_scale="none", num_codes=args.num_codes, codebook_path=str(codebook_path),
                                 embedding_path=str(embedding_path) if embedding_path else "",
                                 mode=args.codebook_mode),
      data=dataclasses.replace(base.data, use_images=False, tokenizer_dir=str(tokenizer_dir),
                               max_instruction_tokens=instruction_tokens, max_reasoning_tokens=0,
                               synth_if_missing=False, ego_state=args.ego_state, ego_slots=EGO_SLOTS,
                               ego_features=ego_features, ego_hidden=args.ego_hidden),
      train=dataclasses.replace(base.train, stage=1, steps=args.steps, global_batch_size=args.batch_size,
                                learning_rate=args.lr, warmup_steps=min(100, args.steps // 10),
                                trainable=("backbone", "action_rows", "ego_encoder"), checkpoint_every=args.steps,
                                log_every=25, seed=args.seed, tensorboard=False, action_soft_tau=args.soft_tau,
                                weight_decay=args.weight_decay, ema_decay=args.ema_decay),
      decode=dataclasses.replace(base.decode, policy=args.policy, steps=6, action_steps=args.action_steps,
                                 temperature=0.0, batch_size=args.eval_batch_size),
  )


class ListSource:
  """A grain random-access source over prepared sample dicts (stable repr for iterator restore)."""

  def __init__(self, samples: list[dict], name: str):
    self.samples, self.name = samples, name

  def __len__(self) -> int:
    return len(self.samples)

  def __getitem__(self, index: int) -> dict:
    return self.samples[index]

  def __repr__(self) -> str:
    return f"ListSource({self.name!r}, {len(self.samples)})"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--shared", required=True, help="the shared/ folder (holds data/LightEMMA)")
  parser.add_argument("--out", required=True)
  parser.add_argument("--test-scenes", type=int, default=30)
  parser.add_argument("--split-seed", type=int, default=0)
  parser.add_argument("--num-codes", type=int, default=256)
  parser.add_argument("--steps", type=int, default=3000)
  parser.add_argument("--batch-size", type=int, default=64)
  parser.add_argument("--eval-batch-size", type=int, default=64)
  parser.add_argument("--lr", type=float, default=2e-3)
  parser.add_argument("--d-model", type=int, default=64)
  parser.add_argument("--layers", type=int, default=2)
  parser.add_argument("--embed-steps", type=int, default=800)
  parser.add_argument("--ego-state", choices=("text", "embed"), default="embed")
  parser.add_argument("--ego-hidden", type=int, default=128)
  parser.add_argument("--soft-tau", type=float, default=0.5, help="soft targets over codes, metres; 0 = one-hot")
  parser.add_argument("--weight-decay", type=float, default=0.0)
  parser.add_argument("--ema-decay", type=float, default=0.999,
                      help="evaluate a moving average of the weights (train.ema_decay; 0 = the last weights)")
  parser.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True,
                      help="train on the training frames and their left-right mirror images (the ridge peer: as is)")
  parser.add_argument("--codebook-mode", choices=("waypoint", "displacement"), default="waypoint")
  parser.add_argument("--action-embeddings", choices=("geometry", "random"), default="geometry")
  parser.add_argument("--policy", choices=("action_priority", "global_confidence"), default="action_priority")
  parser.add_argument("--action-steps", type=int, default=2,
                      help="decoding steps for the six action tokens (decode.action_steps; 0 = one per token)")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()

  import grain
  import jax

  from mvlad_jax.actions.codebook import Codebook, read_trajectory, save_codebook, trajectory_steps
  from mvlad_jax.actions.embed_train import train_action_embeddings
  from mvlad_jax.actions.embeddings import save_action_embeddings
  from mvlad_jax.actions.kmeans import fit_kmeans
  from mvlad_jax.data.sequences import (PROMPT_PREFIX, PROMPT_SUFFIX, TASK_DRIVE, CodebookEncoder, SequenceBuilder,
                                        SequenceLayout)
  from mvlad_jax.data.tokenizer import load_tokenizer, train_tokenizer
  from mvlad_jax.evaluate.decoding import BatchDecoder
  from mvlad_jax.evaluate.model_loading import load_model
  from mvlad_jax.sharding import activate, make_mesh
  from mvlad_jax.train.loop import PipelineBatches
  from mvlad_jax.train.loop import train

  started = time.time()
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  data = lightemma.load_lightemma(Path(args.shared) / "data" / "LightEMMA" / "results" / "gpt-4o" / "output")
  train_part, test_part = lightemma.scene_split(data, args.test_scenes, args.split_seed)
  test_scenes = sorted(set(test_part.scene_names.tolist()))
  ridge_part = train_part  # the ridge peer fits the training frames as they are
  if args.mirror:
    train_part = with_mirrored(train_part)
  print(f"real trajectories: {len(train_part)} train frames, {len(test_part)} test frames in {len(test_scenes)} "
        "held-out scenes")

  # Codebook and geometry-aware embeddings from the training futures only.
  train_points = trajectory_steps(train_part.future_positions.astype(np.float32), args.codebook_mode).reshape(-1, 2)
  fit = fit_kmeans(train_points, args.num_codes, seed=args.seed)
  codebook = Codebook(np.asarray(fit.centroids, np.float32), args.codebook_mode,
                      {"source": "LightEMMA train scenes", "points": int(len(train_points))})
  codebook_path = out / "CODEBOOK.npz"
  save_codebook(codebook, codebook_path)
  embedded = train_action_embeddings(codebook, train_points, C.ActionConfig(embed_steps=args.embed_steps), args.d_model,
                                     seed=args.seed)
  embedding_path = out / "E.npz"
  save_action_embeddings(embedding_path, embedded.embeddings, embedded.projection, embedded.report)
  if args.action_embeddings == "random":  # the ablation: the action rows keep their random init
    embedding_path = None

  # Tokenizer on the training instructions; the instruction slot sized to the longest one.
  embed = args.ego_state == "embed"
  if embed:  # the ridge's 22 numbers, standardised by the training frames
    train_x = history_features(train_part.past_positions, train_part.past_actions)
    mean, std = train_x.mean(axis=0), train_x.std(axis=0) + 1e-6
    ego = {name: ((history_features(part.past_positions, part.past_actions) - mean) / std
                  ).astype(np.float32) for name, part in (("train", train_part), ("test", test_part))}
    train_text, test_text = [""] * len(train_part), [""] * len(test_part)
  else:
    train_text = [instruction_text(p, a) for p, a in zip(train_part.past_positions, train_part.past_actions)]
    test_text = [instruction_text(p, a) for p, a in zip(test_part.past_positions, test_part.past_actions)]
  tokenizer_dir = train_tokenizer(train_text if not embed else ["Past waypoints and actions."], 512,
                                  out / "tokenizer")
  tokenizer = load_tokenizer(tokenizer_dir)
  longest = max(len(tokenizer(PROMPT_PREFIX + t + PROMPT_SUFFIX, add_special_tokens=False)["input_ids"])
                for t in train_text + test_text) + (EGO_SLOTS if embed else 0)
  workdir = out / "workdir"
  config = experiment_config(args, tokenizer_dir, codebook_path, embedding_path, longest,
                             ego["train"].shape[1] if embed else 0)
  tokenizer = load_tokenizer(tokenizer_dir, config.model)
  builder = SequenceBuilder(tokenizer, SequenceLayout.from_config(config), CodebookEncoder(codebook))

  def samples(part, texts, name):
    rows = []
    part_codes = codebook_codes(codebook, part)
    for i, text in enumerate(texts):
      sample = builder.build(text, part.future_positions[i].astype(np.float32), np.ones(6, np.int32), None,
                             TASK_DRIVE, part_codes[i])
      sample["sample_index"] = np.int32(i)
      if embed:  # LightEMMA frames all have 8 past poses and 6 actions: every entry is valid
        sample["ego_features"], sample["ego_valid"] = ego[name][i], np.ones_like(ego[name][i])
      rows.append(sample)
    return rows

  train_samples, test_samples = samples(train_part, train_text, "train"), samples(test_part, test_text, "test")
  if builder.truncations:
    raise SystemExit(f"instructions were cut: {dict(builder.truncations)}")
  dataset = (grain.MapDataset.source(ListSource(train_samples, "lightemma-train")).shuffle(seed=args.seed)
             .repeat(None).batch(args.batch_size, drop_remainder=True).to_iter_dataset())
  result = train(config, workdir, PipelineBatches(dataset), dataset_size=len(train_samples))

  # Decode the held-out frames (action-priority, greedy) and score all three planners on them.
  mesh = make_mesh(config.mesh)
  with activate(mesh, config.mesh.logical_axis_rules):
    model = load_model(workdir, config, mesh)
  decoder = BatchDecoder(config, model, mesh)
  codes, probs = [], []
  batch_size = args.eval_batch_size
  for start in range(0, len(test_samples), batch_size):
    chunk = test_samples[start:start + batch_size]
    chunk = chunk + [chunk[-1]] * (batch_size - len(chunk))
    batch = {k: np.stack([s[k] for s in chunk]) for k in chunk[0]}
    decoded = decoder(batch, jax.random.key(args.seed), plan_only=True)
    codes.append(decoded.output["action_codes"])
    probs.append(decoded.output["action_probs"])
  codes = np.concatenate(codes)[:len(test_samples)]
  probs = np.concatenate(probs)[:len(test_samples)]
  predicted = np.asarray(read_trajectory(codebook, codes), np.float64)  # [N, 6, 2]
  centroid = np.asarray(read_trajectory(codebook, codes, probs, "centroid"), np.float64)
  with atomic_file(out / "test_decoded.npz") as f:  # the decoder's outputs on the held-out frames, for readouts
    np.savez(f, codes=codes, probs=probs.astype(np.float32), truth=test_part.future_positions.astype(np.float32))

  ridge = RidgeBaseline(1.0).fit(history_features(ridge_part.past_positions,
                                                                      ridge_part.past_actions),
                                           ridge_part.future_positions)
  planners = {
      "model": predicted,
      "model_centroid": centroid,
      "constant_velocity": baselines.constant_velocity(test_part.past_positions),
      "ridge": ridge.predict(history_features(test_part.past_positions, test_part.past_actions)),
  }
  tokens = [f"{s}:{t}" for s, t in zip(test_part.scene_names, test_part.sample_tokens)]
  truth = {k: {"waypoints": w, "valid": np.ones(6, np.int32)} for k, w in zip(tokens, test_part.future_positions)}
  metrics = {"test_scenes": test_scenes, "num_train_frames": int(len(train_part)),
             "num_test_frames": int(len(test_part))}
  for name, trajectories in planners.items():
    metrics[name] = planning.json_safe(planning.score(dict(zip(tokens, trajectories)), truth))
  quantised = np.asarray(read_trajectory(codebook, codebook_codes(codebook, test_part)), np.float64)
  metrics["codebook_oracle"] = planning.json_safe(planning.score(dict(zip(tokens, quantised)), truth))
  metrics["settings"] = {k: v for k, v in vars(args).items() if k not in ("shared", "out")}
  metrics["final_train_loss"] = result.last_metrics.get("loss")
  metrics["embedding_report"] = embedded.report
  metrics["wall_seconds"] = round(time.time() - started, 1)
  atomic_write_json(out / "metrics.json", metrics)
  print(json.dumps({k: metrics[k] for k in ("model", "model_centroid", "constant_velocity", "ridge",
                                            "codebook_oracle")}, indent=2))
  return 0


def codebook_codes(codebook, part) -> np.ndarray:
  """The codes of the true futures (the training targets; decoded, the codebook's own quantisation floor)."""
  from mvlad_jax.actions.codebook import encode_trajectory
  return np.asarray(encode_trajectory(codebook, part.future_positions.astype(np.float32)))


def with_mirrored(part):
  """The frames plus their left-right mirror images (y -> -y of every position, curvature -> -curvature): twice
  the training frames, every turn seen both ways (--mirror, a training-data augmentation beyond the paper)."""
  flip = np.array([1.0, -1.0])
  return lightemma.RealTrajectories(
      np.concatenate([part.scene_names, part.scene_names]),
      np.concatenate([part.sample_tokens, np.char.add(part.sample_tokens.astype(str), ":mirrored")]),
      np.concatenate([part.past_positions, part.past_positions * flip]),
      np.concatenate([part.past_actions, part.past_actions * flip]),
      np.concatenate([part.future_positions, part.future_positions * flip]))


if __name__ == "__main__":
  sys.exit(main())
