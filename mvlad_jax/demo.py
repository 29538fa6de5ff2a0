"""`mvlad demo --out DIR [--quick] [--config FILE[:VARIANT]]`: the whole pipeline on a synthetic world, on the CPU,
with no downloads (what `make demo` runs).

1. ensure_data: synthesise the world, prepare train/val, train the tokenizer and the action codebook (cached).
2. Geometry-aware action embeddings (E.npz) from the train split's waypoints; MVLAD's action rows start from them.
3. Train the tiny MVLAD (random-init backbone and vision tower) through stage 1 and stage 2 (initialised from stage
   1); the same recipe once more without images (vision.enabled=False): the vision-blind baseline.
4. Evaluate both on the held-out val scenes (evaluate_split), score constant velocity on the same keyframes, answer a
   few nuScenes-style questions, draw pictures, and write DIR/ atomically (built in a temp folder beside it, renamed
   when complete; metrics.json is written last inside it):
     metrics.json        {"model", "vision_blind", "constant_velocity"}: the L2 keys of `mvlad score` (+ the full
                         evaluation of each model under "evaluation"), timings, settings
     predictions/        {model,vision_blind,constant_velocity,ground_truth}.json: `mvlad score` inputs
     report.md           the report: table, pictures, sample explanations and answers
     closed_loop/        `mvlad drive` of both models on the val scenes (closed_loop.json, report.md, gifs/);
                         metrics.json "closed_loop": driving score and infractions per planner (demo_closed_loop)
     figures/            camera_*.png, bev_*.png, loss_curves.png; codebook/ (centroids.png, usage.png, report.json)
     runs/<variant>/stage{1,2}/   the training workdirs (config.json, metrics.jsonl, checkpoints/)
     action_embeddings.npz
`--quick` shrinks everything (steps, scenes) for a smoke test of the plumbing.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mvlad_jax.config import Config, apply_overrides, load_config
from mvlad_jax.data.prepare import full_futures
from mvlad_jax.errors import ConfigError
from mvlad_jax.fileio import (add_force_argument, atomic_directory, atomic_write_json, atomic_write_text, check_output,
                              mark_output)

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "demo.py"
VARIANTS = ("model", "vision_blind")


@dataclasses.dataclass(frozen=True)
class DemoSettings:
  # Sized for 15 minutes on 2 CPU cores (`make demo` 13 min 46 s in a fresh clone with the world cached, 822 s inside
  # the demo, most of it the model's stage 1 with the 3000-step vision warm-up): ~0.25 s (images) / ~0.18 s (no
  # images) CPU per stage-1 step of 16, ~1.3x that in stage 2. At 1000 stage-1 steps whether the model beat constant
  # velocity depended on float rounding; at 2000 it did for both seeds tried (docs/benchmarks.md "Demo").
  stage1_steps: int = 2000
  stage2_steps: int = 250
  embed_steps: int = 300
  # Stage 2 restarts the schedule at this fraction of train.learning_rate. With train.loss_balance="per_modality"
  # (configs/demo.py) stage 2 at 0.3 keeps stage 1's plan (L2@3s -3.5% / -1.3% for seeds 0 / 1) where 1.0 moved it
  # by +6.5% / -2.2% (docs/benchmarks.md, "Demo", issue 12).
  stage2_lr_scale: float = 0.3
  vision_warmup_steps: int | None = None  # None: the config's train.vision_warmup_steps
  pictures: int = 4  # val keyframes drawn (camera + BEV)
  questions: int = 8  # val questions answered in the report


QUICK_SCENES = 5  # --quick: one val scene
QUICK = DemoSettings(stage1_steps=3, stage2_steps=2, embed_steps=10, vision_warmup_steps=3, pictures=2, questions=2)
# The closed-loop section: the demo's held-out val scenes (at most DEMO_SCENES, the whole 19.5 s log each; --quick:
# QUICK_SECONDS), sized for the demo's 15-minute budget: about 1.5 minutes of CPU for 20 scenes x 39 closed-loop
# steps x 2 models.
DEMO_SCENES = 20
QUICK_SECONDS = 2.0
SUMMARY_KEYS = ("driving_score", "driving_score_std", "route_completion", "infraction_penalty", "infractions",
                "red_light_and_crosswalk_per_km", "distance_km", "collisions_by_agent_kind")


def variant_config(config: Config, variant: str, stage: int, steps: int, init: str = "",
                   learning_rate: float | None = None) -> Config:
  """The config of one training run: stage, steps, images on or off (vision_blind: drive.run.blind_config, the twin
  `mvlad drive` loads), stage-1 init, learning rate."""
  from mvlad_jax.drive.run import blind_config

  train = dataclasses.replace(config.train, stage=stage, steps=steps, init_checkpoint=init,
                              warmup_steps=min(config.train.warmup_steps, max(steps // 5, 1)),
                              learning_rate=config.train.learning_rate if learning_rate is None else learning_rate)
  out = dataclasses.replace(config, name=f"{config.name}-{variant}-stage{stage}", train=train)
  return blind_config(out) if variant == "vision_blind" else out


def _train_run(config: Config, workdir: Path, progress: bool) -> None:
  """One run through train_from_config, the function `mvlad train` runs (the same config counts the same steps)."""
  from mvlad_jax.train.loop import train_from_config

  train_from_config(config, workdir, progress=progress)


def action_embeddings(config: Config, path: Path, steps: int, progress: bool = True) -> dict[str, Any]:
  """Trains the geometry-aware action embeddings on the train split's waypoints and saves E.npz at ``path``."""
  from mvlad_jax.actions.codebook import load_codebook, trajectory_steps
  from mvlad_jax.actions.embed_train import train_action_embeddings
  from mvlad_jax.actions.embeddings import save_action_embeddings

  action = dataclasses.replace(config.action, embed_steps=steps)
  codebook = load_codebook(action.codebook_path)
  points = trajectory_steps(full_futures(config.data.prepared_dir, config.data.train_split), codebook.mode)
  points = points.reshape(-1, 2)
  result = train_action_embeddings(codebook, points, action, action.embed_dim or config.model.d_model,
                                   seed=config.train.seed, progress=progress)
  report = {k: v for k, v in result.report.items() if k != "history"}
  save_action_embeddings(path, result.embeddings, result.projection, {"steps": steps, "report": report})
  return report


def constant_velocity_predictions(config: Config, split: str) -> dict[str, np.ndarray]:
  """sample_token -> constant-velocity waypoints [6, 2] of every keyframe of ``split`` (the past ends one step
  before the current position, the ego origin)."""
  from mvlad_jax.data.store import Store
  from mvlad_jax.evaluate.baselines import constant_velocity

  store = Store(Path(config.data.prepared_dir) / f"{split}.store")
  past = np.asarray(store.column("past_waypoints"), np.float64)  # [n, P, 2], oldest first
  with_current = np.concatenate([past, np.zeros_like(past[:, :1])], axis=1)  # [n, P + 1, 2]
  predicted = constant_velocity(with_current, config.action.num_waypoints)
  return {store.text("sample_token", i): predicted[i] for i in range(len(store))}


def evaluate_variant(config: Config, workdir: Path) -> tuple[dict[str, Any], Any]:
  """evaluate_split of the latest checkpoint in ``workdir`` on data.eval_split (drive samples only)."""
  from mvlad_jax.evaluate.model_loading import load_on_mesh
  from mvlad_jax.evaluate.runner import evaluate_split

  config = dataclasses.replace(config, data=dataclasses.replace(config.data, use_qa=False))
  mesh, model = load_on_mesh(workdir, config)
  return evaluate_split(config, model, mesh, config.data.eval_split)


def answer_questions(config: Config, workdir: Path, count: int) -> list[dict[str, str]]:
  """The model's answers to the first ``count`` val questions (one per keyframe, spread over the split)."""
  import jax

  from mvlad_jax.data.pipeline import PreparedSource, SampleTransform, builder_from_config
  from mvlad_jax.data.sequences import TASK_QA
  from mvlad_jax.evaluate.decoding import BatchDecoder
  from mvlad_jax.evaluate.model_loading import load_on_mesh
  from mvlad_jax.evaluate.qa import normalize_answer

  data = config.data
  source = PreparedSource(data.prepared_dir, data.eval_split, stage=2, require_full_future=False, use_qa=True,
                          max_qa_per_keyframe=1)
  qa_items = np.flatnonzero(source.items[:, 0] == TASK_QA)
  if not len(qa_items) or count < 1:
    return []
  chosen = qa_items[np.linspace(0, len(qa_items) - 1, min(count, len(qa_items))).round().astype(int)]
  builder = builder_from_config(config)
  source.encode_actions(builder.encode_actions)
  transform = SampleTransform(builder, source.store.info["nuscenes_root"], tuple(config.vision.cameras),
                              data.image_size, data.use_images and config.vision.enabled)
  raws = [source[int(i)] for i in chosen]
  samples = [transform.map(raw) for raw in raws]
  batch_size = config.decode.batch_size
  samples += [samples[-1]] * (-len(samples) % batch_size)  # whole batches
  mesh, model = load_on_mesh(workdir, config)
  decoder = BatchDecoder(config, model, mesh)
  answers = []
  for start in range(0, len(samples), batch_size):
    rows = samples[start:start + batch_size]
    batch = {key: np.stack([row[key] for row in rows]) for key in rows[0]}
    output = decoder(batch, jax.random.key(config.train.seed), plan_only=False).output
    answers += [builder.decode_reasoning(ids) for ids in output["token_ids"]]
  return [{"sample_token": source.store.text("sample_token", int(raw["sample_index"])), "question": raw["question"],
           "answer": answer, "reference": normalize_answer(raw["answer"])}
          for raw, answer in zip(raws, answers)]


def run_demo(out: str | Path, config: Config, settings: DemoSettings, *, progress: bool = True) -> dict[str, Any]:
  """Runs every step of the demo and writes ``out`` (see the module docstring); returns metrics.json's content."""
  from mvlad_jax import report
  from mvlad_jax.actions.codebook import load_codebook
  from mvlad_jax.actions.report import write_report
  from mvlad_jax.evaluate.planning import json_safe, score
  from mvlad_jax.data.synth import ensure_data

  say = (lambda message: print(f"mvlad demo: {message}", flush=True)) if progress else (lambda message: None)
  started = time.perf_counter()
  timings: dict[str, float] = {}

  def lap(name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] = round(now - since, 2)
    return now

  config = ensure_data(config, quiet=not progress)
  if settings.vision_warmup_steps is not None:
    config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                   vision_warmup_steps=settings.vision_warmup_steps))
  tick = lap("data", started)
  out = Path(out)
  with atomic_directory(out) as tmp:
    say("codebook report and geometry-aware action embeddings")
    codebook = load_codebook(config.action.codebook_path)
    trajectories = full_futures(config.data.prepared_dir, config.data.train_split)
    codebook_report = write_report(codebook, trajectories, tmp / "figures" / "codebook")
    embedding_report = action_embeddings(config, tmp / "action_embeddings.npz", settings.embed_steps, progress)
    config = dataclasses.replace(config, action=dataclasses.replace(config.action,
                                                                    embedding_path=str(tmp / "action_embeddings.npz")))
    tick = lap("codebook_and_embeddings", tick)

    final: dict[str, tuple[Config, Path]] = {}
    for variant in VARIANTS:
      init = ""  # stage 2 starts from stage 1's run, at stage2_lr_scale of the learning rate
      for stage, steps in ((1, settings.stage1_steps), (2, settings.stage2_steps)):
        run_config = variant_config(config, variant, stage, steps, init=init, learning_rate=None if stage == 1
                                    else config.train.learning_rate * settings.stage2_lr_scale)
        workdir = tmp / "runs" / variant / f"stage{stage}"
        say(f"{variant}: stage {stage}, {steps} steps" + (", initialised from stage 1" if init else ""))
        _train_run(run_config, workdir, progress)
        tick = lap(f"{variant}_stage{stage}", tick)
        init = str(workdir)
      final[variant] = (run_config, workdir)

    evaluations, outputs = {}, {}
    for variant, (variant_cfg, workdir) in final.items():
      say(f"{variant}: evaluating on the held-out {config.data.eval_split} scenes")
      evaluations[variant], outputs[variant] = evaluate_variant(variant_cfg, workdir)
      tick = lap(f"{variant}_evaluate", tick)
    ground_truth = outputs["model"].ground_truth
    cv = constant_velocity_predictions(config, config.data.eval_split)
    predictions = {**{variant: outputs[variant].trajectories for variant in VARIANTS},
                   "constant_velocity": {t: cv[t].tolist() for t in ground_truth}}
    entries = {name: score({t: np.asarray(w) for t, w in p.items()}, ground_truth) for name, p in predictions.items()}
    for name, p in {**predictions, "ground_truth": ground_truth}.items():
      atomic_write_json(tmp / "predictions" / f"{name}.json", p)
    answers = answer_questions(final["model"][0], final["model"][1], settings.questions)
    tick = lap("questions", tick)

    # Closed loop: the same models drive the val scenes; DIR/closed_loop/.
    closed_loop = demo_closed_loop(final, tmp / "closed_loop", quick=settings == QUICK, progress=say)
    tick = lap("closed_loop", tick)

    say("pictures and report")
    figures = report.draw_samples(tmp / "figures", config, outputs, cv, settings.pictures)
    report.loss_curves(tmp / "figures" / "loss_curves.png",
                       {f"{variant} stage {stage}": report.read_metrics_log(tmp / "runs" / variant / f"stage{stage}")
                        for variant in VARIANTS for stage in (1, 2)})
    lap("report", tick)
    timings["total"] = round(time.perf_counter() - started, 2)
    metrics = {
        **{name: json_safe(entry) for name, entry in entries.items()},
        "improvement_at_3s": report.improvements(entries, "l2_at_3s"),
        "closed_loop": closed_loop,
        "evaluation": {variant: json_safe(evaluations[variant]) for variant in VARIANTS},
        "codebook": {k: v for k, v in codebook_report.items() if k != "usage"},
        "action_embeddings": embedding_report,
        "settings": dataclasses.asdict(settings), "seconds": timings,
        "world": {"scenes": config.data.synth_scenes, "seed": config.data.synth_seed,
                  "prepared_dir": config.data.prepared_dir},
    }
    atomic_write_text(tmp / "report.md", report.markdown(metrics, figures, outputs["model"], answers))
    # The runs' config.json files name the temp folder (embeddings, stage-1 init): point them at ``out``, where the
    # folder will be, so `mvlad evaluate` / `mvlad train` can use a run's own config after the demo.
    for path in sorted((tmp / "runs").glob("*/*/config.json")):
      atomic_write_text(path, path.read_text().replace(str(tmp), str(out.absolute())))
    atomic_write_json(tmp / "metrics.json", metrics)  # last: its presence says the folder is complete
  say(f"wrote {out}/ in {timings['total']:.0f} s: " + report.summary_line(metrics))
  return metrics


def demo_closed_loop(final: dict[str, tuple[Any, Path]], out: Path, *, quick: bool,
                     progress: Callable[[str], None] = lambda message: None) -> dict[str, Any]:
  """The closed-loop section: the demo's model and its vision-blind twin, constant velocity and the expert drive the
  val scenes, and the results go to ``out`` (closed_loop.json, timing.json, report.md, gifs/). ``final`` maps
  "model" / "vision_blind" to (config, training workdir). Returns metrics.json's "closed_loop" entry: per planner
  the overall driving score and infractions, plus the settings."""
  from mvlad_jax.drive.cli import write_outputs
  from mvlad_jax.drive.run import DriveSettings, drive, world_of

  config, workdir = final["model"]
  world = world_of(config)
  scenes = min(DEMO_SCENES, len(world.splits[config.data.eval_split]))
  settings = DriveSettings(scenes=scenes, seconds=QUICK_SECONDS if quick else 0.0)
  progress(f"closed loop: {scenes} val scenes, model / vision_blind / constant_velocity / expert")
  result = drive(config, workdir, final["vision_blind"][1], settings, progress=progress)
  write_outputs(Path(out), result, gifs=2)
  record = result["closed_loop"]
  return {"settings": record["settings"], "penalties": record["penalties"],
          **{planner: {key: entry["overall"][key] for key in SUMMARY_KEYS}
             for planner, entry in record["planners"].items()},
          "step_median_s": {planner: entry["step_median_s"] for planner, entry in result["timing"].items()},
          "report": f"{Path(out).name}/report.md"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument, add_progress_argument

  parser.add_argument("--out", required=True, help="output folder (replaced atomically when the demo completes)")
  add_config_argument(parser, default=str(DEFAULT_CONFIG), missing="default: configs/demo.py")
  parser.add_argument("--quick", action="store_true", help="a few steps and scenes: checks the plumbing only")
  parser.add_argument("--stage1-steps", type=int, default=None, help="override the stage-1 step count")
  parser.add_argument("--stage2-steps", type=int, default=None, help="override the stage-2 step count")
  add_progress_argument(parser)
  add_force_argument(parser)


def main(args: argparse.Namespace) -> int:
  check_output(args.out, "demo", inputs=(args.config,), force=args.force)
  config = load_config(args.config)
  if args.quick:  # before the overrides, which may set it
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, synth_scenes=QUICK_SCENES))
  config = apply_overrides(config, args.config_overrides)
  settings = QUICK if args.quick else DemoSettings()
  for name in ("stage1_steps", "stage2_steps"):
    value = getattr(args, name)
    if value is not None:
      if value < 1:
        raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
      settings = dataclasses.replace(settings, **{name: value})
  run_demo(args.out, config, settings, progress=not args.no_progress)
  mark_output(args.out, "demo")
  return 0
